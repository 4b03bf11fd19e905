"""PipelineDriver parts / worker / params without DDS and with a fake model (fast)."""
import threading
import time

from hypothesis import given, HealthCheck, settings
from hypothesis import strategies as st
import numpy as np
import pytest

from msg_adapters import (CameraIntrinsics, Detections, intrinsics_to_camera_info,
                          numpy_to_image, to_pointcloud2)
from msg_adapters.backend import get_backend
from msg_adapters.hazards import LETHAL, read_detection_table
from scafusion_core.config import get_preset
from scafusion_ros import params as P
from scafusion_ros.driver import PipelineDriver
from scafusion_ros.outputs import OutputBuilder
from scafusion_ros.pipeline_config import PipelineConfig
from scafusion_ros.worker import InferenceWorker

NS = 1_000_000_000
T0 = 1_700_000_000 * NS
CFG = get_preset('lunar-lite')


class FakeModel:
    """Same interface as SCAFusion in eval: batch -> [Detections]; one box per frame."""

    def __init__(self):
        self.cfg = CFG
        self.batches = []

    def __call__(self, batch):
        self.batches.append(batch)
        n = len(batch['points'][0])
        box = [[5.0, 2.0, 0.0, 2.0, 1.0, 1.0, 0.3, 0.0, 0.0]]
        return [Detections(box, [0.9 if n else 0.1], [1], CFG.class_names)]


def make_pipeline(**kw):
    p = P.load(overrides=kw.pop('params', None))
    cfg = PipelineConfig.from_params(p, CFG)
    for k, v in kw.items():
        setattr(cfg, k, v)
    clock = {'now': T0}
    pipe = PipelineDriver(FakeModel(), cfg, clock=lambda: clock['now'])
    return pipe, clock


def cloud(t, n=200, seed=0, frame='lidar'):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-20, 20, (n, 3)).astype(np.float32)
    return to_pointcloud2({'x': xyz[:, 0], 'y': xyz[:, 1], 'z': xyz[:, 2],
                           'intensity': np.ones(n, np.float32)}, frame, t)


def image(t, w=64, h=40):
    return numpy_to_image(np.full((h, w, 3), 100, np.uint8), 'camera', t)


def info(t, w=64, h=40):
    K = np.array([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]])
    intr = CameraIntrinsics(w, h, K, np.zeros(5), 'plumb_bob', np.eye(3),
                            np.hstack([K, np.zeros((3, 1))]), 'camera')
    return intrinsics_to_camera_info(intr, t)


def odom(t, x=0.0, yaw=0.0):
    from nav_msgs.msg import Odometry
    m = Odometry()
    m.header.stamp.sec, m.header.stamp.nanosec = t // NS, t % NS
    m.header.frame_id, m.child_frame_id = 'odom', 'base_link'
    m.pose.pose.position.x = float(x)
    m.pose.pose.orientation.z, m.pose.pose.orientation.w = np.sin(yaw / 2), np.cos(yaw / 2)
    return m


def drive(pipe, clock, t_end_s, cam_until_s=None, lidar_until_s=None, start=T0, v=1.0):
    """Feed a synthetic rig for ``t_end_s``; return the results of every frame."""
    out = []
    for k in range(int(t_end_s * 20)):
        t = start + k * NS // 20
        clock['now'] = t
        pipe.inputs.on_odom(odom(t, x=v * (t - start) / NS))
        if k % 2 == 0 and (cam_until_s is None or t - start < cam_until_s * NS):
            pipe.inputs.on_camera_info(0, info(t))
            pipe.inputs.on_image(0, image(t))
        if k % 2 == 0 and (lidar_until_s is None or t - start < lidar_until_s * NS):
            fr = pipe.inputs.on_cloud(cloud(t, seed=k))
            if fr is not None:
                out.append((t, pipe.detector.process(fr)))
        pipe.inputs.on_timeout(t)
    return out


