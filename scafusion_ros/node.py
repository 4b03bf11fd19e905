"""``scafusion_node``: the ROS 2 detector node (``scafusion node`` / ``scafusion_node``).

Thin rclpy shell around :class:`scafusion_ros.pipeline.DetectionPipeline`: callbacks hand the
messages to the pipeline (sync, never blocking); clouds and images are decoded off the executor
thread by one decoder thread per input (queue of one, newest wins, drops counted), frames go to
an :class:`~scafusion_ros.worker.InferenceWorker` (the same queue) and results are published
from the worker thread.

Inputs (parameters, see ``config/scafusion_node.yaml``): the cloud, per camera an image (or
``<topic>/compressed``) and camera_info, odometry; all best-effort (cloud and images depth 1,
odometry ``odom_qos_depth``). Outputs (reliable, volatile): ``~/output/markers``
(MarkerArray, depth 5), ``~/output/hazard_map`` (OccupancyGrid), ``~/output/objects``
(PointCloud2 detection table, docs/planner_interface.md), ``~/output/detections``
(vision_msgs/Detection3DArray, depth 1, when vision_msgs is importable), ``~/debug/<stage>_ms``
(std_msgs/Float64 for preprocess, inference, postprocess, total, pipeline_latency) and
``/diagnostics``. Output headers carry the cloud's stamp (and the cloud or output frame).
Inference is skipped while nobody subscribes to markers, hazard map or objects, unless
``evaluation_mode``.

TF (``tf.enabled``, when tf2_msgs is importable): ``/tf_static`` (reliable, transient-local,
depth 1, as tf2's static listener) and ``/tf`` (reliable, volatile, depth 100) feed a
:class:`~scafusion_ros.tf_input.TfInput`, which sets the LiDAR and camera extrinsics from
``base_frame <- <header frame>`` when present (the parameters otherwise; a missing transform is
logged once and reported in ``/diagnostics`` with both frame names) and, with
``odometry_source: tf``, replaces the odometry topic by ``tf.odom_frame -> base_frame``.
Incompatible-QoS events are logged, malformed messages counted and logged
(throttled). SIGINT shuts down cleanly.
"""
import argparse
import os
import signal
import sys
import threading
import time
from typing import List, Optional

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import OccupancyGrid, Odometry
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import (PublisherEventCallbacks, SubscriptionEventCallbacks,
                                 UnsupportedEventTypeError)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Float64
from visualization_msgs.msg import MarkerArray

from scafusion_core.allocator import retain_freed_memory
from scafusion_ros import params as P
from scafusion_ros.pipeline import (DetectionPipeline, load_model, OutputBuilder,
                                    PipelineConfig, resolve_device, set_threads)
from scafusion_ros.tf_input import TfInput, TfInputConfig
from scafusion_ros.worker import InferenceWorker

NODE_NAME = 'scafusion_node'
DEBUG_STAGES = ('preprocess', 'inference', 'postprocess', 'total', 'pipeline_latency')
INPUT_CHECK_S = 5.0  # seconds after start: warn about inputs nobody publishes


def _qos():
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)

    def sensor(depth):
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                          reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)

    def output(depth):
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    return sensor, output


def _optional_msg(module: str, name: str):
    """Return the message class ``module.name``, or None when its package is not importable."""
    import importlib
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return None


# no wheels on PyPI: built by `make` (interfaces/), system packages on a ROS install
TFMessage = _optional_msg('tf2_msgs.msg', 'TFMessage')
Detection3DArray = _optional_msg('vision_msgs.msg', 'Detection3DArray')


