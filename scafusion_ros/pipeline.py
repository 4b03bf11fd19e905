"""The ROS-free core of ``scafusion_node``: decoded sensor data in, detections out.

:class:`DetectionPipeline` is fed by the node's callbacks (or by offline replay) through
``on_cloud``, ``on_image``, ``on_camera_info`` and ``on_odom``; each accepts rclpy or rosbags
messages, never raises (malformed input is counted in ``stats['malformed']`` and skipped) and
returns a :class:`FrameInput` when a frame is ready for inference, else None. ``process`` turns
a frame into a :class:`Result` (preprocess -> model forward -> postprocess, each timed).

Sync (``sync_mode='lidar_triggered'``, as autoware_bevfusion): every cloud triggers a frame;
each camera contributes its newest frame if ``cloud_stamp - image_stamp <
max_camera_lidar_delay`` (signed: newer images always pass), otherwise it is masked
(``camera_mask`` 0) and the frame is flagged degraded; the node never waits for a camera.
``sync_mode='approximate'`` uses the message_filters replica of :mod:`scafusion_ros.sync`
over ``[cloud, camera 0..N-1]`` instead (frames only for complete sets).

Geometry: odometry (``odom <- base``) is interpolated at every sensor stamp with a
:class:`~msg_adapters.PoseBuffer`. Past sweeps (``sweeps`` of them, at most ``max_sweep_age``
old) are moved into the current LiDAR frame (``inv(T_bl) inv(P(t)) P(t_k) T_bl``) and get the
time-lag channel ``t - t_k`` in seconds, the current sweep lag 0 (the 5-channel layout of
the dataset reader). ``camera2lidar`` includes the ego motion between the image and cloud
stamps, as BEVFusion's ``sensor2lidar``. Without odometry at the cloud stamp the frame still
runs, with the current sweep only and static extrinsics, flagged degraded (``no_odometry``).

A stamp more than ``time_jump_tolerance`` behind the newest one seen (a looping bag, a
restarted driver) resets every buffer (``stats['resets']``).
"""
from collections import deque
from dataclasses import dataclass, field
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from msg_adapters.camera_info import camera_info_to_intrinsics, CameraIntrinsics
from msg_adapters.detections import Detections
from msg_adapters.hazards import HazardGridConfig
from msg_adapters.image import compressed_to_numpy, image_to_numpy
from msg_adapters.markers import MarkerConfig
from msg_adapters.odometry import odometry_to_pose, PoseBuffer, PoseLookupError
from msg_adapters.pointcloud2 import field_names, read_points
from scafusion_ros.sync import ApproxTimeSync

NS = 1_000_000_000
TOPICS = ('cloud', 'image', 'camera_info', 'odom')
# intensity range the shipped presets were trained on (nuScenes LIDAR_TOP, the lunar sim)
MODEL_INTENSITY_MAX = 255.0


def fit_resize(width: int, height: int, final_dim) -> float:
    """Smallest resize of a ``width x height`` image that covers ``final_dim = (H, W)``.

    BEVFusion's test pipeline resizes by a fixed factor, then crops the bottom centre; this is
    the factor that keeps the most of the image for the incoming size (the crop then removes
    only the excess of one side). ``int(width * r)`` is guaranteed ``>= W`` (and likewise H).
    """
    fh, fw = final_dim
    r = max(fh / float(height), fw / float(width))
    while int(width * r) < fw or int(height * r) < fh:
        r = float(np.nextafter(r, np.inf))
    return r


def camera_projection(intr: CameraIntrinsics):
    """``(K (3, 3), T_rect_cam (4, 4), uses_p)`` of one camera.

    With a plain monocular CameraInfo (``P``'s last column zero) this is ``K`` and identity.
    When ``P`` carries a translation (the second camera of a rectified stereo rig, KITTI's
    ``P2``), a point ``X`` of the camera frame projects as ``P [R X; 1]`` (ROS CameraInfo):
    ``P = K' [I | t']`` gives ``K = K'`` and ``T_rect_cam = [R | t']``.
    """
    p = np.asarray(intr.P, np.float64).reshape(3, 4)
    kp = p[:, :3]
    if not np.any(p[:, 3]) or abs(np.linalg.det(kp)) < 1e-12:
        return intr.K, np.eye(4), False
    t = np.eye(4)
    t[:3, :3] = intr.R
    t[:3, 3] = np.linalg.solve(kp, p[:, 3])
    return kp.copy(), t, True


