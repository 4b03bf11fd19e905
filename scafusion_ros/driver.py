"""The one driver of the pipeline: messages in, publications out (node, replay, benchmark).

:class:`PipelineDriver` composes the parts, each with its own state: the input side
(:class:`~scafusion_ros.sensors.SensorInputs`: stamp gate, sweep and pose history, camera
state, frame assembler), the safety gate (:class:`~scafusion_ros.safety.SafetyGate`), the
detector call (:class:`~scafusion_ros.detector.Detector`), the health monitor, the output
messages (:class:`~scafusion_ros.outputs.OutputBuilder`) and the frame consumers.

- ``feed(source, msg, now) -> [Outputs]``: one message; every frame it made ready is
  processed, admitted and built. It is ``run`` over ``ingest``; the node calls the two halves
  on two threads (decoder thread: ``ingest``; inference worker: ``run``).
- ``on_timeout(now) -> Outputs | None``: the LiDAR watchdog; a clear when it fires.
- ``poll(now)`` / ``flush(now)``: frames whose camera wait expired / every waiting frame.

Every :class:`~scafusion_ros.records.Outputs` (a frame's messages or a clear) goes to
``publish`` (when given) under the driver's lock, which also serialises ``admit`` and the
clears: nothing older than a clear is ever handed out. A cloud time jump (stamps more than
``time_jump_tolerance`` back) is a clear too (reason ``time_jump``), and the frames on the
new time base are published at once.

Frame consumers (:class:`FrameConsumer`, e.g. a rolling hazard map or a tracker) see every
published frame after detection (:class:`ProcessedFrame`), every watchdog clear and every
reset, in order, under the same lock; what they return is added to the publication.
"""
from dataclasses import dataclass, replace
import threading
import time
from typing import Callable, Dict, Iterable, List, NamedTuple, Optional, Protocol

import numpy as np

from scafusion_core.data import frames as core_frames
from scafusion_core.structures import Detections
from scafusion_ros.detector import Detector
from scafusion_ros.health import camera_lag_ms, cloud_loss, HealthMonitor, PipelineStatus
from scafusion_ros.outputs import OutputBuilder
from scafusion_ros.pipeline_config import PipelineConfig
from scafusion_ros.records import FrameInput, Outputs, Result, SayOnce, TimeJump
from scafusion_ros.safety import SafetyGate
from scafusion_ros.sensors import SensorInputs
from scafusion_ros.stats import PipelineStats


class Source(NamedTuple):
    """Which input a message is: ``kind`` cloud / odom / image / camera_info, its camera."""

    kind: str
    camera: int = -1


CLOUD = Source('cloud')
ODOM = Source('odom')


@dataclass
class ProcessedFrame:
    """What a frame consumer sees of a published frame.

    ``points`` (P, 4) is the current sweep in the cloud frame (``frame.past`` holds the
    past sweeps with their transforms), ``pose`` the ego pose ``odom <- base`` (4, 4) at
    ``stamp_ns`` (None without odometry), ``detections`` the thresholded boxes in the cloud
    frame. ``points_merged`` (P, 5) float32 is the merged sweeps of the model's batch before
    its range mask (:meth:`~scafusion_ros.batch.BatchBuilder.merged`; None for a blind frame
    or when not made). A consumer may replace ``detections`` (same boxes, e.g. with track ids
    in ``extras``); the published messages are built from it.
    """

    stamp_ns: int
    frame_id: str
    points: np.ndarray
    pose: Optional[np.ndarray]
    T_base_lidar: np.ndarray
    detections: Detections
    blind: bool
    frame: FrameInput
    points_merged: Optional[np.ndarray] = None


class FrameConsumer(Protocol):
    """A per-frame part after detection (hazard map, tracker).

    ``on_frame`` and ``on_timeout`` return extra messages ``{output name: message}`` (or
    None) added to the publication; the node publishes the names it has publishers for,
    replay writes those it has topics for. ``on_reset(reason)`` follows a time jump of any
    input (``reason`` from :attr:`~scafusion_ros.records.TimeJump.reason`): drop memory.
    """

    def on_frame(self, frame: ProcessedFrame) -> Optional[Dict[str, object]]:
        """Take a published frame."""

    def on_timeout(self, now_ns: int) -> Optional[Dict[str, object]]:
        """Follow a LiDAR watchdog clear at ``now_ns`` (watchdog clock): outputs are cleared."""

    def on_reset(self, reason: str) -> None:
        """Drop memory: an input's stamps jumped back (``reason`` names it)."""


