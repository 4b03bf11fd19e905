"""The ROS-free core of ``scafusion_node``: decoded sensor data in, detections out.

This module holds the sensor handlers, the sync and the inference call; the other jobs have
their own modules, re-exported here: stamp checks (:mod:`scafusion_ros.stamps`), records
(:mod:`scafusion_ros.records`), parameter mapping (:mod:`scafusion_ros.pipeline_config`),
batch building (:mod:`scafusion_ros.batch`, on :mod:`scafusion_core.data.frames`), health
(:mod:`scafusion_ros.health`), outputs and diagnostics (:mod:`scafusion_ros.outputs`),
checkpoint discovery and model loading (:mod:`scafusion_ros.runtime`). Messages are decoded
by :mod:`msg_adapters` (one decoder per input, shared with bag2nus).

:class:`DetectionPipeline` is fed by the node's callbacks (or by offline replay) through
``on_cloud``, ``on_image``, ``on_camera_info`` and ``on_odom``; each accepts rclpy or rosbags
messages and never raises (malformed input is counted in ``stats['malformed']`` and skipped).
``on_cloud`` and ``on_image`` return the next ready :class:`FrameInput` (or None);
:meth:`DetectionPipeline.poll` returns every frame that became ready since (a camera wait
that expired); the node calls it from a wall-time timer. ``process`` turns a frame into a
:class:`Result` (preprocess -> model forward -> postprocess, each timed).

Sync (``sync_mode='lidar_triggered'``, as autoware_bevfusion): every cloud triggers a frame;
each camera contributes the image of its recent ones whose stamp is closest to the cloud's
if ``|cloud_stamp - image_stamp| < max_camera_lidar_delay`` (both directions), otherwise it
is masked (``camera_mask`` 0) and the frame is flagged degraded. When a camera's matching
image may still be on its way (its newest image is older than the cloud and the next one,
at the camera's measured period, would still match), the frame waits for it at most
``camera_wait`` seconds of wall time; images that arrive after their frame left and would
have matched better are counted in ``stats['late_images']``. ``sync_mode='approximate'``
uses the message_filters replica of :mod:`scafusion_ros.sync` over ``[cloud, camera
0..N-1]`` instead; a cloud that finds no complete set within ``sync_slop + camera_wait``
becomes a degraded LiDAR-only frame (``stats['approx_fallbacks']``), as in LiDAR-triggered
mode, instead of stalling.

Clocks: stamps are checked per input (the cloud, each camera's images and camera_info,
odometry). A zero stamp, ``nanosec >= 1e9`` or a stamp more than ``max_future_stamp`` ahead
of the pipeline clock (of the newest stamp seen while the clock reads 0; three consecutive
agreeing messages then confirm a real jump) is malformed (``stats['stamp_outliers']``). A
stamp more than ``time_jump_tolerance`` behind its own input's newest (a bag loop, a
restarted driver) resets only what that input owns (``stats['resets']``): the sweeps and
the pending frame (cloud), that camera's images, the pose buffer (odometry); intrinsics are
kept across resets. A cloud stamp not newer than the newest accepted one (a repeat, a small
backwards step) never makes a frame (``stats['out_of_order']``).

Safety: the LiDAR watchdog (:meth:`check_timeout`) runs on ``watchdog_clock`` (the node
passes the monotonic wall clock, so it works with sim time and after resets) from the first
message or check on; every clear bumps ``epoch`` and :meth:`admit` refuses results of an
older epoch or with a stamp not newer than the last published one, so nothing older than a
clear is ever published. A cloud with fewer than ``lidar_min_points`` finite points inside
``point_cloud_range`` (empty, all-NaN, out of range) makes a *blind* frame: no model call,
an all-unknown hazard map, no boxes, diagnostics ERROR.

Geometry: odometry (``odom <- base``) is interpolated at every sensor stamp with a
:class:`~scafusion_core.data.frames.PoseTrack` (the interpolation bag2nus writes into the
dataset's ``ego_pose`` table). Past sweeps (``sweeps`` of them, at most ``max_sweep_age``
old) are moved into the current LiDAR frame (``inv(P(t) T_bl) P(t_k) T_bl``) and get the
time-lag channel ``t - t_k`` in seconds, the current sweep lag 0 (the 5-channel layout of
the dataset reader). ``camera2lidar`` includes the ego motion between the image and cloud
stamps, as BEVFusion's ``sensor2lidar``. Without odometry at the cloud stamp the frame still
runs, with the current sweep only and static extrinsics, flagged degraded (``no_odometry``).
"""
from collections import deque
import threading
import time
from typing import Callable, Dict, List, Optional

import numpy as np

