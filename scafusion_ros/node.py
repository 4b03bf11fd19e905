"""``scafusion_node``: the ROS 2 detector node (``scafusion node`` / ``scafusion_node``).

ROS wiring only, around :class:`scafusion_ros.driver.PipelineDriver`: callbacks hand the
messages to the driver's input half (``ingest``, never blocking); clouds and images are decoded
off the executor thread by one decoder thread per input (queue of one, newest wins, drops
counted), frames go to an :class:`~scafusion_ros.worker.InferenceWorker` (the same queue) that
runs the driver's output half (``run``), and every :class:`~scafusion_ros.records.Outputs`
(frames and clears) is published by the driver's ``publish`` callback. Replay drives the same
driver with ``feed``. Startup (transport profile, signals): :mod:`scafusion_ros.node_main`.

Inputs (parameters, see ``config/scafusion_node.yaml``): the cloud, per camera an image (or
``<topic>/compressed``) and camera_info, odometry; all best-effort (cloud and images depth 1,
odometry ``odom_qos_depth``). Outputs (reliable, volatile): ``~/output/markers``
(MarkerArray, depth 5), ``~/output/hazard_map`` (OccupancyGrid, the LiDAR frame),
``~/output/hazard_map_odom`` (OccupancyGrid in ``hazard.map_frame``, with ``hazard.memory``),
``~/output/objects`` (PointCloud2 detection table, docs/planner_interface.md),
``~/output/detections``
(vision_msgs/Detection3DArray, depth 1, when vision_msgs is importable), ``~/debug/<stage>_ms``
(std_msgs/Float64 for preprocess, inference, postprocess, total, pipeline_latency) and
``/diagnostics``. Output headers carry the cloud's stamp (and the cloud or output frame).
Inference is skipped while nobody subscribes to an output, unless
``evaluation_mode``.

TF (``tf.enabled``, when tf2_msgs is importable): ``/tf_static`` (reliable, transient-local,
depth 1, as tf2's static listener) and ``/tf`` (reliable, volatile, depth 100) feed a
:class:`~scafusion_ros.tf_input.TfInput`, which sets the LiDAR and camera extrinsics from
``base_frame <- <header frame>`` when present (the parameters otherwise; a missing transform is
logged once and reported in ``/diagnostics`` with both frame names) and, with
``odometry_source: tf``, replaces the odometry topic by ``tf.odom_frame -> base_frame``.
Incompatible-QoS events are logged, malformed messages counted and logged
(throttled).
"""
import os
import threading
import time
from typing import List

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64

from scafusion_core.allocator import retain_freed_memory
from scafusion_ros import params as P, ros_io
from scafusion_ros.driver import CLOUD, ODOM, PipelineDriver, Source
from scafusion_ros.hazard_consumer import consumer_status, hazard_consumers
from scafusion_ros.outputs import OutputBuilder
from scafusion_ros.pipeline_config import PipelineConfig
from scafusion_ros.runtime import load_model, resolve_device, set_threads
from scafusion_ros.tf_input import TfInput, TfInputConfig
from scafusion_ros.worker import InferenceWorker

NODE_NAME = 'scafusion_node'
INPUT_CHECK_S = 5.0  # seconds after start: warn about inputs nobody publishes


