"""The ROS-free core of ``scafusion_node``: decoded sensor data in, detections out.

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
old) are moved into the current LiDAR frame (``inv(T_bl) inv(P(t)) P(t_k) T_bl``) and get the
time-lag channel ``t - t_k`` in seconds, the current sweep lag 0 (the 5-channel layout of
the dataset reader). ``camera2lidar`` includes the ego motion between the image and cloud
stamps, as BEVFusion's ``sensor2lidar``. Without odometry at the cloud stamp the frame still
runs, with the current sweep only and static extrinsics, flagged degraded (``no_odometry``).
"""
from collections import deque
from dataclasses import dataclass, field
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from msg_adapters.backend import check_stamp_fields, header_stamp_ns
from msg_adapters.camera_info import camera_info_to_intrinsics, CameraIntrinsics
from msg_adapters.hazards import HazardGridConfig, UNKNOWN
from msg_adapters.image import decode_camera_image
from msg_adapters.lidar import decode_cloud
from msg_adapters.markers import MarkerConfig
from msg_adapters.odometry import odometry_to_tq
from scafusion_core.data import frames
from scafusion_core.data.frames import fit_resize, PoseLookupError, PoseTrack  # noqa: F401
from scafusion_core.structures import Detections
from scafusion_ros.sync import ApproxTimeSync

NS = 1_000_000_000
TOPICS = ('cloud', 'image', 'camera_info', 'odom')
MIN_IMAGE_SIDE = 8          # px; smaller images are malformed (the resize would be empty)
MAX_PENDING = 8             # LiDAR-triggered frames waiting for a camera at once
CONFIRM_JUMP = 3            # consecutive agreeing "future" stamps that confirm a real jump
OK, WARN, ERROR = 0, 1, 2

# intensity range the shipped presets were trained on (nuScenes LIDAR_TOP, the lunar sim)
MODEL_INTENSITY_MAX = 255.0


def camera_projection(intr: CameraIntrinsics):
    """``(K (3, 3), T_rect_cam (4, 4), uses_p)`` of one camera.

    With a plain monocular CameraInfo (``P``'s last column zero) this is ``K`` and identity.
    When ``P`` carries a translation (the second camera of a rectified stereo rig, KITTI's
    ``P2``), a point ``X`` of the camera frame projects as ``P [R X; 1]`` (ROS CameraInfo):
    ``P = K' [I | t']`` gives ``K = K'`` and ``T_rect_cam = [R | t']``.
    """
    return frames.camera_projection(intr.K, intr.P, intr.R)


stamp_ns_of = header_stamp_ns   # the one checked header-stamp conversion (msg_adapters)


@dataclass
class CameraSpec:
    """One camera of the rig: name and ``T_base_camera`` (4, 4) (optical frame)."""

    name: str
    T_base_camera: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass
