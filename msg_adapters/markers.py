"""Detections -> ``visualization_msgs/MarkerArray`` (wireframe, label, heading per box).

Layout: one namespace per class (``<ns_prefix><class>``); detection j of a class (in input
order) uses ids ``3j`` (LINE_LIST wireframe), ``3j + 1`` (TEXT_VIEW_FACING label
``"<class> <score:.2f>"``) and ``3j + 2`` (ARROW along the heading). A
:class:`MarkerPublisherState` remembers the ``(ns, id)`` pairs it published: in ``replace``
mode (default) the next array re-uses ids (ADD replaces) and DELETEs only the leftovers, so
there is no DELETEALL flicker; ``deleteall`` mode starts each array with one namespaced
DELETEALL (id -1) per class namespace. Non-finite boxes are dropped, dimensions clamped to
>= 1e-3.
"""
from dataclasses import dataclass, field
import threading
from typing import Dict, Optional, Sequence, Set, Tuple
import zlib

import numpy as np

from msg_adapters.backend import get_backend
from scafusion_core.boxes import box_corners
from scafusion_core.structures import Detections

ARROW, LINE_LIST, TEXT_VIEW_FACING = 0, 5, 9
ADD, DELETE, DELETEALL = 0, 2, 3

DEFAULT_COLOURS = {
    'car': (1.0, 0.62, 0.0), 'truck': (1.0, 0.39, 0.28),
    'construction_vehicle': (0.91, 0.59, 0.48),
    'bus': (1.0, 0.27, 0.0), 'trailer': (1.0, 0.55, 0.0), 'barrier': (0.44, 0.5, 0.56),
    'motorcycle': (1.0, 0.24, 0.39), 'bicycle': (0.86, 0.08, 0.24),
    'pedestrian': (0.0, 0.0, 0.9), 'traffic_cone': (0.18, 0.31, 0.31),
}
# The 12 edges of scafusion_core.boxes.BOX_EDGES (its corner order), the bottom and top loops
# walked counter-clockwise seen from above: the LINE_LIST point order the markers always had.
_EDGES = np.array([(0, 3), (3, 2), (2, 1), (1, 0), (4, 7), (7, 6), (6, 5), (5, 4),
                   (0, 4), (3, 7), (2, 6), (1, 5)]).reshape(-1)


@dataclass
class MarkerConfig:
    """Marker appearance and update policy."""

    ns_prefix: str = ''
    line_width: float = 0.05
    text_height: float = 0.5
    text_offset: float = 0.3
    arrow_width: float = 0.1
    alpha: float = 1.0
    lifetime_s: float = 0.3
    mode: str = 'replace'  # or 'deleteall'
    colours: Dict[str, Tuple[float, float, float]] = field(
        default_factory=lambda: dict(DEFAULT_COLOURS))


def class_colour(name: str, colours=None) -> Tuple[float, float, float]:
    """RGB in [0, 1] of a class: configured, else a stable hash colour."""
    colours = DEFAULT_COLOURS if colours is None else colours
    if name in colours:
        return tuple(float(c) for c in colours[name])
    h = zlib.crc32(name.encode())
    return (0.3 + 0.7 * ((h & 0xFF) / 255), 0.3 + 0.7 * (((h >> 8) & 0xFF) / 255),
            0.3 + 0.7 * (((h >> 16) & 0xFF) / 255))


def _clean(dets: Detections) -> Detections:
    dets = dets.finite()
    if len(dets):
        dets.boxes[:, 3:6] = np.maximum(dets.boxes[:, 3:6], 1e-3)
    return dets


