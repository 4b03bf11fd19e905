"""LiDAR modality dropout (training only; ``scafusion train --lidar-dropout P``).

Not part of the spec's SCAFusion or BEVFusion recipes. With probability ``lidar`` per training
sample, the sample's LiDAR BEV is zeroed and the view transform's depth net gets no LiDAR depth
input; the targets stay, so the head has to find those boxes from the camera alone. This is
the modality dropout that fusion detectors use against a branch that one modality starves (the
LiDAR finds most lunar rocks, so the detection loss barely reaches the camera path;
``docs/detection_quality.md``). The deploy model carries nothing of it.
"""
from dataclasses import dataclass
from typing import Optional

import torch


@dataclass
class ModalityDropoutConfig:
    """``lidar``: probability that a training sample loses its LiDAR (0 = off)."""

    lidar: float = 0.0


def lidar_keep(batch: int, p: float, device=None) -> Optional[torch.Tensor]:
    """Random ``(B,)`` float keep flags (1 = the sample keeps its LiDAR); None when ``p`` is 0."""
    if p <= 0:
        return None
    return (torch.rand(batch, device=device) >= p).float()