class PipelineConfig:
    """Everything the pipeline needs besides the model (see :mod:`scafusion_ros.params`)."""

    class_names: Sequence[str]
    cameras: List[CameraSpec] = field(default_factory=lambda: [CameraSpec('front')])
    image_size: Sequence[int] = (160, 256)
    resize_test: float = 0.4
    point_cloud_range: Sequence[float] = (-32.0, -32.0, -5.0, 32.0, 32.0, 3.0)
    sweeps: int = 0
    max_sweep_age_s: float = 1.0
    remove_close: float = 1.0
    max_camera_lidar_delay_s: float = 0.12
    score_thresholds: Dict[str, float] = field(default_factory=dict)
    default_score_threshold: float = 0.3
    T_base_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))
    base_frame: str = 'base_link'
    output_frame: str = ''
    time_jump_tolerance_s: float = 0.5
    odom_buffer_size: int = 400
    pose_extrapolation_s: float = 0.15
    lidar_timeout_s: float = 0.5
    sync_mode: str = 'lidar_triggered'
    sync_slop_s: float = 0.06
    sync_queue_size: int = 5
    sync_safe: bool = True
    marker: MarkerConfig = field(default_factory=MarkerConfig)
    hazard: HazardGridConfig = field(default_factory=HazardGridConfig)
    intensity_field: str = 'intensity'
    intensity_scale: float = 1.0
    image_resize: object = 'fit'     # 'fit', 'preset' or a float (params.resize_mode)
    n_model_cameras: int = 0         # cameras the model was trained with (0 = unknown)
    camera_wait_s: float = 0.05
    lidar_min_points: int = 1
    max_future_stamp_s: float = 5.0
    max_image_pixels: int = 4096 * 4096
    camera_timeout_s: float = 1.0

    @classmethod
    def from_params(cls, p: dict, model_cfg) -> 'PipelineConfig':
        """Build from resolved node parameters (:func:`scafusion_ros.params.load`)."""
        from scafusion_ros import params as P
        names = tuple(model_cfg.class_names)
        sweeps = int(p['sweeps'])
        cams = [CameraSpec(c, P.matrix(p[f'cameras.{c}.T_base_camera'], c))
                for c in p['cameras.names']]
        pcr = tuple(float(v) for v in model_cfg.data.point_cloud_range)
        half = max(abs(v) for v in (pcr[0], pcr[1], pcr[3], pcr[4]))
        # 0 = from the preset's point-cloud range (a params file inherits the preset's map)
        size = float(p['hazard.size']) or 2.0 * half
        sensor_range = float(p['hazard.sensor_range']) or half
        classes = [c for c in p['hazard.classes'] if c] or None
        return cls(
            class_names=names, cameras=cams, image_size=tuple(model_cfg.data.image_size),
            resize_test=float(model_cfg.data.resize_test),
            point_cloud_range=tuple(model_cfg.data.point_cloud_range),
            sweeps=int(model_cfg.data.sweeps) if sweeps < 0 else sweeps,
            max_sweep_age_s=float(p['max_sweep_age']), remove_close=float(p['remove_close']),
            max_camera_lidar_delay_s=float(p['max_camera_lidar_delay']),
            score_thresholds=P.score_thresholds(p, names),
            default_score_threshold=float(p['score_threshold.default']),
            T_base_lidar=P.matrix(p['T_base_lidar'], 'T_base_lidar'),
            base_frame=str(p['base_frame']), output_frame=str(p['output_frame']),
            time_jump_tolerance_s=float(p['time_jump_tolerance']),
            odom_buffer_size=int(p['odom_buffer_size']),
            lidar_timeout_s=float(p['lidar_timeout']), sync_mode=str(p['sync.mode']),
            sync_slop_s=float(p['sync.slop']), sync_queue_size=int(p['sync.queue_size']),
            sync_safe=bool(p['sync.safe']),
            marker=MarkerConfig(lifetime_s=float(p['marker.lifetime']),
                                mode=str(p['marker.mode'])),
            hazard=HazardGridConfig(resolution=float(p['hazard.resolution']), size_x=size,
                                    size_y=size, x_min=-size / 2, y_min=-size / 2,
                                    inflation_radius=float(p['hazard.inflation_radius']),
                                    sensor_range=sensor_range,
                                    min_score=float(p['hazard.min_score']), classes=classes),
            intensity_field=str(p.get('intensity_field', 'intensity') or ''),
            intensity_scale=float(p.get('intensity_scale', 1.0)),
            image_resize=P.resize_mode(p.get('image_resize', 'fit')),
            n_model_cameras=len(getattr(model_cfg.data, 'cameras', ()) or ()),

            camera_wait_s=float(p['camera_wait']), lidar_min_points=int(p['lidar_min_points']),
            max_future_stamp_s=float(p['max_future_stamp']),
            max_image_pixels=int(p['max_image_pixels']),
            camera_timeout_s=float(p['camera_timeout']))


@dataclass
class CameraFrame:
    """A decoded camera image (RGB uint8 (H, W, 3)), its stamp and wall arrival time."""

    stamp_ns: int
    image: np.ndarray
    arrival_ns: int = 0


@dataclass
class FrameInput:
    """Everything one inference needs (immutable snapshot taken when the frame triggered)."""

    seq: int
    stamp_ns: int
    frame_id: str
    points: np.ndarray                       # (P, 4) current sweep, lidar frame
    past: List[tuple]                        # [(lag_s, points (P, 4), T_cur_past (4, 4))]
    images: List[Optional[np.ndarray]]       # per camera RGB or None (masked)
    image_stamps: List[Optional[int]]
    intrinsics: List[Optional[CameraIntrinsics]]
    camera2lidar: List[np.ndarray]           # (4, 4) per camera
    camera_mask: np.ndarray                  # (N,)
    reasons: List[str]                       # why degraded (empty: healthy)
    arrival_ns: int = 0                      # pipeline clock at trigger
    arrival_wall: float = 0.0                # time.perf_counter() at trigger
    epoch: int = 0                           # clear epoch at trigger (see admit)
    blind: bool = False                      # too few valid points: no model call
    n_valid: int = 0                         # finite points inside point_cloud_range

    @property
    def degraded(self) -> bool:
        """Tell whether a camera was masked, odometry was missing or the LiDAR is blind."""
        return bool(self.reasons)