class ScafusionNode(Node):
    """The detector node; ``model`` may be injected (tests), else loaded from params.

    Callbacks hand messages to :class:`~scafusion_ros.pipeline.DetectionPipeline`; frames go
    to an :class:`~scafusion_ros.worker.InferenceWorker`; results are published from it.
    """

    def __init__(self, model=None, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.p = self._declare_all()
        P.validate(self.p)
        self.p['device'] = resolve_device(self.p['device'], self._log)
        set_threads(int(self.p['threads']))
        retain_freed_memory()
        self.model = model if model is not None else load_model(
            self.p['checkpoint'], self.p['device'], self.p['preset'], self.p['runtime'],
            self.p['onnx_dir'], log=self.get_logger().info)
        names = tuple(self.model.cfg.class_names)
        for c in names:
            self.p[f'score_threshold.{c}'] = self._declare(
                P.score_param_def(c, self.p['score_threshold.default']))
        self.cfg = PipelineConfig.from_params(self.p, self.model.cfg)
        # stamps are checked against the node clock; the watchdog, camera wait and rates
        # run on the monotonic wall clock (they must work when /clock stops)
        self.pipeline = DetectionPipeline(
            self.model, self.cfg, self.p['device'],
            clock=lambda: self.get_clock().now().nanoseconds, log=self._log,
            watchdog_clock=time.monotonic_ns)
        self.outputs = OutputBuilder(self.cfg, detections3d=Detection3DArray is not None)
        self.tf = TfInput(TfInputConfig.from_params(self.p), self.pipeline)
        self.model_name = f'{self.model.cfg.name} ({self.p["checkpoint"] or "shipped"})'
        self.skipped_no_subscriber = 0
        self.published = 0
        self.last_timings = {}
        self._pub_lock = threading.Lock()
        self._last_malformed = 0
        self._malformed_lock = threading.Lock()
        self._setup_io()
        self.worker = InferenceWorker(self.pipeline.process, self._publish_result)
        # cloud and image decoding run off the executor thread (the newest message of each
        # input wins; the executor only deserialises and hands the message over)
        self.cloud_decoder = InferenceWorker(self._decode_cloud, None,
                                             name='scafusion-decode-cloud')
        self.decoders = [InferenceWorker(lambda m, i=i: self._decode(i, m), None,
                                         name=f'scafusion-decode-{i}')
                         for i in range(len(self.cfg.cameras))]
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(float(self.p['diagnostics.period']), self._publish_diagnostics,
                          clock=steady)
        self.create_timer(0.1, self._check_timeout, clock=steady)
        self.create_timer(0.02, self._poll, clock=steady)
        self._input_timer = self.create_timer(INPUT_CHECK_S, self._check_inputs_once,
                                              clock=steady)
        self.get_logger().info(
            f'scafusion_node ready: model {self.model_name} on {self.p["device"]}, '
            f'{len(self.cfg.cameras)} camera(s), sweeps {self.cfg.sweeps}, sync '
            f'{self.cfg.sync_mode}')

    def _log(self, level: str, text: str):
        """Pipeline / setup messages (intensity range, image resize, device)."""
        # one call site per severity: rclpy refuses a call site whose severity changes
        if level == 'warning':
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)

    # ----------------------------------------------------------- parameters
    def _declare(self, d: P.ParamDef):
        """Declare ``d`` statically typed (type, range, choices from the table in params)."""
        if not self.has_parameter(d.name):
            try:
                self.declare_parameter(d.name, d.default, P.descriptor(d))
            except (InvalidParameterTypeException, InvalidParameterValueException) as e:
                want = f'{d.type} in [{d.range[0]}, {d.range[1]}]' if d.range else d.type
                raise ValueError(f'parameter {d.name}: {e} (the parameter is {want}; '
                                 'integers are not doubles: write 255.0, not 255)') from None
        return self.get_parameter(d.name).value

    def _declare_all(self) -> dict:
        vals = {d.name: self._declare(d) for d in P.PARAMS}
        for cam in vals['cameras.names']:
            for d in P.camera_param_defs(cam):
                vals[d.name] = self._declare(d)
        return P.resolve(vals)

    # ----------------------------------------------------------- I/O
    def _setup_io(self):
        sensor, output = _qos()
        p = self.p
        sub_ev = SubscriptionEventCallbacks(incompatible_qos=self._sub_incompatible)
        pub_ev = PublisherEventCallbacks(incompatible_qos=self._pub_incompatible)
        # message_lost counts what the middleware lost on the way (docs/transport.md),
        # unlike clouds overwritten in the depth-1 history while the executor was busy
        self.cloud_lost_in_transport = 0
        try:
            cloud_ev = SubscriptionEventCallbacks(incompatible_qos=self._sub_incompatible,
                                                  message_lost=self._cloud_lost)
            cloud_sub = self.create_subscription(PointCloud2, p['input.pointcloud'],
                                                 self._on_cloud, sensor(1),
                                                 event_callbacks=cloud_ev)
        except UnsupportedEventTypeError:   # an RMW without the event
            self.cloud_lost_in_transport = -1
            cloud_sub = self.create_subscription(PointCloud2, p['input.pointcloud'],
                                                 self._on_cloud, sensor(1),
                                                 event_callbacks=sub_ev)
        self.subs = [cloud_sub]
        if p['odometry_source'] == 'odom':
            self.subs.append(self.create_subscription(
                Odometry, p['input.odometry'], self._on_odom,
                sensor(int(p['odom_qos_depth'])), event_callbacks=sub_ev))
        compressed = bool(p['use_compressed_images'])
        for i, cam in enumerate(self.cfg.cameras):
            topic = p[f'cameras.{cam.name}.image_topic']
            if compressed:
                self.subs.append(self.create_subscription(
                    CompressedImage, topic + '/compressed',
                    lambda m, i=i: self._on_image(i, m), sensor(1), event_callbacks=sub_ev))
            else:
                self.subs.append(self.create_subscription(
                    Image, topic, lambda m, i=i: self._on_image(i, m), sensor(1),
                    event_callbacks=sub_ev))
            self.subs.append(self.create_subscription(
                CameraInfo, p[f'cameras.{cam.name}.camera_info_topic'],
                lambda m, i=i: self._on_info(i, m), sensor(1), event_callbacks=sub_ev))
        self._setup_tf(sub_ev)      # after the inputs check_inputs() names, in this order
        self.pub_markers = self.create_publisher(MarkerArray, '~/output/markers', output(5),
                                                 event_callbacks=pub_ev)
        self.pub_hazard = self.create_publisher(OccupancyGrid, '~/output/hazard_map',
                                                output(1), event_callbacks=pub_ev)
        self.pub_objects = self.create_publisher(PointCloud2, '~/output/objects', output(1),
                                                 event_callbacks=pub_ev)
        self.pub_detections = None
        if Detection3DArray is not None:
            self.pub_detections = self.create_publisher(
                Detection3DArray, '~/output/detections', output(1), event_callbacks=pub_ev)
        else:
            self.get_logger().warning(
                'vision_msgs is not importable: ~/output/detections is not published '
                '(make builds it into .venv; on ROS 2: ros-jazzy-vision-msgs)')
        self.pub_debug = {s: self.create_publisher(Float64, f'~/debug/{s}_ms', output(1))
                          for s in DEBUG_STAGES}
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', output(10))

    def check_inputs(self) -> List[str]:
        """Warnings for subscribed inputs that nobody publishes (topic, type, a fix)."""
        from scafusion_ros import inputs as ins_mod
        odom = [('odometry', -1)] if self.p['odometry_source'] == 'odom' else []
        roles = [('pointcloud', -1)] + odom + [
            (r, i) for i in range(len(self.cfg.cameras)) for r in ('image', 'camera_info')]
        subscribed = [(r, sub.topic_name, i) for (r, i), sub in zip(roles, self.subs)]
        graph = {t: list(ty) for t, ty in self.get_topic_names_and_types()}
        return ins_mod.graph_check(self.p, subscribed, graph, self.count_publishers)

    def _check_inputs_once(self):
        self._input_timer.cancel()
        for line in self.check_inputs():
            self.get_logger().warning(line)

    def _setup_tf(self, sub_ev):
        from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                               ReliabilityPolicy)
        if not self.p['tf.enabled']:
            return
        if TFMessage is None:
            self.get_logger().error(
                'tf.enabled but tf2_msgs is not importable: extrinsics from the parameters'
                + (', and no odometry (odometry_source tf)'
                   if self.p['odometry_source'] == 'tf' else ''))
            return

        def qos(depth, durability):
            return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                              reliability=ReliabilityPolicy.RELIABLE, durability=durability)
        self.subs.append(self.create_subscription(
            TFMessage, '/tf_static', lambda m: self._on_tf(m, True),
            qos(1, DurabilityPolicy.TRANSIENT_LOCAL), event_callbacks=sub_ev))
        self.subs.append(self.create_subscription(
            TFMessage, '/tf', lambda m: self._on_tf(m, False),
            qos(100, DurabilityPolicy.VOLATILE), event_callbacks=sub_ev))

    def _log_tf(self):
        for level, text in self.tf.take_warnings():
            if level == 'info':
                self.get_logger().info(text)
            else:
                self.get_logger().warning(text)

    def _cloud_lost(self, event):
        self.cloud_lost_in_transport = int(event.total_count)

    def _sub_incompatible(self, event):
        self.get_logger().error(
            f'incompatible QoS on a subscription (policy {event.last_policy_kind}); '
            'sensors must be published best-effort or reliable, volatile')

    def _pub_incompatible(self, event):
        self.get_logger().error(
            f'incompatible QoS requested by a subscriber of an output (policy '
            f'{event.last_policy_kind})')

    def _has_subscribers(self) -> bool:
        return any(pub is not None and pub.get_subscription_count() > 0 for pub in (
            self.pub_markers, self.pub_hazard, self.pub_objects, self.pub_detections))

    def _after_input(self):
        """Log (throttled) when the malformed count moved; called from every input thread."""
        n = sum(self.pipeline.stats['malformed'].values())
        with self._malformed_lock:
            if n == self._last_malformed:
                return
            self._last_malformed = n
            self.get_logger().warning(
                f'malformed input skipped ({n} so far): {self.pipeline.last_error}',
                throttle_duration_sec=5.0)

    def _submit(self, frame):
        frames = ([frame] if frame is not None else []) + self.pipeline.poll()
        for fr in frames:
            if not (self.p['evaluation_mode'] or self._has_subscribers()):
                self.skipped_no_subscriber += 1
                continue
            self.worker.submit(fr)

    def _poll(self):
        self._submit(None)

    # ----------------------------------------------------------- callbacks
    def _on_cloud(self, msg):
        self.tf.before_cloud(_frame_id(msg))
        self._log_tf()
        self.cloud_decoder.submit(msg)

    def _decode_cloud(self, msg):
        """Decode + sync one cloud (decoder thread); a malformed one is counted and logged."""
        self._submit(self.pipeline.on_cloud(msg))
        self._after_input()

    def _on_image(self, i, msg):
        self.tf.before_image(i, _frame_id(msg))
        self._log_tf()
        self.decoders[i].submit(msg)

    def _decode(self, i, msg):
        try:
            frame = self.pipeline.decode_image(i, msg)
        except Exception as e:  # noqa: B902 (malformed: counted, logged, skipped)
            self.pipeline._bad('image', e)
            self._after_input()
            return
        self._submit(self.pipeline.ingest_image(i, frame))
        self._after_input()

    def _on_tf(self, msg, static):
        self.tf.on_tf(msg, static)
        self._log_tf()
        self._after_input()

    def _on_info(self, i, msg):
        self.pipeline.on_camera_info(i, msg)
        self._after_input()

    def _on_odom(self, msg):
        self.pipeline.on_odom(msg)
        self._after_input()

    # ----------------------------------------------------------- outputs
    def _publish_result(self, res):
        if res is None:
            self.get_logger().error(f'frame failed: {self.pipeline.last_error}',
                                    throttle_duration_sec=1.0)
            return
        msgs = self.outputs.build(res)
        now = self.get_clock().now().nanoseconds
        timings = dict(res.timings_ms)
        if now > 0 and now >= res.frame.stamp_ns:
            timings['pipeline_latency'] = (now - res.frame.stamp_ns) / 1e6
        self.last_timings = timings
        with self._pub_lock:
            # never publish anything older than the last clear or than what went out
            if not self.pipeline.admit(res.frame):
                return
            self.pub_markers.publish(msgs['markers'])
            self.pub_hazard.publish(msgs['hazard_map'])
            self.pub_objects.publish(msgs['objects'])
            if self.pub_detections is not None:
                self.pub_detections.publish(msgs['detections'])
            for s in DEBUG_STAGES:
                self.pub_debug[s].publish(Float64(data=float(timings.get(s, 0.0))))
            self.published += 1
        if res.degraded:
            self.get_logger().warning(f'degraded frame: {",".join(res.reasons)}',
                                      throttle_duration_sec=5.0)

    def diagnostics_extra(self) -> dict:
        """Node-level values added to /diagnostics."""
        return {'model': self.model_name, 'dropped': self.worker.dropped,
                'skipped_no_subscriber': self.skipped_no_subscriber,
                'published': self.published, 'sync_mode': self.cfg.sync_mode,
                'worker_errors': self.worker.errors,
                'image_decode_dropped': sum(d.dropped for d in self.decoders),
                'cloud_decode_dropped': self.cloud_decoder.dropped,
                'transport_profile': os.environ.get(P.PROFILE_ENV, ''),
                'cloud_publishers': self.subs[0].get_publisher_count(),
                'cloud_lost_in_transport': self.cloud_lost_in_transport,
                **self.tf.diagnostics()}

    def transport_state(self) -> dict:
        """Return what health needs to tell transport loss from a node that is too slow.

        ``lost_in_transport``: the cloud subscription's message_lost total (-1 without the
        event); ``dropped_busy``: frames replaced in the inference queue and clouds replaced
        in the cloud decoder's queue while they were busy.
        """
        return {'cloud_publishers': self.subs[0].get_publisher_count(),
                'lost_in_transport': self.cloud_lost_in_transport,
                'dropped_busy': self.worker.replaced + self.cloud_decoder.replaced}

    def _publish_diagnostics(self):
        msg = self.outputs.diagnostics(
            self.pipeline, max(self.get_clock().now().nanoseconds, 0),
            self.diagnostics_extra(), self.last_timings,
            float(self.p['diagnostics.max_processing_time_ms']),
            transport=self.transport_state())
        with self._pub_lock:
            self.pub_diag.publish(msg)

    def _check_timeout(self):
        with self._pub_lock:
            if not self.pipeline.check_timeout():
                return
            # the epoch moved on: queued and in-flight frames will not be published
            self.worker.discard_pending()
            msgs = self.outputs.clear(self.pipeline.clear_frame_id(),
                                      max(self.get_clock().now().nanoseconds, 0))
            self.pub_markers.publish(msgs['markers'])
            self.pub_hazard.publish(msgs['hazard_map'])
            self.pub_objects.publish(msgs['objects'])
            if self.pub_detections is not None:
                self.pub_detections.publish(msgs['detections'])
        self.get_logger().warning('no point cloud for '
                                  f'{self.cfg.lidar_timeout_s:.2f} s: outputs cleared')

    @property
    def threads(self) -> List[InferenceWorker]:
        """Return the node's own threads: cloud decoder, image decoders, inference worker."""
        return [self.cloud_decoder] + self.decoders + [self.worker]

    def shutdown(self, timeout: float = 10.0):
        """Stop the decoders and the worker (the running frame finishes first)."""
        for t in self.threads:      # decoders first, the worker last
            t.stop(timeout)


