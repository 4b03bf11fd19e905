"""The hazard map without DDS: coverage, odom-frame memory, clearing and the safety rules.

Scenes are flat ground (z = 0 in odom) scanned by a synthetic 32-beam LiDAR 1.6 m high
(``scafusion_core.testing.lunar_scan``), with a front camera 0.45 m ahead, 0.25 m below the
LiDAR, pitched 8 deg down (as the sim's rig).
"""
import numpy as np
import pytest

from msg_adapters.hazards import FREE, LETHAL, UNKNOWN
from scafusion_core.structures import Detections
from scafusion_core.testing.lunar_scan import front_camera, pose, scan, VLP32C_ELEVATION_DEG
from scafusion_ros.coverage import CoverageConfig
from scafusion_ros.hazard_map import CameraView, HazardMap, HazardMapConfig
from scafusion_ros.tracker import TrackerConfig

CLASSES = ('meteor', 'platform')
CAM = CameraView(*front_camera())
K, W, H = CAM.K, CAM.width, CAM.height


def dets_lidar(T, rocks, score=0.6, names=None):
    """Detections in the LiDAR frame of odom boxes ``(x, y, sx, sy, h)``."""
    inv = np.linalg.inv(T)
    boxes = []
    for x, y, sx, sy, h in rocks:
        c = inv @ np.array([x, y, h / 2, 1.0])
        boxes.append([c[0], c[1], c[2], sx, sy, h, -np.arctan2(T[1, 0], T[0, 0]), 0, 0])
    names = names or ['meteor'] * len(rocks)
    return Detections(np.array(boxes).reshape(-1, 9), np.full(len(rocks), score),
                      [CLASSES.index(n) for n in names], CLASSES)


