"""Hazard tracks in the odom frame: association, stable ids, confidence (numpy only).

A static-world tracker (Autoware runs a separate ``multi_object_tracker`` after its stateless
detectors; this is the minimal one a rock field needs): rocks do not move, so a track keeps a
smoothed odom-frame position; the classes in ``moving_classes`` (the platform) follow their
latest detection within a wider gate. Each track has a number (``uint32``, never re-used in a
process: the detection table's ``track_id`` and the marker id) and a string id (the same
number in decimal: ``vision_msgs/Detection3D.id``).

Association: greedy by distance within ``gate``, one detection per track. Duplicates: a
detection left over after the association within ``duplicate_gate`` of a track its class
matched in the same frame takes that track (the decoder keeps neighbouring peaks: one rock
comes as several boxes); the others scored ``start_score`` or more start tracks, the most
confident first, and their own duplicates join them (a weaker one that joins nothing stays
untracked: a weak detection may confirm a rock, not start one). One rock is one track,
duplicates do not fill the cap, and a neighbouring rock farther than ``duplicate_gate`` keeps
a track of its own. The cap (``max_tracks``) keeps, with ``cap_order='nearest'`` (the
default), the tracks nearest the rover, lethal or not; with ``'distance'`` the lethal ones and
then the others, nearest the rover first; with ``'confidence'`` the most confident.

Confidence: a new track starts at its detection's score; each further detection raises it
(``c <- 1 - (1 - c) (1 - score)``); each frame in which a sensor looked at the track (the caller
says which: ``visible``) without a matching detection multiplies it by ``miss_decay``. A track
is deleted after ``clear_misses`` such frames in a row, when its confidence falls below
``drop_confidence``, when observations that contradict it (e.g. LiDAR ground returns through
its footprint) have brought its confidence below ``drop_confidence`` (``contradicted``: each
such frame without a detection multiplies it by ``contradiction_decay``; 0: the first one
deletes it), or by :meth:`HazardTracker.drop`. A one-frame false positive
therefore fades; a track out of every sensor's view keeps its confidence.

Spread: each track keeps the mean squared distance of its detections (associated and
duplicates) from its centre, smoothed like its position. With ``footprint_spread`` > 0 the
map grows a lethal track's footprint by that RMS distance, at most ``footprint_spread``
(:attr:`TrackSet.spread`): when a rock's detections join a neighbour's track (boulder
fields, rocks 0.7-1 m apart), the footprint covers where they fell, not only their mean.

Satellites (``satellite_gate`` > 0, 0.5 m by default; 0 = off): a detection that joins a
static track (associated or a duplicate) more than ``satellite_gate`` from its centre is
remembered beside it, with its own box, and the map draws it as a lethal footprint of that
track (:attr:`TrackSet.satellites`): the rock whose detections joined a neighbour's track
keeps a footprint where they fell, without growing every footprint as ``footprint_spread``
does. A later detection of the track within ``satellite_gate`` of a satellite refreshes it
(position smoothed like a track's); a track keeps at most ``satellite_max`` (the least
recently refreshed goes). A satellite lives while its track does; it goes after
``clear_misses`` frames in which its track was seen (detected, or ``visible``) with no
detection near it, so one out of every sensor's view (the blind zone) stays.

Every deletion is recorded in :attr:`HazardTracker.removals` (bounded, newest last): ``(number,
reason)`` with reason ``contradicted``, ``misses``, ``confidence``, ``cap``, ``reset`` or the
reason given to :meth:`HazardTracker.drop` (``window``), for diagnostics and the planner's
benchmark.
"""
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence, Tuple

import numpy as np

MAX_TRACK_NUMBER = (2 ** 31 - 1) // 3   # marker ids 3 * n + (0, 1, 2) are int32
REMOVALS_KEPT = 4096
# which tracks the cap keeps: the most confident; the lethal ones and then the others, each
# nearest the rover first; or the nearest the rover, lethal or not (``update(..., rover_xy=)``)
CAP_ORDERS = ('confidence', 'distance', 'nearest')


