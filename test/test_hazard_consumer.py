"""The hazard map wired into the driver (no DDS): the sim bag through PipelineDriver + consumer.

The model is a fake that reports one rock fixed in the odom frame (the test gives it the
LiDAR pose of the odometry it fed last), so the track, the odom map and the LiDAR-frame map
can be checked against a known position; the replay test checks the output bag's topics.
"""
import numpy as np
import pytest

from msg_adapters.hazards import (FREE, LETHAL, occupancy_grid_to_numpy, read_detection_table,
                                  UNKNOWN)
from msg_adapters.odometry import odometry_to_tq
from msg_adapters.pointcloud2 import read_points
from scafusion_core.geometry import transform_matrix
from scafusion_core.structures import Detections
from scafusion_core.testing.bags import sim_bag
from scafusion_ros import params as P
from scafusion_ros.bag2nus import extrinsic, static_tf
from scafusion_ros.driver import CLOUD, ODOM, PipelineDriver, Source
from scafusion_ros.hazard_consumer import hazard_consumers
from scafusion_ros.outputs import OutputBuilder
from scafusion_ros.pipeline_config import PipelineConfig
from test_node_pipeline import CFG

NS = 1_000_000_000


class RockModel:
    """One meteor fixed in the odom frame, seen from ``T_odom_lidar`` (set by the feeder)."""

    def __init__(self):
        self.cfg = CFG
        self.T_odom_lidar = None
        self.rock = None

    def __call__(self, batch):
        if self.T_odom_lidar is None or self.rock is None:
            return [Detections.empty(CFG.class_names)]
        c = np.linalg.inv(self.T_odom_lidar) @ self.rock
        box = [[c[0], c[1], c[2], 0.6, 0.6, 0.4, 0.0, 0.0, 0.0]]
        return [Detections(box, [0.8], [CFG.class_names.index('meteor')], CFG.class_names)]


@pytest.fixture(scope='module')
def bag():
    return sim_bag()


def _messages(bag):
    """``[(kind, msg, t_ns)]`` of the bag in order, and ``T_base_lidar``."""
    from rosbags.highlevel import AnyReader
    kinds = {'sensor_msgs/msg/PointCloud2': CLOUD, 'nav_msgs/msg/Odometry': ODOM,
             'sensor_msgs/msg/Image': Source('image', 0),
             'sensor_msgs/msg/CameraInfo': Source('camera_info', 0)}
    out = []
    with AnyReader([bag]) as r:
        tree = static_tf(r)
        conns = [c for c in r.connections if c.msgtype in kinds]
        for c, t, raw in r.messages(connections=conns):
            out.append((kinds[c.msgtype], r.deserialize(raw, c.msgtype), int(t)))
    lidar = next(m for k, m, _ in out if k == CLOUD).header.frame_id
    return out, extrinsic(tree, 'base_link', lidar)


def _driver(T_base_lidar, **params):
    p = P.load(overrides=dict({'camera_wait': 0.0, 'score_threshold.default': 0.3}, **params))
    p['T_base_lidar'] = T_base_lidar.reshape(-1).tolist()
    cfg = PipelineConfig.from_params(p, CFG)
    clock = {'now': 0}
    consumers = hazard_consumers(p, cfg, clock=lambda: clock['now'])
    model = RockModel()
    drv = PipelineDriver(model, cfg, clock=lambda: clock['now'],
                         outputs=OutputBuilder(cfg, detections3d=True), consumers=consumers)
    return drv, model, clock, consumers[0]


def _feed(drv, model, clock, msgs, T_base_lidar):
    outs = []
    for kind, msg, t in msgs:
        clock['now'] = t
        if kind == ODOM:
            t_, q = odometry_to_tq(msg)[1:]
            model.T_odom_lidar = transform_matrix(t_, q) @ T_base_lidar
            if model.rock is None:
                model.rock = model.T_odom_lidar @ np.array([6.0, 0.5, -1.4, 1.0])
        outs += drv.feed(kind, msg, t)
        out = drv.on_timeout(t)
        outs += [out] if out is not None else []
    return outs


