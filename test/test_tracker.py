"""Hazard tracks: stable ids across frames and sensors, confidence, moving platforms, cap."""
import numpy as np
import pytest

from scafusion_core.structures import Detections
from scafusion_core.testing.lunar_scan import pose, scan
from scafusion_ros.hazard_map import CameraView, HazardMap
from scafusion_ros.tracker import HazardTracker, TrackerConfig

CLASSES = ('meteor', 'platform')


def box(x, y, size=0.4):
    return [x, y, 0.15, size, size, 0.3, 0.0]


def test_a_rock_seen_by_camera_and_lidar_in_alternate_frames_keeps_one_track_id():
    """Through the map: the rover drives and turns; odd frames are camera + LiDAR detections
    (tight), even ones LiDAR-only (the camera is masked: 0.6 m off, other size, lower score).
    In the LiDAR frame the rock moves by 0.4 m a frame; in the odom frame it stays."""
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    Tc = np.eye(4)
    Tc[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    cam = CameraView(K, Tc, 640, 480)
    rock = np.array([15.0, 3.0, 0.2])
    hm = HazardMap()
    ids = []
    for k in range(16):
        T = pose(0.4 * k, 0.0, yaw=0.02 * k)
        both = k % 2 == 1
        # the LiDAR-only centre is 0.6 m off, on alternating sides
        err = np.array([0.1, -0.05]) if both else 0.6 * np.array([(-1) ** (k // 2), 0.3])
        c = np.linalg.inv(T) @ np.append(rock + np.append(err, 0.0), 1.0)
        size = 0.45 if both else 0.6
        d = Detections([[c[0], c[1], c[2], size, size, 0.3, 0.0, 0, 0]],
                       [0.7 if both else 0.4], [0], CLASSES)
        cloud = scan(T, [(15.0, 3.0, 0.45, 0.45, 0.3)], n_azimuth=300)
        out = hm.on_frame(k * 100_000_000, T, cloud, d, [cam] if both else [])
        ids.append(out.track_ids[0])
    assert set(ids) == {ids[0]} and ids[0] != ''
    assert out.tracks.confidence[0] > 0.99          # repeated detections raise it


def test_one_frame_false_positives_fade_and_repeated_detections_rise():
    tr = HazardTracker(TrackerConfig(clear_misses=5, miss_decay=0.8, lethal_confidence=0.3))
    a = tr.update([box(10, 0)], [0.35], ['meteor'])
    assert a.ids == ('1',) and tr.tracks().lethal.tolist() == [True]
    tr.update([], [], [], visible=[True])
    ts = tr.tracks()
    assert ts.lethal.tolist() == [False] and ts.confidence[0] == pytest.approx(0.28)
    for _ in range(3):
        tr.update([], [], [], visible=[True])
    assert len(tr) == 1
    tr.update([], [], [], visible=[True])
    assert len(tr) == 0                               # K = 5 looks without a detection
    c = [tr.update([box(5, 5)], [0.4], ['meteor']).confidence[0] for _ in range(4)]
    assert np.all(np.diff(c) > 0) and c[-1] == pytest.approx(1 - 0.6 ** 4, rel=1e-5)


def test_out_of_view_tracks_persist_and_contradicted_tracks_go():
    tr = HazardTracker()
    tr.update([box(1, 0), box(8, 0)], [0.5, 0.5], ['meteor', 'meteor'])
    for _ in range(100):
        tr.update([], [], [], visible=[False, False])
    ts = tr.tracks()
    assert ts.ids == ('1', '2') and np.allclose(ts.confidence, 0.5)
    # each contradicted frame halves the confidence (contradiction_decay 0.5): 0.5 -> 0.25
    # -> 0.125 -> 0.0625, below 0.1 at the third
    for _ in range(2):
        tr.update([], [], [], contradicted=[False, True])
    assert tr.tracks().ids == ('1', '2') and np.isclose(tr.tracks().confidence[1], 0.125)
    tr.update([], [], [], contradicted=[False, True])
    assert tr.tracks().ids == ('1',)
    # a detection wins over a contradiction in the same frame
    tr.update([box(1.1, 0)], [0.5], ['meteor'], contradicted=[True])
    assert tr.tracks().ids == ('1',)


def test_platform_tracks_may_move_rocks_do_not():
    tr = HazardTracker(TrackerConfig(gate=1.0, moving_gate=3.0))
    ids_p, ids_m = set(), set()
    for k in range(6):
        a = tr.update([box(2.0 * k, 10.0, 3.0), box(1.5 * k, -10.0)], [0.8, 0.8],
                      ['platform', 'meteor'])
        ids_p.add(a.ids[0])
        ids_m.add(a.ids[1])
    assert len(ids_p) == 1                      # the platform drove 2 m per frame
    assert len(ids_m) == 6                      # a "rock" that jumps 1.5 m is a new one
    p = [t for t, n in zip(tr.tracks().boxes, tr.tracks().names) if n == 'platform'][0]
    assert p[0] == pytest.approx(10.0)          # follows its latest detection
    # a static rock's position is smoothed, not replaced
    tr = HazardTracker()
    tr.update([box(0.0, 0.0)], [0.8], ['meteor'])
    tr.update([box(0.4, 0.0)], [0.8], ['meteor'])
    assert tr.tracks().boxes[0, 0] == pytest.approx(0.2)


def test_classes_never_share_a_track_and_the_cap_holds():
    tr = HazardTracker(TrackerConfig(max_tracks=10))
    a = tr.update([box(0, 0), box(0, 0)], [0.9, 0.9], ['meteor', 'platform'])
    assert a.ids[0] != a.ids[1]
    rng = np.random.default_rng(0)
    for _ in range(30):
        xy = rng.uniform(-50, 50, (8, 2))
        a = tr.update([box(x, y) for x, y in xy], rng.uniform(0.3, 0.9, 8), ['meteor'] * 8)
        assert len(tr) <= 10
        assert len(a.ids) == 8
    ts = tr.tracks()
    assert len(set(ts.ids)) == len(ts.ids)


def test_ids_are_not_reused_after_a_reset():
    tr = HazardTracker()
    first = tr.update([box(0, 0), box(5, 0)], [0.5, 0.5], ['meteor'] * 2).ids
    tr.reset()
    again = tr.update([box(0, 0)], [0.5], ['meteor']).ids
    assert len(tr) == 1 and again[0] not in first
    assert tr.update([box(0, 0)], [0.5], ['meteor']).numbers.dtype == np.uint32


def test_bad_evidence_shapes_are_refused():
    tr = HazardTracker()
    tr.update([box(0, 0)], [0.5], ['meteor'])
    with pytest.raises(ValueError):
        tr.update([], [], [], visible=[True, False])
    with pytest.raises(ValueError):
        tr.update([box(0, 0)], [0.5, 0.4], ['meteor'])


def test_duplicate_detections_of_one_rock_share_its_track():
    """The decoder keeps neighbouring peaks: one rock comes as several boxes in a frame. They
    take one track (no new track per duplicate), so the cap is not filled by duplicates: a
    rock near the rover seen at a low score keeps its track among 100 duplicated far ones."""
    tr = HazardTracker(TrackerConfig(max_tracks=120))
    a = tr.update([box(5, 0), box(5.3, 0.2), box(4.9, -0.2)], [0.4, 0.6, 0.35], ['meteor'] * 3)
    assert len(tr) == 1 and set(a.ids) == {a.ids[0]} and a.ids[0] != ''
    assert tr.tracks().boxes[0, 0] == pytest.approx(5.3)    # the most confident starts it
    a = tr.update([box(5.1, 0), box(5.4, 0.1)], [0.5, 0.5], ['meteor'] * 2)
    assert len(tr) == 1 and set(a.ids) == {tr.tracks().ids[0]}
    # two rocks 1.5 m apart stay two
    tr.update([box(20, 0), box(21.5, 0)], [0.5, 0.5], ['meteor'] * 2)
    assert len(tr) == 3
    rng = np.random.default_rng(1)
    far = rng.uniform(-40, 40, (100, 2)) + [60.0, 0.0]
    for _ in range(5):
        dup = np.concatenate([far, far + rng.normal(0, 0.2, far.shape)])
        a = tr.update([box(x, y) for x, y in dup] + [box(3.0, 1.0)], [0.8] * 200 + [0.3],
                      ['meteor'] * 201)
        assert a.ids[-1] != ''
    assert len(tr) <= 120


def test_a_neighbouring_rock_beyond_the_duplicate_gate_keeps_its_own_track():
    """Two rocks 0.8 m apart, both detected in one frame: with the default ``duplicate_gate``
    (0.7 m) each gets its own track; with a duplicate gate of 1 m (the association gate) the
    second box would be taken for a duplicate of the first and the second rock would never
    get a track of its own."""
    rocks = [box(6.0, 0.0, 0.3), box(6.0, 0.8, 0.3)]
    tight = HazardTracker(TrackerConfig())
    wide = HazardTracker(TrackerConfig(gate=1.0, duplicate_gate=1.0))
    for _ in range(3):
        a = tight.update(rocks, [0.6, 0.5], ['meteor'] * 2)
        b = wide.update(rocks, [0.6, 0.5], ['meteor'] * 2)
    assert len(tight) == 2 and a.ids[0] != a.ids[1]
    assert len(wide) == 1 and b.ids[0] == b.ids[1]
    assert sorted(tight.tracks().boxes[:, 1]) == pytest.approx([0.0, 0.8])
    # a duplicate within the gate still joins: one rock, two boxes 0.3 m apart
    c = tight.update([box(6.0, 0.0, 0.3), box(6.0, -0.3, 0.3)], [0.6, 0.4], ['meteor'] * 2)
    assert len(tight) == 2 and c.ids[0] == c.ids[1]
    with pytest.raises(ValueError):
        TrackerConfig(duplicate_gate=0.0)


@pytest.mark.parametrize('order', ['confidence', 'distance', 'nearest'])
def test_the_cap_keeps_the_tracks_its_order_names(order):
    """Four rock tracks, a cap of 2. ``confidence`` keeps the two most confident, wherever
    they lie; ``distance`` keeps the lethal tracks first, then the others nearest the rover,
    so a weak track beside the rover outlives a less weak one 15 m away; ``nearest`` keeps
    the two nearest, so both weak tracks beside the rover outlive a lethal one 20 m away."""
    tr = HazardTracker(TrackerConfig(max_tracks=2, cap_order=order))
    # lethal far, weak near, weak far, weakest near (lethal_confidence 0.3)
    xy, sc = [(20, 0), (2, 0), (15, 0), (3, 0)], [0.9, 0.2, 0.25, 0.15]
    a = tr.update([box(x, y) for x, y in xy], sc, ['meteor'] * 4, rover_xy=(0.0, 0.0))
    kept = {tuple(int(v) for v in np.round(b[:2])) for b in tr.tracks().boxes}
    assert kept == {'confidence': {(20, 0), (15, 0)}, 'distance': {(20, 0), (2, 0)},
                    'nearest': {(2, 0), (3, 0)}}[order]
    assert sum(bool(i) for i in a.ids) == 2
    with pytest.raises(ValueError, match='cap_order'):
        TrackerConfig(cap_order='age')


def test_a_weak_detection_confirms_a_track_but_starts_none():
    """``start_score``: a detection below it joins a nearby track (or a duplicate of one)
    but starts none; it is reported untracked (id '', number 0), never as another track."""
    tr = HazardTracker(TrackerConfig(start_score=0.3))
    a = tr.update([box(10, 0)], [0.2], ['meteor'])        # no track yet: none starts
    assert a.ids == ('',) and a.numbers[0] == 0 and len(tr) == 0
    a = tr.update([box(5, 0), box(10, 0)], [0.5, 0.2], ['meteor'] * 2)
    assert a.ids[0] and a.ids[1] == '' and a.numbers[1] == 0 and len(tr) == 1
    b = tr.update([box(5.2, 0), box(10, 0)], [0.2, 0.2], ['meteor'] * 2)
    assert b.ids[0] == a.ids[0] and b.ids[1] == '' and len(tr) == 1
    assert tr.tracks().confidence[0] > 0.5          # the weak detection confirmed it


def test_contradictions_wear_a_confident_track_down_instead_of_deleting_it():
    """``contradiction_decay`` 0.5: each contradicted frame halves a track's confidence and
    it goes below 0.1; a confident rock (0.9) outlasts three such frames, a weak one (0.3)
    goes at the second; the default (0) deletes at the first."""
    for decay, frames_kept in ((0.5, (3, 1)), (0.0, (0, 0))):
        for score, kept in zip((0.9, 0.3), frames_kept):
            tr = HazardTracker(TrackerConfig(contradiction_decay=decay))
            tr.update([box(5, 0)], [score], ['meteor'])
            n = 0
            while len(tr) and n < 10:
                tr.update(np.zeros((0, 7)), [], [], np.zeros(1, bool), np.ones(1, bool))
                n += len(tr)
            assert n == kept, (decay, score, n)
            assert tr.removals[-1][1] == 'contradicted'
    with pytest.raises(ValueError, match='contradiction_decay'):
        TrackerConfig(contradiction_decay=1.0)


def test_a_track_fed_two_neighbouring_rocks_spreads_its_footprint_over_both():
    """Detections alternating between two rocks 0.9 m apart (both within the gate) make one
    track between them; its spread is their distance from its centre, capped by
    footprint_spread, and the lethal footprint the map draws grows by it. A rock whose
    detections fall on one spot keeps spread 0; footprint_spread 0 means no growth."""
    from msg_adapters.hazards import HazardGridConfig
    from scafusion_ros.map_raster import lethal_detections
    cfg = TrackerConfig(footprint_spread=1.0, min_gain=0.2)
    tr = HazardTracker(cfg)
    for k in range(30):
        tr.update([box(10.0 + 0.9 * (k % 2), 0.0), box(0.0, 8.0)], [0.5, 0.5],
                  ['meteor', 'meteor'])
    ts = tr.tracks()
    assert len(ts) == 2
    pair, alone = (0, 1) if ts.boxes[0, 1] < 4 else (1, 0)
    assert 10.2 < ts.boxes[pair, 0] < 10.7
    assert ts.spread[pair] == pytest.approx(0.45, abs=0.08)
    assert ts.spread[alone] == 0.0
    grid = HazardGridConfig(classes=None)
    dets = lethal_detections(ts, np.eye(4), grid)
    size = {round(float(b[1])): float(b[3]) for b in dets.boxes}
    assert size[0] == pytest.approx(0.4 + 2 * ts.spread[pair])
    assert size[8] == pytest.approx(0.4)
    capped = HazardTracker(TrackerConfig(footprint_spread=0.2))
    off = HazardTracker(TrackerConfig())
    for k in range(30):
        for t in (capped, off):
            t.update([box(10.0 + 0.9 * (k % 2), 0.0)], [0.5], ['meteor'])
    assert capped.tracks().spread[0] == pytest.approx(0.2)
    assert off.tracks().spread[0] == 0.0
    assert lethal_detections(off.tracks(), np.eye(4), grid).boxes[0, 3] == pytest.approx(0.4)


def test_a_rock_whose_detections_join_a_neighbours_track_keeps_a_satellite_footprint():
    """A rock 0.9 m from a tracked neighbour, detected in the frames that miss the neighbour:
    its detections join the neighbour's track (within the gate), and with satellite_gate set
    (0.5 m, the default) the map draws a footprint where they fell, with the rock's own box,
    which stays while the track is out of view and goes after clear_misses looks with no
    detection near it. Off (0) or a rock whose detections fall on one spot: no satellite."""
    from msg_adapters.hazards import HazardGridConfig
    from scafusion_ros.map_raster import lethal_detections
    grid = HazardGridConfig(classes=None)
    tr = HazardTracker(TrackerConfig(satellite_gate=0.5, clear_misses=4))
    off = HazardTracker(TrackerConfig(satellite_gate=0.0))
    for k in range(12):
        b = [box(10.9, 0.0)] if k % 3 == 2 else [box(10.0, 0.0)]
        for t in (tr, off):
            t.update(b, [0.6] * len(b), ['meteor'] * len(b))
    ts = tr.tracks()
    assert len(ts) == 1 and 10.0 <= ts.boxes[0, 0] < 10.45    # one track, nearer the first rock
    assert ts.satellites.shape == (1, 8) and ts.satellites[0, 0] == 0
    assert ts.satellites[0, 1] == pytest.approx(10.9, abs=0.05)
    dets = lethal_detections(ts, np.eye(4), grid)
    assert len(dets) == 2
    assert sorted(dets.boxes[:, 0]) == pytest.approx([ts.boxes[0, 0], ts.satellites[0, 1]])
    assert np.allclose(dets.scores, ts.confidence[0])
    assert len(off.tracks().satellites) == 0 and len(lethal_detections(
        off.tracks(), np.eye(4), grid)) == 1
    for _ in range(10):                       # out of every sensor's view: it stays
        tr.update(np.zeros((0, 7)), [], [])
    assert len(tr.tracks().satellites) == 1
    for _ in range(3):                        # looked at, detected at the track only
        tr.update([box(10.0, 0.0)], [0.6], ['meteor'])
    assert len(tr.tracks().satellites) == 1
    tr.update([box(10.0, 0.0)], [0.6], ['meteor'])
    assert len(tr.tracks().satellites) == 0   # the 4th look without it
    # one spot, scatter within the gate: none; the cap of satellites per track holds
    one = HazardTracker(TrackerConfig(satellite_gate=0.5, satellite_max=2))
    for k in range(20):
        one.update([box(5.0 + 0.1 * (k % 3), 0.0)], [0.6], ['meteor'])
    assert len(one.tracks().satellites) == 0
    for k in range(9):
        one.update([box(5.0, 0.0), box(5.0 + 0.6 * np.cos(k), 0.6 * np.sin(k))], [0.6, 0.6],
                   ['meteor', 'meteor'])
    assert 1 <= len(one.tracks().satellites) <= 2
    one.drop(np.ones(1, bool))
    assert len(one.tracks().satellites) == 0  # they go with their track
    with pytest.raises(ValueError, match='satellite_gate >= 0'):
        TrackerConfig(satellite_gate=-1.0)
