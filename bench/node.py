"""Benchmark of the node's pipeline (no DDS); prints one JSON line at the end.

- ``overhead_over_forward``: (end-to-end latency - model forward) / forward, median of frames
  (decode + sync + preprocessing + model + postprocessing + output messages); goal <= 0.10.
- ``overload_latency_over_forward``: clouds submitted to the worker at twice the rate it can
  serve; latency (trigger -> outputs built) of served frames / forward (goal <= 2), drops counted.
- ``replay_over_forward``: offline replay wall time / sum of forward times (goal <= 1.10).
- ``soak_rss_growth``: 30 min of bag time (10 Hz cloud + camera, 20 Hz odom) through the
  pipeline with a zero-cost model, as fast as possible; RSS growth after warm-up (goal < 5%).

Usage: ``python bench/node.py [--frames 3] [--soak-minutes 30]`` (CPU by default).
"""
import argparse
import json
import os
from pathlib import Path
import statistics
import sys
import tempfile
import time


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'test'))


def rss_mb():
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2 ** 20


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument('--frames', type=int, default=3)
    ap.add_argument('--soak-minutes', type=float, default=30.0)
    ap.add_argument('--device', default='cpu')
    args = ap.parse_args(argv)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore, Stores
    from test_node_pipeline import CFG, cloud, FakeModel, image, info, odom
    from test_replay_determinism import model_checkpoint, sim_bag

    from scafusion_ros import params as P
    from scafusion_ros.pipeline import (DetectionPipeline, load_model, OutputBuilder,
                                        PipelineConfig)
    from scafusion_ros.replay import replay
    from scafusion_ros.worker import InferenceWorker
    out = {'device': args.device}
    bag = sim_bag()
    tmp = Path(tempfile.mkdtemp(prefix='scafusion_bench_'))
    model = load_model(model_checkpoint(tmp), args.device)
    p = P.load(overrides={'score_threshold.default': 0.0})
    ts = get_typestore(Stores.ROS2_JAZZY)
    msgs = []
    with AnyReader([bag], default_typestore=ts) as r:
        for c, t, raw in r.messages():
            if c.topic in ('/odom', '/pc_scan', '/rgb_data', '/rgb_data/camera_info'):
                msgs.append((c.topic, t, r.deserialize(raw, c.msgtype)))
    cfg = PipelineConfig.from_params(p, model.cfg)
    clock = {'now': 0}
    pipe = DetectionPipeline(model, cfg, args.device, clock=lambda: clock['now'])
    ob = OutputBuilder(cfg, ts)

    def feed(limit_frames, on_frame):
        n = 0
        for topic, t, m in msgs:
            clock['now'] = t
            fr = None
            if topic == '/odom':
                pipe.on_odom(m)
            elif topic == '/rgb_data':
                fr = pipe.on_image(0, m)
            elif topic == '/rgb_data/camera_info':
                pipe.on_camera_info(0, m)
            else:
                t0 = time.perf_counter()
                fr = pipe.on_cloud(m)
                if fr is not None:
                    fr.arrival_wall = t0
            if fr is not None:
                on_frame(fr)
                n += 1
                if n >= limit_frames:
                    return

    # warm-up + overhead
    lat, fwd = [], []

    def one(fr):
        res = pipe.process(fr)
        ob.build(res)
        lat.append(time.perf_counter() - fr.arrival_wall)
        fwd.append(res.timings_ms['inference'] / 1e3)
    feed(1, one)
    lat.clear()
    fwd.clear()
    pipe.reset()
    feed(args.frames + 1, one)
    lat, fwd = lat[1:], fwd[1:]
    f_med = statistics.median(fwd)
    out['forward_s'] = f_med
    out['overhead_over_forward'] = statistics.median(
        [(a - b) / b for a, b in zip(lat, fwd)])

    # overload: submit at twice the serving rate
    served = []

    def work(fr):
        res = pipe.process(fr)
        ob.build(res)
        return time.perf_counter() - fr.arrival_wall
    w = InferenceWorker(work, served.append)
    pipe.reset()
    n_sub = 2 * args.frames + 2
    frames = []
    feed(n_sub, frames.append)
    for fr in frames:
        fr.arrival_wall = time.perf_counter()
        w.submit(fr)
        time.sleep(f_med / 2)
    w.wait_idle(600)
    w.stop()
    out['overload_latency_over_forward'] = max(served) / f_med
    out['overload_submitted'] = w.submitted
    out['overload_dropped'] = w.dropped

    # offline replay
    s = replay(bag, out=str(tmp / 'replay'), model=model, overrides={
        'score_threshold.default': 0.0}, max_frames=args.frames, progress=False,
        evaluate=False, verbose=False)
    # replay wall covers reading + decoding the whole bag; scale to the inferred part
    out['replay_over_forward'] = s['wall_s'] / s['forward_s']
    out['replay_frames'] = s['frames']

    # soak: zero-cost model, accelerated bag time
    fake = FakeModel()
    fake.batches = None

    class Model:
        cfg = CFG

        def __call__(self, batch):
            return FakeModel.__call__(fake_self, batch)
    fake_self = type('S', (), {'batches': type('L', (), {'append': lambda *_: None})()})()
    soak = DetectionPipeline(Model(), PipelineConfig.from_params(P.load(), CFG),
                             clock=lambda: clock['now'])
    sob = OutputBuilder(soak.cfg)
    ns = 1_000_000_000
    t_start = 1_700_000_000 * ns
    n_odom = int(args.soak_minutes * 60 * 20)
    ci, im = info(t_start), image(t_start, 128, 80)
    wall0 = time.perf_counter()
    rss = []
    for k in range(n_odom):
        t = t_start + k * ns // 20
        clock['now'] = t
        soak.on_odom(odom(t, x=0.05 * k))
        if k % 2 == 0:
            ci.header.stamp.sec, ci.header.stamp.nanosec = t // ns, t % ns
            im.header.stamp.sec, im.header.stamp.nanosec = t // ns, t % ns
            soak.on_camera_info(0, ci)
            soak.on_image(0, im)
            fr = soak.on_cloud(cloud(t, n=2000, seed=k % 7))
            res = soak.process(fr)
            sob.build(res)
            soak.check_timeout(t)
        if k % (n_odom // 20) == 0:
            rss.append(rss_mb())
    rss.append(rss_mb())
    base = rss[2]   # after warm-up (10% of the soak)
    out['soak_bag_minutes'] = args.soak_minutes
    out['soak_wall_s'] = time.perf_counter() - wall0
    out['soak_rss_mb'] = [round(x, 1) for x in (rss[0], base, rss[-1])]
    out['soak_rss_growth'] = (rss[-1] - base) / base
    out['soak_frames'] = soak.stats['processed']
    print(json.dumps(out))


if __name__ == '__main__':
    main()
