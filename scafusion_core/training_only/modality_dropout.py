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
  on"); on the lunar recipe 0.3 made those false positives more frequent, because a blanked
  image keeps its camera-only targets (the same document, stop 35).
"""
from dataclasses import dataclass
from typing import Optional

import torch

from scafusion_core.data.transforms import IMAGENET_MEAN, IMAGENET_STD


@dataclass
class ModalityDropoutConfig:
    """Probabilities (0 = off) of losing a sample's LiDAR and of blanking an image.

    ``lidar``: per training sample; ``camera``: per training image.
    """

    lidar: float = 0.0
    camera: float = 0.0


def lidar_keep(batch: int, p: float, device=None) -> Optional[torch.Tensor]:
    """Random ``(B,)`` float keep flags (1 = the sample keeps its LiDAR); None when ``p`` is 0."""
    if p <= 0:
        return None
    return (torch.rand(batch, device=device) >= p).float()


def blank_images(img: torch.Tensor, p: float) -> torch.Tensor:
    """Return ``img`` ``(B, N, 3, H, W)`` (normalised) with each image blanked with prob. ``p``.

    A blanked image holds the normalised value of a black pixel in every position. ``img``
    itself is not modified; with ``p`` 0 (or no image drawn) it is returned as it is.
    """
    if p <= 0 or img.numel() == 0:
        return img
    drop = torch.rand(img.shape[:2], device=img.device) < p
    if not bool(drop.any()):
        return img
    black = (-torch.tensor(IMAGENET_MEAN, dtype=img.dtype, device=img.device)
             / torch.tensor(IMAGENET_STD, dtype=img.dtype, device=img.device)).view(1, 1, 3, 1, 1)
    return torch.where(drop.view(*drop.shape, 1, 1, 1), black.expand_as(img), img)