class ScafusionNode(Node):
    """The detector node; ``model`` may be injected (tests), else loaded from params.

    Callbacks hand messages to :class:`~scafusion_ros.driver.PipelineDriver` (``ingest``);
    frames go to an :class:`~scafusion_ros.worker.InferenceWorker` (``run``); the driver hands
    every publication to :meth:`_publish`. ``consumers``: frame consumers of the driver
    (:class:`~scafusion_ros.driver.FrameConsumer`); the outputs they add are published by
    the publishers they register in ``pubs`` (output name -> publisher). ``consumers=None``:
    the default, the hazard map (:mod:`scafusion_ros.hazard_consumer`; ``hazard.memory``),
    whose ``topics`` get publishers here.
    """

    def __init__(self, model=None, consumers=None, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.p = ros_io.declare_all(self)
        P.validate(self.p)
        self.p['device'] = resolve_device(self.p['device'], self._log)
        set_threads(int(self.p['threads']))
        retain_freed_memory()
        self.model = model if model is not None else load_model(
            self.p['checkpoint'], self.p['device'], self.p['preset'], self.p['runtime'],
            self.p['onnx_dir'], log=self.get_logger().info,
            linear_backend=self.p['linear_backend'])
        names = tuple(self.model.cfg.class_names)
        for c in names:
            self.p[f'score_threshold.{c}'] = ros_io.declare(
                self, P.score_param_def(c, self.p['score_threshold.default']))
        self.cfg = PipelineConfig.from_params(self.p, self.model.cfg,
                                              getattr(self.model, 'input_spec', None))
        self.consumers = list(hazard_consumers(self.p, self.cfg, clock=lambda: self.get_clock(
        ).now().nanoseconds) if consumers is None else consumers)
        # stamps are checked against the node clock; the watchdog, camera wait and rates
        # run on the monotonic wall clock (they must work when /clock stops)
        self.driver = PipelineDriver(
            self.model, self.cfg, self.p['device'],
            clock=lambda: self.get_clock().now().nanoseconds, log=self._log,
            watchdog_clock=time.monotonic_ns,
            outputs=OutputBuilder(self.cfg, detections3d=ros_io.Detection3DArray is not None),
            publish=self._publish, select=self._wanted, consumers=self.consumers)
        self.tf = TfInput(TfInputConfig.from_params(self.p), self.driver.inputs)
        self.model_name = f'{self.model.cfg.name} ({self.p["checkpoint"] or "shipped"})'
        self.published = 0
        self.last_timings = {}
        self._last_malformed = 0
        self._last_failed = 0
        self._malformed_lock = threading.Lock()
        self._setup_io()
        self.worker = InferenceWorker(self.driver.run, self._after_frame)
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

    # ----------------------------------------------------------- I/O
    def _setup_io(self):
        p = self.p
        sub_ev, pub_ev = ros_io.qos_events(self)
        # message_lost counts what the middleware lost on the way (docs/transport.md),
        # unlike clouds overwritten in the depth-1 history while the executor was busy
        self.subs, lost_event = ros_io.subscribe_sensors(
            self, p, [c.name for c in self.cfg.cameras], sub_ev, on_cloud=self._on_cloud,
            on_odom=self._on_odom, on_image=self._on_image, on_info=self._on_info,
            on_cloud_lost=self._cloud_lost)
        self.cloud_lost_in_transport = 0 if lost_event else -1
        if p['tf.enabled']:         # after the inputs check_inputs() names, in this order
            self.subs += ros_io.subscribe_tf(self, self._on_tf, sub_ev, p['odometry_source'])
        # Outputs.messages name -> publisher (frame consumers' outputs get theirs here)
        self.pubs = ros_io.create_outputs(self, pub_ev, self.consumers)
        self.pub_markers, self.pub_hazard = self.pubs['markers'], self.pubs['hazard_map']
        self.pub_objects, self.pub_detections = self.pubs['objects'], self.pubs['detections']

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

    def _log_tf(self):
        for level, text in self.tf.take_warnings():
            self._log('info' if level == 'info' else 'warning', text)

    def _cloud_lost(self, event):
        self.cloud_lost_in_transport = int(event.total_count)

    def _wanted(self, frame) -> bool:
        """Run a frame only when somebody subscribes to an output (or evaluation_mode)."""
        return bool(self.p['evaluation_mode']) or any(
            pub is not None and pub.get_subscription_count() > 0 for pub in self.pubs.values())

    def _after_input(self):
        """Log (throttled) when the malformed count moved; called from every input thread."""
        st = self.driver.stats
        n = sum(st.malformed.values())
        with self._malformed_lock:
            if n == self._last_malformed:
                return
            self._last_malformed = n
            self.get_logger().warning(
                f'malformed input skipped ({n} so far): {st.last_error}',
                throttle_duration_sec=5.0)

    def _submit(self, frames):
        for fr in frames:
            self.worker.submit(fr)

    def _poll(self):
        self._submit(self.driver.ready())

    # ----------------------------------------------------------- callbacks
    def _on_cloud(self, msg):
        self.tf.before_cloud(_frame_id(msg))
        self._log_tf()
        self.cloud_decoder.submit(msg)

    def _decode_cloud(self, msg):
        """Decode + sync one cloud (decoder thread); a malformed one is counted and logged."""
        self._submit(self.driver.ingest(CLOUD, msg))
        self._after_input()

    def _on_image(self, i, msg):
        self.tf.before_image(i, _frame_id(msg))
        self._log_tf()
        self.decoders[i].submit(msg)

    def _decode(self, i, msg):
        """Decode + sync one image (its decoder thread)."""
        self._submit(self.driver.ingest(Source('image', i), msg))
        self._after_input()

    def _on_tf(self, msg, static):
        self.tf.on_tf(msg, static)
        self._log_tf()
        self._after_input()

    def _on_info(self, i, msg):
        self._submit(self.driver.ingest(Source('camera_info', i), msg))
        self._after_input()

    def _on_odom(self, msg):
        self._submit(self.driver.ingest(ODOM, msg))
        self._after_input()

    # ----------------------------------------------------------- outputs
    def _publish(self, out):
        """Publish one :class:`~scafusion_ros.records.Outputs` (under the driver's lock)."""
        for key, msg in out.messages.items():
            pub = self.pubs.get(key)
            if pub is not None:
                pub.publish(msg)
        if out.result is None:
            return
        timings = out.timings_ms
        now = self.get_clock().now().nanoseconds
        if now > 0 and now >= out.stamp_ns:
            timings['pipeline_latency'] = (now - out.stamp_ns) / 1e6
        self.last_timings = timings
        for s in ros_io.DEBUG_STAGES:
            self.pub_debug[s].publish(Float64(data=float(timings.get(s, 0.0))))
        self.published += 1

    def _after_frame(self, out):
        """Worker thread, after ``run``: log a failed or degraded frame (throttled)."""
        failed = self.driver.stats.process_errors
        if failed != self._last_failed:
            self._last_failed = failed
            self.get_logger().error(f'frame failed: {self.driver.stats.last_error}',
                                    throttle_duration_sec=1.0)
        if out is not None and out.result.degraded:
            self.get_logger().warning(f'degraded frame: {",".join(out.result.reasons)}',
                                      throttle_duration_sec=5.0)

    def diagnostics_extra(self) -> dict:
        """Node-level values added to /diagnostics."""
        return {'model': self.model_name, 'dropped': self.worker.dropped,
                'skipped_no_subscriber': self.driver.stats.skipped,
                'published': self.published, 'sync_mode': self.cfg.sync_mode,
                'worker_errors': self.worker.errors,
                'image_decode_dropped': sum(d.dropped for d in self.decoders),
                'cloud_decode_dropped': self.cloud_decoder.dropped,
                'transport_profile': os.environ.get(P.PROFILE_ENV, ''),
                'cloud_publishers': self.subs[0].get_publisher_count(),
                'cloud_lost_in_transport': self.cloud_lost_in_transport,
                **self.tf.diagnostics(), **consumer_status(self.consumers)}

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
        msg = self.driver.diagnostics(
            max(self.get_clock().now().nanoseconds, 0), self.diagnostics_extra(),
            self.last_timings, float(self.p['diagnostics.max_processing_time_ms']),
            transport=self.transport_state())
        self.pub_diag.publish(msg)

    def _check_timeout(self):
        out = self.driver.on_timeout()   # publishes the clear when the watchdog fires
        if out is None:
            return
        # the epoch moved on: queued and in-flight frames will not be published
        self.worker.discard_pending()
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


def _frame_id(msg) -> str:
    """Header frame of a message ('' when it has none: the pipeline counts it malformed)."""
    try:
        return str(msg.header.frame_id)
    except AttributeError:
        return ''