@dataclass
class Result:
    """Output of :meth:`DetectionPipeline.process`."""

    frame: FrameInput
    detections: Detections           # in the output frame
    detections_lidar: Detections     # in the cloud frame
    timings_ms: Dict[str, float]
    degraded: bool
    reasons: List[str]
    # every finite detection in the cloud frame, before the score thresholds: what an
    # evaluation needs (AP ranks all scores); the published outputs use ``detections``
    detections_all: Optional[Detections] = None
    blind: bool = False


@dataclass
class _Pending:
    """A LiDAR-triggered frame waiting (bounded) for a camera."""

    stamp: int
    frame_id: str
    pts: np.ndarray
    n_valid: int
    deadline: int
    arrival_wall: float
    arrival_ns: int = 0     # watchdog clock at the cloud's arrival


class _ArrivalRate:
    """Arrival rate over a sliding wall-time window: decays to 0 when a topic stops."""

    def __init__(self, window_ns: int = 3 * NS):
        self.window = int(window_ns)
        self.t = deque(maxlen=512)

    def add(self, now: int):
        self.t.append(int(now))

    def rate(self, now: int) -> float:
        while self.t and self.t[0] < now - self.window:
            self.t.popleft()
        if len(self.t) < 2 or now <= self.t[0]:
            return 0.0
        return (len(self.t) - 1) * NS / (now - self.t[0])

    def clear(self):
        self.t.clear()