def cell(out, x, y, lidar=False, T=None):
    """Value of the map cell holding odom point ``(x, y)`` (``lidar``: of the LiDAR grid)."""
    if lidar:
        p = np.linalg.inv(T) @ np.array([x, y, 0.0, 1.0])
        x, y = p[0], p[1]
        ox, oy = out.lidar_origin
        g = out.lidar_grid
    else:
        ox, oy = out.origin
        g = out.grid
    return int(g[int((y - oy) // out.resolution), int((x - ox) // out.resolution)])


def test_a_rock_entering_the_blind_zone_stays_lethal():
    rock = (12.0, 0.0, 0.4, 0.4, 0.3)
    hm = HazardMap()
    ids = set()
    for k, x in enumerate(np.arange(0.0, 11.6, 0.5)):
        T = pose(x, 0.0)
        dist = rock[0] - x
        # the detector finds it only while 4 m or more ahead (LiDAR + camera both see it)
        seen = [rock] if dist >= 4.0 else []
        out = hm.on_frame(k * 500_000_000, T, scan(T, [rock], n_azimuth=600),
                          dets_lidar(T, seen), [CAM])
        ids.update(out.track_ids)
        assert cell(out, rock[0], rock[1]) == LETHAL, f'rock {dist:.1f} m ahead not lethal'
        assert cell(out, rock[0], rock[1], lidar=True, T=T) == LETHAL
    assert ids == {'1'}
    assert len(out.tracks) == 1 and out.tracks.ids == ('1',)


def test_lidar_ground_returns_clear_a_false_hazard():
    fp = (9.7, 0.0, 0.4, 0.4, 0.3)
    hm = HazardMap()
    T = pose(0.0, 0.0)
    ground = scan(T, [], n_azimuth=900)
    out = hm.on_frame(0, T, ground, dets_lidar(T, [fp]))
    assert cell(out, 9.7, 0.0) == LETHAL
    # no camera: only the LiDAR rays that cross the footprint low can clear it; each such
    # frame halves its confidence (tracks.contradiction_decay 0.5): 0.6 -> 0.3 -> 0.15 ->
    # 0.075, below 0.1 at the third, and it stops being lethal (0.3) after the second
    for k in (1, 2):
        out = hm.on_frame(k * 100_000_000, T, ground, dets_lidar(T, []))
        assert len(out.tracks) == 1
    assert cell(out, 9.7, 0.0) != LETHAL
    out = hm.on_frame(300_000_000, T, ground, dets_lidar(T, []))
    assert len(out.tracks) == 0
    assert cell(out, 9.7, 0.0) == FREE
    # the same detection on a real rock is not cleared by the rays the rock stops
    hm = HazardMap()
    rocky = scan(T, [fp], n_azimuth=900)
    hm.on_frame(0, T, rocky, dets_lidar(T, [fp]))
    for k in range(1, 4):
        out = hm.on_frame(k * 100_000_000, T, rocky, dets_lidar(T, []))
        assert cell(out, 9.7, 0.0) == LETHAL and len(out.tracks) == 1


def test_the_camera_clears_a_false_hazard_after_k_frames():
    fp = (12.0, 0.0, 0.4, 0.4, 0.3)
    cfg = HazardMapConfig(clear_rays=10 ** 6,     # the LiDAR never clears
                          tracker=TrackerConfig(clear_misses=4, miss_decay=1.0))
    hm = HazardMap(cfg)
    T = pose(0.0, 0.0)
    ground = scan(T, [], n_azimuth=600)
    hm.on_frame(0, T, ground, dets_lidar(T, [fp]), [CAM])
    for k in range(1, 4):
        out = hm.on_frame(k * 100_000_000, T, ground, dets_lidar(T, []), [CAM])
        assert cell(out, 12.0, 0.0) == LETHAL, f'cleared after {k} camera frames'
    out = hm.on_frame(400_000_000, T, ground, dets_lidar(T, []), [CAM])
    assert cell(out, 12.0, 0.0) == FREE and len(out.tracks) == 0
    # behind the rover no camera looks: the same false hazard persists
    hm = HazardMap(cfg)
    back = (-12.0, 0.0, 0.4, 0.4, 0.3)
    hm.on_frame(0, T, ground, dets_lidar(T, [back]), [CAM])
    for k in range(1, 8):
        out = hm.on_frame(k * 100_000_000, T, ground, dets_lidar(T, []), [CAM])
    assert cell(out, -12.0, 0.0) == LETHAL


def test_a_rock_the_lidar_hits_is_no_camera_miss():
    """The detector stops finding a real rock in the camera's view: its LiDAR returns (its
    front face) occlude its footprint from the camera, so the camera-miss rule does not count
    those frames and the rock stays; the same box on bare ground is cleared after
    ``clear_misses`` camera frames."""
    rock = (8.0, 0.0, 0.5, 0.5, 0.4)
    cfg = HazardMapConfig(clear_rays=10 ** 6,     # the LiDAR never clears
                          tracker=TrackerConfig(clear_misses=4, miss_decay=1.0))
    T = pose(0.0, 0.0)
    for world, kept in (([rock], True), ([], False)):
        hm = HazardMap(cfg)
        cloud = scan(T, world, n_azimuth=900)
        hm.on_frame(0, T, cloud, dets_lidar(T, [rock]), [CAM])
        for k in range(1, 6):
            out = hm.on_frame(k * 100_000_000, T, cloud, dets_lidar(T, []), [CAM])
        assert (len(out.tracks) == 1) == kept
        assert (cell(out, 8.0, 0.0) == LETHAL) == kept


def test_a_lidar_timeout_turns_the_memory_unknown():
    rock = (10.0, 2.0, 0.4, 0.4, 0.3)
    hm = HazardMap()
    T = pose(0.0, 0.0)
    out = hm.on_frame(0, T, scan(T, [rock], n_azimuth=600), dets_lidar(T, [rock]), [CAM])
    assert (out.grid == FREE).sum() > 1000
    out = hm.on_timeout(600_000_000)
    assert out.stamp_ns == 600_000_000
    assert not (out.grid == FREE).any() and not (out.lidar_grid == FREE).any()
    assert cell(out, 10.0, 2.0) == LETHAL           # a remembered hazard is never made free
    assert (out.grid == UNKNOWN).sum() > 0.9 * out.grid.size
    # when the LiDAR is back, only what it observes again is free
    T = pose(0.1, 0.0)
    out = hm.on_frame(700_000_000, T, scan(T, [rock], n_azimuth=600), dets_lidar(T, []))
    assert (out.grid == FREE).any() and cell(out, 10.0, 2.0) == LETHAL


@pytest.mark.parametrize('jump,stamp,reason', [((5.0, 0.0, 0.0), 100_000_000, 'odometry jump'),
                                               ((0.0, 0.0, 1.2), 100_000_000, 'odometry jump'),
                                               ((0.0, 0.0, 0.0), -30 * 10 ** 9, 'clock jump')])
def test_an_odometry_or_clock_jump_drops_the_memory(jump, stamp, reason):
    rock = (10.0, 0.0, 0.4, 0.4, 0.3)
    hm = HazardMap()
    T = pose(0.0, 0.0)
    out = hm.on_frame(0, T, scan(T, [rock], n_azimuth=600), dets_lidar(T, [rock]), [CAM])
    assert out.reset_reason == '' and cell(out, 10.0, 0.0) == LETHAL
    T2 = pose(*jump)
    out = hm.on_frame(stamp, T2, scan(T2, [], n_azimuth=600), dets_lidar(T2, []), [CAM])
    assert out.reset_reason.startswith(reason)
    assert hm.status()['hazard_map_last_reset'] == out.reset_reason
    assert hm.status()['hazard_map_resets'] == '1'
    assert len(out.tracks) == 0 and not (out.grid == LETHAL).any()
    out = hm.on_frame(stamp + 100_000_000, T2, scan(T2, [], n_azimuth=600), dets_lidar(T2, []))
    assert out.reset_reason == ''


def _shadowed(o, p, box):
    """Whether the segment ``o -> p`` (3,) passes through the axis-aligned ``box``."""
    x, y, sx, sy, h = box
    lo, hi = np.array([x - sx / 2, y - sy / 2, 0.0]), np.array([x + sx / 2, y + sy / 2, h])
    d = p - o
    with np.errstate(divide='ignore', invalid='ignore'):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tn, tf = np.nanmax(np.minimum(t1, t2)), np.nanmin(np.maximum(t1, t2))
    return tn <= tf and tf > 0 and tn < 1


def _in_camera(T, x, y):
    Tc = T @ CAM.T_lidar_camera
    q = np.linalg.inv(Tc) @ np.array([x, y, 0.0, 1.0])
    if q[2] <= 0:
        return False
    u, v = K[0, 0] * q[0] / q[2] + K[0, 2], K[1, 1] * q[1] / q[2] + K[1, 2]
    return 0 <= u < W and 0 <= v < H and np.hypot(x - Tc[0, 3], y - Tc[1, 3]) <= 25.6


@pytest.mark.parametrize('mode', ['sensors', 'range'])
def test_no_cell_is_free_that_no_sensor_observed(mode):
    """Oracle on a synthetic scene: every free cell is in the camera's frustum (and range)
    with a line of sight, or on flat ground where a LiDAR ray runs at most 0.15 m above it
    before landing, with a line of sight from the LiDAR."""
    boulder = (8.0, -3.0, 2.0, 2.0, 1.5)
    rock = (14.0, 4.0, 0.5, 0.5, 0.3)
    cfg = HazardMapConfig(coverage=CoverageConfig(mode=mode))
    hm = HazardMap(cfg)
    T = pose(0.0, 0.0, yaw=0.3)
    out = hm.on_frame(0, T, scan(T, [boulder, rock], n_azimuth=900),
                      dets_lidar(T, [rock]), [CAM])
    hh, z0 = 0.15, 1.6
    slopes = np.tan(-np.deg2rad([e for e in VLP32C_ELEVATION_DEG if e < 0]))
    r2 = out.resolution / 2
    ox, oy = out.origin
    o_l = T[:3, 3]
    o_c = (T @ CAM.T_lidar_camera)[:3, 3]

    def hidden(o, p):
        return _shadowed(o, p, boulder) or _shadowed(o, p, rock)

    bad = []
    for j, i in zip(*np.nonzero(out.grid == FREE)):
        x, y = ox + (i + 0.5) * out.resolution, oy + (j + 0.5) * out.resolution
        # a sensor may see part of a cell: its centre or a corner
        corners = [(x + dx, y + dy) for dx, dy in
                   ((0, 0), (-r2, -r2), (-r2, r2), (r2, -r2), (r2, r2))]
        cam_ok = _in_camera(T, x, y) and not all(
            hidden(o_c, np.array([cx, cy, hh])) for cx, cy in corners)
        # a LiDAR ray reaches the cell at most hh above the ground (it would hit a hazard)
        lid_ok = False
        for cx, cy in corners:
            h = z0 - np.hypot(cx - o_l[0], cy - o_l[1]) * slopes
            for hk in h[(h >= -0.05) & (h <= hh + 0.02)]:
                lid_ok = lid_ok or not hidden(o_l, np.array([cx, cy, max(hk, 0.0)]))
        if not (cam_ok or lid_ok):
            bad.append((round(x - o_l[0], 1), round(y - o_l[1], 1)))
    if mode == 'range':      # the former rule calls unobserved cells free: the oracle sees it
        assert len(bad) > 1000
        return
    assert not bad, f'{len(bad)} free cells no sensor observed, e.g. {bad[:5]}'
    assert (out.grid == FREE).sum() > 2000
    # the boulder (not detected) is not free, nor the cells in its shadow
    assert cell(out, 8.0, -3.0) != FREE and cell(out, 8.0, -4.5) != FREE
    assert cell(out, 14.0, 4.0) == LETHAL


def test_memory_stays_bounded():
    cfg = HazardMapConfig(tracker=TrackerConfig(max_tracks=40))
    hm = HazardMap(cfg)
    rng = np.random.default_rng(3)
    ground = scan(pose(0.0, 0.0), [], n_azimuth=300)
    shape = None
    for k in range(40):
        x = 2.0 * k                     # 80 m: more than the 51.2 m window
        T = pose(x, 0.0)
        fps = [(x + rng.uniform(-20, 20), rng.uniform(-20, 20), 0.4, 0.4, 0.3)
               for _ in range(15)]
        out = hm.on_frame(k * 2 * 10 ** 9, T, ground, dets_lidar(T, fps))
        assert len(out.tracks) <= 40
        shape = shape or out.grid.shape
        assert out.grid.shape == shape
        half = shape[0] * out.resolution / 2
        assert np.all(np.abs(out.tracks.boxes[:, 0] - x) <= half + 0.5)
    assert abs(out.origin[0] - (x - half)) <= 1.0


def test_the_odom_map_follows_the_pose_at_the_cloud_stamp():
    rock = (10.0, 5.0, 0.4, 0.4, 0.3)
    hm = HazardMap()
    for k, (x, yaw) in enumerate([(0.0, 0.0), (0.3, 0.1), (0.6, 0.2)]):
        T = pose(x, 0.0, yaw)
        out = hm.on_frame(k * 100_000_000, T, scan(T, [rock], n_azimuth=600),
                          dets_lidar(T, [rock]), [CAM])
        assert out.frame_id == 'odom' and out.stamp_ns == k * 100_000_000
        assert cell(out, 10.0, 5.0) == LETHAL
        assert cell(out, 10.0, 5.0, lidar=True, T=T) == LETHAL
    assert out.track_ids == ('1',) and out.track_numbers.tolist() == [1]


def test_the_parameter_table_gives_the_config_defaults():
    from msg_adapters.hazards import HazardGridConfig
    from scafusion_ros import params as P
    from scafusion_ros.hazard_map import hazard_map_config
    grid = HazardGridConfig(size_x=51.2, size_y=51.2, x_min=-25.6, y_min=-25.6,
                            sensor_range=25.6)
    cfg = hazard_map_config(P.resolve(), grid)
    assert cfg == HazardMapConfig(grid=grid)
    cfg = hazard_map_config(P.resolve({'hazard.coverage': 'range', 'tracks.moving_classes':
                                       [''], 'hazard.camera_range': 12.0}), grid)
    assert cfg.coverage.mode == 'range' and cfg.tracker.moving_classes == ()
    assert cfg.coverage.camera_range == 12.0
    with pytest.raises(ValueError):
        CoverageConfig(mode='raytrace')


def test_obstacle_returns_protect_a_hazard_and_unfree_a_cell():
    T = pose(0.0, 0.0)
    # the detector's box is larger than the rock, which sits off its centre: rays cross the
    # box's core low, but the rock's returns in its footprint keep it
    hm = HazardMap()
    cloud = scan(T, [(10.15, 0.0, 0.25, 0.25, 0.5)], n_azimuth=900)
    hm.on_frame(0, T, cloud, dets_lidar(T, [(9.7, 0.0, 1.2, 1.2, 0.5)]))
    out = hm.on_frame(100_000_000, T, cloud, dets_lidar(T, []))
    assert len(out.tracks) == 1 and cell(out, 9.7, 0.0) == LETHAL
    # a cell observed free, then holding an (undetected) obstacle return, is free no more
    hm = HazardMap()
    out = hm.on_frame(0, T, scan(T, [], n_azimuth=900), dets_lidar(T, []))
    assert cell(out, 9.9, 0.0) == FREE
    # (its front face is hit in the cell 9.8-10.0 m)
    out = hm.on_frame(100_000_000, T, scan(T, [(10.1, 0.0, 0.3, 0.3, 0.5)], n_azimuth=900),
                      dets_lidar(T, []))
    assert cell(out, 9.9, 0.0) == UNKNOWN


def test_a_blind_frame_observes_nothing():
    # no returns: neither the LiDAR nor the camera (whose line of sight the returns check)
    hm = HazardMap()
    T = pose(0.0, 0.0)
    out = hm.on_frame(0, T, np.zeros((0, 3)), dets_lidar(T, []), [CAM])
    assert not (out.grid == FREE).any() and not (out.lidar_grid == FREE).any()
    boulder = (8.0, 0.0, 2.0, 2.0, 1.5)
    seen = hm.on_frame(100_000_000, T, scan(T, [boulder], n_azimuth=600), dets_lidar(T, []),
                       [CAM])
    for k, cloud in enumerate([np.full((5, 4), np.nan), np.zeros((0, 3))]):
        again = hm.on_frame(200_000_000 + k, T, cloud, dets_lidar(T, []), [CAM])
        # memory only: nothing new behind the boulder
        np.testing.assert_array_equal(again.grid == FREE, seen.grid == FREE)


def test_the_lidar_observes_free_only_within_lidar_free_range():
    T = pose(0.0, 0.0)
    cloud = scan(T, [], n_azimuth=600)
    reach = []
    for rng in (10.0, 30.0):
        hm = HazardMap(HazardMapConfig(coverage=CoverageConfig(lidar_free_range=rng)))
        out = hm.on_frame(0, T, cloud, dets_lidar(T, []))          # no camera
        j, i = np.nonzero(out.grid == FREE)
        x = out.origin[0] + (i + 0.5) * out.resolution
        y = out.origin[1] + (j + 0.5) * out.resolution
        reach.append(np.hypot(x, y).max())
    assert reach[0] <= 10.0 + out.resolution and reach[1] > 20.0


def test_the_camera_observes_nothing_free_within_camera_free_min_range():
    """Cells 2.5-4 m ahead, between the LiDAR's rings and in the camera's view: with
    ``camera_free_min_range`` 4 m the camera no longer frees them (they stay unknown), the
    cells beyond stay free, and the tracker's camera looks are unchanged."""
    T = pose(0.0, 0.0)
    cloud = scan(T, [], n_azimuth=600)
    outs = []
    for rmin in (0.0, 4.0):
        hm = HazardMap(HazardMapConfig(coverage=CoverageConfig(camera_free_min_range=rmin)))
        outs.append(hm.on_frame(0, T, cloud, dets_lidar(T, []), [CAM]))
    near = [(x, 0.0) for x in (2.6, 2.9, 3.8)]      # 3.2-3.5 m: a LiDAR ring frees it
    assert all(cell(outs[0], x, y) == FREE for x, y in near)
    assert all(cell(outs[1], x, y) == UNKNOWN for x, y in near)
    free0, free1 = outs[0].grid == FREE, outs[1].grid == FREE
    assert not (free1 & ~free0).any()                  # it only takes free cells away
    j, i = np.nonzero(free0 & ~free1)
    x = outs[0].origin[0] + (i + 0.5) * outs[0].resolution
    y = outs[0].origin[1] + (j + 0.5) * outs[0].resolution
    assert len(x) and np.hypot(x, y).max() <= 4.0      # and only within the range
    assert cell(outs[1], 6.0, 0.0) == FREE
    # a track the camera looks at 6 m out still decays without detections
    for rmin in (0.0, 4.0):
        hm = HazardMap(HazardMapConfig(coverage=CoverageConfig(camera_free_min_range=rmin)))
        rock = (6.0, 0.0, 0.4, 0.4, 0.2)
        first = hm.on_frame(0, T, scan(T, [], n_azimuth=600), dets_lidar(T, [rock], 0.5),
                            [CAM])
        later = hm.on_frame(100_000_000, T, scan(T, [], n_azimuth=600), dets_lidar(T, []),
                            [CAM])
        assert later.tracks.confidence[0] < first.tracks.confidence[0]


def test_a_reset_drops_the_memory_and_says_why():
    rock = (9.0, 1.0, 0.4, 0.4, 0.3)
    hm = HazardMap()
    T = pose(0.0, 0.0)
    cloud = scan(T, [rock], n_azimuth=300)
    first = hm.on_frame(0, T, cloud, dets_lidar(T, [rock]), [CAM])
    hm.on_reset('odometry reset')
    assert hm.status()['hazard_map_last_reset'] == 'odometry reset'
    out = hm.on_timeout(50_000_000)           # nothing remembered: all unknown
    assert (out.grid == UNKNOWN).all() and (out.lidar_grid == UNKNOWN).all()
    assert out.reset_reason == 'odometry reset'
    out = hm.on_frame(100_000_000, T, cloud, dets_lidar(T, [rock]), [CAM])
    assert out.reset_reason == '' and out.track_ids != first.track_ids   # ids never reused
    assert cell(out, 9.0, 1.0) == LETHAL


def test_the_vectorised_evidence_matches_the_per_track_rule():
    """``HazardMap._evidence`` (all tracks at once) gives the per-track rule's verdicts:
    footprint cells by ``box_cells_scaled`` (the centre cell listed again), visible when every
    one is camera-seen and the track is ``miss_min_range`` away, contradicted on
    ``clear_rays`` core crossings and no obstacle return. Random tracks, some off the grid,
    some larger than a platform, one larger than the grid, random layers."""
    from scafusion_ros.rolling_grid import box_cells_scaled, GridGeometry
    rng = np.random.default_rng(3)
    geom = GridGeometry(-10.0, -8.0, 0.2, 80, 100)
    cfg = HazardMapConfig(clear_rays=3)
    hm = HazardMap(cfg)

    class Tracks:
        def __init__(self, boxes):
            self.boxes = boxes

        def __len__(self):
            return len(self.boxes)
    verdicts = np.zeros(2, int)
    for trial in range(20):
        n = int(rng.integers(0, 150))          # several evidence chunks (EVIDENCE_CHUNK)
        boxes = np.column_stack([rng.uniform(-14, 14, n), rng.uniform(-12, 12, n),
                                 np.zeros(n), rng.uniform(0.05, 3.0, n),
                                 rng.uniform(0.05, 3.0, n), np.full(n, 0.3),
                                 rng.uniform(-4, 4, n)])
        if n > 2:
            boxes[1, 3:5] = 40.0                # larger than the grid
        seen = rng.random(geom.shape) < 0.9
        counts = (rng.integers(0, 3, geom.rows * geom.cols) * (rng.random(geom.rows * geom.cols)
                                                               < 0.5),
                  rng.integers(0, 2, geom.rows * geom.cols) * (rng.random(geom.rows * geom.cols)
                                                               < 0.05))
        T = np.eye(4)
        T[:2, 3] = rng.uniform(-3, 3, 2)
        got = hm._evidence(Tracks(boxes), geom, seen, counts, T)
        want_v, want_c = np.zeros(n, bool), np.zeros(n, bool)
        for t in range(n):
            b = boxes[t]
            dist = np.hypot(b[0] - T[0, 3], b[1] - T[1, 3])
            (j, i), (jc, ic) = box_cells_scaled(b, geom, (1.0, cfg.clear_core))
            if not len(j):
                continue
            want_v[t] = dist >= cfg.miss_min_range and bool(seen[j, i].all())
            want_c[t] = counts[0][jc * geom.cols + ic].sum() >= cfg.clear_rays and \
                counts[1][j * geom.cols + i].sum() == 0
        assert np.array_equal(got[0], want_v) and np.array_equal(got[1], want_c), trial
        verdicts += [want_v.sum(), want_c.sum()]
    assert (verdicts > 10).all()         # both rules fired on some tracks


def test_boxes_cells_gives_box_cells_cells():
    from scafusion_ros.rolling_grid import box_cells, boxes_cells, GridGeometry
    rng = np.random.default_rng(5)
    geom = GridGeometry(-5.0, -4.0, 0.2, 40, 50)
    boxes = np.column_stack([rng.uniform(-7, 7, 200), rng.uniform(-6, 6, 200), np.zeros(200),
                             rng.uniform(0.01, 2.5, 200), rng.uniform(0.01, 2.5, 200),
                             np.ones(200), rng.uniform(-4, 4, 200)])
    for scale in (1.0, 0.5):
        inside, jj, ii, centre, cj, ci = boxes_cells(boxes, geom, scale)
        for t in range(len(boxes)):
            j, i = box_cells(boxes[t], geom, scale)
            a, b = np.nonzero(inside[t])
            got = sorted(zip(jj[t, a].tolist(), ii[t, b].tolist())) + \
                ([(int(cj[t]), int(ci[t]))] if centre[t] else [])
            assert sorted(got) == sorted(zip(j.tolist(), i.tolist())), t
