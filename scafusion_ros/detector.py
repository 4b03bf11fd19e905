"""The detector call: frame -> batch -> model -> thresholds -> output frame (each timed).

:class:`Detector` turns a :class:`~scafusion_ros.records.FrameInput` into a
:class:`~scafusion_ros.records.Result`: the batch (:class:`~scafusion_ros.batch.BatchBuilder`),
the model forward, the finite detections above the per-class score thresholds, moved into
``output_frame`` (the cloud frame, or ``base_frame`` through ``T_base_lidar``). A blind frame
(too few valid points) skips the model. A frame that fails is counted
(``stats.process_errors``, ``stats.last_error``) and gives None.
"""
import time
from typing import Optional

from scafusion_core.structures import Detections
from scafusion_ros.batch import BatchBuilder
from scafusion_ros.records import FrameInput, Result


class Detector:
    """Model call with its batch builder, thresholds and output frame.

    Args:
        model: callable ``model(batch) -> [Detections]`` (a frozen SCAFusion or a fake).
        cfg: :class:`~scafusion_ros.pipeline_config.PipelineConfig`.
        device: torch device of the model.
        stats: :class:`~scafusion_ros.stats.PipelineStats`.
        say: once-logger (:class:`~scafusion_ros.records.SayOnce`).
    """

    def __init__(self, model, cfg, device: str, stats, say):
        self.model, self.cfg, self.device, self.stats = model, cfg, device, stats
        self.batches = BatchBuilder(cfg, stats, say)

    def build_batch(self, fr: FrameInput, merged=None) -> dict:
        """Build the model batch of docs/INTERFACES.md (B = 1) (:mod:`scafusion_ros.batch`).

        ``merged``: the frame's merged sweeps when already made
        (:meth:`~scafusion_ros.batch.BatchBuilder.merged`).
        """
        return self.batches.build(fr, self.device, merged)

    def thresholds(self, class_names) -> dict:
        """Score threshold per class (``score_threshold.<class>``, else the default)."""
        return {c: self.cfg.score_thresholds.get(c, self.cfg.default_score_threshold)
                for c in class_names}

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
            self.stats.processed += 1
            self.stats.degraded += 1
            zero = {k: 0.0 for k in ('preprocess', 'inference', 'postprocess', 'total')}
            zero['pipeline_latency'] = (time.perf_counter() - fr.arrival_wall) * 1e3
            return Result(fr, self.to_output_frame(empty), empty, zero, empty, blind=True)
        try:
            merged = self.batches.merged(fr)     # the model's and the hazard map's points
            batch = self.build_batch(fr, merged)
            t1 = time.perf_counter()
            with torch.inference_mode():
                dets = self.model(batch)[0]
            if str(self.device).startswith('cuda'):
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            masked = [c.name for i, c in enumerate(self.cfg.cameras)
                      if fr.camera_mask[i] and not float(batch['camera_mask'][0, i])]
            degraded = bool(fr.reasons or masked)
            dets_all = Detections(dets.boxes, dets.scores, dets.labels, dets.class_names,
                                  fr.frame_id, fr.stamp_ns, degraded).finite()
            dets = dets_all.above(self.thresholds(dets_all.class_names))
            out = self.to_output_frame(dets)
            t3 = time.perf_counter()
        except Exception as e:  # noqa: B902 (a failing frame is logged and skipped)
            self.stats.process_errors += 1
            self.stats.last_error = f'process: {type(e).__name__}: {e}'
            return None
        self.stats.processed += 1
        self.stats.degraded += int(degraded)
        timings = {'preprocess': (t1 - t0) * 1e3, 'inference': (t2 - t1) * 1e3,
                   'postprocess': (t3 - t2) * 1e3, 'total': (t3 - t0) * 1e3,
                   'pipeline_latency': (t3 - fr.arrival_wall) * 1e3}
        return Result(fr, out, dets, timings, dets_all, bad_images=masked, points_merged=merged)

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
