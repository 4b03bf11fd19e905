"""LiDAR obstacle marks in the hazard map (``hazard.lidar_obstacles``), without DDS.

Flat ground (z = 0 in odom) scanned by the synthetic 32-beam LiDAR 1.6 m high
(``scafusion_core.testing.lunar_scan``); no detections: every lethal cell here comes from the
LiDAR's geometry alone.
"""
import numpy as np
import pytest

from msg_adapters.hazards import LETHAL
from scafusion_core.structures import Detections
from scafusion_core.testing.lunar_scan import pose, scan
from scafusion_ros.hazard_map import HazardMap, HazardMapConfig
from scafusion_ros.obstacle_layer import _disc, ObstacleConfig

NONE = Detections(np.zeros((0, 9)), np.zeros(0), np.zeros(0, np.int64), ('meteor',))


def cell(out, x, y, lidar=False, T=None):
    """Value of the cell holding odom ``(x, y)`` (``lidar``: of the LiDAR-frame grid)."""
    if lidar:
        p = np.linalg.inv(T) @ np.array([x, y, 0.0, 1.0])
        x, y = p[0], p[1]
        (ox, oy), g = out.lidar_origin, out.lidar_grid
    else:
        (ox, oy), g = out.origin, out.grid
    return int(g[int((y - oy) // out.resolution), int((x - ox) // out.resolution)])


def marking_map(**kw):
    return HazardMap(HazardMapConfig(obstacles=ObstacleConfig(enabled=True, **kw)))


def test_off_by_default_no_detection_no_lethal_cell():
    rock = (8.0, 0.0, 0.4, 0.4, 0.3)
    hm = HazardMap()
    T = pose(0.0, 0.0)
    for k in range(3):
        out = hm.on_frame(k * 100_000_000, T, scan(T, [rock], n_azimuth=900), NONE)
    assert not (out.grid == LETHAL).any()


def test_a_rock_the_lidar_hits_is_lethal_through_the_blind_zone():
    rock = (10.0, 0.0, 0.4, 0.4, 0.3)
    hm = marking_map()
    for k, x in enumerate(np.arange(0.0, 9.6, 0.25)):
        T = pose(x, 0.0)
        out = hm.on_frame(k * 250_000_000, T, scan(T, [rock], n_azimuth=900), NONE)
        dist = rock[0] - x
        if k == 0:
            # beyond lidar_obstacle_range (10 m): no mark yet
            assert cell(out, *rock[:2]) != LETHAL
        if dist <= 8.5:
            # the beams hit the rock's face 0.15 m or more up from about 9 m on; marked in two
            # frames: lethal, and it stays so in the blind zone (nearer than ~3.4 m no beam
            # reaches the rock or the ground around it)
            assert cell(out, *rock[:2]) == LETHAL, f'rock {dist:.2f} m ahead not lethal'
            assert cell(out, *rock[:2], lidar=True, T=T) == LETHAL
    # the footprint is grown by the inflation radius (0.5 m) beside the rock, not beyond
    assert cell(out, rock[0], rock[1] + 0.55) == LETHAL
    assert cell(out, rock[0], rock[1] + 1.0) != LETHAL
    assert not len(out.tracks)


def approach(hm, rocks, xs, yaw=0.0, t0=0, extra=None):
    """Drive the rover along x through ``xs`` (0.1 s a frame); return the last output, pose."""
    for k, x in enumerate(xs):
        T = pose(x, 0.0, yaw=yaw)
        cloud = scan(T, rocks, n_azimuth=900)
        if extra is not None:
            cloud = np.concatenate([cloud, extra])
        out = hm.on_frame(t0 + k * 100_000_000, T, cloud, NONE)
    return out, T


def test_marks_need_min_frames_and_low_rays_clear_them():
    rock = [(9.0, 1.5, 0.4, 0.4, 0.3)]
    xs = np.arange(0.0, 3.0, 0.1)
    out, _ = approach(marking_map(min_frames=100), rock, xs)
    assert not (out.grid == LETHAL).any()                 # marked in fewer than 100 frames
    hm = marking_map()
    out, _ = approach(hm, rock, xs)
    assert cell(out, 9.0, 1.5) == LETHAL
    # the rock is gone (a false mark): as the rover drives past again, rings that land just
    # beyond its cells cross them low and clear them
    out, _ = approach(hm, [], xs, t0=10 ** 10)
    assert cell(out, 9.0, 1.5) != LETHAL


def test_a_low_rock_and_the_rovers_own_returns_mark_nothing():
    low = [(7.0, 0.0, 0.4, 0.4, 0.1)]         # below lidar_obstacle_height 0.15
    body = np.array([[0.6, 0.0, -1.0], [0.5, 0.2, -0.9]])   # the rover itself, LiDAR frame
    out, _ = approach(marking_map(), low, np.arange(0.0, 3.0, 0.1), extra=body)
    assert not (out.grid == LETHAL).any()


def test_min_returns_drops_a_lone_high_return_and_keeps_a_rock():
    """One return 0.3 m above the flat ground, in every frame (rough terrain read high): marked
    by the default rule (any one return), not with ``min_returns`` 3; a 0.3 m rock the beams
    hit gives many returns around its cells and stays lethal with it."""
    lone = np.array([[6.0, -1.0, -1.3]])           # LiDAR frame: 0.3 m above the ground
    xs = np.zeros(6)                               # a standing rover
    out, _ = approach(marking_map(), [], xs, extra=lone)
    assert (out.grid == LETHAL).any()
    out, _ = approach(marking_map(min_returns=3), [], xs, extra=lone)
    assert not (out.grid == LETHAL).any()
    rock = [(9.0, 1.5, 0.4, 0.4, 0.3)]
    out, _ = approach(marking_map(min_returns=3), rock, np.arange(0.0, 3.0, 0.1))
    assert cell(out, 9.0, 1.5) == LETHAL


def test_the_marks_follow_the_lidar_frame_and_a_reset_drops_them():
    hm = marking_map()
    rock = [(7.0, -1.0, 0.4, 0.4, 0.4)]
    out, T = approach(hm, rock, np.arange(0.0, 2.0, 0.1), yaw=0.2)
    assert cell(out, 7.0, -1.0) == LETHAL and cell(out, 7.0, -1.0, lidar=True, T=T) == LETHAL
    hm.on_reset('test')
    out, _ = approach(hm, [], [2.0], yaw=0.2, t0=10 ** 10)
    assert not (out.grid == LETHAL).any()


def test_the_disc_grows_a_cell_by_the_radius():
    dj, di = _disc(0.2, 0.5)
    # the neighbours up to 0.5 m beside the cell's edge: 0.1 + 0.5 = 0.6 m = 3 cells
    assert (0, 3) in set(zip(dj.tolist(), di.tolist()))
    assert (0, 4) not in set(zip(dj.tolist(), di.tolist()))
    assert (3, 3) not in set(zip(dj.tolist(), di.tolist()))      # rounded corner
    assert (2, 2) in set(zip(dj.tolist(), di.tolist()))


@pytest.mark.parametrize('kw', [dict(min_height=0.0), dict(min_range=5.0, max_range=4.0),
                                dict(min_frames=0), dict(min_frames=128),
                                dict(reference='lowest'), dict(plane_radius=0.0),
                                dict(min_returns=0)])
def test_a_bad_rule_is_refused(kw):
    with pytest.raises(ValueError, match='ObstacleConfig'):
        ObstacleConfig(**kw)


def test_the_parameters_build_the_rule():
    from msg_adapters.hazards import HazardGridConfig
    from scafusion_ros import params as P
    from scafusion_ros.hazard_map import hazard_map_config
    grid = HazardGridConfig(size_x=51.2, size_y=51.2, x_min=-25.6, y_min=-25.6,
                            sensor_range=25.6)
    cfg = hazard_map_config(P.resolve({'hazard.lidar_obstacles': True,
                                       'hazard.lidar_obstacle_height': 0.2,
                                       'hazard.lidar_obstacle_frames': 3,
                                       'hazard.lidar_obstacle_reference': 'plane',
                                       'hazard.lidar_obstacle_plane_radius': 1.2,
                                       'hazard.lidar_obstacle_min_returns': 4,
                                       'hazard.ground_max_slope': 20.0}), grid)
    assert cfg.obstacles == ObstacleConfig(enabled=True, min_height=0.2, min_frames=3,
                                           reference='plane', plane_radius=1.2, min_returns=4)
    assert cfg.ground.max_slope_deg == 20.0


def test_the_map_benchmark_times_the_marks():
    from bench.hazard_map import make_frames, time_map
    frames = make_frames(3, n_detections=5)
    med, p90 = time_map(frames, 'sensors', 1, obstacles=True)
    assert 0 < med <= p90
    med, p90 = time_map(frames, 'sensors', 1, ObstacleConfig(enabled=True, reference='plane'))
    assert 0 < med <= p90


def test_plane_heights_measure_a_block_above_a_sloped_plane():
    """Returns on the plane z = 0.3 x - 0.2 y + 0.4 (17 and 11 deg) on a 5 cm lattice, with a
    0.4 m block 0.25 m high on it (its top only): the ground reads 0 above the plane, the
    block's top 0.25, the ground beside it is not pulled up, and a window with too few returns
    gives NaN. (The ground's heights are not 0 exactly: the ridge term biases the fitted
    slopes by about 0.1 %.)"""
    from scafusion_ros.obstacle_layer import plane_heights
    from scafusion_ros.rolling_grid import GridGeometry
    g = np.arange(-4.0, 4.0, 0.05)
    X, Y = np.meshgrid(g, g)
    x, y = X.ravel(), Y.ravel()
    plane = 0.3 * x - 0.2 * y + 0.4
    top = (np.abs(x - 1.0) <= 0.2) & (np.abs(y - 1.0) <= 0.2)
    pts = np.stack([x, y, plane + np.where(top, 0.25, 0.0)], 1)
    alone = np.array([[5.5, 5.5, 0.0]])                     # 1.5 m from the lattice
    geom = GridGeometry(-6.0, -6.0, 0.2, 60, 60)
    h = plane_heights(np.vstack([pts, alone]), geom, np.array([0.0, 0.0, 1.6]),
                      ObstacleConfig(reference='plane', plane_radius=0.6, plane_iterations=5))
    far = np.hypot(x - 1.0, y - 1.0) > 1.2
    assert np.abs(h[:-1][far]).max() < 1e-3
    assert np.abs(h[:-1][top] - 0.25).max() < 0.02
    assert np.abs(h[:-1][~top & ~far]).max() < 0.02
    assert np.isnan(h[-1])


def test_on_a_slope_the_plane_reference_marks_no_ground():
    """A 20 deg slope (the rover and its LiDAR tilted with it), no rock: against the map's
    ground model, whose slope limit is 15 deg, the slope's returns read raised and mark cells;
    against a local plane none does."""
    a = np.deg2rad(20.0)
    R = np.eye(4)
    R[:3, :3] = [[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]]
    lethal = {}
    for ref in ('ground', 'plane'):
        hm = marking_map(reference=ref)
        for k, x in enumerate(np.arange(0.0, 2.0, 0.25)):
            T = pose(x, 0.0)
            out = hm.on_frame(k * 250_000_000, R @ T, scan(T, [], n_azimuth=900), NONE)
        lethal[ref] = int((out.grid == LETHAL).sum())
    assert lethal['ground'] > 1000 and lethal['plane'] == 0
