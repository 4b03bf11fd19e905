"""The pipeline's records: decoded camera frames, frame snapshots, results, outputs.

:class:`FrameInput` is the snapshot a trigger takes (what one inference needs);
:class:`Result` what :meth:`~scafusion_ros.detector.Detector.process` returns;
:class:`Outputs` what :class:`~scafusion_ros.driver.PipelineDriver` hands to the node (to
publish) and to replay (to write). Also the constants shared by the node's modules (stamps in
ns, topic names, health levels) and :class:`SayOnce`, the once-per-key logger.
"""
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np

from msg_adapters.camera_info import CameraIntrinsics
from scafusion_core.structures import Detections

NS = 1_000_000_000
TOPICS = ('cloud', 'image', 'camera_info', 'odom')
MIN_IMAGE_SIDE = 8          # px; smaller images are malformed (the resize would be empty)
MAX_PENDING = 8             # LiDAR-triggered frames waiting for a camera at once
CONFIRM_JUMP = 3            # consecutive agreeing "future" stamps that confirm a real jump
OK, WARN, ERROR = 0, 1, 2

# intensity range the shipped presets were trained on (nuScenes LIDAR_TOP, the lunar sim)
MODEL_INTENSITY_MAX = 255.0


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
    pose: Optional[np.ndarray] = None        # (4, 4) odom <- base at the stamp (None: none)

    @property
    def degraded(self) -> bool:
        """Tell whether a camera was masked, odometry was missing or the LiDAR is blind."""
        return bool(self.reasons)


@dataclass
class Result:
    """Output of :meth:`~scafusion_ros.detector.Detector.process`."""

    frame: FrameInput
    detections: Detections           # in the output frame
    detections_lidar: Detections     # in the cloud frame
    timings_ms: Dict[str, float]
    # every finite detection in the cloud frame, before the score thresholds: what an
    # evaluation needs (AP ranks all scores); the published outputs use ``detections``
    detections_all: Optional[Detections] = None
    blind: bool = False
    bad_images: List[str] = field(default_factory=list)   # cameras masked by a bad image
    # the merged sweeps (P, 5) float32 in the cloud frame before the range mask, made once for
    # the model's batch (batch.BatchBuilder.merged) and reused by the frame consumers; None
    # for a blind frame (no model call)
    points_merged: Optional[np.ndarray] = None

    @property
    def reasons(self) -> List[str]:
        """Why degraded: the frame's reasons plus ``bad_image:<camera>`` (empty: healthy)."""
        return list(self.frame.reasons) + [f'bad_image:{n}' for n in self.bad_images]

    @property
    def degraded(self) -> bool:
        """Tell whether :attr:`reasons` is not empty."""
        return bool(self.frame.reasons or self.bad_images)


@dataclass
class Outputs:
    """One publication: a processed frame's messages, or a clear.

    ``messages`` maps output names to messages: ``markers``, ``hazard_map``, ``objects``
    (+ ``detections`` when the backend has vision_msgs) and whatever frame consumers added
    (:class:`~scafusion_ros.driver.FrameConsumer`). ``kind`` is ``'frame'`` or ``'clear'``;
    a clear has no ``result`` and names its ``reason`` (``lidar_timeout``, ``time_jump``).
    """

    kind: str
    stamp_ns: int
    frame_id: str
    messages: Dict[str, object]
    result: Optional[Result] = None
    reason: str = ''

    @property
    def timings_ms(self) -> Dict[str, float]:
        """Stage timings of the frame (empty for a clear)."""
        return dict(self.result.timings_ms) if self.result is not None else {}


@dataclass
class TimeJump:
    """An input whose stamps went more than ``time_jump_tolerance`` back (a reset)."""

    topic: str          # one of TOPICS
    index: int          # camera index (-1: not a camera)
    back_ns: int        # how far back from the input's newest stamp

    @property
    def reason(self) -> str:
        """Say which input jumped and how far (for logs, diagnostics, consumers)."""
        who = self.topic if self.index < 0 else f'{self.topic} {self.index}'
        return f'time jump: {who} stamps {self.back_ns / NS:.1f} s back'


class SayOnce:
    """Log each text once (per key) through ``log(level, text)``; keep every line said."""

    def __init__(self, log: Optional[Callable[[str, str], None]] = None):
        self.log = log
        self.said = set()
        self.messages: List[tuple] = []

    def __call__(self, level: str, text: str, key: Optional[str] = None) -> None:
        """Say ``text`` at ``level`` (``'info'`` / ``'warning'``) unless ``key`` was said."""
        key = text if key is None else key
        if key in self.said:
            return
        self.said.add(key)
        self.messages.append((level, text))
        if self.log is not None:
            self.log(level, text)

    def warnings(self) -> List[str]:
        """Warnings said so far (for summaries)."""
        return [t for lv, t in self.messages if lv == 'warning']


@dataclass
class Pending:
    """A LiDAR-triggered frame waiting (bounded) for a camera."""

    stamp: int
    frame_id: str
    pts: np.ndarray
    n_valid: int
    deadline: int
    arrival_wall: float
    arrival_ns: int = 0     # watchdog clock at the cloud's arrival


class ArrivalRate:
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