def test_params_files_load_and_validate():
    lunar = P.load()
    P.validate(lunar)
    assert lunar['cameras.names'] == ['front'] and lunar['input.pointcloud'] == '/pc_scan'
    nus = P.load(P.default_config_path('scafusion_node_nuscenes.yaml'))
    P.validate(nus)
    assert len(nus['cameras.names']) == 6
    with pytest.raises(ValueError):
        P.validate(dict(lunar, **{'sync.mode': 'bogus'}))
    cfg = PipelineConfig.from_params(lunar, CFG)
    assert cfg.sweeps == CFG.data.sweeps and cfg.score_thresholds['meteor'] == 0.15
    assert cfg.score_thresholds['platform'] == 0.1


def test_frames_and_batch_layout():
    pipe, clock = make_pipeline()
    res = drive(pipe, clock, 1.0)
    assert len(res) == 10 and all(r is not None for _, r in res)
    t, r = res[-1]
    assert r.detections.stamp_ns == t and r.detections.frame_id == 'lidar'
    assert not r.degraded and len(r.detections) == 1
    b = pipe.detector.model.batches[-1]
    assert b['img'].shape == (1, 1, 3, *CFG.data.image_size)
    assert b['points'][0].shape[1] == 5
    lags = np.unique(b['points'][0][:, 4].numpy())
    assert len(lags) == 1 + CFG.data.sweeps and lags[0] == 0.0
    assert np.allclose(lags[1:], [0.1 * (k + 1) for k in range(CFG.data.sweeps)], atol=1e-6)
    assert float(b['camera_mask'][0, 0]) == 1.0


def test_past_sweeps_moved_into_current_frame():
    """A static world point seen from a moving rover lands at one place after merging."""
    pipe, clock = make_pipeline()
    world = np.array([10.0, 3.0, 0.5])
    for k in range(9):   # within time_jump_tolerance of the first cloud
        t = T0 + k * NS // 20
        pipe.inputs.on_odom(odom(t, x=0.1 * k, yaw=0.02 * k))
    for k in (0, 2, 4):
        t = T0 + k * NS // 20
        x, yaw = 0.1 * k, 0.02 * k
        c, s = np.cos(yaw), np.sin(yaw)
        rel = world - np.array([x, 0, 0]) - np.array([0, 0, 1.6])   # T_base_lidar z 1.6
        p = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]], np.float32)
        msg = to_pointcloud2({'x': p[:1] * 0 + p[0], 'y': p[1:2], 'z': p[2:3],
                              'intensity': np.ones(1, np.float32)}, 'lidar', t)
        fr = pipe.inputs.on_cloud(msg)
    pipe.cfg.remove_close = 0.0
    pts = pipe.detector.build_batch(fr)['points'][0].numpy()
    assert len(pts) == 1 + min(CFG.data.sweeps, 2)
    assert np.allclose(pts[:, :3], pts[0, :3], atol=1e-4)


def test_camera_dropout_degraded_within_a_second_and_detections_continue():
    pipe, clock = make_pipeline()
    res = drive(pipe, clock, 3.0, cam_until_s=1.0)
    first_deg = min(t for t, r in res if r.degraded)
    assert first_deg - T0 <= 2.0 * NS and first_deg - T0 >= 1.0 * NS
    assert (first_deg - T0) - 1.0 * NS <= 1.0 * NS
    after = [r for t, r in res if t >= first_deg]
    assert after and all(len(r.detections) == 1 and r.degraded for r in after)
    assert any('stale_image:front' in r.reasons for r in after)
    assert float(pipe.detector.model.batches[-1]['camera_mask'][0, 0]) == 0.0


def test_lidar_dropout_boxes_do_not_outlive_lifetime():
    pipe, clock = make_pipeline()
    ob = OutputBuilder(pipe.cfg)
    events = []
    for k in range(60):
        t = T0 + k * NS // 20
        clock['now'] = t
        pipe.inputs.on_odom(odom(t))
        if k % 2 == 0 and k < 20:
            r = pipe.detector.process(pipe.inputs.on_cloud(cloud(t)))
            events.append(('add', t, ob.build(r)['markers']))
        if pipe.inputs.on_timeout(t):
            events.append(('clear', t, ob.clear('lidar', t)['markers']))
    last_add = max(t for e, t, _ in events if e == 'add')
    clears = [(t, m) for e, t, m in events if e == 'clear']
    assert len(clears) == 1
    t_clear, m = clears[0]
    life = pipe.cfg.marker.lifetime_s
    assert t_clear - last_add <= (pipe.cfg.lidar_timeout_s + 0.1) * NS
    assert m.markers and all(x.action == 2 for x in m.markers)   # DELETE every published id
    add = [x for x in events[-2][2].markers if x.action == 0]
    assert add and all(abs(x.lifetime.sec + x.lifetime.nanosec / 1e9 - life) < 1e-6
                       for x in add)
    assert pipe.stats.timeouts == 1