def make_node_class():
    """Return :class:`ScafusionNode` (kept for callers of the former class factory)."""
    return ScafusionNode


def _frame_id(msg) -> str:
    """Header frame of a message ('' when it has none: the pipeline counts it malformed)."""
    try:
        return str(msg.header.frame_id)
    except AttributeError:
        return ''


def build_argparser() -> argparse.ArgumentParser:
    """Options of ``scafusion node`` (everything after ``--ros-args`` goes to ROS)."""
    ap = argparse.ArgumentParser(prog='scafusion node', description=__doc__.split('\n')[0])
    ap.add_argument('--params-file', default=None,
                    help='parameter YAML (default: the shipped lunar rig file)')
    ap.add_argument('--checkpoint', default=None, help='override the checkpoint parameter')
    ap.add_argument('--device', default=None, help='override the device parameter (cpu/cuda)')
    ap.add_argument('--evaluation-mode', action='store_true',
                    help='always infer, even without subscribers')
    ap.add_argument('--use-sim-time', action='store_true', help='follow /clock')
    return ap


def ros_args(opts, extra: List[str]) -> List[str]:
    """Build the argument list handed to ``rclpy.init``."""
    args = ['scafusion_node', '--ros-args', '--params-file',
            opts.params_file or P.default_config_path()]
    for name, val in (('checkpoint', opts.checkpoint), ('device', opts.device)):
        if val is not None:
            args += ['-p', f'{name}:={val}']
    if opts.evaluation_mode:
        args += ['-p', 'evaluation_mode:=true']
    if opts.use_sim_time:
        args += ['-p', 'use_sim_time:=true']
    return args + list(extra)


