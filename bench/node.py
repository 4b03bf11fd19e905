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
- ``latency_10hz_ms_p50`` / ``latency_10hz_ms_p99``: the stamp-to-publish latency at 10 Hz
  input (issue 27: p99 <= 150 ms on the shipped lite model). The bag is played in real time,
  looped with shifted stamps for ``--latency-seconds`` (10 Hz clouds and camera, 20 Hz
  odometry), through the node's two halves: ``ingest`` on the feeding thread, ``run`` on the
  inference worker (queue of one, newest wins), the hazard map and tracker included (the
  node's default consumers, ``hazard.memory``). Latency: from the moment the cloud's stamp
  comes round on the playback clock to its outputs built, of the published frames; median
  and 99th percentile (ms). ``dropped_10hz``: clouds fed that were never published (replaced
  in the worker's queue while it was busy, refused, failed); ``published_10hz`` and
  ``clouds_10hz`` / ``images_10hz`` the counts, ``forward_10hz_ms_p50`` / ``_mean`` the
  forward's median and mean in that phase. The same keys ending ``_camera_2hz`` (``--camera-hz``)
  come from the phase run again with the images at the lunar rig's 2 Hz (the first image of
  each half second of bag time): the node pairs each cloud with the nearest image within
  ``max_camera_lidar_delay``, so clouds repeat an image (the deploy graph reuses its camera
  features) or have none near enough (the camera stream is skipped).
- ``replay_over_forward``: offline replay wall time / sum of forward times (goal <= 1.10).
- ``soak_rss_growth``: ``--soak-minutes`` of bag time (the bag looped with shifted stamps:
  10 Hz cloud + camera, 20 Hz odometry) through deserialisation, the pipeline with the real
  model on every frame, output and diagnostics messages, as fast as possible; RSS growth
  after warm-up (goal < 5 %). About ``forward x 600`` s of wall time per bag minute.

Every phase runs the node's default frame consumers (the hazard map and tracker, unless
``hazard.memory`` is false). About three minutes with the defaults on a 2-core CPU.

Usage: ``python bench/node.py [--frames 3] [--latency-seconds 10] [--camera-hz 2]
[--soak-minutes 1]`` (CPU by default).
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


def _drain(drv, w):
    """Hand the driver's held frames to the worker ``w``, wait for it to finish, stop it."""
    for f in drv.inputs.flush():
        w.submit(f)
    w.wait_idle(600)
    w.stop()


def rss_mb():
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2 ** 20


def stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * NS + int(msg.header.stamp.nanosec)