class PipelineDriver:
    """Messages in, :class:`~scafusion_ros.records.Outputs` out (see the module docstring).

    Args:
        model: callable ``model(batch) -> [Detections]`` (a frozen SCAFusion or a fake).
        cfg: :class:`~scafusion_ros.pipeline_config.PipelineConfig`.
        device: torch device of the model.
        clock: ``() -> int`` ns of the stamp checks and the clear stamps (node clock / bag
            clock); default wall time.
        watchdog_clock: ``() -> int`` ns of the watchdog, the camera wait and the rates;
            default ``clock`` (the node passes ``time.monotonic_ns``).
        log: ``(level, text)``: the input notes, each said once.
        outputs: the message builder (default: rclpy messages, no Detection3DArray).
        publish: ``(Outputs) -> None``, called under the driver's lock.
        select: ``(FrameInput) -> bool``: run this frame? (the node: somebody subscribes;
            replay: keyframes only); skipped frames count in ``stats.skipped``.
        consumers: :class:`FrameConsumer` parts, called in order.

    Raises:
        ValueError: more cameras configured than the model was trained with.
    """

    def __init__(self, model, cfg: PipelineConfig, device: str = 'cpu',
                 clock: Optional[Callable[[], int]] = None,
                 watchdog_clock: Optional[Callable[[], int]] = None,
                 log: Optional[Callable[[str, str], None]] = None,
                 outputs: Optional[OutputBuilder] = None,
                 publish: Optional[Callable[[Outputs], None]] = None,
                 select: Optional[Callable[[FrameInput], bool]] = None,
                 consumers: Iterable[FrameConsumer] = ()):
        self.cfg, self.device = cfg, device
        self.clock = clock or time.time_ns
        self.wall = watchdog_clock or self.clock
        self.say = SayOnce(log)
        _check_cameras(cfg, model, self.say)
        # extrinsics as the dataset holds them (through (t, q)): see frames.canonical_pose
        cfg.T_base_lidar = core_frames.canonical_pose(cfg.T_base_lidar)
        for cam in cfg.cameras:
            cam.T_base_camera = core_frames.canonical_pose(cam.T_base_camera)
        self.stats = PipelineStats()
        self.safety = SafetyGate(cfg.lidar_timeout_s, cfg.output_frame, self.stats)
        self.inputs = SensorInputs(cfg, self.stats, self.safety, self.clock, self.wall,
                                   self.say)
        self.detector = Detector(model, cfg, device, self.stats, self.say)
        self.monitor = HealthMonitor(cfg)
        self.outputs = outputs if outputs is not None else OutputBuilder(cfg)
        self.publish = publish
        self.select = select
        self.consumers: List[FrameConsumer] = list(consumers)
        self._lock = threading.RLock()   # admit + build + publish, the clears, consumers

    # ----------------------------------------------------------------- input half
    def ingest(self, source, msg, now: Optional[int] = None) -> List[FrameInput]:
        """Hand one message to the input side; return the selected frames now ready.

        A time jump it reveals is handled first (consumers reset; a cloud jump publishes a
        clear). ``source`` is a :class:`Source` (or ``(kind, camera)``).
        """
        return [fr for fr in self._ingest(source, msg, now)[1] if self._wanted(fr)]

    def _ingest(self, source, msg, now: Optional[int]):
        """Return ``(clears, frames)``: the clears of the time jumps, the frames ready."""
        kind, cam = (source, -1) if isinstance(source, str) else tuple(source)
        inp = self.inputs
        if kind == 'cloud':
            first = inp.on_cloud(msg, now)
        elif kind == 'image':
            first = inp.on_image(cam, msg, now)
        elif kind == 'camera_info':
            first = inp.on_camera_info(cam, msg, now)
        elif kind == 'odom':
            first = inp.on_odom(msg, now)
        else:
            raise ValueError(f'unknown input {source!r}')
        clears = [self._on_jump(jump) for jump in inp.take_jumps()]
        return [c for c in clears if c is not None], (
            ([first] if first is not None else []) + inp.poll(now))

    def _wanted(self, fr: FrameInput) -> bool:
        if self.select is None or self.select(fr):
            return True
        self.stats.skipped += 1
        return False

    def ready(self, now: Optional[int] = None) -> List[FrameInput]:
        """Frames whose camera wait (or approximate-mode fallback) expired, selected."""
        return [fr for fr in self.inputs.poll(now) if self._wanted(fr)]

    # ----------------------------------------------------------------- output half
    def run(self, fr: FrameInput) -> Optional[Outputs]:
        """Detect, admit, let the consumers see it, build and publish (None: refused/failed)."""
        res = self.detector.process(fr)
        if res is None:
            return None
        with self._lock:
            if not self.safety.admit(fr):
                return None
            res, extra = self._consume(res)
            msgs = self.outputs.build(res, provided=extra.keys())
            msgs.update(extra)
            return self._emit(Outputs('frame', fr.stamp_ns, res.detections.frame_id, msgs,
                                      res))

    def _consume(self, res: Result):
        extra = {}
        if not self.consumers:
            return res, extra
        fr = res.frame
        pf = ProcessedFrame(fr.stamp_ns, fr.frame_id, fr.points, fr.pose,
                            np.array(self.cfg.T_base_lidar), res.detections_lidar,
                            res.blind, fr, res.points_merged)
        for c in self.consumers:
            extra.update(c.on_frame(pf) or {})
        if pf.detections is not res.detections_lidar:
            res = replace(res, detections_lidar=pf.detections,
                          detections=self.detector.to_output_frame(pf.detections))
        return res, extra

    def feed(self, source, msg, now: Optional[int] = None) -> List[Outputs]:
        """One message in; the publications it led to (clears first, then frames)."""
        clears, frames = self._ingest(source, msg, now)
        return clears + self._run_all(frames)

    def poll(self, now: Optional[int] = None) -> List[Outputs]:
        """Run the frames whose camera wait expired (wall-time timer, replay per message)."""
        return self._run_all(self.inputs.poll(now))

    def flush(self, now: Optional[int] = None) -> List[Outputs]:
        """Run every frame still waiting for a camera (end of a bag)."""
        return self._run_all(self.inputs.flush(now))

    def _run_all(self, frames: List[FrameInput]) -> List[Outputs]:
        outs = []
        for fr in frames:
            if self._wanted(fr):   # one at a time: ``select`` may count what ran
                out = self.run(fr)
                if out is not None:
                    outs.append(out)
        return outs

    # ----------------------------------------------------------------- clears
    def on_timeout(self, now: Optional[int] = None) -> Optional[Outputs]:
        """Run the LiDAR watchdog; when it fires, publish and return the clear."""
        now = int(self.wall()) if now is None else int(now)
        with self._lock:
            if not self.inputs.on_timeout(now):
                return None
            extra = {}
            for c in self.consumers:
                extra.update(c.on_timeout(now) or {})
            return self._clear('lidar_timeout', extra)

    def _on_jump(self, jump: TimeJump) -> Optional[Outputs]:
        with self._lock:
            for c in self.consumers:
                c.on_reset(jump.reason)
            if jump.topic == 'cloud':   # the outputs' time base: clear (the gate resynced)
                return self._clear('time_jump', {})
        return None

    def _clear(self, reason: str, extra: dict) -> Outputs:
        stamp = max(int(self.clock()), 0)
        frame_id = self.safety.clear_frame_id()
        msgs = self.outputs.clear(frame_id, stamp)
        msgs.update(extra)
        return self._emit(Outputs('clear', stamp, frame_id, msgs, reason=reason))

    def _emit(self, out: Outputs) -> Outputs:
        if self.publish is not None:
            self.publish(out)
        return out

    # ----------------------------------------------------------------- health
    def status(self, now: Optional[int] = None,
               transport: Optional[dict] = None) -> PipelineStatus:
        """Health verdict and the values of the diagnostics (advances health's counts)."""
        inputs = self.inputs.state(now)
        loss = cloud_loss(inputs.cloud_stamps)
        tr = dict(transport or {})
        tr.setdefault('loss', loss)
        level, msg = self.monitor.report(inputs, self.safety.state(), self.stats, tr)
        return PipelineStatus(level, msg, self.stats, self.inputs.input_rates(inputs.now),
                              str(self.device), inputs.last_reasons,
                              camera_lag_ms(inputs.camera_lags), loss)

    def health(self, now: Optional[int] = None, transport: Optional[dict] = None):
        """``(level, message)`` of the operator's view (:func:`scafusion_ros.health.health`)."""
        st = self.status(now, transport)
        return st.level, st.message

    def diagnostics(self, stamp_ns: int, extra: Optional[dict] = None,
                    timings: Optional[dict] = None, max_ms: float = 5000.0,
                    transport: Optional[dict] = None):
        """``diagnostic_msgs/DiagnosticArray`` of the pipeline now, stamped ``stamp_ns``."""
        return self.outputs.diagnostics(self.status(transport=transport), stamp_ns, extra,
                                        timings, max_ms)

    def camera_lag_ms(self) -> Optional[tuple]:
        """``(p50, p90)`` ms of image arrival minus its cloud's (:mod:`scafusion_ros.health`)."""
        return camera_lag_ms(self.inputs.state().camera_lags)

    def cloud_loss(self) -> Optional[float]:
        """Fraction of clouds lost in transport (:func:`scafusion_ros.health.cloud_loss`)."""
        return cloud_loss(self.inputs.state().cloud_stamps)


def _check_cameras(cfg: PipelineConfig, model, say: SayOnce) -> None:
    """Refuse more cameras than the model was trained with; warn about fewer."""
    n_cams = len(cfg.cameras)
    n_model = int(cfg.n_model_cameras or 0)
    if n_model and n_cams > n_model:
        raise ValueError(
            f'cameras.names lists {n_cams} cameras '
            f'({", ".join(c.name for c in cfg.cameras)}) but the model '
            f'{getattr(getattr(model, "cfg", None), "name", "")!s} was trained with '
            f'{n_model}; list {n_model} camera(s) in cameras.names or use a '
            f'{n_cams}-camera checkpoint')
    if n_model and n_cams < n_model:
        say('warning', f'{n_cams} camera(s) configured, the model was trained '
            f'with {n_model}: it sees only the configured ones')