def _cell(msg, x, y):
    g = occupancy_grid_to_numpy(msg)
    o, r = msg.info.origin.position, msg.info.resolution
    return int(g[int((y - o.y) // r), int((x - o.x) // r)])


def test_sim_bag_through_the_driver_odom_map_ids_timeout_and_jump(bag):
    msgs, t_bl = _messages(bag)
    drv, model, clock, hc = _driver(t_bl)
    outs = _feed(drv, model, clock, msgs, t_bl)
    frames = [o for o in outs if o.kind == 'frame']
    assert len(frames) >= 10 and not [o for o in outs if o.kind == 'clear']
    ids = set()
    for o in frames[1:]:
        m = o.messages
        odom = m['hazard_map_odom']
        assert odom.header.frame_id == 'odom' and m['hazard_map'].header.frame_id == 'lidar'
        assert odom.header.stamp == m['objects'].header.stamp   # the cloud's stamp
        table = read_points(m['objects'], ('track_id',))
        assert len(table) == 1
        ids.add(int(table[0, 0]))
        assert [d.id for d in m['detections'].detections] == [str(int(table[0, 0]))]
        # the rock is lethal in the odom map where it lies
        assert _cell(odom, model.rock[0], model.rock[1]) == LETHAL
        wires = [x for x in m['markers'].markers if x.action == 0 and x.type == 5]
        assert [x.id for x in wires] == [3 * int(table[0, 0])]
    assert len(ids) == 1                       # one rock, one track id, one marker
    g = occupancy_grid_to_numpy(frames[-1].messages['hazard_map_odom'])
    assert (g == FREE).any() and (g == UNKNOWN).any()
    lidar = occupancy_grid_to_numpy(frames[-1].messages['hazard_map'])
    assert (lidar == LETHAL).any() and (lidar == UNKNOWN).any()
    st = hc.status()
    assert st['hazard_tracks'] == '1' and st['hazard_map_resets'] == '0'
    # the LiDAR stops: the memory's free cells become unknown, the rock stays lethal
    clear = drv.on_timeout(clock['now'] + 2 * NS)
    assert clear is not None and clear.kind == 'clear'
    odom = clear.messages['hazard_map_odom']
    g = occupancy_grid_to_numpy(odom)
    assert not (g == FREE).any() and _cell(odom, model.rock[0], model.rock[1]) == LETHAL
    assert (occupancy_grid_to_numpy(clear.messages['hazard_map']) == UNKNOWN).all()
    # an odometry jump (10 m in 3 s) drops the memory and the diagnostics say why
    kind, cloud_msg, t = [x for x in msgs if x[0] == CLOUD][-1]
    odom_msg = [x for x in msgs if x[0] == ODOM][-1][1]
    odom_msg.pose.pose.position.x += 10.0
    model.T_odom_lidar = None                # and the rock is no longer reported
    later = t + 3 * NS
    for m_, k_ in ((odom_msg, ODOM), (cloud_msg, CLOUD)):
        m_.header.stamp.sec, m_.header.stamp.nanosec = later // NS, later % NS
        clock['now'] = later
        drv.feed(k_, m_, later)
    st = hc.status()
    assert st['hazard_map_resets'] == '1' and 'odometry jump' in st['hazard_map_last_reset']
    assert st['hazard_tracks'] == '0'
    keys = {kv.key: kv.value for kv in drv.diagnostics(later, hc.status()).status[0].values}
    assert 'odometry jump' in keys['hazard_map_last_reset']


def test_memory_off_is_the_one_frame_map(bag):
    msgs, t_bl = _messages(bag)
    drv, model, clock, hc = _driver(t_bl)
    p = P.load(overrides={'hazard.memory': False})
    assert hazard_consumers(p, drv.cfg) == []


def test_the_one_frame_map_is_not_built_when_the_consumer_publishes_one(bag, monkeypatch):
    import msg_adapters.hazards as H
    msgs, t_bl = _messages(bag)
    drv, model, clock, hc = _driver(t_bl)
    calls = []
    real = H.hazard_grid_msg
    monkeypatch.setattr(H, 'hazard_grid_msg', lambda *a, **k: calls.append(1) or real(*a, **k))
    frames = [o for o in _feed(drv, model, clock, msgs, t_bl) if o.kind == 'frame']
    assert len(frames) >= 10 and not calls
    # the map published is the consumer's: the remembered rock, seen from the LiDAR
    assert all((occupancy_grid_to_numpy(o.messages['hazard_map']) == LETHAL).any()
               for o in frames[1:])
    # the builder alone still makes the one-frame map
    res = frames[-1].result
    assert 'hazard_map' in drv.outputs.build(res) and calls
    assert 'hazard_map' not in drv.outputs.build(res, provided={'hazard_map'})


def test_replay_writes_the_odom_map_and_track_ids(bag, tmp_path):
    from rosbags.highlevel import AnyReader

    from scafusion_ros.replay import replay
    s = replay(bag, out=str(tmp_path / 'r'), model=RockModel(), max_frames=3, progress=False,
               plots=False, verbose=False, evaluate=False)
    assert s['frames'] == 3
    with AnyReader([tmp_path / 'r' / 'bag']) as r:
        topics = {c.topic: c for c in r.connections}
        assert '/scafusion_node/output/hazard_map_odom' in topics
        grids = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(
            connections=[topics['/scafusion_node/output/hazard_map_odom']])]
        tables = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(
            connections=[topics['/scafusion_node/output/objects']])]
    assert len(grids) == 3 and all(g.header.frame_id == 'odom' for g in grids)
    assert all('track_id' in [f.name for f in t.fields] for t in tables)
    assert len(read_detection_table(tables[0], CFG.class_names)) == 0   # no rock: no pose


def test_a_failing_map_publishes_unknown_and_counts(bag):
    msgs, t_bl = _messages(bag)
    drv, model, clock, hc = _driver(t_bl)

    def broken(*a, **k):
        raise RuntimeError('broken')
    hc.map.on_frame = broken
    outs = [o for o in _feed(drv, model, clock, msgs[:40], t_bl) if o.kind == 'frame']
    assert outs and all((occupancy_grid_to_numpy(o.messages['hazard_map']) == UNKNOWN).all()
                        for o in outs)
    assert all('hazard_map_odom' not in o.messages for o in outs)
    st = hc.status()
    assert st['hazard_map_errors'] == str(len(outs)) and 'broken' in st['hazard_map_last_error']


def test_output_frame_base_puts_the_lidar_map_in_the_base_frame(bag):
    msgs, t_bl = _messages(bag)
    drv, model, clock, hc = _driver(t_bl, output_frame='base_link')
    outs = [o for o in _feed(drv, model, clock, msgs[:60], t_bl) if o.kind == 'frame']
    m = outs[-1].messages
    assert m['hazard_map'].header.frame_id == 'base_link'
    rock_base = np.linalg.inv(model.T_odom_lidar @ np.linalg.inv(t_bl)) @ model.rock
    assert _cell(m['hazard_map'], rock_base[0], rock_base[1]) == LETHAL
    assert m['objects'].header.frame_id == 'base_link'
    assert len(read_points(m['objects'], ('track_id',))) == 1


def test_the_map_takes_the_model_batchs_merged_sweeps(bag, monkeypatch):
    """The sweeps are merged once per frame (for the model) and the map reuses that array."""
    import scafusion_ros.hazard_consumer as hc_mod
    from scafusion_core.data.frames import merge_sweeps
    msgs, t_bl = _messages(bag)
    drv, model, clock, hc = _driver(t_bl)
    seen, inner = [], hc.map.on_frame

    def spy(stamp, T, pts, dets, cams):
        seen.append(pts)
        return inner(stamp, T, pts, dets, cams)

    def no_merge(*a, **k):
        raise AssertionError('the consumer merged the sweeps again')
    hc.map.on_frame = spy
    monkeypatch.setattr(hc_mod, 'merge_sweeps', no_merge)
    got = []
    orig = hc.on_frame
    monkeypatch.setattr(hc, 'on_frame', lambda pf: (got.append(pf), orig(pf))[1])
    outs = [o for o in _feed(drv, model, clock, msgs[:60], t_bl) if o.kind == 'frame']
    assert outs and len(seen) == len(outs) == len(got)
    assert any(len(pf.frame.past) for pf in got)          # past sweeps were merged
    for pf, pts in zip(got, seen):
        full = merge_sweeps(pf.points, pf.frame.past, drv.cfg.remove_close)
        assert np.array_equal(pf.points_merged, full)
        assert np.shares_memory(pts, pf.points_merged) and np.array_equal(pts, full[:, :3])