def latency_10hz(seconds, raw_msgs, types, sources, new_driver, clock, deserialize,
                 camera_hz=None, suffix=''):
    """The 10 Hz phase (see the module docstring): its keys, each name ending in ``suffix``.

    ``camera_hz``: feed the images at this rate instead of the bag's (the first image of each
    ``1 / camera_hz`` slot of bag time); None: every image.
    """
    from scafusion_ros.worker import InferenceWorker
    drv = new_driver()
    t_first, t_last = raw_msgs[0][1], raw_msgs[-1][1]
    loop_ns = (t_last - t_first) + NS // 10
    n_loops = max(1, int(round(seconds * NS / loop_ns)))
    start = None
    lat, fwd = [], []

    def work(fr):
        """The node's worker job: the driver's output half (outputs built)."""
        o = drv.run(fr)
        if o is None:
            return None
        due = start + (fr.stamp_ns - t_first) / NS     # the stamp on the playback clock
        return time.perf_counter() - due, o.result.timings_ms['inference']
    w = InferenceWorker(work, lambda x: x is not None and (lat.append(x[0] * 1e3),
                                                           fwd.append(x[1])))
    clouds, images, slot = 0, 0, None
    start = time.perf_counter()
    for loop in range(n_loops):
        shift = loop * loop_ns
        for topic, t, raw in raw_msgs:
            if camera_hz and sources[topic].kind == 'image':
                this = (t + shift - t_first) * camera_hz // NS
                if this == slot:
                    continue                       # not this camera rate's image
                slot = this
            images += sources[topic].kind == 'image'
            # each message when its bag time comes round (real time, no faster)
            time.sleep(max(0.0, start + (t + shift - t_first) / NS - time.perf_counter()))
            m = deserialize(raw, types[topic])
            st = stamp_ns(m) + shift
            m.header.stamp.sec, m.header.stamp.nanosec = st // NS, st % NS
            clock['now'] = t + shift
            clouds += topic == '/pc_scan'
            for f in drv.ingest(sources[topic], m):
                w.submit(f)
    _drain(drv, w)
    q = statistics.quantiles(lat, n=100, method='inclusive') if len(lat) > 1 else lat * 99
    keys = {'latency_10hz_ms_p50': round(statistics.median(lat), 1) if lat else None,
            'latency_10hz_ms_p99': round(q[98], 1) if lat else None,
            'dropped_10hz': clouds - len(lat), 'published_10hz': len(lat),
            'clouds_10hz': clouds, 'images_10hz': images,
            'forward_10hz_ms_p50': round(statistics.median(fwd), 1) if fwd else None,
            'forward_10hz_ms_mean': round(statistics.fmean(fwd), 1) if fwd else None,
            'input_seconds_10hz': round(n_loops * loop_ns / NS, 1)}
    return {k + suffix: v for k, v in keys.items()}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument('--frames', type=int, default=3)
    ap.add_argument('--latency-seconds', type=float, default=10.0,
                    help='input seconds of the 10 Hz latency phase (0: skip it)')
    ap.add_argument('--camera-hz', type=float, default=2.0,
                    help='also run the 10 Hz phase with the images at this rate (the lunar '
                    "rig's 2 Hz; the bag's camera runs at 10 Hz); 0: skip it")
    ap.add_argument('--soak-minutes', type=float, default=1.0)
    ap.add_argument('--device', default='cpu')
    args = ap.parse_args(argv)
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    from scafusion_core.testing.bags import sim_bag
    from scafusion_ros import params as P
    from scafusion_ros.driver import CLOUD, ODOM, PipelineDriver, Source
    from scafusion_ros.hazard_consumer import hazard_consumers
    from scafusion_ros.pipeline_config import PipelineConfig
    from scafusion_ros.replay import replay
    from scafusion_ros.runtime import default_checkpoint, load_model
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
    cfg = PipelineConfig.from_params(p, model.cfg, getattr(model, 'input_spec', None))
    clock = {'now': 0}

    sources = {'/odom': ODOM, '/pc_scan': CLOUD, '/rgb_data': Source('image', 0),
               '/rgb_data/camera_info': Source('camera_info', 0)}

    def new_driver():
        """The node's driver (outputs built for rclpy, as the node publishes them).

        With the node's default frame consumers: the hazard map and tracker.
        """
        return PipelineDriver(model, cfg, args.device, clock=lambda: clock['now'],
                              consumers=hazard_consumers(p, cfg, clock=lambda: clock['now']))
    out['hazard_map_consumers'] = len(hazard_consumers(p, cfg))

    # ------------------------------------------------------------- overhead
    # Every step is timed (deserialise, feed: handler, poll, process, outputs built); a
    # frame's cost is the busy time since the previous frame was built, so each input's
    # decoding is counted once, in the frame it precedes (an image that completes a waiting
    # frame too; two frames out of one message share its time).
    drv = new_driver()
    busy, fwd = [], []
    acc = 0.0
    for topic, t, raw in raw_msgs:
        clock['now'] = t
        t0 = time.perf_counter()
        m = deserialize_message(raw, types[topic])
        done = [o.result for o in drv.feed(sources[topic], m) if o.result is not None]
        t1 = time.perf_counter()
        for res in done:
            last_frame = res.frame
            busy.append((acc + t1 - t0) / len(done))
            fwd.append(res.timings_ms['inference'] / 1e3)
        if done:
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
    f_now = statistics.median(drv.detector.process(last_frame).timings_ms['inference'] / 1e3
                              for _ in range(2))
    drv = new_driver()
    served = []
    triggers = {}

    def work(fr):
        """The node's worker job: the driver's output half (outputs built)."""
        out = drv.run(fr)
        if out is None:
            return None
        return (time.perf_counter() - triggers[fr.stamp_ns],
                out.result.timings_ms['inference'] / 1e3)
    w = InferenceWorker(work, lambda x: x is not None and served.append(x))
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
        for f in drv.ingest(sources[topic], m):
            w.submit(f)
    _drain(drv, w)
    # the forward time of this phase (a shared machine's load changes between phases)
    f_over = statistics.median(f for _, f in served)
    lat_ok = [x for x, _ in served]
    out['overload_latency_over_forward'] = max(lat_ok) / f_over
    out['overload_latency_over_forward_p50'] = statistics.median(lat_ok) / f_over
    out['overload_arrival_over_service'] = f_over / period   # 2 when the load held
    out['overload_submitted'] = w.submitted
    out['overload_dropped'] = w.dropped

    print(f'overload: {out}', file=sys.stderr, flush=True)
    # ------------------------------------------------------------- 10 Hz input latency
    if args.latency_seconds > 0:
        out.update(latency_10hz(args.latency_seconds, raw_msgs, types, sources, new_driver,
                                clock, deserialize_message))
        if args.camera_hz > 0:      # the lunar rig's camera rate
            out.update(latency_10hz(args.latency_seconds, raw_msgs, types, sources, new_driver,
                                    clock, deserialize_message, camera_hz=args.camera_hz,
                                    suffix=f'_camera_{args.camera_hz:g}hz'))
        print(f'latency: {out}', file=sys.stderr, flush=True)
    # ------------------------------------------------------------- offline replay
    s = replay(bag, out=str(tmp / 'replay'), model=model, max_frames=args.frames,
               progress=False, evaluate=False, verbose=False)
    out['replay_over_forward'] = s['wall_s'] / s['forward_s']
    out['replay_frames'] = s['frames']

    # ------------------------------------------------------------- soak (real model)
    drv = new_driver()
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
            frames += sum(o.result is not None for o in drv.feed(sources[topic], m))
            drv.on_timeout(clock['now'])
            if next_diag is None or clock['now'] >= next_diag:
                drv.diagnostics(clock['now'], {'model': model.cfg.name})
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
    out['soak_resets'] = drv.stats.resets
    print(json.dumps(out))


if __name__ == '__main__':
    main()
