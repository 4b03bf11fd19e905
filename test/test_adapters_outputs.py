"""MarkerArray state, hazard OccupancyGrid and detection table."""
import numpy as np
import pytest
from rosbags.typesys import get_typestore, Stores

from msg_adapters.detections import Detections
from msg_adapters.hazards import (detection_table_msg, hazard_grid_msg, HazardGridConfig,
                                  occupancy_grid_to_numpy, rasterize_hazards,
                                  read_detection_table)
from msg_adapters.markers import MarkerConfig, MarkerPublisherState

TS = get_typestore(Stores.ROS2_JAZZY)
NAMES = ('car', 'pedestrian')


def dets(n=4, seed=0):
    rng = np.random.default_rng(seed)
    b = np.c_[rng.uniform(-10, 10, (n, 2)), rng.uniform(-1, 1, n), rng.uniform(1, 4, (n, 3)),
              rng.uniform(-3, 3, n), rng.normal(size=(n, 2))]
    return Detections(b, rng.random(n), np.arange(n) % 2, NAMES, 'lidar', 10 ** 9 + 5)


@pytest.mark.parametrize('backend', [None, TS])
def test_markers_replace_mode(backend):
    st = MarkerPublisherState(MarkerConfig(lifetime_s=0.25), backend=backend)
    ma = st.build(dets(4))
    ids = [(m.ns, m.id) for m in ma.markers]
    assert len(ids) == len(set(ids)) == 12
    assert {m.ns for m in ma.markers} == set(NAMES)
    types = sorted({m.type for m in ma.markers})
    assert types == [0, 5, 9]
    wire = [m for m in ma.markers if m.type == 5][0]
    assert len(wire.points) == 24 and wire.color.a == 1.0 and wire.lifetime.nanosec == 250000000
    text = [m for m in ma.markers if m.type == 9][0]
    assert text.text.startswith('car ')
    assert all(m.action != 3 for m in ma.markers)
    ma2 = st.build(dets(2, seed=1))
    adds = {(m.ns, m.id) for m in ma2.markers if m.action == 0}
    dels = {(m.ns, m.id) for m in ma2.markers if m.action == 2}
    assert adds == {('car', 0), ('car', 1), ('car', 2), ('pedestrian', 0), ('pedestrian', 1),
                    ('pedestrian', 2)}
    assert dels == set(ids) - adds
    if backend is not None:
        TS.serialize_cdr(ma2, 'visualization_msgs/msg/MarkerArray')
    assert len(st.clear('lidar').markers) == 6


def test_markers_drop_non_finite_and_deleteall():
    d = dets(3)
    d.boxes[1, 0] = np.nan
    st = MarkerPublisherState(MarkerConfig(mode='deleteall'))
    ma = st.build(d)
    assert [m.action for m in ma.markers[:2]] == [3, 0] and ma.markers[0].id == -1
    assert ma.markers[0].ns == 'car'
    assert sum(m.action == 0 for m in ma.markers) == 6
    for m in ma.markers:
        for p in m.points:
            assert np.isfinite([p.x, p.y, p.z]).all()
    with pytest.raises(ValueError, match='mode'):
        MarkerPublisherState(MarkerConfig(mode='x'))


def test_hazard_grid():
    cfg = HazardGridConfig(resolution=0.5, size_x=20, size_y=10, x_min=-10, y_min=-5,
                           inflation_radius=0.0, sensor_range=8.0)
    box = Detections([[2.0, 1.0, 0, 4.0, 2.0, 1.5, np.pi / 2, 0, 0]], [0.9], [0], NAMES)
    g = rasterize_hazards(box, cfg)
    assert g.shape == (20, 40) and g.dtype == np.int8
    lethal = np.argwhere(g == 100)
    xs = -10 + (lethal[:, 1] + 0.5) * 0.5
    ys = -5 + (lethal[:, 0] + 0.5) * 0.5
    # rotated 90 deg: 2 m along x, 4 m along y
    assert xs.min() >= 1.0 and xs.max() <= 3.0 and ys.min() >= -1.0 and ys.max() <= 3.0
    assert len(lethal) == 4 * 8
    assert g[0, 0] == -1 and g[10, 10] == 0
    g2 = rasterize_hazards(box, HazardGridConfig(**{**cfg.__dict__, 'inflation_radius': 0.5}))
    assert (g2 == 100).sum() > len(lethal)
    for backend in (None, TS):
        msg = hazard_grid_msg(box, cfg, backend=backend, frame_id='base_link')
        assert msg.info.width == 40 and msg.info.height == 20 and msg.info.resolution == 0.5
        assert msg.info.origin.position.x == -10 and msg.header.frame_id == 'base_link'
        np.testing.assert_array_equal(occupancy_grid_to_numpy(msg), g)
    TS.serialize_cdr(msg, 'nav_msgs/msg/OccupancyGrid')


