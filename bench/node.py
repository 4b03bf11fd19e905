"""Benchmark of the node's pipeline (no DDS, the real model); prints one JSON line at the end.

Inputs are the raw CDR bytes of the simulated lunar bag, deserialised with rclpy's
``deserialize_message`` exactly as a subscription callback would receive them; the model is
the shipped lunar-lite checkpoint (``scafusion_core/weights/lunar_lite.safetensors``).

- ``overhead_over_forward``: per frame, (busy time since the previous frame's outputs were
  built: every input's deserialisation and handler, odometry / camera_info / image decoding
  included, the cloud's decoding, preprocessing, postprocessing and the output messages -
  model forward) / forward; median of frames. Goal <= 0.10.
- ``overload_latency_over_forward``: clouds arrive in real time at twice the rate the worker
  can serve (period forward / 2; the other inputs just before their cloud); latency from the
  cloud's arrival (before deserialisation) to its outputs built, of served frames, over the
  median forward time of that phase: max (and ``_p50``). Goal <= 2; drops counted;
  ``overload_arrival_over_service`` says how much overload was achieved (2 when the forward
  time stayed as timed just before the phase).
- ``replay_over_forward``: offline replay wall time / sum of forward times (goal <= 1.10).
- ``soak_rss_growth``: ``--soak-minutes`` of bag time (the bag looped with shifted stamps:
  10 Hz cloud + camera, 20 Hz odometry) through deserialisation, the pipeline with the real
  model on every frame, output and diagnostics messages, as fast as possible; RSS growth
  after warm-up (goal < 5 %). About ``forward x 600`` s of wall time per bag minute.

Usage: ``python bench/node.py [--frames 3] [--soak-minutes 5]`` (CPU by default).
"""
import argparse
import json
import os
from pathlib import Path
import statistics
import sys
import tempfile
import time

NS = 1_000_000_000


