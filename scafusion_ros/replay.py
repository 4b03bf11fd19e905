"""``scafusion replay BAG [--checkpoint C] [--out DIR]``: offline, deterministic replay.

The node's :class:`~scafusion_ros.driver.PipelineDriver` is driven in-process in bag order
with the bag's clock (no DDS, nothing dropped: every frame is processed, or only the
ground-truth keyframes with ``--keyframes-only``): ``feed`` per message, the watchdog
(``on_timeout``) after each, so the output bag holds what the node publishes, the clears
(LiDAR timeout, time jump) and the admit rule included. Extrinsics come from the bag's
``/tf_static`` when present (else from the parameter file). Topics and cameras are the node's
options (``--params-file``, ``-p NAME:=VALUE``, ``-r FROM:=TO``; :mod:`scafusion_ros.inputs`).
Every input is reported at start (topic, type, message count); a missing point cloud stops
with one line (exit 1), a missing camera / camera_info / odometry is a warning, repeated in
the summary. Without odometry the results use the identity ego pose. Writes under ``DIR``:

- ``bag/``: a rosbag2 (mcap) with ``/scafusion_node/output/{markers,hazard_map,objects}``
  (+ ``hazard_map_odom``, the objects' ``track_id``: the node's hazard map consumer)
  (every :class:`~scafusion_ros.records.Outputs`: frames and clears; the typestore has no
  vision_msgs, so no ``detections``) and ``/diagnostics`` (per frame), stamped with the bag
  time of the message that led to them;
- ``results_nusc.json``: nuScenes results (global = odometry frame), one sample per keyframe
  of ``ground_truth.json`` (or per frame without it), with the sample tokens that
  ``scafusion bag2nus`` gives the same bag (:func:`scafusion_core.data.bag2nus.token`);
- ``gt_nusc.json`` (when ``ground_truth.json`` exists): the ground truth in the same format;
- ``eval/`` (when ``ground_truth.json`` exists): the report and PNG figures of
  :func:`scafusion_core.eval.cli.run`;
- ``summary.json``: counts, timings and the headline metrics.
"""
import argparse
import contextlib
import json
import os
from pathlib import Path
import re
import sys
import time
from typing import Optional

import numpy as np

from msg_adapters.odometry import odometry_to_tq
from scafusion_core.allocator import retain_freed_memory
from scafusion_core.data import results as res_fmt
from scafusion_core.data.categories import YAW_PERIOD_PI_CLASSES
from scafusion_core.data.frames import PoseTrack
from scafusion_core.progress import Progress
from scafusion_ros import params as P
from scafusion_ros.bag2nus import extrinsic, static_tf
from scafusion_ros.driver import CLOUD, ODOM, PipelineDriver, Source
from scafusion_ros.hazard_consumer import consumer_status, hazard_consumers
from scafusion_ros.outputs import OutputBuilder
from scafusion_ros.pipeline_config import PipelineConfig
from scafusion_ros.runtime import CheckpointMissing, load_model, resolve_device, set_threads