def _footprints_one_box_at_a_time(dets, cfg):
    """The footprint rule, one box at a time (the reference of the vectorised draw)."""
    rows, cols = cfg.shape()
    res, r = cfg.resolution, float(cfg.inflation_radius)
    xs = cfg.x_min + (np.arange(cols) + 0.5) * res
    ys = cfg.y_min + (np.arange(rows) + 0.5) * res
    grid = np.zeros((rows, cols), np.int8)
    for b in dets.boxes:
        x, y, hl, hw, yaw = float(b[0]), float(b[1]), b[3] / 2, b[4] / 2, float(b[6])
        c, s = np.cos(yaw), np.sin(yaw)
        ex = abs(c) * hl + abs(s) * hw + r
        ey = abs(s) * hl + abs(c) * hw + r
        i0 = max(int(np.floor((x - ex - cfg.x_min) / res)), 0)
        i1 = min(int(np.ceil((x + ex - cfg.x_min) / res)), cols)
        j0 = max(int(np.floor((y - ey - cfg.y_min) / res)), 0)
        j1 = min(int(np.ceil((y + ey - cfg.y_min) / res)), rows)
        if i0 >= i1 or j0 >= j1:
            continue
        dx = xs[None, i0:i1] - x
        dy = ys[j0:j1, None] - y
        u = np.maximum(np.abs(c * dx + s * dy) - hl, 0.0)
        v = np.maximum(np.abs(-s * dx + c * dy) - hw, 0.0)
        grid[j0:j1, i0:i1][u * u + v * v <= r * r + 1e-12] = 100
    return grid


@pytest.mark.parametrize('inflation', [0.0, 0.5, 1.3])
def test_vectorised_footprints_match_one_box_at_a_time(inflation):
    rng = np.random.default_rng(3)
    n = 300                 # several chunks of boxes
    b = np.zeros((n, 9), np.float32)
    b[:, :2] = rng.uniform(-14, 14, (n, 2))         # some beyond the grid's edges
    b[:, 3:5] = rng.choice([0.05, 0.3, 0.7, 2.5], (n, 2)) * rng.uniform(0.5, 1.5, (n, 2))
    b[:, 6] = rng.uniform(-np.pi, np.pi, n)
    b[:4, 3:5] = 40.0                               # boxes larger than the grid
    b[4, :2] = 1e20                                 # far outside
    d = Detections(b, np.ones(n), np.zeros(n, np.int64), NAMES)
    cfg = HazardGridConfig(resolution=0.2, size_x=20, size_y=16, x_min=-10, y_min=-8,
                           inflation_radius=inflation, sensor_range=None)
    for sel in (slice(4, None), slice(None)):
        got = rasterize_hazards(d.select(np.arange(n)[sel]), cfg)
        want = _footprints_one_box_at_a_time(d.select(np.arange(n)[sel]), cfg)
        np.testing.assert_array_equal(got, want)
        assert 0 < (got == 100).sum() < got.size or sel == slice(None)


@pytest.mark.parametrize('backend', [None, TS])
def test_detection_table_roundtrip(backend):
    d = dets(5)
    msg = detection_table_msg(d, backend=backend)
    names = [f.name for f in msg.fields]
    assert names == ['x', 'y', 'z', 'length', 'width', 'height', 'yaw', 'vx', 'vy', 'score',
                     'label']
    assert [f.datatype for f in msg.fields] == [7] * 10 + [4]
    back = read_detection_table(msg, NAMES)
    np.testing.assert_array_equal(back.boxes, d.boxes)
    np.testing.assert_array_equal(back.labels, d.labels)
    assert back.stamp_ns == d.stamp_ns
    with pytest.raises(ValueError, match='label_map'):
        detection_table_msg(d, label_map={'car': 1})


@pytest.mark.parametrize('backend', [None, TS])
def test_track_ids_in_the_table_the_markers_and_a_grid_of_arrays(backend):
    from msg_adapters.hazards import occupancy_grid_msg
    from msg_adapters.pointcloud2 import read_points
    d = dets(4)
    d.boxes[2, 0] = np.nan                          # dropped, with its id
    ids = [7, 9, 11, 13]
    msg = detection_table_msg(d, backend=backend, track_ids=ids)
    assert [f.name for f in msg.fields][-1] == 'track_id' and msg.fields[-1].datatype == 6
    assert read_points(msg, ('track_id',))[:, 0].tolist() == [7, 9, 13]
    np.testing.assert_array_equal(read_detection_table(msg, NAMES).labels, [0, 1, 1])
    st = MarkerPublisherState(backend=backend)
    first = {(m.ns, m.id) for m in st.build(d, track_ids=ids).markers}
    assert first == {(ns, 3 * n + k) for ns, n in (('car', 7), ('pedestrian', 9),
                                                   ('pedestrian', 13)) for k in range(3)}
    # the same rocks in another order keep their markers: nothing is deleted
    again = st.build(d.select([3, 1, 0]), track_ids=[13, 9, 7]).markers
    assert {(m.ns, m.id) for m in again} == first and all(m.action == 0 for m in again)
    with pytest.raises(ValueError, match='track id'):
        st.build(d, track_ids=[1, 2, 3])
    with pytest.raises(ValueError, match='track ids'):
        detection_table_msg(d, track_ids=[1])
    g = np.full((3, 5), -1, np.int8)
    g[1, 2] = 100
    og = occupancy_grid_msg(g, (4.0, -2.0), 0.5, 'odom', 123, backend)
    assert og.header.frame_id == 'odom' and og.info.width == 5 and og.info.height == 3
    assert og.info.origin.position.x == 4.0 and og.info.origin.position.y == -2.0
    np.testing.assert_array_equal(occupancy_grid_to_numpy(og), g)