from msg_adapters.backend import check_stamp_fields, header_stamp_ns
from msg_adapters.camera_info import camera_info_to_intrinsics, CameraIntrinsics
from msg_adapters.image import decode_camera_image
from msg_adapters.lidar import decode_cloud
from msg_adapters.odometry import odometry_to_tq
from scafusion_core.data import frames
from scafusion_core.data.frames import fit_resize, PoseLookupError, PoseTrack
from scafusion_core.structures import Detections
from scafusion_ros import batch as _batch
from scafusion_ros.batch import camera_projection
from scafusion_ros import health as _health
from scafusion_ros.outputs import OutputBuilder
from scafusion_ros.pipeline_config import CameraSpec, PipelineConfig
from scafusion_ros.records import (ArrivalRate, CameraFrame, CONFIRM_JUMP, ERROR, FrameInput,
                                   MAX_PENDING, MIN_IMAGE_SIDE, MODEL_INTENSITY_MAX, NS, OK,
                                   Pending, Result, TOPICS, valid_points_in_range, WARN)
from scafusion_ros.runtime import (CheckpointMissing, DEFAULT_WEIGHTS, default_checkpoint,
                                   load_model, resolve_device, RUNTIMES, set_threads,
                                   torch_threads)
from scafusion_ros.stamps import StampChecks, StampOutlier
from scafusion_ros.sync import ApproxTimeSync

# the names this module has always offered (node, replay, tests, bench)
__all__ = [
    'ArrivalRate', 'CameraFrame', 'CameraSpec', 'CheckpointMissing', 'CONFIRM_JUMP',
    'DEFAULT_WEIGHTS', 'default_checkpoint', 'DetectionPipeline', 'ERROR', 'FrameInput',
    'camera_projection', 'check_stamp_fields', 'fit_resize', 'load_model', 'MAX_PENDING',
    'MIN_IMAGE_SIDE', 'MODEL_INTENSITY_MAX', 'NS', 'OK', 'OutputBuilder', 'Pending',
    'PipelineConfig', 'PoseLookupError', 'PoseTrack', 'resolve_device', 'Result', 'RUNTIMES',
    'set_threads', 'stamp_ns_of', 'TOPICS', 'torch_threads', 'valid_points_in_range', 'WARN',
]

stamp_ns_of = header_stamp_ns   # the one checked header-stamp conversion (msg_adapters)