def apply_transport_profile(opts, extra: List[str]) -> str:
    """Select the Fast DDS profile of ``transport.profile`` before rclpy starts.

    The value comes from the parameter file, or ``-p transport.profile:=...`` in the ROS
    arguments. It sets ``FASTRTPS_DEFAULT_PROFILES_FILE`` unless the environment already
    names a profile (that one wins). Return the profile file in effect ('' = defaults).
    """
    value = P.read_yaml(opts.params_file or P.default_config_path()).get(
        'transport.profile', '')
    for i, a in enumerate(extra):
        nxt = extra[i + 1] if i + 1 < len(extra) else ''
        if a in ('-p', '--param') and nxt.startswith('transport.profile:='):
            value = nxt.split(':=', 1)[1]
    path = P.transport_profile_path(value)
    current = os.environ.get(P.PROFILE_ENV, '')
    if current:
        if path and os.path.abspath(current) != path:
            print(f'scafusion node: {P.PROFILE_ENV}={current} is set; transport.profile '
                  f'{value!r} ignored', file=sys.stderr)
        return current
    if path:
        os.environ[P.PROFILE_ENV] = path
    return path


def main(argv: Optional[List[str]] = None) -> int:
    """Run the node until SIGINT / SIGTERM; return the exit code (0 on a signal).

    rclpy's signal handler is not installed: it shuts the context down under a running
    executor (``RCLError: failed to initialize wait set``). Our handler only sets a flag;
    the loop spins in 0.1 s steps, then stops the decoders and the worker (waiting at most
    1.2 s for a running frame), destroys the node and shuts rclpy down. A frame still in the
    model after that is abandoned with ``os._exit`` (finalising the interpreter under a
    running torch thread aborts). Exit 0 within 2 s of the signal (test_node_dds_robustness).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    argv = list(sys.argv[1:] if argv is None else argv)
    if '--ros-args' in argv:
        k = argv.index('--ros-args')
        own, extra = argv[:k], argv[k:]
    else:
        own, extra = argv, []
    opts = build_argparser().parse_args(own)
    try:
        apply_transport_profile(opts, extra)
    except ValueError as e:
        print(f'scafusion node: error: {e}', file=sys.stderr)
        return 1
    stop = threading.Event()
    old = {sig: signal.signal(sig, lambda *_: stop.set())
           for sig in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=ros_args(opts, extra), signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = None
    rc = 0
    try:
        node = ScafusionNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (FileNotFoundError, ValueError) as e:
        print(f'scafusion node: error: {e}', file=sys.stderr)
        rc = 1
    finally:
        if node is not None:
            node.shutdown(timeout=1.2)   # the running frame gets 1.2 s to finish
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, h in old.items():
            signal.signal(sig, h)
    if node is not None and not all(not w.alive for w in node.threads):
        # a frame is still inside the model: interpreter finalisation would abort in torch
        # ("terminate called without an active exception"); everything ROS is shut down
        print('scafusion node: a frame was still running at shutdown; exiting without '
              'waiting for it', file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc


if __name__ == '__main__':
    sys.exit(main())
