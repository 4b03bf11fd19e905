"""Batch building: a :class:`~scafusion_ros.records.FrameInput` -> the model batch (B = 1).

The node's side of :mod:`scafusion_core.data.frames`: points merged with
:func:`~scafusion_core.data.frames.merge_sweeps`, camera matrices with
:func:`~scafusion_core.data.frames.camera_matrices` (a rectified CameraInfo through
:func:`~scafusion_core.data.frames.rectified_camera`), images resized / cropped by the one
resize rule (:func:`scafusion_core.data.input_spec.resize_for`, ``image_resize``) and
normalised with :func:`~scafusion_core.data.frames.camera_image`; the item is assembled by
:func:`scafusion_core.data.collate.collate`, exactly as the dataset reader's.
:class:`BatchBuilder` owns the per-image-size cache of the resize plans.
"""
from typing import Dict, Optional

import numpy as np

from scafusion_core.data import frames
from scafusion_core.data.collate import collate, to_device
from scafusion_core.data.input_spec import resize_for, ResizePlan
from scafusion_ros.records import FrameInput, MIN_IMAGE_SIDE


class BatchBuilder:
    """Frames -> model batches for one rig.

    Args:
        cfg: :class:`~scafusion_ros.pipeline_config.PipelineConfig` (its input spec, resize
            mode, cameras).
        stats: :class:`~scafusion_ros.stats.PipelineStats` (``last_error`` of a bad image,
            ``image_size_warning`` when an image size is not the trained one).
        say: ``(level, text, key)`` once-logger (:class:`~scafusion_ros.records.SayOnce`).
    """

    def __init__(self, cfg, stats, say):
        self.cfg, self.stats, self.say = cfg, stats, say
        self._plans: Dict[tuple, ResizePlan] = {}

    def plan(self, index: int, width: int, height: int) -> ResizePlan:
        """Resize plan of camera ``index`` for an incoming ``width x height`` image."""
        key = (index, int(width), int(height))
        plan = self._plans.get(key)
        if plan is not None:
            return plan
        cfg = self.cfg
        name = cfg.cameras[index].name if index < len(cfg.cameras) else str(index)
        mode = 'spec' if cfg.image_resize == 'model' else cfg.image_resize
        plan = resize_for(cfg.effective_spec(), width, height, name, mode)
        self._plans[key] = plan
        if plan.warning:
            self.stats.image_size_warning = plan.warning
            self.say('warning', plan.warning, f'resize:{key}')
            return plan
        nw, nh = plan.resized
        crop = plan.crop
        fh, fw = cfg.image_size
        label = cfg.image_resize if isinstance(cfg.image_resize, str) else 'fixed'
        text = (f'camera {name}: {width}x{height} image, resize {plan.resize:.4g} '
                f'({label}) to {nw}x{nh}, crop x {crop[0]}..{crop[2]} y {crop[1]}..{crop[3]} '
                f'-> model input {fw}x{fh} ({100 * plan.kept:.0f}% of the image kept)')
        pad = crop[0] < 0 or crop[1] < 0 or crop[2] > nw or crop[3] > nh
        self.say('warning' if plan.kept < 0.5 or pad else 'info',
                 text + ('; padded' if pad else '') + (
                     '; set image_resize: fit to see the whole image'
                     if plan.kept < 0.5 and cfg.image_resize != 'fit' else ''),
                 f'resize:{key}')
        return plan

    def merged(self, fr: FrameInput) -> np.ndarray:
        """Return the frame's sweeps merged: ``(P, 5)`` float32, cloud frame, range not masked.

        :func:`~scafusion_core.data.frames.merge_sweeps` with ``remove_close``: the model's
        points before :meth:`item` keeps those inside ``point_cloud_range``; the hazard map
        takes them all (:class:`~scafusion_ros.records.Result` ``points_merged``).
        """
        return frames.merge_sweeps(fr.points, fr.past, self.cfg.remove_close)

    def item(self, fr: FrameInput, merged: Optional[np.ndarray] = None) -> dict:
        """Return the frame as a dataset-style sample, the input of the one assembler.

        ``merged``: :meth:`merged` of ``fr`` when the caller has it already. A bad image
        masks its camera only (``stats.last_error``).
        """
        import torch

        from scafusion_core.data import transforms
        cfg = self.cfg
        points = self.merged(fr) if merged is None else merged
        points = points[transforms.range_mask_points(points, cfg.point_cloud_range)]
        fh, fw = cfg.image_size
        n = len(cfg.cameras)
        images = torch.zeros(n, 3, fh, fw)
        mask = np.array(fr.camera_mask, np.float32)
        mats = {k: np.tile(np.eye(4), (n, 1, 1))
                for k in frames.CAMERA_MATRIX_KEYS + ('img_aug_matrix',)}
        for i in range(n):
            intr = fr.intrinsics[i]
            k3, c2l = np.eye(3), fr.camera2lidar[i]
            if intr is not None:
                k3, c2l, uses_p = frames.rectified_camera(intr.K, intr.P, intr.R, c2l)
                if uses_p:
                    self.say('info', f'camera {cfg.cameras[i].name}: CameraInfo P carries a '
                             f'translation {np.round(intr.P[:, 3], 4).tolist()}: projecting '
                             'with P and R (rectified stereo image; T_base_camera / the tf '
                             'frame is the pair\'s reference camera, as in ROS CameraInfo)',
                             f'use_p:{i}')
            for k, v in frames.camera_matrices(k3, c2l).items():
                mats[k][i] = v
            done = False
            if fr.images[i] is not None:
                try:
                    h_i, w_i = fr.images[i].shape[:2]
                    if min(h_i, w_i) < MIN_IMAGE_SIDE:
                        raise ValueError(f'{w_i}x{h_i} image, under {MIN_IMAGE_SIDE} px')
                    images[i], mats['img_aug_matrix'][i] = frames.camera_image(
                        fr.images[i], self.plan(i, w_i, h_i).aug)
                    done = True
                except Exception as e:  # noqa: B902 (one bad image masks its camera only)
                    mask[i] = 0.0
                    self.stats.last_error = (f'image {cfg.cameras[i].name}: '
                                             f'{type(e).__name__}: {e}')
            if not done and intr is not None:
                mats['img_aug_matrix'][i] = frames.image_aug_matrix_only(
                    intr.width, intr.height, self.plan(i, intr.width, intr.height).aug)
        return dict(mats, cameras=[c.name for c in cfg.cameras], images=images,
                    camera_mask=mask, points=points, frame_id=fr.frame_id,
                    stamp_ns=fr.stamp_ns, timestamp=fr.stamp_ns // 1000)

    def build(self, fr: FrameInput, device: str = 'cpu',
              merged: Optional[np.ndarray] = None) -> dict:
        """Build the model batch of docs/INTERFACES.md (B = 1) for a frame.

        Points ``(P, 5)`` (x, y, z, intensity, time lag), ``img`` ``(1, N, 3, H, W)``, the
        camera matrices ``(1, N, 4, 4)`` and ``camera_mask`` ``(1, N)``: :meth:`item`
        assembled by :func:`scafusion_core.data.collate.collate`, the dataset's assembler;
        ``merged`` as for :meth:`item`.
        """
        return to_device(collate([self.item(fr, merged)]), device)