class MarkerPublisherState:
    """Builds MarkerArrays and remembers published ids (create one per output topic).

    Thread-safe: :meth:`build` and :meth:`clear` run under one lock (the node builds from
    its inference worker and clears from a timer on a LiDAR timeout), so each sees and
    leaves a consistent set of published ids.
    """

    def __init__(self, cfg: Optional[MarkerConfig] = None, backend=None):
        self.cfg = cfg or MarkerConfig()
        if self.cfg.mode not in ('replace', 'deleteall'):
            raise ValueError(f'MarkerConfig.mode must be replace or deleteall, got '
                             f'{self.cfg.mode!r}')
        self.backend = get_backend(backend)
        self.published: Set[Tuple[str, int]] = set()
        self._lock = threading.Lock()

    def _marker(self, header, ns, mid, mtype, action, **kw):
        be = self.backend
        return be.new('visualization_msgs/msg/Marker', header=header, ns=ns, id=int(mid),
                      type=mtype, action=action, **kw)

    def build(self, dets: Detections, frame_id: Optional[str] = None,
              stamp_ns: Optional[int] = None, track_ids: Optional[Sequence[int]] = None):
        """Build the MarkerArray for ``dets`` (header from the detections unless overridden).

        ``track_ids (N,)``: one per detection, ints in ``[1, (2**31 - 1) // 3]``: a tracked
        box's markers are ``3 * id + (0, 1, 2)`` (box, label, heading), so one rock keeps its
        markers across frames. Without them the markers are numbered in order per class.
        """
        if track_ids is not None:
            track_ids = np.asarray(track_ids, np.int64).reshape(-1)
            if len(track_ids) != len(dets) or (len(track_ids) and (
                    track_ids.min() < 1 or track_ids.max() > (2 ** 31 - 1) // 3)):
                raise ValueError('MarkerPublisherState.build: one track id in '
                                 '[1, (2**31 - 1) // 3] per detection')
            track_ids = track_ids[np.isfinite(dets.boxes).all(axis=1) &
                                  np.isfinite(dets.scores)]
        with self._lock:
            return self._build(dets, frame_id, stamp_ns, track_ids)

    def _build(self, dets: Detections, frame_id: Optional[str], stamp_ns: Optional[int],
               track_ids=None):
        be, cfg = self.backend, self.cfg
        dets = _clean(dets)
        header = be.header(dets.frame_id if frame_id is None else frame_id,
                           dets.stamp_ns if stamp_ns is None else stamp_ns)
        life_ns = int(round(cfg.lifetime_s * 1e9))
        new = be.new
        corners = box_corners(dets.boxes) if len(dets) else np.zeros((0, 8, 3))
        markers, current = [], set()
        if cfg.mode == 'deleteall':
            for ns in sorted({ns for ns, _ in self.published} |
                             {cfg.ns_prefix + n for n in dets.names}):
                markers.append(self._marker(header, ns, -1, LINE_LIST, DELETEALL))
        counters: Dict[str, int] = {}
        # sub-messages every marker of a class shares (the array is built, then only read)
        Point = be.cls('geometry_msgs/msg/Point')
        ident = new('geometry_msgs/msg/Quaternion', x=0.0, y=0.0, z=0.0, w=1.0)
        pose0 = new('geometry_msgs/msg/Pose', position=Point(x=0.0, y=0.0, z=0.0),
                    orientation=ident)
        lifetime = new('builtin_interfaces/msg/Duration', sec=life_ns // 1_000_000_000,
                       nanosec=life_ns % 1_000_000_000)
        line_scale = new('geometry_msgs/msg/Vector3', x=cfg.line_width, y=0.0, z=0.0)
        text_scale = new('geometry_msgs/msg/Vector3', x=0.0, y=0.0, z=cfg.text_height)
        arrow_scale = new('geometry_msgs/msg/Vector3', x=cfg.arrow_width,
                          y=2 * cfg.arrow_width, z=2 * cfg.arrow_width)
        # the fields a box marker leaves at their defaults, made once
        unused = dict(texture=new('sensor_msgs/msg/CompressedImage'),
                      mesh_file=new('visualization_msgs/msg/MeshFile'))
        colours = {}
        edges = corners[:, _EDGES].astype(np.float64).tolist() if len(dets) else []
        for k in range(len(dets)):
            name = dets.class_names[dets.labels[k]]
            ns = cfg.ns_prefix + name
            j = counters.get(ns, 0) if track_ids is None else int(track_ids[k])
            counters[ns] = j + 1
            if name not in colours:
                r, g, b = class_colour(name, cfg.colours)
                colours[name] = new('std_msgs/msg/ColorRGBA', r=r, g=g, b=b,
                                    a=float(cfg.alpha))
            common = dict(color=colours[name], lifetime=lifetime, **unused)
            x, y, z, ln, w, h, yaw = (float(v) for v in dets.boxes[k, :7])
            pts = [Point(x=p[0], y=p[1], z=p[2]) for p in edges[k]]
            markers.append(self._marker(
                header, ns, 3 * j, LINE_LIST, ADD, pose=pose0, points=pts, scale=line_scale,
                **common))
            tpose = new('geometry_msgs/msg/Pose',
                        position=Point(x=x, y=y, z=z + h / 2 + cfg.text_offset),
                        orientation=ident)
            markers.append(self._marker(
                header, ns, 3 * j + 1, TEXT_VIEW_FACING, ADD, pose=tpose,
                text=f'{name} {float(dets.scores[k]):.2f}', scale=text_scale, **common))
            reach = ln / 2 + 1.0
            arrow = [Point(x=x, y=y, z=z),
                     Point(x=x + reach * float(np.cos(yaw)), y=y + reach * float(np.sin(yaw)),
                           z=z)]
            markers.append(self._marker(
                header, ns, 3 * j + 2, ARROW, ADD, pose=pose0, points=arrow, scale=arrow_scale,
                **common))
            current.update({(ns, 3 * j), (ns, 3 * j + 1), (ns, 3 * j + 2)})
        if cfg.mode == 'replace':
            for ns, mid in sorted(self.published - current):
                markers.append(self._marker(header, ns, mid, LINE_LIST, DELETE))
        self.published = current
        return be.new('visualization_msgs/msg/MarkerArray', markers=markers)

    def clear(self, frame_id: str = '', stamp_ns: int = 0):
        """Build a MarkerArray deleting every marker this state published (e.g. at shutdown)."""
        with self._lock:
            header = self.backend.header(frame_id, stamp_ns)
            markers = [self._marker(header, ns, mid, LINE_LIST, DELETE)
                       for ns, mid in sorted(self.published)]
            self.published = set()
        return self.backend.new('visualization_msgs/msg/MarkerArray', markers=markers)