class DetectionPipeline:
    """Sensor handlers + batch building + model call (see the module docstring).

    Args:
        model: callable ``model(batch) -> [Detections]`` (a frozen SCAFusion or a fake).
        cfg: :class:`PipelineConfig`.
        device: torch device of the model.
        clock: ``() -> int`` nanoseconds (node clock / bag clock); default: wall time.
        log: ``(level, text)`` with level ``'info'`` or ``'warning'``: one line about the
            input (intensity range, image resize, P projection), each said once; every line
            is also kept in ``messages``.

    Raises:
        ValueError: more cameras configured than the model was trained with.
        watchdog_clock: ``() -> int`` nanoseconds of the LiDAR watchdog, the camera wait and
            the arrival rates; default ``clock``. The node passes ``time.monotonic_ns``.
    """

    def __init__(self, model, cfg: PipelineConfig, device: str = 'cpu',
                 clock: Optional[Callable[[], int]] = None,
                 log: Optional[Callable[[str, str], None]] = None,
                 watchdog_clock: Optional[Callable[[], int]] = None):
        self.model = model
        self.cfg = cfg
        self.device = device
        self.clock = clock or time.time_ns
        self.wall = watchdog_clock or self.clock
        self.n_cams = len(cfg.cameras)
        self._log = log
        self.messages: List[tuple] = []
        self._said = set()
        self._aug_cache: Dict[tuple, object] = {}
        self._intensity_checked = False
        n_model = int(cfg.n_model_cameras or 0)
        if n_model and self.n_cams > n_model:
            raise ValueError(
                f'cameras.names lists {self.n_cams} cameras '
                f'({", ".join(c.name for c in cfg.cameras)}) but the model '
                f'{getattr(getattr(model, "cfg", None), "name", "")!s} was trained with '
                f'{n_model}; list {n_model} camera(s) in cameras.names or use a '
                f'{self.n_cams}-camera checkpoint')
        if n_model and self.n_cams < n_model:
            self.say('warning', f'{self.n_cams} camera(s) configured, the model was trained '
                     f'with {n_model}: it sees only the configured ones')
        # extrinsics as the dataset holds them (through (t, q)): see frames.canonical_pose
        cfg.T_base_lidar = frames.canonical_pose(cfg.T_base_lidar)
        for cam in cfg.cameras:
            cam.T_base_camera = frames.canonical_pose(cam.T_base_camera)
        self._lock = threading.RLock()
        self.stats = {'received': {t: 0 for t in TOPICS}, 'malformed': {t: 0 for t in TOPICS},
                      'frames': 0, 'processed': 0, 'degraded': 0, 'masked_cameras': 0,
                      'pose_failures': 0, 'resets': 0, 'process_errors': 0, 'timeouts': 0,
                      'stamp_outliers': 0, 'out_of_order': 0, 'blind_frames': 0,
                      'late_images': 0, 'camera_waits': 0, 'approx_fallbacks': 0,
                      'stale_results': 0, 'resets_by_topic': {t: 0 for t in TOPICS}}
        self.last_error = ''
        self.last_reasons: List[str] = []
        self.intrinsics: List[Optional[CameraIntrinsics]] = [None] * self.n_cams
        self.rates = {t: ArrivalRate() for t in TOPICS}
        self.cam_rates = [ArrivalRate() for _ in range(self.n_cams)]
        self.stamps = StampChecks(int(cfg.time_jump_tolerance_s * NS),
                                  int(cfg.max_future_stamp_s * NS))
        self.seq = 0
        # watchdog / safety state: never touched by reset()
        self.epoch = 0
        self.last_published_ns: Optional[int] = None
        self.watch_start: Optional[int] = None
        self.last_cloud_wall: Optional[int] = None
        self.timed_out = False
        self.blind = False
        self.last_n_valid = 0
        self.last_frame_id = ''
        self.last_image_wall: List[Optional[int]] = [None] * self.n_cams
        self.recent_masks = deque(maxlen=20)   # per frame: camera_mask
        self.recent_no_odom = deque(maxlen=20)
        self._ready: deque = deque()
        self._cam_lags = deque(maxlen=200)   # image arrival - its cloud's arrival (ns)
        self._last_emitted: Optional[tuple] = None   # (cloud stamp, [|dt| per camera])
        self.sync = None
        self._sync_clouds: Dict[int, Pending] = {}
        self._prev_counts: Optional[dict] = None       # counts at the previous health()
        self.images = [deque(maxlen=8) for _ in range(self.n_cams)]   # CameraFrame per camera
        self.reset(count=False)

    # ----------------------------------------------------------------- state
    def reset(self, count: bool = True):
        """Forget every buffered sensor message (kept: intrinsics, watchdog, epoch)."""
        with self._lock:
            for t in ('cloud', 'image', 'odom'):
                self._reset_topic(t, count=False)
            self.stamps.clear()
        if count:
            self.stats['resets'] += 1

    def say(self, level: str, text: str, key: Optional[str] = None) -> None:
        """Log ``text`` once (per ``key``, default the text) and keep it in ``messages``."""
        key = text if key is None else key
        if key in self._said:
            return
        self._said.add(key)
        self.messages.append((level, text))
        if self._log is not None:
            self._log(level, text)

    def warnings(self) -> List[str]:
        """Warnings said so far (for summaries)."""
        return [t for lv, t in self.messages if lv == 'warning']

    def _reset_topic(self, topic: str, index: Optional[int] = None, count: bool = True):
        """Reset what ``topic`` (camera ``index``) owns; intrinsics are never dropped."""
        cfg = self.cfg
        if topic == 'cloud':
            self.sweeps = deque(maxlen=max(cfg.sweeps, 0) + 1)   # (stamp, points)
            self._pending: deque = deque()   # _Pending frames, oldest first
            self._last_emitted = None
            self._sync_clouds = {}
            self._cloud_stamp_hist = deque(maxlen=40)
            if cfg.sync_mode == 'approximate':
                if self.sync is None:
                    self.sync = ApproxTimeSync(1 + self.n_cams, cfg.sync_queue_size,
                                               cfg.sync_slop_s, strict_compat=not cfg.sync_safe,
                                               stamp_getter=lambda item: item[0])
                self.sync.reset(0)
        elif topic == 'image':
            idx = range(self.n_cams) if index is None else [index]
            for i in idx:
                self.images[i].clear()
                if self.sync is not None:
                    self.sync.reset(1 + i)
        elif topic == 'odom':
            self.poses = PoseTrack(max_size=max(2, cfg.odom_buffer_size),
                                   max_extrapolation_ns=int(cfg.pose_extrapolation_s * NS))
        if count:
            self.stats['resets'] += 1
            self.stats['resets_by_topic'][topic] += 1

    @property
    def latest_images(self) -> List[Optional[CameraFrame]]:
        """Newest decoded image per camera (None before the first one)."""
        return [q[-1] if q else None for q in self.images]

    def _bad(self, topic: str, err: Exception):
        self.stats['malformed'][topic] += 1
        self.last_error = f'{topic}: {type(err).__name__}: {err}'

    def _check_stamp(self, topic: str, key, stamp: int) -> str:
        """Per-input stamp checks (:class:`scafusion_ros.stamps.StampChecks`)."""
        try:
            return self.stamps.check(key, stamp, int(self.clock()))
        except StampOutlier:
            self.stats['stamp_outliers'] += 1
            raise

    def input_rates(self, now: Optional[int] = None) -> Dict[str, float]:
        """Arrival rates in Hz over the last 3 s of ``watchdog_clock`` (0 during an outage)."""
        now = int(self.wall()) if now is None else int(now)
        return {t: r.rate(now) for t, r in self.rates.items()}

    # ----------------------------------------------------------------- handlers
    def on_odom(self, msg) -> None:
        """Odometry (``odom <- base``) into the pose buffer."""
        try:
            header_stamp_ns(msg)   # zero / negative / unnormalised stamps are malformed
            stamp, tr, q = odometry_to_tq(msg)
            with self._lock:
                verdict = self._check_stamp('odom', 'odom', stamp)
        except Exception as e:  # noqa: B902 (anything malformed is counted, never raised)
            self._bad('odom', e)
            return None
        with self._lock:
            self._count('odom')
            if verdict == 'reset':
                self._reset_topic('odom')
            self.poses.add(stamp, tr, q)
            self._expire()
        return None

    def on_pose(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Odometry as a pose ``odom <- base`` (4, 4) at ``stamp_ns`` (from TF)."""
        try:
            stamp = int(stamp_ns)
            pose = np.asarray(pose, np.float64)
            if stamp < 0 or pose.shape != (4, 4) or not np.isfinite(pose).all():
                raise ValueError(f'pose at {stamp} ns: need stamp >= 0 and a finite (4, 4)')
        except (TypeError, ValueError) as e:
            self._bad('odom', e)
            return None
        with self._lock:
            try:
                verdict = self._check_stamp('odom', 'odom', stamp)
            except ValueError as e:
                self._bad('odom', e)
                return None
            self._count('odom')
            if verdict == 'reset':
                self._reset_topic('odom')
            self.poses.add(stamp, pose)
            self._expire()
        return None

    def set_extrinsics(self, T_base_lidar: Optional[np.ndarray] = None,
                       cameras: Optional[Dict[int, np.ndarray]] = None) -> bool:
        """Replace ``T_base_lidar`` and/or ``T_base_camera`` of cameras ``{index: (4, 4)}``.

        Used when TF provides the extrinsics; frames built afterwards use them. Return True
        when a value changed.
        """
        changed = False
        with self._lock:
            if T_base_lidar is not None:
                T = frames.canonical_pose(T_base_lidar)
                if not np.array_equal(T, self.cfg.T_base_lidar):
                    self.cfg.T_base_lidar = T
                    changed = True
            for i, T in (cameras or {}).items():
                cam = self.cfg.cameras[i]
                T = None if T is None else frames.canonical_pose(T)
                if T is not None and not np.array_equal(T, cam.T_base_camera):
                    cam.T_base_camera = T
                    changed = True
        return changed

    def on_camera_info(self, index: int, msg) -> None:
        """Take the CameraInfo of camera ``index`` (intrinsics cached; the newest wins)."""
        try:
            if not 0 <= index < self.n_cams:
                raise IndexError(f'camera index {index} out of range')
            intr = camera_info_to_intrinsics(msg)
            stamp = stamp_ns_of(msg)
            with self._lock:
                self._check_stamp('camera_info', ('camera_info', index), stamp)
        except Exception as e:  # noqa: B902
            self._bad('camera_info', e)
            return None
        with self._lock:
            self._count('camera_info')
            self.intrinsics[index] = intr
            self._expire()
        return None

    def decode_image(self, index: int, msg) -> CameraFrame:
        """Check and decode an Image / CompressedImage (ValueError when malformed).

        Thread-safe and lock-free: the node runs it off the executor thread. A compressed
        image's header size is checked against ``max_image_pixels`` and the camera's
        ``camera_info`` (at most twice its width and height) before decoding.
        """
        if not 0 <= index < self.n_cams:
            raise IndexError(f'camera index {index} out of range')
        intr = self.intrinsics[index] if hasattr(msg, 'format') else None
        limit = (2 * intr.width, 2 * intr.height) if intr is not None else None
        stamp, img = decode_camera_image(msg, self.cfg.max_image_pixels, limit, MIN_IMAGE_SIDE)
        return CameraFrame(stamp, img)

    def on_image(self, index: int, msg) -> Optional[FrameInput]:
        """Image or CompressedImage of camera ``index`` (decoded now; see ``ingest_image``)."""
        try:
            frame = self.decode_image(index, msg)
        except Exception as e:  # noqa: B902
            self._bad('image', e)
            return self._pop_ready()
        return self.ingest_image(index, frame)

    def ingest_image(self, index: int, frame: CameraFrame) -> Optional[FrameInput]:
        """Take a decoded camera frame (from :meth:`decode_image`)."""
        with self._lock:
            try:
                verdict = self._check_stamp('image', ('image', index), frame.stamp_ns)
            except ValueError as e:
                self._bad('image', e)
                return self._pop_ready()
            self._count('image')
            now = int(self.wall())
            frame.arrival_ns = now
            self.cam_rates[index].add(now)
            self.last_image_wall[index] = now
            if verdict == 'reset':
                self._reset_topic('image', index)
            elif verdict == 'old':
                self.stats['out_of_order'] += 1
                return self._pop_ready()
            self.images[index].append(frame)
            self._note_late(index, frame.stamp_ns)
            if self.sync is not None:
                out = self.sync.add(1 + index, (frame.stamp_ns, frame))
                if out:
                    self._frame_from_set(out)
            else:
                self._release()
            self._expire()
            return self._pop_ready()

    def on_cloud(self, msg) -> Optional[FrameInput]:
        """PointCloud2: updates the sweep history and (lidar-triggered) makes a frame."""
        try:
            stamp, frame_id, pts, names = decode_cloud(msg, self.cfg.intensity_field,
                                                       self.cfg.intensity_scale)
            with self._lock:
                verdict = self._check_stamp('cloud', 'cloud', stamp)
        except Exception as e:  # noqa: B902
            self._bad('cloud', e)
            with self._lock:
                return self._pop_ready()
        fld = self.cfg.intensity_field
        if fld and fld not in names:
            self.say('warning', f'the cloud has no field {fld!r} (fields: {", ".join(names)}): '
                     'intensity is 0; set intensity_field to the intensity field', 'no_field')
        elif fld and not self._intensity_checked and len(pts):
            self._check_intensity(pts[:, 3])
        with self._lock:
            self._count('cloud')
            if verdict == 'reset':
                self._reset_topic('cloud')
            elif verdict == 'old':
                self.stats['out_of_order'] += 1
                return self._pop_ready()
            now = int(self.wall())
            self._cloud_stamp_hist.append(stamp)
            self.last_cloud_wall = now
            self.timed_out = False
            self.last_frame_id = frame_id
            n_valid = valid_points_in_range(pts, self.cfg.point_cloud_range)
            self.last_n_valid = n_valid
            self.blind = n_valid < max(int(self.cfg.lidar_min_points), 1)
            wait = int(max(self.cfg.camera_wait_s, 0.0) * NS)
            if self.blind:
                self._release(force=True)
                self._emit(self._make_frame(stamp, frame_id, pts, [None] * self.n_cams,
                                            blind=True, n_valid=n_valid, cloud_arrival=now))
            elif self.sync is not None:
                self._sync_clouds[stamp] = Pending(
                    stamp, frame_id, pts, n_valid,
                    now + int(self.cfg.sync_slop_s * NS) + wait, time.perf_counter(), now)
                out = self.sync.add(0, (stamp, (frame_id, pts)))
                if out:
                    self._frame_from_set(out)
            else:
                p = Pending(stamp, frame_id, pts, n_valid, now + wait, time.perf_counter(), now)
                if wait > 0 and self._waiting_cams(stamp):
                    self.stats['camera_waits'] += 1
                self._pending.append(p)
                self._release()
            self._expire()
            return self._pop_ready()

    def _check_intensity(self, inten: np.ndarray) -> None:
        """Say once whether the (scaled) intensity range fits the model's 0-255."""
        self._intensity_checked = True
        fld, scale = self.cfg.intensity_field, self.cfg.intensity_scale
        lo, hi = float(inten.min()), float(inten.max())
        p99 = float(np.percentile(inten, 99))
        rng = f'intensity ({fld!r} x {scale:g}) spans {lo:.3g}..{hi:.3g}'
        if 0.0 < hi <= 1.0:
            self.say('warning', f'{rng}: this looks like a 0-1 reflectance but the model '
                     f'expects 0-{MODEL_INTENSITY_MAX:.0f}; set intensity_scale: '
                     f'{float(MODEL_INTENSITY_MAX * scale)!r}', 'intensity_range')
        elif p99 > 1.5 * MODEL_INTENSITY_MAX:
            self.say('warning', f'{rng} (99th percentile {p99:.4g}): the model expects '
                     f'0-{MODEL_INTENSITY_MAX:.0f}; set intensity_scale: '
                     f'{float(f"{MODEL_INTENSITY_MAX * scale / hi:.3g}")!r}', 'intensity_range')
        else:
            self.say('info', rng + f' (model: 0-{MODEL_INTENSITY_MAX:.0f})', 'intensity_range')

    def image_aug(self, index: int, width: int, height: int):
        """``ImageAugConfig`` of camera ``index`` for a ``width x height`` image (logged once)."""
        return _batch.image_aug(self, index, width, height)

    def poll(self, now: Optional[int] = None) -> List[FrameInput]:
        """Release every frame whose camera wait (or approximate-mode fallback) expired."""
        with self._lock:
            self._expire(now)
            out = list(self._ready)
            self._ready.clear()
            return out

    def flush(self) -> List[FrameInput]:
        """Release every waiting frame now (end of a bag)."""
        with self._lock:
            self._release(force=True)
            for st in sorted(self._sync_clouds):
                self._fallback(st)
            out = list(self._ready)
            self._ready.clear()
            return out

    # ----------------------------------------------------------------- sync internals
    def _count(self, topic: str):
        self.stats['received'][topic] += 1
        now = int(self.wall())
        self.rates[topic].add(now)
        if self.watch_start is None:
            self.watch_start = now

    def _pop_ready(self) -> Optional[FrameInput]:
        return self._ready.popleft() if self._ready else None

    def _emit(self, fr: FrameInput):
        self._ready.append(fr)

    def _cam_period(self, i: int) -> Optional[int]:
        q = self.images[i]
        if len(q) < 2:
            return None
        d = np.diff([f.stamp_ns for f in q])
        d = d[d > 0]
        return int(np.median(d)) if len(d) else None

    def _waiting_cams(self, stamp: int) -> List[int]:
        """Cameras whose matching image for ``stamp`` may still arrive."""
        delay = int(self.cfg.max_camera_lidar_delay_s * NS)
        now = int(self.wall())
        out = []
        for i in range(self.n_cams):
            if self.intrinsics[i] is None or not self.images[i]:
                continue   # no camera_info / never seen: nothing to wait for
            last = self.last_image_wall[i]
            if last is None or now - last > int(self.cfg.camera_timeout_s * NS):
                continue   # silent camera
            newest = self.images[i][-1].stamp_ns
            if newest >= stamp:
                continue
            period = self._cam_period(i)
            if period is not None and newest + period - stamp >= delay:
                continue   # the next image would not match either
            out.append(i)
        return out

    def _best_images(self, stamp: int) -> List[Optional[CameraFrame]]:
        out = []
        for q in self.images:
            out.append(min(q, key=lambda f: abs(f.stamp_ns - stamp)) if q else None)
        return out

    def _release(self, now: Optional[int] = None, force: bool = False):
        """Emit waiting frames, oldest first, once complete or expired (FIFO: stamps rise).

        At most ``MAX_PENDING`` frames wait (a camera slower than the LiDAR period keeps
        several in flight); beyond that the oldest goes out as it is.
        """
        now = int(self.wall()) if now is None else int(now)
        while self._pending:
            head = self._pending[0]
            if not (force or len(self._pending) > MAX_PENDING or now >= head.deadline
                    or not self._waiting_cams(head.stamp)):
                break
            self._finish_pending(self._pending.popleft())

    def _finish_pending(self, p: Pending):
        fr = self._make_frame(p.stamp, p.frame_id, p.pts, self._best_images(p.stamp),
                              n_valid=p.n_valid, cloud_arrival=p.arrival_ns)
        fr.arrival_wall = p.arrival_wall
        self._emit(fr)

    def _note_late(self, i: int, stamp: int):
        """Count an image that would have matched an already emitted frame better."""
        if self._last_emitted is None:
            return
        c, dts, arrival = self._last_emitted
        delay = int(self.cfg.max_camera_lidar_delay_s * NS)
        d = abs(stamp - c)
        if d < delay and (dts[i] is None or d < dts[i]):
            self.stats['late_images'] += 1
            dts[i] = d
            if arrival is not None:
                self._cam_lags.append(int(self.wall()) - arrival)

    def _expire(self, now: Optional[int] = None):
        now = int(self.wall()) if now is None else int(now)
        self._release(now)
        for st in sorted(self._sync_clouds):
            if now >= self._sync_clouds[st].deadline:
                self._fallback(st)

    def _fallback(self, st: int):
        """Approximate mode: a cloud without a complete set becomes a LiDAR-only frame."""
        p = self._sync_clouds.pop(st)
        self.sync.remove(0, st)
        if self._last_emitted is not None and st <= self._last_emitted[0]:
            return
        self.stats['approx_fallbacks'] += 1
        fr = self._make_frame(st, p.frame_id, p.pts, self._best_images(st), n_valid=p.n_valid,
                              extra_reason='approx_fallback', cloud_arrival=p.arrival_ns)
        fr.arrival_wall = p.arrival_wall
        self._emit(fr)

    def _frame_from_set(self, items):
        stamp, (frame_id, pts) = items[0]
        p = self._sync_clouds.pop(stamp, None)
        for st in [s for s in self._sync_clouds if s < stamp]:
            self._fallback(st)   # older unmatched clouds go first, LiDAR-only
        if self._last_emitted is not None and stamp <= self._last_emitted[0]:
            self.stats['out_of_order'] += 1
            return
        fr = self._make_frame(stamp, frame_id, pts, [it[1] for it in items[1:]],
                              n_valid=p.n_valid if p else 0,
                              cloud_arrival=p.arrival_ns if p else None)
        if p is not None:
            fr.arrival_wall = p.arrival_wall
        self._emit(fr)

    def _pose(self, stamp: int) -> Optional[np.ndarray]:
        try:
            return self.poses.lookup(stamp)
        except PoseLookupError:
            return None

    def _make_frame(self, stamp, frame_id, pts, images, blind: bool = False, n_valid: int = 0,
                    extra_reason: str = '', cloud_arrival: Optional[int] = None) -> FrameInput:
        cfg = self.cfg
        reasons = ['lidar_blind'] if blind else []
        if extra_reason:
            reasons.append(extra_reason)
        pose = self._pose(stamp)
        if pose is None:
            self.stats['pose_failures'] += 1
            reasons.append('no_odometry')
        t_bl = cfg.T_base_lidar
        eye = np.eye(4)
        past = []
        max_age = int(cfg.max_sweep_age_s * NS)
        if pose is not None and cfg.sweeps > 0 and not blind:
            for s_stamp, s_pts in reversed(self.sweeps):
                if len(past) >= cfg.sweeps:
                    break
                if not (stamp - max_age <= s_stamp < stamp):
                    continue
                p_past = self._pose(s_stamp)
                if p_past is None:
                    continue
                past.append((frames.lag_seconds(stamp, s_stamp), s_pts,
                             frames.sensor_to_sensor(pose, t_bl, p_past, t_bl)))
        if not blind:
            self.sweeps.append((stamp, pts))
        imgs, img_stamps, intrs, c2l, dts = [], [], [], [], []
        mask = np.zeros(self.n_cams, np.float32)
        delay = int(cfg.max_camera_lidar_delay_s * NS)
        for i, cam in enumerate(cfg.cameras):
            fr = images[i] if i < len(images) else None
            intr = self.intrinsics[i]
            dt = None if fr is None else abs(stamp - fr.stamp_ns)
            dts.append(dt)
            ok = fr is not None and intr is not None and dt < delay and not blind
            static = frames.sensor_to_sensor(eye, t_bl, eye, cam.T_base_camera)
            if not ok:
                if not blind:
                    why = 'no_camera_info' if intr is None else (
                        'no_image' if fr is None else (
                            'stale_image' if fr.stamp_ns < stamp else 'future_image'))
                    reasons.append(f'{why}:{cam.name}')
                imgs.append(None)
                img_stamps.append(None if fr is None else fr.stamp_ns)
                intrs.append(intr)
                c2l.append(static)
                continue
            mask[i] = 1.0
            if cloud_arrival is not None and fr.arrival_ns:
                self._cam_lags.append(fr.arrival_ns - cloud_arrival)
            p_cam = self._pose(fr.stamp_ns) if pose is not None else None
            if p_cam is not None:
                c2l.append(frames.sensor_to_sensor(pose, t_bl, p_cam, cam.T_base_camera))
            else:
                c2l.append(static)
            imgs.append(fr.image)
            img_stamps.append(fr.stamp_ns)
            intrs.append(intr)
        self._last_emitted = (stamp, dts, cloud_arrival)
        if not blind:
            self.stats['masked_cameras'] += int((mask == 0).sum())
            self.recent_masks.append(mask.copy())
            self.recent_no_odom.append(pose is None)
        else:
            self.stats['blind_frames'] += 1
        self.seq += 1
        self.stats['frames'] += 1
        self.last_reasons = reasons
        return FrameInput(self.seq, stamp, frame_id, pts, past, imgs, img_stamps, intrs, c2l,
                          mask, reasons, int(self.clock()), time.perf_counter(), self.epoch,
                          blind, n_valid)

    # ----------------------------------------------------------------- safety
    def check_timeout(self, now_ns: Optional[int] = None) -> bool:
        """Return True once when no usable cloud arrived for ``lidar_timeout`` (clear now).

        Counts on ``watchdog_clock`` from the last usable cloud (resets do not touch it).
        Before the first cloud there is nothing to clear (False; :meth:`health` reports
        ERROR "no point cloud received"). A True return bumps ``epoch`` (see :meth:`admit`).
        """
        now = int(self.wall()) if now_ns is None else int(now_ns)
        with self._lock:
            if self.watch_start is None:
                self.watch_start = now
            if self.timed_out or self.last_cloud_wall is None:
                return False
            since = self.last_cloud_wall
            if now - since > self.cfg.lidar_timeout_s * NS:
                self.timed_out = True
                self.stats['timeouts'] += 1
                self.epoch += 1
                self._pending.clear()
                self._ready.clear()
                return True
        return False

    def admit(self, fr: FrameInput) -> bool:
        """Tell whether a result of ``fr`` may be published now (and record it).

        False when a clear happened after the frame triggered (its epoch is old) or a frame
        with the same or a newer stamp was published already (``stats['stale_results']``).
        Call it under the lock that also serialises the clears.
        """
        with self._lock:
            if fr.epoch != self.epoch or (self.last_published_ns is not None and
                                          fr.stamp_ns <= self.last_published_ns):
                self.stats['stale_results'] += 1
                return False
            self.last_published_ns = fr.stamp_ns
            return True

    def clear_frame_id(self) -> str:
        """Frame of the clear messages: ``output_frame``, else the last cloud's frame."""
        return self.cfg.output_frame or self.last_frame_id or 'lidar'

    # ----------------------------------------------------------------- health
    def health(self, now: Optional[int] = None, transport: Optional[dict] = None):
        """``(level, message)`` of the operator's view (:func:`scafusion_ros.health.health`)."""
        return _health.health(self, now, transport)

    def camera_lag_ms(self) -> Optional[tuple]:
        """``(p50, p90)`` ms of image arrival minus its cloud's (:mod:`scafusion_ros.health`)."""
        return _health.camera_lag_ms(self)

    def cloud_loss(self) -> Optional[float]:
        """Fraction of clouds lost in transport (:func:`scafusion_ros.health.cloud_loss`)."""
        return _health.cloud_loss(self)

    # ----------------------------------------------------------------- batch
    def build_batch(self, fr: FrameInput) -> dict:
        """Build the model batch of docs/INTERFACES.md (B = 1) (:mod:`scafusion_ros.batch`)."""
        return _batch.build_batch(self, fr)

    # ----------------------------------------------------------------- run
    def process(self, fr: FrameInput) -> Optional[Result]:
        """Preprocess, run the model and postprocess one frame (None on a model error).

        A blind frame skips the model: its result has no detections and ``blind`` set.
        """
        import torch
        t0 = time.perf_counter()
        if fr.blind:
            empty = Detections.empty(self.cfg.class_names, fr.frame_id, fr.stamp_ns)
            empty = Detections(empty.boxes, empty.scores, empty.labels, empty.class_names,
                               fr.frame_id, fr.stamp_ns, True)
            self.stats['processed'] += 1
            self.stats['degraded'] += 1
            zero = {k: 0.0 for k in ('preprocess', 'inference', 'postprocess', 'total')}
            zero['pipeline_latency'] = (time.perf_counter() - fr.arrival_wall) * 1e3
            return Result(fr, self.to_output_frame(empty), empty, zero, empty, blind=True)
        try:
            batch = self.build_batch(fr)
            t1 = time.perf_counter()
            with torch.inference_mode():
                dets = self.model(batch)[0]
            if str(self.device).startswith('cuda'):
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            masked = [c.name for i, c in enumerate(self.cfg.cameras)
                      if fr.camera_mask[i] and not float(batch['camera_mask'][0, i])]
            degraded = bool(fr.reasons or masked)
            dets = Detections(dets.boxes, dets.scores, dets.labels, dets.class_names,
                              fr.frame_id, fr.stamp_ns, degraded).finite()
            thr = {c: self.cfg.score_thresholds.get(c, self.cfg.default_score_threshold)
                   for c in dets.class_names}
            dets_all = dets
            dets = dets.above(thr)
            out = self.to_output_frame(dets)
            t3 = time.perf_counter()
        except Exception as e:  # noqa: B902 (a failing frame is logged and skipped)
            self.stats['process_errors'] += 1
            self.last_error = f'process: {type(e).__name__}: {e}'
            return None
        self.stats['processed'] += 1
        self.stats['degraded'] += int(degraded)
        timings = {'preprocess': (t1 - t0) * 1e3, 'inference': (t2 - t1) * 1e3,
                   'postprocess': (t3 - t2) * 1e3, 'total': (t3 - t0) * 1e3,
                   'pipeline_latency': (t3 - fr.arrival_wall) * 1e3}
        return Result(fr, out, dets, timings, dets_all, bad_images=masked)

    def to_output_frame(self, dets: Detections) -> Detections:
        """Move lidar-frame detections into ``output_frame`` (the cloud frame or the base)."""
        of = self.cfg.output_frame
        if not of or of == dets.frame_id:
            return dets
        if of != self.cfg.base_frame:
            raise ValueError(f'output_frame {of!r} is neither the cloud frame nor '
                             f'{self.cfg.base_frame!r}')
        from scafusion_core.data.transforms import transform_boxes
        boxes = transform_boxes(dets.boxes, self.cfg.T_base_lidar) if len(dets) else dets.boxes
        return Detections(boxes, dets.scores, dets.labels, dets.class_names, of, dets.stamp_ns,
                          dets.degraded, dict(dets.extras))
