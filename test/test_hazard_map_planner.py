"""The planner's benchmark (bench/hazard_map_planner.py) runs on the small sim bag."""
import numpy as np
import pytest

from msg_adapters.hazards import FREE
from scafusion_core.structures import Detections
from scafusion_core.testing.bags import sim_bag
from scafusion_ros.rolling_grid import transform_points
from test_hazard_consumer import RockModel


@pytest.mark.parametrize('coverage', ['sensors', 'range'])
def test_planner_benchmark_on_the_sim_bag(coverage):
    from bench.hazard_map_planner import evaluate
    r = evaluate([sim_bag()], model=RockModel(), max_frames=8,
                 params=[f'hazard.coverage:={coverage}'])
    assert r['frames'] == 8 and r['keyframes'] >= 1 and r['free_cells'] > 0
    assert r['map_ms_per_frame'] > 0 and r['map_over_forward'] > 0
    assert r['false_lethal_m2_per_frame'] == 0.0     # the fake reports no rock here
    assert r['false_lethal_far_m2_per_frame'] == 0.0
    assert sum(r['false_lethal_far_by_range_m2_per_frame'].values()) == 0.0
    if coverage == 'sensors':
        assert r['free_unobserved_share'] == 0.0
    else:                                             # free within range: the blind zone too
        assert r['free_unobserved_share'] > 0.0


def _rig_gt(T_lidar_camera, K, width, height):
    """The ``ground_truth.json`` fields the benchmark's oracle reads, for the synthetic rig."""
    from scafusion_core.testing.lunar_scan import VLP32C_ELEVATION_DEG
    return {'extrinsics': {'base_link->lidar': {'translation': [0.0, 0.0, 1.6]},
                           'lidar->camera': {'matrix': np.asarray(T_lidar_camera).tolist()}},
            'lidar': {'elevation_deg': list(VLP32C_ELEVATION_DEG), 'max_range_m': 100.0},
            'camera': {'K': np.asarray(K).reshape(-1).tolist(), 'width': width,
                       'height': height}}


@pytest.mark.parametrize('roll_deg,slope', [(0.0, False), (-8.0, False), (8.0, False),
                                            (8.0, True), (0.0, 'rim')])