def test_loop_resets_cleanly():
    pipe, clock = make_pipeline()
    drive(pipe, clock, 1.0)
    assert pipe.stats.resets == 0
    res = drive(pipe, clock, 1.0)   # same stamps again: a looping bag
    # each input resets what it owns, once; camera_info (intrinsics) is never reset
    assert pipe.stats.resets_by_topic == {'cloud': 1, 'image': 1, 'odom': 1,
                                          'camera_info': 0}
    assert pipe.stats.resets == 3
    assert all(r is not None for _, r in res)
    b = pipe.detector.model.batches[-1]
    assert float(b['points'][0][:, 4].max()) <= 0.1 * CFG.data.sweeps + 1e-6  # fresh sweeps
    assert len(pipe.inputs.history.poses) <= 20


def test_hazard_map_lethal_where_detections_are():
    pipe, clock = make_pipeline()
    _, r = drive(pipe, clock, 0.2)[-1]
    msgs = OutputBuilder(pipe.cfg).build(r)
    grid = np.asarray(msgs['hazard_map'].data, np.int8).reshape(
        msgs['hazard_map'].info.height, msgs['hazard_map'].info.width)
    dets = read_detection_table(msgs['objects'], CFG.class_names)
    assert len(dets) == 1
    x, y = dets.boxes[0, :2]
    res, ox, oy = pipe.cfg.hazard.resolution, pipe.cfg.hazard.x_min, pipe.cfg.hazard.y_min
    assert grid[int((y - oy) / res), int((x - ox) / res)] == LETHAL
    assert grid[0, int((0 - ox) / res)] != LETHAL


def test_worker_newest_wins_and_counts_drops():
    gate = threading.Event()
    seen = []

    def fn(job):
        gate.wait(5)
        return job
    w = InferenceWorker(fn, seen.append)
    t0 = time.perf_counter()
    for k in range(10):
        w.submit(k)
    assert time.perf_counter() - t0 < 0.5   # submit never blocks
    gate.set()
    assert w.wait_idle(5)
    w.stop()
    assert seen[-1] == 9 and w.dropped == 10 - len(seen)
    assert w.submitted == 10 and w.dropped >= 1