def valid_points_in_range(pts: np.ndarray, pcr) -> int:
    """Count the finite points inside ``point_cloud_range`` (x, y, z)."""
    if not len(pts):
        return 0
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    with np.errstate(invalid='ignore'):
        m = ((x >= pcr[0]) & (x < pcr[3]) & (y >= pcr[1]) & (y < pcr[4]) & (z >= pcr[2])
             & (z < pcr[5]))
    return int(np.count_nonzero(m))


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
        self.rates = {t: _ArrivalRate() for t in TOPICS}
        self.cam_rates = [_ArrivalRate() for _ in range(self.n_cams)]
        self.newest: Dict[object, int] = {}
        self._future: Dict[object, List[int]] = {}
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
        self._sync_clouds: Dict[int, _Pending] = {}
        self.reset(count=False)

    # ----------------------------------------------------------------- state
    def reset(self, count: bool = True):
        """Forget every buffered sensor message (kept: intrinsics, watchdog, epoch)."""
        with self._lock:
            for t in ('cloud', 'image', 'odom'):
                self._reset_topic(t, count=False)
            self.newest.clear()
            self._future.clear()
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
            if not hasattr(self, 'images'):
                self.images = [deque(maxlen=8) for _ in range(self.n_cams)]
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
        """Per-input stamp checks: 'ok', 'old' (not newer) or 'reset'; ValueError: outlier."""
        tol = int(self.cfg.time_jump_tolerance_s * NS)
        fut = int(self.cfg.max_future_stamp_s * NS)
        now = int(self.clock())
        newest = self.newest.get(key)
        if now > 0:
            ahead = stamp > now + fut
            confirmable = False
        else:
            ref = max(self.newest.values()) if self.newest else None
            ahead = ref is not None and stamp > ref + fut
            confirmable = True
        if ahead:
            cand = self._future.setdefault(key, [])
            if cand and abs(stamp - cand[-1]) > max(tol, fut):
                cand.clear()
            cand.append(stamp)
            if not (confirmable and len(cand) >= CONFIRM_JUMP):
                self.stats['stamp_outliers'] += 1
                raise ValueError(f'stamp {stamp / NS:.3f} s is more than '
                                 f'{self.cfg.max_future_stamp_s:g} s in the future '
                                 f'(reference {(now if now > 0 else ref) / NS:.3f} s)')
            self._future.pop(key, None)
            self.newest[key] = stamp
            return 'ok'
        self._future.pop(key, None)
        if newest is not None and stamp < newest - tol:
            self.newest[key] = stamp
            return 'reset'
        if newest is not None and stamp <= newest:
            return 'old'
        self.newest[key] = stamp
        return 'ok'

    def input_rates(self, now: Optional[int] = None) -> Dict[str, float]:
        """Arrival rates in Hz over the last 3 s of ``watchdog_clock`` (0 during an outage)."""
        now = int(self.wall()) if now is None else int(now)
        return {t: r.rate(now) for t, r in self.rates.items()}

    # ----------------------------------------------------------------- handlers
    def on_odom(self, msg) -> None:
        """Odometry (``odom <- base``) into the pose buffer."""
        try:
            stamp, tr, q = odometry_to_tq(msg)
            s = msg.header.stamp
            check_stamp_fields(int(s.sec), int(s.nanosec))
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
                self._sync_clouds[stamp] = _Pending(
                    stamp, frame_id, pts, n_valid,
                    now + int(self.cfg.sync_slop_s * NS) + wait, time.perf_counter(), now)
                out = self.sync.add(0, (stamp, (frame_id, pts)))
                if out:
                    self._frame_from_set(out)
            else:
                p = _Pending(stamp, frame_id, pts, n_valid, now + wait, time.perf_counter(), now)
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
                     f'{MODEL_INTENSITY_MAX * scale:g}', 'intensity_range')
        elif p99 > 1.5 * MODEL_INTENSITY_MAX:
            self.say('warning', f'{rng} (99th percentile {p99:.4g}): the model expects '
                     f'0-{MODEL_INTENSITY_MAX:.0f}; set intensity_scale: '
                     f'{MODEL_INTENSITY_MAX * scale / hi:.3g}', 'intensity_range')
        else:
            self.say('info', rng + f' (model: 0-{MODEL_INTENSITY_MAX:.0f})', 'intensity_range')

    def image_aug(self, index: int, width: int, height: int):
        """``ImageAugConfig`` of camera ``index`` for an incoming ``width x height`` image."""
        from scafusion_core.data import augment
        key = (index, int(width), int(height))
        aug = self._aug_cache.get(key)
        if aug is not None:
            return aug
        mode = self.cfg.image_resize
        final = tuple(self.cfg.image_size)
        aug = frames.inference_image_aug(width, height, final, mode, self.cfg.resize_test)
        r = aug.test_resize
        self._aug_cache[key] = aug
        _, (nw, nh), crop, _, _ = augment.image_aug_params(width, height, aug, False)
        fh, fw = final
        cx0, cy0 = max(crop[0], 0), max(crop[1], 0)
        cx1, cy1 = min(crop[2], nw), min(crop[3], nh)
        kept = max(cx1 - cx0, 0) * max(cy1 - cy0, 0) / float(nw * nh)
        name = self.cfg.cameras[index].name if index < len(self.cfg.cameras) else index
        text = (f'camera {name}: {width}x{height} image, resize {r:.4g} '
                f'({mode if isinstance(mode, str) else "fixed"}) to {nw}x{nh}, crop '
                f'x {crop[0]}..{crop[2]} y {crop[1]}..{crop[3]} -> model input {fw}x{fh} '
                f'({100 * kept:.0f}% of the image kept)')
        pad = crop[0] < 0 or crop[1] < 0 or crop[2] > nw or crop[3] > nh
        self.say('warning' if kept < 0.5 or pad else 'info',
                 text + ('; padded' if pad else '') + (
                     '; set image_resize: fit to see the whole image'
                     if kept < 0.5 and mode != 'fit' else ''), f'resize:{key}')
        return aug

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

    def _finish_pending(self, p: _Pending):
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
        """``(level, message)`` of the operator's view (OK / WARN / ERROR).

        ERROR: no usable cloud for ``lidar_timeout`` (or never), or the LiDAR is blind. WARN:
        a camera silent for ``camera_timeout`` or masked in most recent frames, odometry
        missing, counts (malformed, stamp outliers, resets, process errors, out-of-order
        stamps, approximate-sync fallbacks) rising since the previous call (late images are
        only counted: a camera slower than ``camera_wait`` shows as masked frames), clouds
        lost in transport (``transport``: ``{'cloud_publishers': n, 'loss': fraction}`` from
        the node). Each call advances the "previous" counts.
        """
        now = int(self.wall()) if now is None else int(now)
        cfg, st = self.cfg, self.stats
        errors, warns = [], []
        transport = transport or {}
        with self._lock:
            since = self.last_cloud_wall
            if since is None:
                msg = 'no point cloud received'
                if transport.get('cloud_publishers'):
                    msg += (f' ({transport["cloud_publishers"]} publisher(s) matched: the '
                            'transport drops the clouds, see docs/transport.md)')
                errors.append(msg)
            elif now - since > cfg.lidar_timeout_s * NS:
                errors.append(f'no point cloud for {(now - since) / NS:.1f} s (lidar timeout)')
            elif self.blind:
                errors.append(f'lidar blind: {self.last_n_valid} valid points in range; no '
                              'hazards seen')
            for i, cam in enumerate(cfg.cameras):
                last = self.last_image_wall[i]
                if last is None:
                    warns.append(f'camera {cam.name}: no image received')
                elif now - last > cfg.camera_timeout_s * NS:
                    warns.append(f'camera {cam.name} silent for {(now - last) / NS:.1f} s')
                elif self.intrinsics[i] is None:
                    warns.append(f'camera {cam.name}: no camera_info')
            if self.recent_masks:
                m = np.stack(list(self.recent_masks))
                n = len(m)
                for i, cam in enumerate(cfg.cameras):
                    k = int((m[:, i] == 0).sum())
                    if k * 2 > n and self.last_image_wall[i] is not None and \
                            now - self.last_image_wall[i] <= cfg.camera_timeout_s * NS:
                        msg = (f'camera {cam.name} masked in {k}/{n} frames (stamps not '
                               'within max_camera_lidar_delay')
                        lags = [x for x in self._cam_lags if x > 0]
                        if lags and max(lags) > cfg.camera_wait_s * NS:
                            msg += (f'; images arrive up to {max(lags) / 1e6:.0f} ms after '
                                    f'their cloud, camera_wait is {cfg.camera_wait_s:g} s')
                        warns.append(msg + ')')
                if sum(self.recent_no_odom) * 2 > len(self.recent_no_odom):
                    warns.append('no odometry at the cloud stamps')
            counts = {'malformed': sum(st['malformed'].values()),
                      'stamp outliers': st['stamp_outliers'], 'resets': st['resets'],
                      'process errors': st['process_errors'],
                      'out-of-order stamps': st['out_of_order'],
                      'approximate-sync fallbacks': st['approx_fallbacks']}
            prev = getattr(self, '_prev_counts', None) or {k: 0 for k in counts}
            for k, v in counts.items():
                if v > prev.get(k, 0):
                    warns.append(f'{k} +{v - prev.get(k, 0)}')
            self._prev_counts = counts
            loss = transport.get('loss')
            if loss is not None and loss > 0.2:
                warns.append(f'~{100 * loss:.0f}% of the clouds lost in transport (stamp gaps; '
                             'see docs/transport.md)')
        if errors:
            return ERROR, '; '.join(errors + warns)
        if warns:
            return WARN, '; '.join(warns)
        return OK, 'ok'

    def camera_lag_ms(self) -> Optional[tuple]:
        """``(p50, p90)`` in ms of image arrival minus its cloud's arrival (fused or late).

        Positive: the camera arrives after its cloud; the p90 is what ``camera_wait`` needs
        to be to fuse the matching image (None before any match).
        """
        with self._lock:
            lags = list(self._cam_lags)
        if not lags:
            return None
        p50, p90 = np.percentile(lags, [50, 90]) / 1e6
        return float(p50), float(p90)

    def cloud_loss(self) -> Optional[float]:
        """Fraction of clouds missing between the last 40 received (from their stamp gaps).

        The nominal period is the 10th percentile of the gaps; None with fewer than 6 clouds.
        """
        with self._lock:
            q = list(self._cloud_stamp_hist)
        if len(q) < 6:
            return None
        d = np.diff(q)
        d = d[d > 0]
        if len(d) < 5:
            return None
        period = float(np.percentile(d, 10))
        expected = (q[-1] - q[0]) / period
        return max(0.0, 1.0 - (len(q) - 1) / expected) if expected > 0 else None

    # ----------------------------------------------------------------- batch
    def build_batch(self, fr: FrameInput) -> dict:
        """Build the model batch of docs/INTERFACES.md (B = 1) for a frame.

        Points, camera matrices and images go through :mod:`scafusion_core.data.frames`, the
        code the dataset reader runs.
        """
        import torch

        from scafusion_core.data import augment
        cfg = self.cfg
        points = frames.merge_sweeps(fr.points, fr.past, cfg.remove_close)
        points = points[augment.range_mask_points(points, cfg.point_cloud_range)]
        fh, fw = cfg.image_size
        n = self.n_cams
        img = torch.zeros(1, n, 3, fh, fw)
        mask = np.array(fr.camera_mask, np.float32)
        mats = {k: np.tile(np.eye(4), (1, n, 1, 1))
                for k in frames.CAMERA_MATRIX_KEYS + ('img_aug_matrix',)}
        for i in range(n):
            intr = fr.intrinsics[i]
            k3 = np.eye(3)
            c2l = fr.camera2lidar[i]
            if intr is not None:
                k3, t_rect_cam, uses_p = camera_projection(intr)
                if uses_p:
                    c2l = c2l @ np.linalg.inv(t_rect_cam)
                    self.say('info', f'camera {cfg.cameras[i].name}: CameraInfo P carries a '
                             f'translation {np.round(intr.P[:, 3], 4).tolist()}: projecting '
                             'with P and R (rectified stereo image; T_base_camera / the tf '
                             'frame is the pair\'s reference camera, as in ROS CameraInfo)',
                             f'use_p:{i}')
            for k, v in frames.camera_matrices(k3, c2l).items():
                mats[k][0, i] = v
            done = False
            if fr.images[i] is not None:
                try:
                    h_i, w_i = fr.images[i].shape[:2]
                    if min(h_i, w_i) < MIN_IMAGE_SIDE:
                        raise ValueError(f'{w_i}x{h_i} image, under {MIN_IMAGE_SIDE} px')
                    img[0, i], mats['img_aug_matrix'][0, i] = frames.camera_image(
                        fr.images[i], self.image_aug(i, w_i, h_i))
                    done = True
                except Exception as e:  # noqa: B902 (one bad image masks its camera only)
                    mask[i] = 0.0
                    self.last_error = f'image {cfg.cameras[i].name}: {type(e).__name__}: {e}'
            if not done and intr is not None:
                mats['img_aug_matrix'][0, i] = frames.image_aug_matrix_only(
                    intr.width, intr.height, self.image_aug(i, intr.width, intr.height))
        dev = self.device
        batch = {k: torch.as_tensor(v, dtype=torch.float32, device=dev) for k, v in mats.items()}
        batch['img'] = img.to(dev)
        batch['points'] = [torch.from_numpy(points).to(dev)]
        batch['lidar_aug_matrix'] = torch.eye(4, device=dev).unsqueeze(0)
        batch['camera_mask'] = torch.as_tensor(mask, device=dev).view(1, n)
        batch['metas'] = [{'frame_id': fr.frame_id, 'stamp_ns': fr.stamp_ns,
                           'timestamp': fr.stamp_ns // 1000}]
        return batch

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
            return Result(fr, self.to_output_frame(empty), empty, zero, True,
                          list(fr.reasons), empty, blind=True)
        try:
            batch = self.build_batch(fr)
            t1 = time.perf_counter()
            with torch.inference_mode():
                dets = self.model(batch)[0]
            if str(self.device).startswith('cuda'):
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            reasons = list(fr.reasons)
            masked = [c.name for i, c in enumerate(self.cfg.cameras)
                      if fr.camera_mask[i] and not float(batch['camera_mask'][0, i])]
            reasons += [f'bad_image:{n}' for n in masked]
            degraded = bool(reasons)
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
        return Result(fr, out, dets, timings, degraded, reasons, dets_all)

    def to_output_frame(self, dets: Detections) -> Detections:
        """Move lidar-frame detections into ``output_frame`` (the cloud frame or the base)."""
        of = self.cfg.output_frame
        if not of or of == dets.frame_id:
            return dets
        if of != self.cfg.base_frame:
            raise ValueError(f'output_frame {of!r} is neither the cloud frame nor '
                             f'{self.cfg.base_frame!r}')
        from scafusion_core.data.augment import transform_boxes
        boxes = transform_boxes(dets.boxes, self.cfg.T_base_lidar) if len(dets) else dets.boxes
        return Detections(boxes, dets.scores, dets.labels, dets.class_names, of, dets.stamp_ns,
                          dets.degraded, dict(dets.extras))


class OutputBuilder:
    """Messages of one :class:`Result` for a backend (rclpy classes or a rosbags typestore).

    ``build`` returns ``{'markers', 'hazard_map', 'objects'}`` (+ ``'detections'``, a
    ``vision_msgs/Detection3DArray``, when ``detections3d``: the backend must know vision_msgs);
    ``clear`` the messages that remove every box and empty the table (LiDAR timeout);
    ``diagnostics`` a ``DiagnosticArray``. The marker state is locked (the worker builds, the
    timer clears).
    """

    def __init__(self, cfg: PipelineConfig, backend=None, label_map=None,
                 detections3d: bool = False):
        from msg_adapters.backend import get_backend
        from msg_adapters.markers import MarkerPublisherState
        self.cfg = cfg
        self.backend = get_backend(backend)
        self.markers = MarkerPublisherState(cfg.marker, self.backend)
        self.label_map = label_map
        self.detections3d = bool(detections3d)
        self._lock = threading.Lock()

    def build(self, res: Result) -> dict:
        """Markers, hazard map and detection table, stamped with the cloud stamp.

        A blind result deletes every box and publishes an all-unknown hazard map.
        """
        from msg_adapters.hazards import detection_table_msg, hazard_grid_msg
        d = res.detections
        with self._lock:
            markers = self.markers.clear(d.frame_id, d.stamp_ns) if res.blind else \
                self.markers.build(d)
        out = {'markers': markers,
               'hazard_map': hazard_grid_msg(d, self.cfg.hazard, self.backend,
                                             fill=UNKNOWN if res.blind else None),
               'objects': detection_table_msg(d, self.backend, label_map=self.label_map)}
        if self.detections3d:
            from msg_adapters.vision import detection3d_array_msg
            out['detections'] = detection3d_array_msg(d, self.backend)
        return out

    def clear(self, frame_id: str, stamp_ns: int) -> dict:
        """Messages that delete every box, empty the table and blank the hazard map.

        The map is all unknown (-1): a silent LiDAR has seen nothing, which is not "free".
        """
        from msg_adapters.hazards import detection_table_msg, hazard_grid_msg
        empty = Detections.empty(self.cfg.class_names, frame_id, stamp_ns)
        with self._lock:
            markers = self.markers.clear(frame_id, stamp_ns)
        out = {'markers': markers,
               'hazard_map': hazard_grid_msg(empty, self.cfg.hazard, self.backend,
                                             fill=UNKNOWN),
               'objects': detection_table_msg(empty, self.backend, label_map=self.label_map)}
        if self.detections3d:
            from msg_adapters.vision import detection3d_array_msg
            out['detections'] = detection3d_array_msg(empty, self.backend)
        return out

    def diagnostics(self, pipe: DetectionPipeline, stamp_ns: int, extra: Optional[dict] = None,
                    timings: Optional[dict] = None, max_ms: float = 5000.0, name: str =
                    'scafusion_node: detector', transport: Optional[dict] = None):
        """``diagnostic_msgs/DiagnosticArray`` of the pipeline state (see ``health``)."""
        be = self.backend
        st = pipe.stats
        values = {'model': str(extra.get('model', '')) if extra else '',
                  'device': str(pipe.device)}
        for t, hz in pipe.input_rates().items():
            values[f'rate_{t}_hz'] = f'{hz:.2f}'
        for t in TOPICS:
            values[f'malformed_{t}'] = str(st['malformed'][t])
            values[f'received_{t}'] = str(st['received'][t])
        for k in ('frames', 'processed', 'degraded', 'masked_cameras', 'pose_failures',
                  'resets', 'process_errors', 'timeouts', 'stamp_outliers', 'out_of_order',
                  'blind_frames', 'late_images', 'camera_waits', 'approx_fallbacks',
                  'stale_results'):
            values[k] = str(st[k])
        for k, v in (extra or {}).items():
            if k != 'model':
                values[k] = str(v)
        for k, v in (timings or {}).items():
            values[f'{k}_ms'] = f'{v:.1f}'
        values['last_frame_degraded'] = str(bool(pipe.last_reasons)).lower()
        values['degraded_reasons'] = ','.join(pipe.last_reasons)
        lag = pipe.camera_lag_ms()
        values['camera_lag_ms_p50'] = '' if lag is None else f'{lag[0]:.1f}'
        values['camera_lag_ms_p90'] = '' if lag is None else f'{lag[1]:.1f}'
        loss = pipe.cloud_loss()
        tr = dict(transport or {})
        tr.setdefault('loss', loss)
        values['cloud_loss_estimate'] = '' if loss is None else f'{loss:.2f}'
        level, msg = pipe.health(transport=tr)
        if level < ERROR and timings and timings.get('total', 0.0) > max_ms:
            slow = f'slow: total {timings["total"]:.0f} ms > {max_ms:.0f} ms'
            level, msg = WARN, slow if level == OK else f'{msg}; {slow}'
        kvs = [be.new('diagnostic_msgs/msg/KeyValue', key=k, value=v) for k, v in values.items()]
        status = be.new('diagnostic_msgs/msg/DiagnosticStatus', name=name, message=msg,
                        hardware_id='scafusion', values=kvs)
        # the level is a single byte: set it after construction (a backend would turn
        # ``bytes`` into an array)
        status.level = bytes([level]) if be.name == 'rclpy' else level
        return be.new('diagnostic_msgs/msg/DiagnosticArray', header=be.header('', stamp_ns),
                      status=[status])


DEFAULT_WEIGHTS = 'lunar_lite.safetensors'


class CheckpointMissing(FileNotFoundError):
    """The shipped default checkpoint is absent (and none was given)."""


def default_checkpoint() -> str:
    """Path of the shipped lunar-lite model (``scafusion_core/weights``); error if absent."""
    from importlib import resources
    try:
        path = resources.files('scafusion_core').joinpath('weights', DEFAULT_WEIGHTS)
    except ModuleNotFoundError:  # pragma: no cover
        path = None
    if path is None or not path.is_file():
        raise CheckpointMissing(
            f'the default checkpoint scafusion_core/weights/{DEFAULT_WEIGHTS} is not installed; '
            'pass a deploy checkpoint (--checkpoint / the "checkpoint" parameter), e.g. one '
            'written by "scafusion export"')
    return str(path)


def resolve_device(device: str, log: Optional[Callable[[str, str], None]] = None) -> str:
    """``device``, or ``cpu`` (with a warning) when CUDA is asked for but unavailable."""
    device = str(device or 'cpu')
    if device.startswith('cuda'):
        import torch
        if not torch.cuda.is_available():
            why = ('this torch is a CPU-only build' if torch.version.cuda is None else
                   'no CUDA device is visible')
            if log is not None:
                log('warning', f'device: {device} requested but {why} (torch '
                    f'{torch.__version__}): running on cpu; set device: cpu to silence this')
            return 'cpu'
    return device


def torch_threads() -> int:
    """Return torch's intra-op thread count (onnxruntime is given the same)."""
    import torch
    return torch.get_num_threads()


def set_threads(threads: int) -> int:
    """Use ``threads`` torch CPU threads and return the count in force.

    0 leaves torch's default (one per physical core).
    """
    import torch
    if threads < 0:
        raise ValueError(f'threads must be >= 0, got {threads}')
    if threads:
        torch.set_num_threads(threads)
    return torch.get_num_threads()


RUNTIMES = ('torch', 'onnxruntime')


def load_model(checkpoint: str = '', device: str = 'cpu', preset: str = '',
               runtime: str = 'torch', onnx_dir: str = '', log=print):
    """Load a deploy checkpoint (default: the shipped one); check its preset if given.

    ``runtime='onnxruntime'`` runs the dense parts on onnxruntime (CPU) from the graphs in
    ``onnx_dir`` (exported there, or into a cache folder when empty, on first use).
    """
    from scafusion_core.deploy import load_deploy
    if runtime not in RUNTIMES:
        raise ValueError(f'runtime must be one of {RUNTIMES}, got {runtime!r}')
    path = checkpoint or default_checkpoint()
    if runtime == 'onnxruntime':
        if str(device) != 'cpu':
            raise ValueError('runtime onnxruntime runs on the CPU; use device cpu')
        from scafusion_core.onnx_deploy import load_onnx_detector
        model = load_onnx_detector(path, onnx_dir, torch_threads(), log)
    else:
        model = load_deploy(path, device)
    if preset and model.cfg.name != preset:
        raise ValueError(f'{path} holds preset {model.cfg.name!r}, parameter preset is '
                         f'{preset!r}')
    return model