OUT_TOPICS = {'markers': ('/scafusion_node/output/markers',
                          'visualization_msgs/msg/MarkerArray'),
              'hazard_map': ('/scafusion_node/output/hazard_map', 'nav_msgs/msg/OccupancyGrid'),
              'objects': ('/scafusion_node/output/objects', 'sensor_msgs/msg/PointCloud2'),
              'diagnostics': ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')}


def scene_name_of(bag) -> str:
    """Return the scene name bag2nus gives a (single) bag."""
    return re.sub(r'[^A-Za-z0-9_.-]', '_', Path(bag).name.removesuffix('.mcap'))


def _first(reader, topic):
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:  # rosbags reads every topic for connections=[]
        return None
    for conn, _, raw in reader.messages(connections=conns):
        return reader.deserialize(raw, conn.msgtype)
    return None


def _stderr_log(verbose=True):
    def log(level, text):
        if level == 'warning':
            print(f'replay: warning: {text}', file=sys.stderr)
        elif verbose:
            print(f'replay: {text}', file=sys.stderr)
    return log


def replay(bag, checkpoint: str = '', out: Optional[str] = None, params_file: Optional[str] =
           None, overrides: Optional[dict] = None, model=None, keyframes_only: bool = False,
           max_frames: int = 0, progress: bool = True, evaluate: bool = True, plots: bool = True,
           write_bag: bool = True, verbose: bool = True, remaps=(), params=(),
           log=None, consumers=None, extra_topics: Optional[dict] = None) -> dict:
    """Replay ``bag`` through the pipeline; return the summary (see the module docstring).

    ``consumers`` are the driver's frame consumers
    (:class:`~scafusion_ros.driver.FrameConsumer`); ``extra_topics`` ``{output name: (topic,
    message type)}`` names the output-bag topics of the outputs they add. ``consumers=None``:
    the node's default (the hazard map, :func:`~scafusion_ros.hazard_consumer.hazard_consumers`),
    its topics under ``/scafusion_node/``; a callable ``(params, PipelineConfig, backend,
    clock) -> consumers`` is called once the configuration is known (the same topics).

    ``remaps`` (``FROM:=TO``) and ``params`` (``NAME:=VALUE``) are the node's ``-r`` / ``-p``;
    ``overrides`` (a dict) apply last. ``log(level, text)`` receives the input report and the
    warnings (default: stderr). Raises :class:`~scafusion_ros.inputs.InputError` (a
    ValueError) when the bag has no usable point cloud.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores

    from scafusion_ros import inputs as ins_mod
    log = log or _stderr_log(verbose)
    warnings = []

    def warn(text):
        warnings.append(text)
        log('warning', text)
    bag = Path(bag)
    p = ins_mod.load_params(params_file, params, overrides)
    ins_mod.inputs_of(p, remaps)  # malformed remaps fail before the bag is opened
    if model is None and (checkpoint or p['checkpoint']):   # a directory: say so, now
        from scafusion_core.checkpoint import check_checkpoint_path
        check_checkpoint_path(checkpoint or p['checkpoint'])
    ts = get_typestore(Stores.ROS2_JAZZY)
    reader = ins_mod.open_bag(bag, ts)
    try:
        ins, info_lines, in_warn = ins_mod.check_bag(reader, p, remaps, 'replay')
    except BaseException:
        reader.close()
        raise
    for line in info_lines:
        log('info', 'input ' + line)
    for line in in_warn:
        warn(line)
    p['device'] = resolve_device(p['device'], lambda lv, t: warn(t))
    set_threads(int(p['threads']))
    retain_freed_memory()
    if model is None:
        try:
            model = load_model(checkpoint or p['checkpoint'], p['device'], p['preset'],
                               p['runtime'], p['onnx_dir'], log=lambda t: log('info', t),
                               linear_backend=p['linear_backend'])
        except BaseException:
            reader.close()
            raise
    out = Path(out or f'outputs/replay/{scene_name_of(bag)}')
    out.mkdir(parents=True, exist_ok=True)
    gt_path = bag / 'ground_truth.json' if bag.is_dir() else None
    gt = json.loads(gt_path.read_text()) if gt_path is not None and gt_path.exists() else None
    scene = scene_name_of(bag)
    clock = {'now': 0}
    by_role = {(x.role, x.camera): x.topic for x in ins}
    types_of = {x.topic: x.types for x in ins}
    with contextlib.closing(reader):
        lidar_topic = by_role[('pointcloud', -1)]
        odom_topic = by_role[('odometry', -1)]
        tree = static_tf(reader)
        if not tree.edges:
            tree = None
            log('info', 'no /tf_static in the bag: extrinsics from the parameters '
                '(T_base_lidar, cameras.*.T_base_camera)')
        cloud0 = _first(reader, lidar_topic)
        lidar_frame = str(cloud0.header.frame_id)
        cam_topics = {}
        for i, cam in enumerate(p['cameras.names']):
            info_t = by_role[('camera_info', i)]
            cam_topics[by_role[('image', i)]] = ('image', i)
            cam_topics[info_t] = ('camera_info', i)
            if tree is not None:
                info = _first(reader, info_t)
                m = None if info is None else extrinsic(tree, p['base_frame'],
                                                        str(info.header.frame_id))
                if m is not None:
                    p[f'cameras.{cam}.T_base_camera'] = m.reshape(-1).tolist()
        m = None if tree is None else extrinsic(tree, p['base_frame'], lidar_frame)
        if m is not None:
            p['T_base_lidar'] = m.reshape(-1).tolist()
        cfg = PipelineConfig.from_params(p, model.cfg, getattr(model, 'input_spec', None))
        if consumers is None or callable(consumers):
            consumers = (consumers or hazard_consumers)(p, cfg, ts, lambda: clock['now'])
            extra_topics = dict({k: (f'/scafusion_node/{t}', m) for c in consumers
                                 for k, (t, m) in getattr(c, 'topics', {}).items()},
                                **(extra_topics or {}))

        def plog(level, text):
            if level == 'warning':
                warn(text)
            else:
                log(level, text)
        key_stamps = None
        if gt is not None:
            key_stamps = np.array(sorted(int(k['stamp_ns']) for k in gt.get('keyframes', [])),
                                  np.int64)
        writer = None
        conns = {}
        out_topics = dict(OUT_TOPICS, **(extra_topics or {}))
        if write_bag:
            bag_out = out / 'bag'
            if bag_out.exists():
                import shutil
                shutil.rmtree(bag_out)
            writer = Writer(bag_out, version=9, storage_plugin=StoragePlugin.MCAP)
            writer.open()
            for key, (topic, mtype) in out_topics.items():
                conns[key] = writer.add_connection(topic, mtype, typestore=ts)

        def write(key, msg, t):
            if writer is not None and key in conns:
                writer.write(conns[key], t, bytes(ts.serialize_cdr(msg, out_topics[key][1])))

        odom = []
        frames = []   # (stamp_ns, Detections lidar frame, degraded)
        forward_ms = []

        def select(frame):
            if key_stamps is not None and keyframes_only and len(key_stamps):
                if np.min(np.abs(key_stamps - frame.stamp_ns)) > 50_000_000:
                    return False
            return not (max_frames and len(frames) >= max_frames)

        def publish(o):
            """Write one publication of the driver (what the node would publish)."""
            for key, msg in o.messages.items():
                write(key, msg, clock['now'])
            if o.result is None:
                return
            res = o.result
            forward_ms.append(res.timings_ms['inference'])
            write('diagnostics', driver.diagnostics(res.frame.stamp_ns, {
                'model': model.cfg.name, **consumer_status(consumers)}), clock['now'])
            # results JSON / evaluation: all scores (AP ranks them), not thresholded
            frames.append((res.frame.stamp_ns, res.detections_all, res.degraded))
        driver = PipelineDriver(model, cfg, p['device'], clock=lambda: clock['now'],
                                log=plog, outputs=OutputBuilder(cfg, ts), publish=publish,
                                select=select, consumers=consumers)
        wall0 = time.perf_counter()
        bar = Progress(reader.message_count, 'replay', progress)
        for conn, t_ns, raw in reader.messages():
            clock['now'] = int(t_ns)
            topic = conn.topic
            if topic == odom_topic and conn.msgtype == ins_mod.ODOMETRY:
                msg = reader.deserialize(raw, conn.msgtype)
                driver.feed(ODOM, msg, t_ns)
                try:
                    odom.append(odometry_to_tq(msg))
                except ValueError:
                    pass
            elif topic == lidar_topic and conn.msgtype == ins_mod.POINTCLOUD2:
                driver.feed(CLOUD, reader.deserialize(raw, conn.msgtype), t_ns)
            elif topic in cam_topics and conn.msgtype in types_of[topic]:
                kind, i = cam_topics[topic]
                driver.feed(Source(kind, i), reader.deserialize(raw, conn.msgtype), t_ns)
            driver.on_timeout(t_ns)
            bar.update(1, f'{len(frames)} frames')
        driver.flush(clock['now'])   # frames still waiting for a camera at the end of the bag
        bar.close()
        wall = time.perf_counter() - wall0
        if writer is not None:
            writer.close()
    t_bl = P.matrix(p['T_base_lidar'])
    if not odom and frames and not any(x.role == 'odometry' and not x.count for x in ins):
        warn(f'no odometry on {odom_topic}: results_nusc.json uses the identity ego pose '
             f'(global = {p["base_frame"]} at every frame)')
    results, gt_res = _nusc(frames, odom, gt, scene, t_bl, key_stamps)
    meta = dict(res_fmt.META)
    with open(out / 'results_nusc.json', 'w') as f:
        json.dump({'meta': meta, 'results': results}, f, sort_keys=True)
    if gt_res is not None:
        # the ground truth in the same format, for `scafusion eval --gt-json` and pooling scenes
        with open(out / 'gt_nusc.json', 'w') as f:
            json.dump({'meta': meta, 'results': gt_res}, f, sort_keys=True)
    summary = {'bag': str(bag), 'out': str(out), 'frames': len(frames),
               'degraded_frames': sum(1 for f in frames if f[2]),
               'detections': sum(len(f[1]) for f in frames), 'wall_s': wall,
               'forward_s': sum(forward_ms) / 1e3, 'stats': driver.stats.as_dict(),
               'results': str(out / 'results_nusc.json'),
               'bag_out': str(out / 'bag') if write_bag else None,
               'inputs': {x.label: {'topic': x.topic, 'type': x.found_type,
                                    'messages': x.count} for x in ins},
               'device': str(p['device']), 'warnings': warnings}
    if gt_res is not None and evaluate:
        from scafusion_core.eval.cli import run
        from scafusion_core.eval.metrics import EvalConfig
        pcr = cfg.point_cloud_range
        rng = float(min(abs(v) for v in (pcr[0], pcr[1], pcr[3], pcr[4])))
        ecfg = EvalConfig(class_range={c: rng for c in cfg.class_names},
                          yaw_period_pi=tuple(c for c in cfg.class_names
                                              if c in YAW_PERIOD_PI_CLASSES))
        metrics = run(results, gt_res, ecfg, str(out / 'eval'), meta, plots=plots,
                      verbose=verbose,     # figures: what the node publishes (its thresholds)
                      figure_kw={'thresholds': dict(cfg.score_thresholds)})
        summary['mAP'] = float(metrics.mean_ap)
        summary['NDS'] = float(metrics.nd_score)
        summary['eval_dir'] = str(out / 'eval')
        plots_dir = out / 'eval' / 'plots'
        summary['figures'] = sorted(str(x) for x in plots_dir.glob('*.png')) if plots else []
    with open(out / 'summary.json', 'w') as f:
        json.dump(summary, f, indent=1, default=str)
    return summary


def _nusc(frames, odom, gt, scene, t_bl, key_stamps):
    """Results-format predictions (and GT) in the odometry frame, bag2nus tokens."""
    from scafusion_core.data import bag2nus
    if not odom:  # identity ego pose (the caller warns)
        odom = [(0, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])]
    track = PoseTrack(max_size=max(len(odom), 2), max_extrapolation_ns=2 ** 62)
    for st, tr, q in odom:   # the ego poses bag2nus writes (PoseTrack over the whole bag)
        track.add(st, tr, q)

    def glob_lidar(ns):
        return track.lookup(ns) @ t_bl

    def tok(ns):
        return bag2nus.token(scene, 'sample', int(ns) // 1000)
    results = {}
    kf_by_stamp = {}
    if gt is not None:
        for kf in gt.get('keyframes', []):
            kf_by_stamp[int(kf['stamp_ns'])] = kf
    frame_stamps = np.array([f[0] for f in frames], np.int64)
    for stamp, dets, _ in frames:
        if key_stamps is not None and len(key_stamps):
            j = int(np.argmin(np.abs(key_stamps - stamp)))
            if abs(int(key_stamps[j]) - stamp) > 50_000_000:
                continue
        m = glob_lidar(stamp)
        ego = (m @ np.linalg.inv(t_bl))[:3, 3]
        results[tok(stamp)] = res_fmt.detections_to_results(
            dets, m, ego, score_threshold=-np.inf, sample_token=tok(stamp))
    if gt is None:
        return results, None
    gt_res = {}
    for s_ns, kf in sorted(kf_by_stamp.items()):
        if len(frame_stamps) == 0 or np.min(np.abs(frame_stamps - s_ns)) > 50_000_000:
            continue
        j = int(np.argmin(np.abs(frame_stamps - s_ns)))
        scan_ns = int(frame_stamps[j])
        m = glob_lidar(scan_ns)
        ego = (m @ np.linalg.inv(t_bl))[:3, 3]
        boxes = kf.get('boxes', [])
        arr = np.array([[*b['center'], *b['size'], b['yaw'], *list(b.get(
            'velocity', [0.0, 0.0]))[:2]] for b in boxes], float).reshape(-1, 9)
        lst = res_fmt.boxes_to_results(arr, [b['class'] for b in boxes], [-1.0] * len(boxes),
                                       m, ego, tok(scan_ns), decimals=res_fmt.DECIMALS)
        for box, b in zip(lst, boxes):
            if b.get('num_lidar_pts') is not None:
                box['num_pts'] = int(b['num_lidar_pts'])
        gt_res[tok(scan_ns)] = lst
    results = {k: v for k, v in results.items() if k in gt_res}
    return results, gt_res


def build_parser():
    """Argument parser of ``scafusion replay``."""
    ap = argparse.ArgumentParser(prog='scafusion replay', description=__doc__.split('\n')[0])
    ap.add_argument('bag', help='rosbag2 folder (with ground_truth.json for evaluation)')
    ap.add_argument('--checkpoint', default='', help='deploy checkpoint (default: shipped)')
    ap.add_argument('--out', default=None, help='output folder (default outputs/replay/NAME)')
    from scafusion_ros import inputs as ins_mod
    ins_mod.add_arguments(ap)
    ap.add_argument('--device', default=None, help='cpu or cuda')
    ap.add_argument('--runtime', default=None, choices=('torch', 'onnxruntime'),
                    help='dense parts on torch (default) or onnxruntime (parameter runtime)')
    ap.add_argument('--onnx-dir', default=None, help='ONNX graph folder (parameter onnx_dir)')
    ap.add_argument('--keyframes-only', action='store_true',
                    help='run the model on ground-truth keyframes only (2 Hz)')
    ap.add_argument('--max-frames', type=int, default=0, help='stop inferring after N frames')
    ap.add_argument('--no-plots', action='store_true', help='no PNG figures')
    ap.add_argument('--quiet', action='store_true', help='no progress bar')
    return ap


def main(argv=None) -> int:
    """Entry point of ``scafusion replay``."""
    from scafusion_ros import inputs as ins_mod
    args = build_parser().parse_args(ins_mod.strip_ros_args(argv))
    ov = {'device': args.device} if args.device else {}
    if args.runtime:
        ov['runtime'] = args.runtime
    if args.onnx_dir:
        ov['onnx_dir'] = args.onnx_dir
    try:
        s = replay(args.bag, args.checkpoint, args.out, args.params_file, ov,
                   keyframes_only=args.keyframes_only, max_frames=args.max_frames,
                   progress=not args.quiet, plots=not args.no_plots, remaps=args.remap,
                   params=args.param)
    except (CheckpointMissing, FileNotFoundError, ValueError) as e:
        print(f'scafusion replay: error: {e}', file=sys.stderr)
        return 1
    if s['warnings']:
        print(f'replay: {len(s["warnings"])} warning(s):', file=sys.stderr)
        for w in s['warnings']:
            print(f'  - {w}', file=sys.stderr)
    print(json.dumps({k: s[k] for k in ('frames', 'detections', 'wall_s', 'forward_s', 'out')
                      if k in s} | {k: s[k] for k in ('mAP', 'NDS') if k in s}))
    return 0


if __name__ == '__main__':
    os.environ.setdefault('PYTHONHASHSEED', '0')
    sys.exit(main())