def stamp_ns_of(msg) -> int:
    """Header stamp in nanoseconds; ValueError when missing or negative."""
    try:
        s = msg.header.stamp
        t = int(s.sec) * NS + int(s.nanosec)
    except (AttributeError, TypeError, ValueError) as e:
        raise ValueError(f'message without a valid header stamp ({e})') from None
    if t < 0:
        raise ValueError(f'negative stamp {t}')
    return t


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
            n_model_cameras=len(getattr(model_cfg.data, 'cameras', ()) or ()))


@dataclass
class CameraFrame:
    """A decoded camera image (RGB uint8 (H, W, 3)) and its stamp."""

    stamp_ns: int
    image: np.ndarray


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

    @property
    def degraded(self) -> bool:
        """Tell whether a camera was masked or odometry was missing."""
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
    """

    def __init__(self, model, cfg: PipelineConfig, device: str = 'cpu',
                 clock: Optional[Callable[[], int]] = None,
                 log: Optional[Callable[[str, str], None]] = None):
        self.model = model
        self.cfg = cfg
        self.device = device
        self.clock = clock or time.time_ns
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
        self._lock = threading.Lock()
        self.stats = {'received': {t: 0 for t in TOPICS}, 'malformed': {t: 0 for t in TOPICS},
                      'frames': 0, 'processed': 0, 'degraded': 0, 'masked_cameras': 0,
                      'pose_failures': 0, 'resets': 0, 'process_errors': 0, 'timeouts': 0}
        self.last_error = ''
        self.last_reasons: List[str] = []
        self._stamps = {t: deque(maxlen=20) for t in TOPICS}
        self.reset(count=False)

    # ----------------------------------------------------------------- state
    def reset(self, count: bool = True):
        """Forget every buffered sensor message (time jump / loop)."""
        cfg = self.cfg
        with self._lock:
            self.poses = PoseBuffer(max_size=max(2, cfg.odom_buffer_size),
                                    max_extrapolation_ns=int(cfg.pose_extrapolation_s * NS))
            self.sweeps = deque(maxlen=max(cfg.sweeps, 0) + 1)   # (stamp, points)
            self.latest_images: List[Optional[CameraFrame]] = [None] * self.n_cams
            self.intrinsics: List[Optional[CameraIntrinsics]] = [None] * self.n_cams
            self.newest_ns: Optional[int] = None
            self.last_cloud_arrival: Optional[int] = None
            self.timed_out = False
            self.seq = 0 if not hasattr(self, 'seq') else self.seq
            self.sync = None
            if cfg.sync_mode == 'approximate':
                self.sync = ApproxTimeSync(1 + self.n_cams, cfg.sync_queue_size,
                                           cfg.sync_slop_s, strict_compat=not cfg.sync_safe,
                                           stamp_getter=lambda item: item[0])
            for q in self._stamps.values():
                q.clear()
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

    def _bad(self, topic: str, err: Exception):
        self.stats['malformed'][topic] += 1
        self.last_error = f'{topic}: {type(err).__name__}: {err}'

    def _arrive(self, topic: str, stamp: int):
        """Count an arrival and detect backwards time jumps (resets the buffers)."""
        self.stats['received'][topic] += 1
        tol = int(self.cfg.time_jump_tolerance_s * NS)
        if self.newest_ns is not None and stamp < self.newest_ns - tol:
            self.reset()
        self.newest_ns = stamp if self.newest_ns is None else max(self.newest_ns, stamp)
        self._stamps[topic].append(stamp)

    def input_rates(self) -> Dict[str, float]:
        """Recent input rates in Hz from header stamps (0 when unknown)."""
        out = {}
        for t, q in self._stamps.items():
            s = sorted(q)
            out[t] = (len(s) - 1) * NS / (s[-1] - s[0]) if len(s) > 1 and s[-1] > s[0] else 0.0
        return out

    # ----------------------------------------------------------------- handlers
    def on_odom(self, msg) -> None:
        """Odometry (``odom <- base``) into the pose buffer."""
        try:
            sample = odometry_to_pose(msg)
            if sample.stamp_ns < 0:
                raise ValueError('negative stamp')
        except Exception as e:  # noqa: B902 (anything malformed is counted, never raised)
            self._bad('odom', e)
            return None
        self._arrive('odom', sample.stamp_ns)
        self.poses.add(sample)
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
        self._arrive('odom', stamp)
        self.poses.add(stamp, pose)
        return None

    def set_extrinsics(self, T_base_lidar: Optional[np.ndarray] = None,
                       cameras: Optional[Dict[int, np.ndarray]] = None) -> bool:
        """Replace ``T_base_lidar`` and/or ``T_base_camera`` of cameras ``{index: (4, 4)}``.

        Used when TF provides the extrinsics; frames built afterwards use them. Return True
        when a value changed.
        """
        changed = False
        with self._lock:
            if T_base_lidar is not None and not np.array_equal(T_base_lidar,
                                                               self.cfg.T_base_lidar):
                self.cfg.T_base_lidar = np.array(T_base_lidar, np.float64)
                changed = True
            for i, T in (cameras or {}).items():
                cam = self.cfg.cameras[i]
                if T is not None and not np.array_equal(T, cam.T_base_camera):
                    cam.T_base_camera = np.array(T, np.float64)
                    changed = True
        return changed

    def on_camera_info(self, index: int, msg) -> None:
        """Take the CameraInfo of camera ``index`` (intrinsics cached; the newest wins)."""
        try:
            if not 0 <= index < self.n_cams:
                raise IndexError(f'camera index {index} out of range')
            intr = camera_info_to_intrinsics(msg)
            stamp = stamp_ns_of(msg)
        except Exception as e:  # noqa: B902
            self._bad('camera_info', e)
            return None
        self._arrive('camera_info', stamp)
        self.intrinsics[index] = intr
        return None

    def on_image(self, index: int, msg) -> Optional[FrameInput]:
        """Image or CompressedImage of camera ``index`` (decoded now, newest kept)."""
        try:
            if not 0 <= index < self.n_cams:
                raise IndexError(f'camera index {index} out of range')
            stamp = stamp_ns_of(msg)
            img = compressed_to_numpy(msg) if hasattr(msg, 'format') else image_to_numpy(msg)
            img = _as_rgb8(img)
        except Exception as e:  # noqa: B902
            self._bad('image', e)
            return None
        self._arrive('image', stamp)
        frame = CameraFrame(stamp, img)
        if self.sync is not None:
            out = self.sync.add(1 + index, (stamp, frame))
            return self._frame_from_set(out) if out else None
        self.latest_images[index] = frame
        return None

    def on_cloud(self, msg) -> Optional[FrameInput]:
        """PointCloud2: updates the sweep history and (lidar-triggered) makes a frame."""
        try:
            stamp = stamp_ns_of(msg)
            names = field_names(msg)
            fld = self.cfg.intensity_field
            cols = ('x', 'y', 'z', fld) if fld and fld in names else ('x', 'y', 'z')
            pts = read_points(msg, cols, remove_nans=True)
            if pts.shape[1] == 3:
                pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], 1)
            elif self.cfg.intensity_scale != 1.0:
                pts[:, 3] *= np.float32(self.cfg.intensity_scale)
            if not np.isfinite(pts).all():
                pts = pts[np.isfinite(pts).all(axis=1)]
            frame_id = str(msg.header.frame_id) or 'lidar'
        except Exception as e:  # noqa: B902
            self._bad('cloud', e)
            return None
        if fld and fld not in names:
            self.say('warning', f'the cloud has no field {fld!r} (fields: {", ".join(names)}): '
                     'intensity is 0; set intensity_field to the intensity field', 'no_field')
        elif fld and not self._intensity_checked and len(pts):
            self._check_intensity(pts[:, 3])
        self._arrive('cloud', stamp)
        self.last_cloud_arrival = int(self.clock())
        self.timed_out = False
        if self.sync is not None:
            out = self.sync.add(0, (stamp, (frame_id, pts)))
            return self._frame_from_set(out) if out else None
        return self._make_frame(stamp, frame_id, pts, self.latest_images)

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
        if mode == 'fit':
            r = fit_resize(width, height, final)
        elif mode == 'preset':
            r = float(self.cfg.resize_test)
        else:
            r = float(mode)
        aug = augment.ImageAugConfig(final_dim=final, test_resize=r)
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

    def _frame_from_set(self, items) -> FrameInput:
        stamp, (frame_id, pts) = items[0]
        return self._make_frame(stamp, frame_id, pts, [it[1] for it in items[1:]])

    def _pose(self, stamp: int) -> Optional[np.ndarray]:
        try:
            return self.poses.lookup(stamp)
        except PoseLookupError:
            return None

    def _make_frame(self, stamp, frame_id, pts, images) -> FrameInput:
        cfg = self.cfg
        reasons = []
        pose = self._pose(stamp)
        if pose is None:
            self.stats['pose_failures'] += 1
            reasons.append('no_odometry')
        t_bl = cfg.T_base_lidar
        t_lb = np.linalg.inv(t_bl)
        past = []
        max_age = int(cfg.max_sweep_age_s * NS)
        if pose is not None and cfg.sweeps > 0:
            inv_cur = t_lb @ np.linalg.inv(pose)
            for s_stamp, s_pts in reversed(self.sweeps):
                if len(past) >= cfg.sweeps:
                    break
                if not (stamp - max_age <= s_stamp < stamp):
                    continue
                p_past = self._pose(s_stamp)
                if p_past is None:
                    continue
                past.append(((stamp - s_stamp) / NS, s_pts, inv_cur @ p_past @ t_bl))
        self.sweeps.append((stamp, pts))
        imgs, img_stamps, intrs, c2l = [], [], [], []
        mask = np.zeros(self.n_cams, np.float32)
        delay = int(cfg.max_camera_lidar_delay_s * NS)
        for i, cam in enumerate(cfg.cameras):
            fr = images[i] if i < len(images) else None
            intr = self.intrinsics[i]
            ok = fr is not None and intr is not None and (stamp - fr.stamp_ns) < delay
            static = t_lb @ cam.T_base_camera
            if not ok:
                why = 'no_camera_info' if intr is None else (
                    'no_image' if fr is None else 'stale_image')
                reasons.append(f'{why}:{cam.name}')
                imgs.append(None)
                img_stamps.append(None if fr is None else fr.stamp_ns)
                intrs.append(intr)
                c2l.append(static)
                continue
            mask[i] = 1.0
            p_cam = self._pose(fr.stamp_ns) if pose is not None else None
            if p_cam is not None:
                c2l.append(t_lb @ np.linalg.inv(pose) @ p_cam @ cam.T_base_camera)
            else:
                c2l.append(static)
            imgs.append(fr.image)
            img_stamps.append(fr.stamp_ns)
            intrs.append(intr)
        self.stats['masked_cameras'] += int((mask == 0).sum())
        self.seq += 1
        self.stats['frames'] += 1
        self.last_reasons = reasons
        return FrameInput(self.seq, stamp, frame_id, pts, past, imgs, img_stamps, intrs, c2l,
                          mask, reasons, int(self.clock()), time.perf_counter())

    # ----------------------------------------------------------------- timeout
    def check_timeout(self, now_ns: Optional[int] = None) -> bool:
        """Return True once when no cloud arrived for ``lidar_timeout`` (outputs must clear)."""
        if self.last_cloud_arrival is None or self.timed_out:
            return False
        now = int(self.clock()) if now_ns is None else int(now_ns)
        if now - self.last_cloud_arrival > self.cfg.lidar_timeout_s * NS:
            self.timed_out = True
            self.stats['timeouts'] += 1
            return True
        return False

    # ----------------------------------------------------------------- batch
    def build_batch(self, fr: FrameInput) -> dict:
        """Build the model batch of docs/INTERFACES.md (B = 1) for a frame."""
        import torch

        from scafusion_core.data import augment
        cfg = self.cfg
        chunks = [np.concatenate([fr.points, np.zeros((len(fr.points), 1), np.float32)], 1)]
        rc = cfg.remove_close
        for lag, pts, t in fr.past:
            p = pts
            if rc:
                p = p[~((np.abs(p[:, 0]) < rc) & (np.abs(p[:, 1]) < rc))]
            xyz = p[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
            chunks.append(np.concatenate([xyz.astype(np.float32), p[:, 3:4],
                                          np.full((len(p), 1), lag, np.float32)], 1))
        points = np.concatenate(chunks).astype(np.float32)
        points = points[augment.range_mask_points(points, cfg.point_cloud_range)]
        fh, fw = cfg.image_size
        n = self.n_cams
        img = torch.zeros(1, n, 3, fh, fw)
        mats = {k: np.tile(np.eye(4), (1, n, 1, 1)) for k in (
            'camera_intrinsics', 'camera2lidar', 'lidar2camera', 'lidar2image',
            'img_aug_matrix')}
        for i in range(n):
            intr = fr.intrinsics[i]
            k4 = np.eye(4)
            c2l = fr.camera2lidar[i]
            if intr is not None:
                k3, t_rect_cam, uses_p = camera_projection(intr)
                k4[:3, :3] = k3
                if uses_p:
                    c2l = c2l @ np.linalg.inv(t_rect_cam)
                    self.say('info', f'camera {cfg.cameras[i].name}: CameraInfo P carries a '
                             f'translation {np.round(intr.P[:, 3], 4).tolist()}: projecting '
                             'with P and R (rectified stereo image; T_base_camera / the tf '
                             'frame is the pair\'s reference camera, as in ROS CameraInfo)',
                             f'use_p:{i}')
            l2c = np.linalg.inv(c2l)
            mats['camera_intrinsics'][0, i] = k4
            mats['camera2lidar'][0, i] = c2l
            mats['lidar2camera'][0, i] = l2c
            mats['lidar2image'][0, i] = k4 @ l2c
            if fr.images[i] is not None:
                h_i, w_i = fr.images[i].shape[:2]
                out, m = augment.augment_image(fr.images[i], self.image_aug(i, w_i, h_i),
                                               train=False)
                img[0, i] = augment.normalize_image(out)
                mats['img_aug_matrix'][0, i] = m
            elif intr is not None:
                r, _, crop, flip, rot = augment.image_aug_params(
                    intr.width, intr.height, self.image_aug(i, intr.width, intr.height), False)
                mats['img_aug_matrix'][0, i] = augment.image_aug_matrix(r, crop, flip, rot)
        dev = self.device
        batch = {k: torch.as_tensor(v, dtype=torch.float32, device=dev) for k, v in mats.items()}
        batch['img'] = img.to(dev)
        batch['points'] = [torch.from_numpy(points).to(dev)]
        batch['lidar_aug_matrix'] = torch.eye(4, device=dev).unsqueeze(0)
        batch['camera_mask'] = torch.as_tensor(fr.camera_mask, device=dev).view(1, n)
        batch['metas'] = [{'frame_id': fr.frame_id, 'stamp_ns': fr.stamp_ns,
                           'timestamp': fr.stamp_ns // 1000}]
        return batch

    # ----------------------------------------------------------------- run
    def process(self, fr: FrameInput) -> Optional[Result]:
        """Preprocess, run the model and postprocess one frame (None on a model error)."""
        import torch
        t0 = time.perf_counter()
        try:
            batch = self.build_batch(fr)
            t1 = time.perf_counter()
            with torch.inference_mode():
                dets = self.model(batch)[0]
            if str(self.device).startswith('cuda'):
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            dets = Detections(dets.boxes, dets.scores, dets.labels, dets.class_names,
                              fr.frame_id, fr.stamp_ns, fr.degraded).finite()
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
        self.stats['degraded'] += int(fr.degraded)
        timings = {'preprocess': (t1 - t0) * 1e3, 'inference': (t2 - t1) * 1e3,
                   'postprocess': (t3 - t2) * 1e3, 'total': (t3 - t0) * 1e3,
                   'pipeline_latency': (t3 - fr.arrival_wall) * 1e3}
        return Result(fr, out, dets, timings, fr.degraded, list(fr.reasons), dets_all)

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


def _as_rgb8(img: np.ndarray) -> np.ndarray:
    """Convert a decoded image to RGB uint8 (H, W, 3) (mono replicated, 16-bit scaled)."""
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f'image of shape {img.shape} is not RGB or mono')
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError('empty image')
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        f = np.nan_to_num(img.astype(np.float32))
        img = np.clip(f * (255.0 if f.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


class OutputBuilder:
    """Messages of one :class:`Result` for a backend (rclpy classes or a rosbags typestore).

    ``build`` returns ``{'markers', 'hazard_map', 'objects'}`` (+ ``'detections'``, a
    ``vision_msgs/Detection3DArray``, when ``detections3d``: the backend must know vision_msgs);
    ``clear`` the messages that remove every box (LiDAR timeout); ``diagnostics`` a
    ``DiagnosticArray``.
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

    def build(self, res: Result) -> dict:
        """Markers, hazard map and detection table, stamped with the cloud stamp."""
        from msg_adapters.hazards import detection_table_msg, hazard_grid_msg
        d = res.detections
        out = {'markers': self.markers.build(d),
               'hazard_map': hazard_grid_msg(d, self.cfg.hazard, self.backend),
               'objects': detection_table_msg(d, self.backend, label_map=self.label_map)}
        if self.detections3d:
            from msg_adapters.vision import detection3d_array_msg
            out['detections'] = detection3d_array_msg(d, self.backend)
        return out

    def clear(self, frame_id: str, stamp_ns: int) -> dict:
        """Messages that delete every published box and empty the hazard map."""
        from msg_adapters.hazards import hazard_grid_msg
        empty = Detections.empty(self.cfg.class_names, frame_id, stamp_ns)
        out = {'markers': self.markers.clear(frame_id, stamp_ns),
               'hazard_map': hazard_grid_msg(empty, self.cfg.hazard, self.backend)}
        if self.detections3d:
            from msg_adapters.vision import detection3d_array_msg
            out['detections'] = detection3d_array_msg(empty, self.backend)
        return out

    def diagnostics(self, pipe: DetectionPipeline, stamp_ns: int, extra: Optional[dict] = None,
                    timings: Optional[dict] = None, max_ms: float = 5000.0, name: str =
                    'scafusion_node: detector'):
        """``diagnostic_msgs/DiagnosticArray`` of the pipeline state."""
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
                  'resets', 'process_errors', 'timeouts'):
            values[k] = str(st[k])
        for k, v in (extra or {}).items():
            if k != 'model':
                values[k] = str(v)
        for k, v in (timings or {}).items():
            values[f'{k}_ms'] = f'{v:.1f}'
        degraded = bool(pipe.last_reasons)
        values['degraded'] = str(degraded).lower()
        values['degraded_reasons'] = ','.join(pipe.last_reasons)
        level, msg = 0, 'ok'
        if degraded:
            level, msg = 1, 'degraded: ' + ','.join(pipe.last_reasons)
        if timings and timings.get('total', 0.0) > max_ms:
            level, msg = 1, f'slow: total {timings["total"]:.0f} ms > {max_ms:.0f} ms'
        if pipe.timed_out:
            level, msg = 2, 'no point cloud (lidar timeout)'
        kvs = [be.new('diagnostic_msgs/msg/KeyValue', key=k, value=v) for k, v in values.items()]
        status = be.new('diagnostic_msgs/msg/DiagnosticStatus', level=bytes([level]) if
                        be.name == 'rclpy' else level, name=name, message=msg,
                        hardware_id='scafusion', values=kvs)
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