def test_the_oracle_sees_every_free_cell_of_a_tilted_rover(roll_deg, slope):
    """A rover rolled by 8 deg on flat ground: its LiDAR's lowest beam sweeps the ground on
    the low side from about 2.2 m. With the camera's free observations from the camera on
    (``camera_free_min_range`` 0) the map calls cells from 2.1 m free; the oracle must find
    each free cell observable. The former oracle took the lowest beam's
    elevation from the horizontal (ground from 2.36 m at best) and failed here. ``slope``: the
    rover stands on an 8 deg slope (the ground follows its plane): on the high side the ground
    rises and the beams land nearer than on a horizontal plane. ``'rim'``: a level rover at the
    foot of a 25 deg slope behind it (a crater rim): the ground 1.7 m behind lies 0.8 m above
    the rover's, the returns show it and the map calls it free; an oracle that only allows
    ground up to 0.5 m above the rover's calls it unobservable (``data/bags_planner_val4``
    scene 015), so the oracle also allows ground as high as the window's returns near a
    cell."""
    from bench.hazard_map_planner import SensorReach
    from scafusion_core.testing.lunar_scan import front_camera, scan
    from scafusion_ros.coverage import CoverageConfig
    from scafusion_ros.hazard_map import CameraView, HazardMap, HazardMapConfig
    K, Tc, w, h = front_camera(640, 400, 320.0)
    r = np.deg2rad(roll_deg)
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, np.cos(r), -np.sin(r)], [0.0, np.sin(r), np.cos(r)]]
    T[:3, 3] = T[:3, :3] @ [0.0, 0.0, 1.6]            # the base origin on the ground (z = 0)
    # the scan of flat ground z = 0 in the rover's plane (slope) or in the odom frame
    T_ground = T
    if slope == 'rim':
        a = np.deg2rad(-25.0)        # the ground plane z = -tan(25 deg) x, rising behind
        R = np.eye(4)
        R[:3, :3] = [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
        T_ground = R @ T
    elif slope:
        T_ground = np.eye(4)
        T_ground[2, 3] = 1.6
    pts = scan(T_ground, n_azimuth=1800)
    hm = HazardMap(HazardMapConfig(coverage=CoverageConfig(camera_free_min_range=0.0)))
    out = hm.on_frame(0, T, pts, Detections.empty(('meteor',)), [CameraView(K, Tc, w, h)])
    rows, cols = out.grid.shape
    xs = out.origin[0] + (np.arange(cols) + 0.5) * out.resolution
    ys = out.origin[1] + (np.arange(rows) + 0.5) * out.resolution
    X, Y = np.meshgrid(xs, ys)
    free = out.grid == FREE
    if roll_deg and not slope:
        assert (free & (np.hypot(X, Y) < 2.36)).any()      # what the former oracle missed
    reach = SensorReach(_rig_gt(Tc, K, w, h))
    top = reach.ground_top(out.grid.shape, out.origin, out.resolution, [transform_points(
        pts, T)])
    seen = reach.observable(T, X, Y, top)
    if slope == 'rim':
        odom = transform_points(pts, T)
        hit = np.zeros(out.grid.shape, bool)
        i = ((odom[:, 0] - out.origin[0]) // out.resolution).astype(int)
        j = ((odom[:, 1] - out.origin[1]) // out.resolution).astype(int)
        ok = (i >= 0) & (i < hit.shape[1]) & (j >= 0) & (j < hit.shape[0])
        hit[j[ok], i[ok]] = True
        behind = hit & (X < -1.5) & (X > -2.0) & (np.abs(Y) < 0.5)
        assert behind.any() and not (reach.observable(T, X, Y) & behind).any()
        assert seen[behind].all()
    assert free.sum() > 1000 and not (free & ~seen).any()
    # and the oracle is not everything: directly under the rover nothing is observable
    assert not seen[np.hypot(X, Y) < 1.0].any()


def test_the_detection_cache_replays_the_recorded_frames(tmp_path):
    """``--cache``: the first run records the model's detections, the second replays them
    without calling the model and gives the same map figures; a longer replay than was
    recorded fails with a message."""
    from bench.hazard_map_planner import evaluate

    class NoModel(RockModel):
        def __call__(self, batch):
            raise AssertionError('the cache should have answered')

    keys = ('frames', 'keyframes', 'near_rocks', 'near_rock_misses', 'free_cells',
            'free_unobserved_share', 'false_lethal_m2_per_frame')
    first = evaluate([sim_bag()], model=RockModel(), max_frames=6, cache=str(tmp_path))
    assert len(list(tmp_path.glob('*.npz'))) == 1
    again = evaluate([sim_bag()], model=NoModel(), max_frames=6, cache=str(tmp_path))
    assert {k: again[k] for k in keys} == {k: first[k] for k in keys}
    with pytest.raises(ValueError, match='frames recorded'):
        evaluate([sim_bag()], model=NoModel(), max_frames=8, cache=str(tmp_path))


def test_the_cache_key_names_the_model_inputs_not_the_thresholds_or_map_rules(tmp_path):
    """The cache holds the model's output before the node's thresholds: a score threshold,
    a map or a tracker rule reuses it; a model input parameter (sweeps), another checkpoint
    or another bag does not."""
    from bench.hazard_map_planner import cache_path
    ck = tmp_path / 'a.safetensors'
    ck.write_bytes(b'weights a')
    other = tmp_path / 'b.safetensors'
    other.write_bytes(b'weights b')
    base = cache_path(str(tmp_path), 'bags/scene_000', str(ck), ['threads:=1'])
    same = ['threads:=1', 'score_threshold.meteor:=0.05', 'tracks.gate:=0.6',
            'hazard.clear_rays:=5']
    assert cache_path(str(tmp_path), 'bags/scene_000', str(ck), same) == base
    assert cache_path(str(tmp_path), 'bags/scene_000', str(ck),
                      ['threads:=1', 'sweeps:=3']) != base
    assert cache_path(str(tmp_path), 'bags/scene_000', str(other), ['threads:=1']) != base
    assert cache_path(str(tmp_path), 'bags/scene_001', str(ck), ['threads:=1']) != base


def test_false_lethal_area_counts_lethal_cells_beyond_the_radius_of_every_object():
    """A lethal square 0.6-1.0 m from a rock counts at radius 0.5, not at 1.5; one 5 m
    away counts at both; free and unknown cells never count."""
    from bench.hazard_map_planner import false_lethal_m2
    from msg_adapters.hazards import LETHAL, UNKNOWN
    from scafusion_ros.rolling_grid import GridGeometry
    geom = GridGeometry(-10.0, -10.0, 0.2, 100, 100)
    grid = np.full(geom.shape, FREE, np.int8)
    grid[:20, :20] = UNKNOWN
    xs, ys = geom.centres()

    def square(x0, x1, y0, y1):
        i = (xs >= x0) & (xs < x1)
        j = (ys >= y0) & (ys < y1)
        grid[np.ix_(j, i)] = LETHAL
        return int(i.sum() * j.sum()) * 0.04
    rock = np.array([[0.0, 0.0, 0.1, 0.2, 0.2, 0.2, 0.0]])
    beside = square(0.7, 1.1, -0.2, 0.2)      # 0.6-1.0 m from the rock's edge
    far = square(5.0, 5.4, 5.0, 5.4)
    assert beside > 0 and far > 0
    assert false_lethal_m2(grid, geom, rock, 0.5) == pytest.approx(beside + far)
    assert false_lethal_m2(grid, geom, rock, 1.5) == pytest.approx(far)
    assert false_lethal_m2(grid, geom, np.zeros((0, 7)), 1.5) == pytest.approx(beside + far)


def test_area_by_range_puts_each_cell_in_the_band_of_its_distance():
    """Band k holds bands[k] <= d < bands[k + 1]; the last band is open; unmasked cells never
    count."""
    from bench.hazard_map_planner import area_by_range
    dist = np.array([[0.0, 4.99, 5.0, 9.0], [10.0, 14.9, 15.0, 40.0]])
    mask = np.ones(dist.shape, bool)
    mask[1, 3] = False
    got = area_by_range(mask, dist, 0.5, bands=(0.0, 5.0, 10.0, 15.0))
    np.testing.assert_allclose(got, np.array([2, 2, 2, 1]) * 0.25)
    assert area_by_range(np.zeros(dist.shape, bool), dist, 0.5).sum() == 0.0


def test_rocks_first_seen_within_near_are_counted_apart_and_their_free_cells_named():
    """``near_rocks_approached``: only the rocks that lay beyond ``--near`` at their first
    keyframe (the ones a map can catch before the rover comes near); a rock the bag starts
    beside is counted in ``near_rocks`` only. A near rock whose centre cell is free is counted
    in ``near_rocks_free_cell`` and named in ``free_centre_rocks``, and every missed near rock
    is listed in ``missed_rocks``."""
    from types import SimpleNamespace
    from bench.hazard_map_planner import PlannerProbe
    from msg_adapters.hazards import LETHAL, UNKNOWN
    from scafusion_core.testing.lunar_scan import front_camera
    from scafusion_ros.rolling_grid import GridGeometry
    from scafusion_ros.tracker import HazardTracker, TrackerConfig
    K, Tc, w, h = front_camera(640, 400, 320.0)
    cfg = SimpleNamespace(hazard=SimpleNamespace(inflation_radius=0.5))
    probe = PlannerProbe(SimpleNamespace(), _rig_gt(Tc, K, w, h), cfg, 10.0, 3.0, 0.15)
    ts = HazardTracker(TrackerConfig()).tracks()
    geom = GridGeometry(-10.0, -10.0, 0.2, 100, 100)

    def rock(iid, x, y):
        return {'instance_id': iid, 'class': 'meteor', 'center': [x, y, 0.1],
                'size': [0.3, 0.3, 0.2], 'yaw': 0.0, 'num_lidar_pts_sweeps': [4, 3],
                'camera_visible_pixels': {'camera': 12}}

    def out(cells):
        grid = np.full(geom.shape, UNKNOWN, np.int8)
        for (x, y), v in cells:
            j, i, _ = geom.cell_of(np.array([x]), np.array([y]))
            grid[j[0], i[0]] = v
        return SimpleNamespace(grid=grid, origin=(geom.x0, geom.y0), resolution=0.2,
                               tracks=ts)

    T = np.eye(4)
    # keyframe 1: A beside the rover (2 m) with its centre cell free, B 6 m ahead; no
    # detection yet
    probe._judge({'boxes': [rock('A', 0.0, 2.0), rock('B', 6.0, 0.0)]}, T, T,
                 out([((0.0, 2.0), FREE)]))
    assert probe.missed['A']['nearest_detection_m'] is None
    # keyframe 2: both within 3 m; B lethal, A unknown; one frame had detections 1.4 m and
    # 3 m from A (beyond the match radius: still a detector miss), and a later one 2 m
    probe.dets.append((np.array([[0.0, 3.4], [3.0, 2.0]]), np.zeros(2, np.int64)))
    probe.dets.append((np.array([[2.0, 2.0]]), np.zeros(1, np.int64)))
    probe._judge({'boxes': [rock('A', 0.0, 2.0), rock('B', 2.5, 0.0)]}, T, T,
                 out([((2.5, 0.0), LETHAL)]))
    assert probe.missed['A']['nearest_detection_m'] == 1.4
    assert probe.rocks == [1, 3]
    assert probe.approached == [1, 1]
    assert probe.free_centre == 1
    assert probe.free_rocks == {'A': {'height': 0.2, 'keyframes': 1, 'nearest_m': 2.0,
                                      'lethal_keyframes': 0, 'max_lidar_pts_sweeps': 7}}
    assert set(probe.missed) == {'A'}
    assert probe.missed['A']['keyframes'] == 2
    assert probe.missed['A']['max_lidar_pts_sweeps'] == 7
    assert probe.missed['A']['max_camera_pixels'] == 12
    assert probe.missed['A']['causes'] == {'detector_miss': 2}


def test_near_rocks_sensed_counts_only_rocks_some_sensor_had_by_then():
    """A rock beside the rover that no sensor had (no LiDAR point, no camera pixels) counts in
    ``near_rocks`` but not in ``near_rocks_sensed``; from the keyframe on where a sensor has it
    (a LiDAR point in the merged sweeps, or 16 pixels) it counts, in later keyframes too."""
    from types import SimpleNamespace
    from bench.hazard_map_planner import PlannerProbe
    from msg_adapters.hazards import LETHAL, UNKNOWN
    from scafusion_core.testing.lunar_scan import front_camera
    from scafusion_ros.rolling_grid import GridGeometry
    from scafusion_ros.tracker import HazardTracker, TrackerConfig
    K, Tc, w, h = front_camera(640, 400, 320.0)
    cfg = SimpleNamespace(hazard=SimpleNamespace(inflation_radius=0.5))
    probe = PlannerProbe(SimpleNamespace(), _rig_gt(Tc, K, w, h), cfg, 10.0, 3.0, 0.15)
    ts = HazardTracker(TrackerConfig()).tracks()
    geom = GridGeometry(-10.0, -10.0, 0.2, 100, 100)

    def rock(points, pixels):
        return {'instance_id': 'C', 'class': 'meteor', 'center': [0.0, -2.0, 0.1],
                'size': [0.3, 0.3, 0.2], 'yaw': 0.0, 'num_lidar_pts_sweeps': points,
                'camera_visible_pixels': {'camera': pixels}}

    def out(value):
        grid = np.full(geom.shape, UNKNOWN, np.int8)
        j, i, _ = geom.cell_of(np.array([0.0]), np.array([-2.0]))
        grid[j[0], i[0]] = value
        return SimpleNamespace(grid=grid, origin=(geom.x0, geom.y0), resolution=0.2,
                               tracks=ts)

    T = np.eye(4)
    probe._judge({'boxes': [rock([0, 0], 15)]}, T, T, out(UNKNOWN))   # 15 px: not seen
    assert probe.rocks == [0, 1] and probe.sensed == [0, 0]
    probe._judge({'boxes': [rock([0, 1], 0)]}, T, T, out(LETHAL))     # a past sweep's point
    probe._judge({'boxes': [rock([0, 0], 0)]}, T, T, out(UNKNOWN))    # had before: counts
    assert probe.rocks == [1, 3] and probe.sensed == [1, 2]