@dataclass
class TrackerConfig:
    """Association and confidence rules (see the module docstring); distances in metres."""

    gate: float = 1.0
    duplicate_gate: float = 0.7
    moving_gate: float = 3.0
    moving_classes: Tuple[str, ...] = ('platform',)
    lethal_confidence: float = 0.3
    drop_confidence: float = 0.1
    miss_decay: float = 0.97
    contradiction_decay: float = 0.5
    clear_misses: int = 15
    max_tracks: int = 256
    cap_order: str = 'nearest'
    start_score: float = 0.0
    min_gain: float = 0.2
    footprint_spread: float = 0.0
    satellite_gate: float = 0.5
    satellite_max: int = 3

    def __post_init__(self):
        if self.gate <= 0 or self.duplicate_gate <= 0 or self.moving_gate <= 0 or \
                self.max_tracks < 1 or \
                self.clear_misses < 1 or not 0.0 < self.miss_decay <= 1.0 or \
                not 0.0 <= self.contradiction_decay < 1.0 or self.footprint_spread < 0 or \
                self.satellite_gate < 0 or self.satellite_max < 1:
            raise ValueError('TrackerConfig: gates > 0, max_tracks >= 1, clear_misses >= 1, '
                             'miss_decay in (0, 1], contradiction_decay in [0, 1), '
                             'footprint_spread >= 0, satellite_gate >= 0, satellite_max >= 1')
        if self.cap_order not in CAP_ORDERS:
            raise ValueError(f'TrackerConfig: cap_order must be one of {CAP_ORDERS}, got '
                             f'{self.cap_order!r}')
        self.moving_classes = tuple(self.moving_classes)


@dataclass(frozen=True)
class TrackSet:
    """The tracks after an update, in the tracker's (odom) frame.

    ``ids``: ``(T,)`` string ids; ``numbers``: ``(T,)`` uint32; ``boxes``: ``(T, 7)``
    ``x, y, z, l, w, h, yaw``; ``names``: ``(T,)`` class names; ``confidence``: ``(T,)``;
    ``lethal``: ``(T,)`` bool (confidence >= ``lethal_confidence``); ``hits``: ``(T,)``
    detections so far; ``spread``: ``(T,)`` metres the map grows each lethal footprint by
    (the RMS distance of the track's detections from its centre, at most
    ``footprint_spread``; zeros when that is 0); ``satellites``: ``(S, 8)`` the footprints
    drawn beside the tracks (module docstring), each ``track index, x, y, z, l, w, h, yaw``
    (none when ``satellite_gate`` is 0).
    """

    ids: Tuple[str, ...]
    numbers: np.ndarray
    boxes: np.ndarray
    names: Tuple[str, ...]
    confidence: np.ndarray
    lethal: np.ndarray
    hits: np.ndarray
    spread: np.ndarray
    satellites: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class TrackAssignment:
    """The track of each detection of an update.

    ``ids (M,)`` ('' if none), ``numbers (M,)`` uint32 (0 if none), ``confidence (M,)`` of
    its track.
    """

    ids: Tuple[str, ...]
    numbers: np.ndarray
    confidence: np.ndarray


