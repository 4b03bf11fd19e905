"""Output building and diagnostics: a :class:`~scafusion_ros.records.Result` -> messages.

The marker state (:class:`~msg_adapters.markers.MarkerPublisherState`) is shared by the
worker thread (``build``) and the timer thread (``clear`` on a LiDAR timeout); it locks
itself, so each call sees and leaves a consistent set of published marker ids.
"""
from typing import Optional

import numpy as np

from msg_adapters.hazards import UNKNOWN
from scafusion_core.structures import Detections
from scafusion_ros.pipeline_config import PipelineConfig
from scafusion_ros.records import ERROR, OK, Result, TOPICS, WARN
from scafusion_ros.stats import COUNTERS


class OutputBuilder:
    """Messages of one :class:`Result` for a backend (rclpy classes or a rosbags typestore).

    ``build`` returns ``{'markers', 'hazard_map', 'objects'}`` (+ ``'detections'``, a
    ``vision_msgs/Detection3DArray``, when ``detections3d``: the backend must know vision_msgs);
    track ids a frame consumer put in ``extras['track_numbers']`` (uint32, 0 = untracked) and
    ``['track_ids']`` go into the table's ``track_id``, ``Detection3D.id`` and the marker ids
    (when every box is tracked);
    ``clear`` the messages that remove every box and empty the table (LiDAR timeout);
    ``diagnostics`` a ``DiagnosticArray``. The marker state locks itself (the worker builds,
    the timer clears).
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

    def build(self, res: Result, provided=()) -> dict:
        """Markers, hazard map and detection table, stamped with the cloud stamp.

        A blind result deletes every box and publishes an all-unknown hazard map. The outputs
        named in ``provided`` (a frame consumer's, e.g. the remembered ``hazard_map``, which
        replaces the one-frame map) are not built here. With track
        ids (a tracking frame consumer), the markers show one box per track, its
        highest-scored detection of the frame: duplicates of one rock share its track, and
        rviz shows one rock as one marker. The table and ``Detection3DArray`` keep every
        detection.
        """
        from msg_adapters.hazards import detection_table_msg, hazard_grid_msg
        d = res.detections
        nums, ids = _track_ids(d)
        if res.blind:
            markers = self.markers.clear(d.frame_id, d.stamp_ns)
        elif nums is not None and (nums > 0).all():
            first = _best_of_each_track(d.scores, nums)
            markers = self.markers.build(d.select(first), track_ids=nums[first])
        else:
            markers = self.markers.build(d)
        out = {'markers': markers,
               'objects': detection_table_msg(d, self.backend, label_map=self.label_map,
                                              track_ids=nums)}
        if 'hazard_map' not in provided:
            out['hazard_map'] = hazard_grid_msg(d, self.cfg.hazard, self.backend,
                                                fill=UNKNOWN if res.blind else None)
        if self.detections3d:
            from msg_adapters.vision import detection3d_array_msg
            out['detections'] = detection3d_array_msg(d, self.backend, ids=ids)
        return out

    def clear(self, frame_id: str, stamp_ns: int) -> dict:
        """Messages that delete every box, empty the table and blank the hazard map.

        The map is all unknown (-1): a silent LiDAR has seen nothing, which is not "free".
        """
        from msg_adapters.hazards import detection_table_msg, hazard_grid_msg
        empty = Detections.empty(self.cfg.class_names, frame_id, stamp_ns)
        markers = self.markers.clear(frame_id, stamp_ns)
        out = {'markers': markers,
               'hazard_map': hazard_grid_msg(empty, self.cfg.hazard, self.backend,
                                             fill=UNKNOWN),
               'objects': detection_table_msg(empty, self.backend, label_map=self.label_map)}
        if self.detections3d:
            from msg_adapters.vision import detection3d_array_msg
            out['detections'] = detection3d_array_msg(empty, self.backend)
        return out

    def diagnostics(self, status, stamp_ns: int, extra: Optional[dict] = None,
                    timings: Optional[dict] = None, max_ms: float = 5000.0, name: str =
                    'scafusion_node: detector'):
        """``diagnostic_msgs/DiagnosticArray`` of a :class:`~scafusion_ros.health.PipelineStatus`.

        A total time over ``max_ms`` turns OK into WARN ("slow").
        """
        be = self.backend
        st = status.stats
        values = {'model': str(extra.get('model', '')) if extra else '',
                  'device': str(status.device)}
        for t, hz in status.rates_hz.items():
            values[f'rate_{t}_hz'] = f'{hz:.2f}'
        for t in TOPICS:
            values[f'malformed_{t}'] = str(st.malformed[t])
            values[f'received_{t}'] = str(st.received[t])
        for k in COUNTERS:
            values[k] = str(getattr(st, k))
        for k, v in (extra or {}).items():
            if k != 'model':
                values[k] = str(v)
        for k, v in (timings or {}).items():
            values[f'{k}_ms'] = f'{v:.1f}'
        values['image_size_warning'] = st.image_size_warning   # '' when the size is trained
        values['last_frame_degraded'] = str(bool(status.last_reasons)).lower()
        values['degraded_reasons'] = ','.join(status.last_reasons)
        lag = status.camera_lag_ms
        values['camera_lag_ms_p50'] = '' if lag is None else f'{lag[0]:.1f}'
        values['camera_lag_ms_p90'] = '' if lag is None else f'{lag[1]:.1f}'
        loss = status.cloud_loss
        values['cloud_loss_estimate'] = '' if loss is None else f'{loss:.2f}'
        level, msg = status.level, status.message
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


def _best_of_each_track(scores: np.ndarray, nums: np.ndarray) -> np.ndarray:
    """Sorted indices ``(T,)`` of the highest-scored detection of each track number."""
    order = np.lexsort((-np.asarray(scores, np.float64), nums))    # by track, best first
    keep = np.ones(len(order), bool)
    keep[1:] = nums[order][1:] != nums[order][:-1]
    return np.sort(order[keep])


def _track_ids(d: Detections):
    """``(numbers (N,) | None, ids (N,) | None)`` a frame consumer attached to ``d``."""
    nums = d.extras.get('track_numbers')
    if nums is None or len(nums) != len(d):
        return None, None
    ids = d.extras.get('track_ids')
    if ids is None or len(ids) != len(d):
        ids = [str(int(n)) if n else '' for n in nums]
    return np.asarray(nums, np.int64), list(ids)