def test_approximate_mode_needs_full_sets():
    pipe, clock = make_pipeline(params={'sync.mode': 'approximate', 'sync.slop': 0.02})
    pipe.inputs.on_camera_info(0, info(T0))
    pipe.inputs.on_odom(odom(T0))
    assert pipe.inputs.on_cloud(cloud(T0)) is None
    fr = pipe.inputs.on_image(0, image(T0 + 5_000_000))
    assert fr is not None and fr.stamp_ns == T0 and fr.camera_mask[0] == 1.0
    assert pipe.inputs.on_cloud(cloud(T0 + NS // 10)) is None


# ----------------------------------------------------------------- fuzzing
FUZZ = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@FUZZ
@given(height=st.integers(0, 4), width=st.integers(0, 40), point_step=st.integers(0, 40),
       row_step=st.integers(0, 2000), data=st.binary(max_size=400),
       offsets=st.lists(st.integers(-4, 40), min_size=3, max_size=5),
       dtypes=st.lists(st.integers(0, 10), min_size=3, max_size=5), big=st.booleans(),
       sec=st.integers(-5, 2 ** 31 - 1))
def test_fuzz_cloud(height, width, point_step, row_step, data, offsets, dtypes, big, sec):
    from sensor_msgs.msg import PointCloud2, PointField
    pipe, _ = make_pipeline()
    names = ['x', 'y', 'z', 'intensity', 'ring']
    fields = []
    for i, (o, d) in enumerate(zip(offsets, dtypes)):
        try:
            fields.append(PointField(name=names[i], offset=max(o, 0), datatype=d, count=1))
        except Exception:  # noqa: B902
            pass
    m = PointCloud2(height=height, width=width, point_step=point_step, row_step=row_step,
                    is_bigendian=big, fields=fields, data=data)
    m.header.stamp.sec = max(sec, 0)
    before = pipe.stats.malformed['cloud'] + pipe.stats.received['cloud']
    fr = pipe.inputs.on_cloud(m)
    assert pipe.stats.malformed['cloud'] + pipe.stats.received['cloud'] == before + 1
    if fr is not None:
        assert pipe.detector.build_batch(fr)['points'][0].shape[1] == 5


@FUZZ
@given(h=st.integers(0, 8), w=st.integers(0, 8), step=st.integers(0, 64),
       enc=st.sampled_from(['rgb8', 'bgr8', 'mono8', 'mono16', 'rgba8', '32FC1', 'bayer_rggb8',
                            'yuv422', 'bogus', '']), data=st.binary(max_size=300),
       big=st.booleans())
def test_fuzz_image(h, w, step, enc, data, big):
    from sensor_msgs.msg import Image
    pipe, _ = make_pipeline()
    m = Image(height=h, width=w, step=step, encoding=enc, is_bigendian=big, data=data)
    pipe.inputs.on_image(0, m)
    assert pipe.stats.malformed['image'] + pipe.stats.received['image'] == 1
    pipe.inputs.on_image(5, image(T0))   # bad camera index
    assert pipe.stats.malformed['image'] + pipe.stats.received['image'] == 2


@FUZZ
@given(vals=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=7,
                     max_size=7), sec=st.integers(0, 2 ** 31 - 1))
def test_fuzz_odometry(vals, sec):
    pipe, _ = make_pipeline()
    m = odom(T0)
    m.header.stamp.sec = sec
    p, o = m.pose.pose.position, m.pose.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = vals
    pipe.inputs.on_odom(m)
    assert pipe.stats.malformed['odom'] + pipe.stats.received['odom'] == 1
    pipe.inputs.on_odom(object())
    assert pipe.stats.malformed['odom'] >= 1
    fr = pipe.inputs.on_cloud(cloud(T0 + sec))
    assert fr is not None


def test_node_handlers_survive_garbage():
    """The node-level handlers (no DDS) never raise on foreign objects."""
    pipe, _ = make_pipeline()
    for h in (pipe.inputs.on_cloud, pipe.inputs.on_odom, lambda m: pipe.inputs.on_image(0, m),
              lambda m: pipe.inputs.on_camera_info(0, m)):
        for junk in (None, 3, 'x', object(), get_backend(None).new('std_msgs/msg/Header')):
            h(junk)
    assert sum(pipe.stats.malformed.values()) == 20
    assert sum(pipe.stats.received.values()) == 0


def test_markers_show_one_box_per_track_and_the_table_keeps_every_detection():
    import dataclasses
    pipe, clock = make_pipeline()
    _, r = drive(pipe, clock, 0.2)[-1]
    d = r.detections
    assert len(d) == 1
    # three detections: two duplicates of track 7 (the better one second), one of track 9
    boxes = np.repeat(d.boxes, 3, axis=0)
    boxes[1, 0] += 0.1
    boxes[2, 0] += 5.0
    dup = Detections(boxes, np.array([0.4, 0.9, 0.5], np.float32), np.repeat(d.labels, 3),
                     d.class_names, d.frame_id, d.stamp_ns,
                     extras={'track_numbers': np.array([7, 7, 9]),
                             'track_ids': ['7', '7', '9']})
    msgs = OutputBuilder(pipe.cfg).build(dataclasses.replace(r, detections=dup))
    wires = [m for m in msgs['markers'].markers if m.action == 0 and m.type == 5]
    assert sorted(m.id for m in wires) == [21, 27]                   # 3 * track number
    seven = next(m for m in wires if m.id == 21)
    xs = [p.x for p in seven.points]
    assert abs((min(xs) + max(xs)) / 2 - float(boxes[1, 0])) < 1e-4   # the 0.9 duplicate
    assert len(read_detection_table(msgs['objects'], CFG.class_names)) == 3
