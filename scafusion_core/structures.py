"""Output structures of the core model: :class:`Detections` (as mmdet3d's Det3DDataSample).

Plain numpy (no torch, no ROS): the model returns it, :mod:`msg_adapters` converts it to
messages, the evaluation reads it.
"""
from dataclasses import dataclass, field
from typing import Sequence, Tuple

import numpy as np

BOX_FIELDS = ('x', 'y', 'z', 'length', 'width', 'height', 'yaw', 'vx', 'vy')


@dataclass
class Detections:
    """3D detections of one frame.

    Attributes:
        boxes: (N, 9) float32 ``[x, y, z_center, length, width, height, yaw, vx, vy]`` in
            ``frame_id``. z is the gravity (geometric) centre; yaw is counter-clockwise from +x
            (REP-103); length lies along the heading.
        scores: (N,) float32 in [0, 1].
        labels: (N,) int64 indices into ``class_names``.
        class_names: names of the label indices.
        frame_id: frame the boxes are expressed in.
        stamp_ns: stamp of the sensor data (nanoseconds).
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    class_names: Tuple[str, ...]
    frame_id: str = 'lidar'
    stamp_ns: int = 0
    degraded: bool = False
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        self.boxes = np.asarray(self.boxes, dtype=np.float32).reshape(-1, 9)
        self.scores = np.asarray(self.scores, dtype=np.float32).reshape(-1)
        self.labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        self.class_names = tuple(self.class_names)
        n = len(self.boxes)
        if len(self.scores) != n or len(self.labels) != n:
            raise ValueError(
                f'Detections: boxes ({n}), scores ({len(self.scores)}) and labels '
                f'({len(self.labels)}) must have the same length')
        if n and (self.labels.min() < 0 or self.labels.max() >= len(self.class_names)):
            raise ValueError(
                f'Detections: labels must lie in [0, {len(self.class_names)}), got '
                f'[{self.labels.min()}, {self.labels.max()}]')

    def __len__(self) -> int:
        return len(self.boxes)

    @property
    def names(self) -> Tuple[str, ...]:
        """Class name of each detection, (N,)."""
        return tuple(self.class_names[i] for i in self.labels)

    def select(self, mask) -> 'Detections':
        """Return the detections where ``mask`` (bool (N,) or index array) holds."""
        mask = np.asarray(mask)
        return Detections(self.boxes[mask], self.scores[mask], self.labels[mask],
                          self.class_names, self.frame_id, self.stamp_ns, self.degraded,
                          dict(self.extras))

    def finite(self) -> 'Detections':
        """Drop detections with any non-finite box value or score."""
        ok = np.isfinite(self.boxes).all(axis=1) & np.isfinite(self.scores)
        return self.select(ok)

    def above(self, thresholds) -> 'Detections':
        """Keep detections whose score >= threshold (a float or per-class sequence/dict)."""
        if isinstance(thresholds, dict):
            thr = np.array([float(thresholds.get(c, 0.0)) for c in self.class_names],
                           dtype=np.float32)
        elif isinstance(thresholds, Sequence) or isinstance(thresholds, np.ndarray):
            thr = np.asarray(thresholds, dtype=np.float32)
        else:
            thr = np.full(len(self.class_names), float(thresholds), dtype=np.float32)
        if len(self):
            return self.select(self.scores >= thr[self.labels])
        return self

    @staticmethod
    def empty(class_names, frame_id='lidar', stamp_ns=0) -> 'Detections':
        """No detections."""
        return Detections(np.zeros((0, 9), np.float32), np.zeros(0, np.float32),
                          np.zeros(0, np.int64), tuple(class_names), frame_id, stamp_ns)