def rss_mb():
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2 ** 20


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument('--frames', type=int, default=3)
    ap.add_argument('--soak-minutes', type=float, default=5.0)
    ap.add_argument('--device', default='cpu')
    args = ap.parse_args(argv)
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    from scafusion_core.testing.bags import sim_bag
    from scafusion_ros import params as P
    from scafusion_ros.pipeline import (default_checkpoint, DetectionPipeline, load_model,
                                        OutputBuilder, PipelineConfig)
    from scafusion_ros.replay import replay
    from scafusion_ros.worker import InferenceWorker
    out = {'device': args.device}
    bag = sim_bag()
    tmp = Path(tempfile.mkdtemp(prefix='scafusion_bench_'))
    model = load_model('', args.device)   # the shipped checkpoint
    out['checkpoint'] = default_checkpoint()
    p = P.load()   # the node's defaults (score thresholds included)
    types = {'/odom': Odometry, '/pc_scan': PointCloud2, '/rgb_data': Image,
             '/rgb_data/camera_info': CameraInfo}
    raw_msgs = []
    with AnyReader([bag]) as r:
        for c, t, raw in r.messages():
            if c.topic in types:
                raw_msgs.append((c.topic, int(t), bytes(raw)))
    cfg = PipelineConfig.from_params(p, model.cfg)
    clock = {'now': 0}

    def new_pipe():
        return DetectionPipeline(model, cfg, args.device, clock=lambda: clock['now'])

    def handle(pipe, topic, m):
        """Hand a deserialised message to the pipeline; return a ready frame or None."""
        if topic == '/odom':
            pipe.on_odom(m)
            return None
        if topic == '/rgb_data':
            return pipe.on_image(0, m)
        if topic == '/rgb_data/camera_info':
            pipe.on_camera_info(0, m)
            return None
        return pipe.on_cloud(m)

    # ------------------------------------------------------------- overhead
    # Every step is timed (deserialise, handler, poll, process, outputs built); a frame's
    # cost is the busy time since the previous frame was built, so each input's decoding is
    # counted once, in the frame it precedes (an image that completes a waiting frame too).
    pipe = new_pipe()
    ob = OutputBuilder(cfg)
    busy, fwd = [], []
    acc = 0.0
    for topic, t, raw in raw_msgs:
        clock['now'] = t
        t0 = time.perf_counter()
        m = deserialize_message(raw, types[topic])
        fr = handle(pipe, topic, m)
        for f in ([fr] if fr is not None else []) + pipe.poll():
            res = pipe.process(f)
            ob.build(res)
            last_frame = f
            t1 = time.perf_counter()
            busy.append(acc + t1 - t0)
            fwd.append(res.timings_ms['inference'] / 1e3)
            acc, t0 = 0.0, t1
        acc += time.perf_counter() - t0
        if len(busy) >= args.frames + 1:
            break
    busy, fwd = busy[1:], fwd[1:]   # the first frame warms up
    f_med = statistics.median(fwd)
    out['forward_s'] = f_med
    out['overhead_over_forward'] = statistics.median([(a - b) / b for a, b in zip(busy, fwd)])

    print(f'overhead: {out}', file=sys.stderr, flush=True)
    # ------------------------------------------------------------- overload
    # pace from a forward timed just now (on a shared machine the load drifts)
    f_now = statistics.median(pipe.process(last_frame).timings_ms['inference'] / 1e3
                              for _ in range(2))
    pipe = new_pipe()
    ob = OutputBuilder(cfg)
    served = []
    triggers = {}

    def work(fr):
        res = pipe.process(fr)
        ob.build(res)
        return time.perf_counter() - triggers[fr.stamp_ns], res.timings_ms['inference'] / 1e3
    w = InferenceWorker(work, served.append)
    n_sub = 2 * args.frames + 2
    period = f_now / 2
    start = time.perf_counter()
    k = 0
    for topic, t, raw in raw_msgs:
        clock['now'] = t
        if topic == '/pc_scan':
            if k >= n_sub:
                break
            time.sleep(max(0.0, start + k * period - time.perf_counter()))
            k += 1
        t0 = time.perf_counter()
        m = deserialize_message(raw, types[topic])
        if topic == '/pc_scan':
            triggers[int(m.header.stamp.sec) * NS + int(m.header.stamp.nanosec)] = t0
        fr = handle(pipe, topic, m)
        for f in ([fr] if fr is not None else []) + pipe.poll():
            w.submit(f)
    for f in pipe.flush():
        w.submit(f)
    w.wait_idle(600)
    w.stop()
    # the forward time of this phase (a shared machine's load changes between phases)
    f_over = statistics.median(f for _, f in served)
    lat_ok = [x for x, _ in served]
    out['overload_latency_over_forward'] = max(lat_ok) / f_over
    out['overload_latency_over_forward_p50'] = statistics.median(lat_ok) / f_over
    out['overload_arrival_over_service'] = f_over / period   # 2 when the load held
    out['overload_submitted'] = w.submitted
    out['overload_dropped'] = w.dropped

    print(f'overload: {out}', file=sys.stderr, flush=True)
    # ------------------------------------------------------------- offline replay
    s = replay(bag, out=str(tmp / 'replay'), model=model, max_frames=args.frames,
               progress=False, evaluate=False, verbose=False)
    out['replay_over_forward'] = s['wall_s'] / s['forward_s']
    out['replay_frames'] = s['frames']

    # ------------------------------------------------------------- soak (real model)
    pipe = new_pipe()
    ob = OutputBuilder(cfg)
    t_first, t_last = raw_msgs[0][1], raw_msgs[-1][1]
    loop_ns = (t_last - t_first) + NS // 10
    n_loops = max(1, int(args.soak_minutes * 60 * NS / loop_ns))
    wall0 = time.perf_counter()
    rss = []
    frames = 0
    next_diag = None
    for loop in range(n_loops):
        shift = loop * loop_ns
        for topic, t, raw in raw_msgs:
            m = deserialize_message(raw, types[topic])
            st = int(m.header.stamp.sec) * NS + int(m.header.stamp.nanosec) + shift
            m.header.stamp.sec, m.header.stamp.nanosec = st // NS, st % NS
            clock['now'] = t + shift
            fr = handle(pipe, topic, m)
            for f in ([fr] if fr is not None else []) + pipe.poll():
                res = pipe.process(f)
                if res is not None:
                    ob.build(res)
                    frames += 1
            if next_diag is None or clock['now'] >= next_diag:
                ob.diagnostics(pipe, clock['now'], {'model': model.cfg.name})
                next_diag = clock['now'] + NS
        if loop % max(1, n_loops // 20) == 0:
            rss.append(rss_mb())
    rss.append(rss_mb())
    base = rss[min(2, len(rss) - 1)]   # after warm-up (about 10 % of the soak)
    out['soak_bag_minutes'] = round(n_loops * loop_ns / NS / 60, 2)
    out['soak_wall_s'] = time.perf_counter() - wall0
    out['soak_rss_mb'] = [round(x, 1) for x in (rss[0], base, rss[-1])]
    out['soak_rss_growth'] = (rss[-1] - base) / base
    out['soak_frames'] = frames
    out['soak_resets'] = pipe.stats['resets']
    print(json.dumps(out))


if __name__ == '__main__':
    main()
