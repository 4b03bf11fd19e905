"""Modality dropout (training only; ``scafusion train --lidar-dropout P --camera-dropout P``).

Not part of the spec's SCAFusion or BEVFusion recipes. The deploy model carries nothing of it.

- ``lidar``: with probability ``lidar`` per training sample, the sample's LiDAR BEV is zeroed
  and the view transform's depth net gets no LiDAR depth input; the targets stay, so the head
  has to find those boxes from the camera alone. This is the modality dropout that fusion
  detectors use against a branch that one modality starves (the LiDAR finds most lunar rocks,
  so the detection loss barely reaches the camera path; ``docs/detection_quality.md``).
- ``camera``: with probability ``camera`` per training image, the image is replaced by a black
  one (after ImageNet normalisation, the value a black pixel takes), as
  ``tools/blank_camera.py`` does to a dataroot; the LiDAR, its depth input and the targets
  stay, camera-only boxes included. Meant against a camera branch that invents objects where
  its image shows nothing (measured: a blank image fills the near ground in front of the
  rover with false rocks, ``docs/detection_quality.md``, "What the false positives fire
  on"); on the lunar recipe 0.3 made those false positives more frequent (the same
  document, stop 35). With ``camera_targets`` ``'lidar'`` (``--camera-dropout-targets
  lidar``) a sample whose every image is blanked also loses the targets that no point of its
  merged sweeps lies in: nothing it still sees shows those boxes. That variant raised the
  false positives further, so the kept camera-only targets are not the reason.
"""
from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch

from scafusion_core.data.transforms import IMAGENET_MEAN, IMAGENET_STD


@dataclass
class ModalityDropoutConfig:
    """Probabilities (0 = off) of losing a sample's LiDAR and of blanking an image.

    ``lidar``: per training sample; ``camera``: per training image. ``camera_targets``: the
    targets of a sample whose images are all blanked, ``'all'`` (kept) or ``'lidar'`` (only
    those with a LiDAR point inside).
    """

    lidar: float = 0.0
    camera: float = 0.0
    camera_targets: str = 'all'

    def __post_init__(self):
        if self.camera_targets not in CAMERA_TARGETS:
            raise ValueError(f'camera_targets must be one of {CAMERA_TARGETS}, got '
                             f'{self.camera_targets!r}')


#: What a sample whose images are all blanked keeps of its targets.
CAMERA_TARGETS = ('all', 'lidar')


def lidar_keep(batch: int, p: float, device=None) -> Optional[torch.Tensor]:
    """Random ``(B,)`` float keep flags (1 = the sample keeps its LiDAR); None when ``p`` is 0."""
    if p <= 0:
        return None
    return (torch.rand(batch, device=device) >= p).float()


def blank_images(img: torch.Tensor, p: float) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Blank each image of ``img`` ``(B, N, 3, H, W)`` (normalised) with probability ``p``.

    Returns ``(images, blanked)``: a blanked image holds the normalised value of a black pixel
    everywhere; ``blanked`` is ``(B, N)`` bool, None when none was drawn (``images`` is then
    ``img`` itself). ``img`` is never modified.
    """
    if p <= 0 or img.numel() == 0:
        return img, None
    drop = torch.rand(img.shape[:2], device=img.device) < p
    if not bool(drop.any()):
        return img, None
    black = (-torch.tensor(IMAGENET_MEAN, dtype=img.dtype, device=img.device)
             / torch.tensor(IMAGENET_STD, dtype=img.dtype, device=img.device)).view(1, 1, 3, 1, 1)
    return torch.where(drop.view(*drop.shape, 1, 1, 1), black.expand_as(img), img), drop


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """``(M,)`` bool: whether some point ``(P, >= 3)`` lies in each box ``(M, >= 7)``.

    Boxes are ``[x, y, z, l, w, h, yaw, ...]`` with a gravity-centre z, in the points' frame
    (the training batch's ``gt_boxes``); faces count as inside.
    """
    if len(boxes) == 0 or len(points) == 0:
        return torch.zeros(len(boxes), dtype=torch.bool, device=boxes.device)
    out = []
    for chunk in boxes.split(16):                # (16, P, 3) at a time, not (M, P, 3)
        d = points[None, :, :3] - chunk[:, None, :3]
        c, s = torch.cos(chunk[:, 6])[:, None], torch.sin(chunk[:, 6])[:, None]
        lx = c * d[..., 0] + s * d[..., 1]
        ly = -s * d[..., 0] + c * d[..., 1]
        out.append(((lx.abs() <= chunk[:, None, 3] / 2) & (ly.abs() <= chunk[:, None, 4] / 2)
                    & (d[..., 2].abs() <= chunk[:, None, 5] / 2)).any(dim=1))
    return torch.cat(out)


def lidar_targets_of_blanked(gt_boxes: List[torch.Tensor], gt_labels: List[torch.Tensor],
                             points: List[torch.Tensor], blanked: torch.Tensor
                             ) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
    """Keep only the LiDAR-supported targets of the samples whose every image is blanked.

    Args:
        gt_boxes: per sample ``(M_b, 9)``.
        gt_labels: per sample ``(M_b,)``.
        points: per sample merged sweeps ``(P_b, 5)`` in the same frame as the boxes.
        blanked: ``(B, N)`` bool from :func:`blank_images`.
    """
    whole = blanked.all(dim=1)
    boxes, labels = [], []
    for b, (bx, lb) in enumerate(zip(gt_boxes, gt_labels)):
        if bool(whole[b]):
            keep = points_in_boxes(points[b].to(bx.dtype), bx)
            bx, lb = bx[keep], lb[keep]
        boxes.append(bx)
        labels.append(lb)
    return boxes, labels