class HazardTracker:
    """Tracks of detections in a world-fixed frame (one instance per map)."""

    def __init__(self, cfg: TrackerConfig = None):
        self.cfg = cfg or TrackerConfig()
        self._next = 1
        self.removals: deque = deque(maxlen=REMOVALS_KEPT)
        self._numbers = np.zeros(0, np.uint32)
        self._moving_codes = np.zeros(0, np.int64)   # of the current update (_codes)
        self.reset()

    def reset(self) -> None:
        """Forget every track (numbers keep increasing: an id never names two rocks)."""
        self._log_removed(np.ones(len(self._numbers), bool), 'reset')
        self._boxes = np.zeros((0, 7))
        self._names: list = []
        self._numbers = np.zeros(0, np.uint32)
        self._conf = np.zeros(0)
        self._hits = np.zeros(0, np.int64)
        self._misses = np.zeros(0, np.int64)
        self._spread2 = np.zeros(0)
        self._sat_num = np.zeros(0, np.uint32)       # the satellite's track number
        self._sat_box = np.zeros((0, 7))
        self._sat_hits = np.zeros(0, np.int64)
        self._sat_misses = np.zeros(0, np.int64)
        self._sat_age = np.zeros(0, np.int64)         # updates since it was refreshed

    def __len__(self) -> int:
        return len(self._numbers)

    def tracks(self) -> TrackSet:
        """Return a copy of the current tracks."""
        spread = np.minimum(np.sqrt(self._spread2), self.cfg.footprint_spread)
        sats = np.zeros((0, 8))
        if len(self._sat_num):
            order = np.argsort(self._numbers, kind='stable')
            at = order[np.searchsorted(self._numbers[order], self._sat_num)]
            sats = np.c_[at.astype(np.float64), self._sat_box]
        return TrackSet(tuple(str(n) for n in self._numbers), self._numbers.copy(),
                        self._boxes.copy(), tuple(self._names), self._conf.copy(),
                        self._conf >= self.cfg.lethal_confidence, self._hits.copy(), spread,
                        sats)

    def update(self, boxes: np.ndarray, scores: np.ndarray, names: Sequence[str],
               visible: np.ndarray = None, contradicted: np.ndarray = None,
               rover_xy: Tuple[float, float] = None) -> TrackAssignment:
        """Associate one frame's detections with the tracks; return each detection's track.

        ``boxes (M, 7+)`` in the tracker's frame, ``scores (M,)``, ``names (M,)`` class names.
        ``visible`` / ``contradicted``: ``(T,)`` bool over the tracks of :meth:`tracks` before
        this call (None: all False). ``rover_xy``: the rover's position in the tracker's frame,
        for ``cap_order='distance'`` (None: the cap keeps the most confident).
        """
        boxes = np.asarray(boxes, np.float64)
        boxes = np.zeros((0, 7)) if boxes.size == 0 else boxes.reshape(len(boxes), -1)
        if boxes.shape[1] < 7:
            raise ValueError('HazardTracker.update: boxes must be (M, 7+)')
        boxes = boxes[:, :7]
        scores = np.clip(np.asarray(scores, np.float64).reshape(-1), 0.0, 1.0)
        names = tuple(names)
        if not len(boxes) == len(scores) == len(names):
            raise ValueError('HazardTracker.update: boxes, scores and names differ in length')
        t = len(self)
        visible = np.zeros(t, bool) if visible is None else np.asarray(visible, bool)
        contradicted = np.zeros(t, bool) if contradicted is None else \
            np.asarray(contradicted, bool)
        if visible.shape != (t,) or contradicted.shape != (t,):
            raise ValueError(f'HazardTracker.update: visible / contradicted must be ({t},)')
        codes, t_codes = self._codes(names)
        pairs = self._associate(boxes, codes, t_codes)
        matched_t = np.zeros(t, bool)
        det_track = np.full(len(boxes), -1, np.int64)
        if len(pairs):
            self._hit(pairs[:, 1], boxes[pairs[:, 0]], scores[pairs[:, 0]],
                      t_codes[pairs[:, 1]])
            matched_t[pairs[:, 1]] = True
            det_track[pairs[:, 0]] = pairs[:, 1]
        missed = ~matched_t & visible & ~contradicted
        self._conf[missed] *= self.cfg.miss_decay
        self._misses[missed] += 1
        against = ~matched_t & contradicted
        self._conf[against] *= self.cfg.contradiction_decay
        gone_c = against & (self._conf < self.cfg.drop_confidence)
        gone_m = ~gone_c & (self._misses >= self.cfg.clear_misses)
        gone_f = ~gone_c & ~gone_m & (self._conf < self.cfg.drop_confidence)
        for mask, why in ((gone_c, 'contradicted'), (gone_m, 'misses'), (gone_f, 'confidence')):
            self._log_removed(mask, why)
        keep = ~(gone_c | gone_m | gone_f)
        # a detection left over near a track its class matched in this frame is a duplicate
        # of that rock (the decoder keeps neighbouring peaks): it takes that track
        matched = np.nonzero(matched_t)[0]
        det_track = self._absorb(boxes, codes, det_track, self._boxes[matched],
                                 t_codes[matched], matched)
        # the rest start tracks (those scored start_score or more), the most confident first;
        # their duplicates join them
        new = self._start(boxes, scores, codes, det_track, t)
        self._append(boxes[new], scores[new], [names[d] for d in new])
        self._spread_update(boxes, det_track, t)
        self._satellite_update(boxes, det_track, matched_t | visible, t)
        keep0 = np.concatenate([keep, np.ones(len(new), bool)])
        keep = self._cap(keep0, rover_xy)
        self._log_removed(keep0 & ~keep, 'cap')
        tracked = det_track >= 0          # (a weak detection may start no track)
        kept = np.zeros(len(det_track), bool)
        kept[tracked] = keep[det_track[tracked]]
        det_num = np.zeros(len(det_track), np.uint32)
        det_num[kept] = self._numbers[det_track[kept]]
        det_conf = np.zeros(len(det_track), np.float32)
        det_conf[kept] = self._conf[det_track[kept]]
        self._select(keep)
        return TrackAssignment(tuple(str(n) if n else '' for n in det_num), det_num, det_conf)

    def drop(self, mask: np.ndarray, reason: str = 'window') -> int:
        """Delete the tracks where ``mask (T,)`` holds (e.g. out of the map window)."""
        mask = np.asarray(mask, bool)
        if mask.shape != (len(self),):
            raise ValueError(f'HazardTracker.drop: mask must be ({len(self)},)')
        self._log_removed(mask, reason)
        self._select(~mask)
        return int(mask.sum())

    # ------------------------------------------------------------------ internals
    def _log_removed(self, mask: np.ndarray, reason: str) -> None:
        self.removals.extend((int(n), reason) for n in self._numbers[np.asarray(mask, bool)])

    def _codes(self, names: Tuple[str, ...]) -> Tuple[np.ndarray, np.ndarray]:
        """Integer class codes ``(M,)`` of ``names`` and ``(T,)`` of the tracks (one table)."""
        table: dict = {}
        codes = np.array([table.setdefault(n, len(table)) for n in names], np.int64)
        t_codes = np.array([table.setdefault(n, len(table)) for n in self._names], np.int64)
        self._moving_codes = np.array([table[n] for n in self.cfg.moving_classes
                                       if n in table], np.int64)
        return codes, t_codes

    def _gates(self, t_codes: np.ndarray, static_gate: float) -> np.ndarray:
        """``(T,)`` gate of each track code: ``moving_gate`` or ``static_gate``."""
        return np.where(np.isin(t_codes, self._moving_codes), self.cfg.moving_gate,
                        static_gate)

    def _associate(self, boxes: np.ndarray, codes: np.ndarray, t_codes: np.ndarray
                   ) -> np.ndarray:
        """``(P, 2)`` greedy nearest pairs ``(detection, track)`` within the gate, same class."""
        if not len(boxes) or not len(self):
            return np.zeros((0, 2), np.int64)
        d = np.hypot(boxes[:, None, 0] - self._boxes[None, :, 0],
                     boxes[:, None, 1] - self._boxes[None, :, 1])
        gate = self._gates(t_codes, self.cfg.gate)
        ok = (codes[:, None] == t_codes[None, :]) & (d <= gate[None, :])
        d = np.where(ok, d, np.inf)
        # greedy nearest-first matching, in rounds: a pair that is the nearest of both its
        # detection and its track among those left is one the greedy order takes (nothing
        # nearer claims either); take every such pair, drop their rows and columns, repeat
        rows, cols = np.nonzero(ok.any(axis=1))[0], np.nonzero(ok.any(axis=0))[0]
        d = d[np.ix_(rows, cols)]
        pairs = []
        while d.size:
            best_t = np.argmin(d, axis=1)
            best_d = np.argmin(d, axis=0)
            r = np.arange(len(rows))
            mutual = np.isfinite(d[r, best_t]) & (best_d[best_t] == r)
            if not mutual.any():
                break
            pairs.append(np.c_[rows[mutual], cols[best_t[mutual]]])
            keep_c = np.ones(len(cols), bool)
            keep_c[best_t[mutual]] = False
            keep_r = ~mutual
            d, rows, cols = d[np.ix_(keep_r, keep_c)], rows[keep_r], cols[keep_c]
            live_r, live_c = np.isfinite(d).any(axis=1), np.isfinite(d).any(axis=0)
            d, rows, cols = d[np.ix_(live_r, live_c)], rows[live_r], cols[live_c]
        return np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)

    def _absorb(self, boxes: np.ndarray, codes: np.ndarray, det_track: np.ndarray,
                t_boxes: np.ndarray, t_codes: np.ndarray, t_index: np.ndarray) -> np.ndarray:
        """Return ``det_track`` with unassigned detections joined to the nearest track.

        Each unassigned detection within the duplicate gate of one of the tracks ``t_boxes``
        (their class codes ``t_codes``, standing for the track indices ``t_index``) of its
        class is given the nearest of them.
        """
        free = np.nonzero(det_track < 0)[0]
        if not len(free) or not len(t_boxes):
            return det_track
        d = np.hypot(boxes[free, None, 0] - t_boxes[None, :, 0],
                     boxes[free, None, 1] - t_boxes[None, :, 1])
        gate = self._gates(t_codes, self.cfg.duplicate_gate)
        d = np.where((codes[free, None] == t_codes[None, :]) & (d <= gate[None, :]), d, np.inf)
        near = np.isfinite(d).any(axis=1)
        det_track = det_track.copy()
        det_track[free[near]] = np.asarray(t_index, np.int64)[np.argmin(d[near], axis=1)]
        return det_track

    def _start(self, boxes: np.ndarray, scores: np.ndarray, codes: np.ndarray,
               det_track: np.ndarray, t: int) -> np.ndarray:
        """Start tracks; return the detections that start them (``det_track`` is updated).

        The unassigned detections scored ``start_score`` or more, the most confident first,
        each start a track (index ``t``, ``t + 1``, ...), and the unassigned detections of its
        class within its duplicate gate join it.
        """
        free = np.nonzero(det_track < 0)[0]
        if not len(free):
            return np.zeros(0, np.int64)
        fx, fy, fc = boxes[free, 0], boxes[free, 1], codes[free]
        gate = self._gates(fc, self.cfg.duplicate_gate)
        order = np.argsort(-scores[free], kind='stable')
        order = order[scores[free][order] >= self.cfg.start_score]
        taken = np.zeros(len(free), bool)
        new = []
        for a in order.tolist():
            if taken[a]:
                continue
            # the free detections of its class within its gate, not yet taken, join it
            join = (fc == fc[a]) & (np.hypot(fx - fx[a], fy - fy[a]) <= gate[a]) & ~taken
            join[a] = True
            taken |= join
            det_track[free[join]] = t + len(new)
            new.append(free[a])
        return np.array(new, np.int64)

    def _hit(self, k: np.ndarray, box: np.ndarray, score: np.ndarray,
             k_codes: np.ndarray) -> None:
        """Update the tracks ``k (P,)`` (distinct) with the detections ``box (P, 7)``.

        ``k_codes (P,)``: the tracks' class codes (:meth:`_codes`).
        """
        moving = np.isin(k_codes, self._moving_codes)
        km, ks = k[moving], k[~moving]
        self._boxes[km] = box[moving]
        gain = np.maximum(1.0 / (self._hits[ks] + 1), self.cfg.min_gain)
        self._boxes[ks, :6] += gain[:, None] * (box[~moving, :6] - self._boxes[ks, :6])
        self._boxes[ks, 6] = box[~moving, 6]
        self._conf[k] = 1.0 - (1.0 - self._conf[k]) * (1.0 - score)
        self._hits[k] += 1
        self._misses[k] = 0

    def _spread_update(self, boxes: np.ndarray, det_track: np.ndarray, t: int) -> None:
        """Smooth each track's mean squared detection distance with this frame's detections.

        ``det_track (M,)``: each detection's track index (-1: none); tracks ``t`` and on were
        started in this frame (their value is this frame's mean). Distances in the ground
        plane, to the track's centre after the update. Nothing to do with
        ``footprint_spread`` 0 (the spreads stay 0).
        """
        on = det_track >= 0
        if self.cfg.footprint_spread <= 0 or not on.any():
            return                              # off: the spread is never drawn
        k = det_track[on]
        d2 = (boxes[on, 0] - self._boxes[k, 0]) ** 2 + (boxes[on, 1] - self._boxes[k, 1]) ** 2
        n = np.bincount(k, minlength=len(self._boxes))
        got = np.nonzero(n)[0]
        mean = np.bincount(k, d2, minlength=len(self._boxes))[got] / n[got]
        gain = np.where(got >= t, 1.0,
                        np.maximum(1.0 / np.maximum(self._hits[got], 1), self.cfg.min_gain))
        self._spread2[got] += gain * (mean - self._spread2[got])

    def _satellite_update(self, boxes: np.ndarray, det_track: np.ndarray, seen: np.ndarray,
                          t: int) -> None:
        """Refresh, add and age the satellites with this frame's detections (docstring).

        ``det_track (M,)``: each detection's track index (-1: none); ``seen (t,)``: the tracks
        (before this frame's new ones) a sensor looked at or that matched a detection. Distances
        in the ground plane, to the track's centre after the update.
        """
        g = self.cfg.satellite_gate
        if g <= 0:
            return
        static = np.array([n not in self.cfg.moving_classes for n in self._names], bool)
        on = np.nonzero(det_track >= 0)[0]
        on = on[static[det_track[on]]]
        k = det_track[on]
        far = np.hypot(boxes[on, 0] - self._boxes[k, 0], boxes[on, 1] - self._boxes[k, 1]) > g
        on, k = on[far], k[far]
        num = self._numbers[k]
        self._sat_age += 1
        refreshed = np.zeros(len(self._sat_num), bool)
        for d, n in zip(on.tolist(), num.tolist()):
            mine = np.nonzero(self._sat_num == n)[0]
            if len(mine):
                dist = np.hypot(self._sat_box[mine, 0] - boxes[d, 0],
                                self._sat_box[mine, 1] - boxes[d, 1])
                j = int(np.argmin(dist))
                if dist[j] <= g:
                    i = mine[j]
                    gain = max(1.0 / (self._sat_hits[i] + 1), self.cfg.min_gain)
                    self._sat_box[i, :6] += gain * (boxes[d, :6] - self._sat_box[i, :6])
                    self._sat_box[i, 6] = boxes[d, 6]
                    self._sat_hits[i] += 1
                    self._sat_misses[i] = 0
                    self._sat_age[i] = 0
                    refreshed[i] = True
                    continue
            self._sat_num = np.append(self._sat_num, np.uint32(n))
            self._sat_box = np.vstack([self._sat_box, boxes[d:d + 1, :7]])
            self._sat_hits = np.append(self._sat_hits, 1)
            self._sat_misses = np.append(self._sat_misses, 0)
            self._sat_age = np.append(self._sat_age, 0)
            refreshed = np.append(refreshed, True)
        # a seen track's satellites that no detection came near count a miss
        seen_nums = self._numbers[:t][np.asarray(seen, bool)]
        missed = ~refreshed & np.isin(self._sat_num, seen_nums)
        self._sat_misses[missed] += 1
        keep = self._sat_misses < self.cfg.clear_misses
        # at most satellite_max per track: the most recently refreshed stay
        order = np.lexsort((self._sat_age, self._sat_num))
        nums_sorted = self._sat_num[order]
        first = np.searchsorted(nums_sorted, nums_sorted)
        rank = np.arange(len(order)) - first
        over = np.zeros(len(order), bool)
        over[order] = rank >= self.cfg.satellite_max
        self._sat_keep(keep & ~over)

    def _sat_keep(self, keep: np.ndarray) -> None:
        self._sat_num = self._sat_num[keep]
        self._sat_box = self._sat_box[keep]
        self._sat_hits = self._sat_hits[keep]
        self._sat_misses = self._sat_misses[keep]
        self._sat_age = self._sat_age[keep]

    def _append(self, boxes: np.ndarray, scores: np.ndarray, names: list) -> None:
        n = len(boxes)
        nums = (self._next - 1 + np.arange(n)) % MAX_TRACK_NUMBER + 1
        self._next = int(nums[-1]) % MAX_TRACK_NUMBER + 1 if n else self._next
        self._boxes = np.concatenate([self._boxes, boxes])
        self._names += list(names)
        self._numbers = np.concatenate([self._numbers, nums.astype(np.uint32)])
        self._conf = np.concatenate([self._conf, scores])
        self._hits = np.concatenate([self._hits, np.ones(n, np.int64)])
        self._misses = np.concatenate([self._misses, np.zeros(n, np.int64)])
        self._spread2 = np.concatenate([self._spread2, np.zeros(n)])

    def _cap(self, keep: np.ndarray, rover_xy=None) -> np.ndarray:
        """Return ``keep`` limited to ``max_tracks`` tracks (see ``cap_order``).

        The most confident (ties: most hits), or (``cap_order='distance'`` and ``rover_xy``)
        the lethal ones nearest the rover, then the others nearest the rover, or
        (``'nearest'``) the nearest the rover.
        """
        idx = np.nonzero(keep)[0]
        if len(idx) <= self.cfg.max_tracks:
            return keep
        if self.cfg.cap_order in ('distance', 'nearest') and rover_xy is not None:
            d = np.hypot(self._boxes[idx, 0] - rover_xy[0], self._boxes[idx, 1] - rover_xy[1])
            order = np.lexsort((d, self._conf[idx] < self.cfg.lethal_confidence)) \
                if self.cfg.cap_order == 'distance' else np.argsort(d, kind='stable')
        else:
            order = np.lexsort((-self._hits[idx], -self._conf[idx]))
        keep = np.zeros_like(keep)
        keep[idx[order[:self.cfg.max_tracks]]] = True
        return keep

    def _select(self, keep: np.ndarray) -> None:
        self._boxes = self._boxes[keep]
        self._names = [n for n, k in zip(self._names, keep) if k]
        self._numbers = self._numbers[keep]
        self._conf = self._conf[keep]
        self._hits = self._hits[keep]
        self._misses = self._misses[keep]
        self._spread2 = self._spread2[keep]
        if len(self._sat_num):                 # a satellite goes with its track
            self._sat_keep(np.isin(self._sat_num, self._numbers))
