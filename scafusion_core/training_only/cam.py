"""Contrastive Alignment Module (CAM), training only (spec §3.4).

The CAM pulls the camera-neck feature of each image towards the LiDAR-depth feature of the
same image and pushes it away from the depth features of every other image in the batch
(the other cameras of the same sample and all cameras of the other samples). The depth
feature ``d`` (``(BN, 64, h, w)``, the output of the view transform's ``dtransform``) is first
lifted to the image-feature width by ``dtransform1`` (two Conv3x3 + BN + ReLU blocks), then
both are flattened whole per image, L2-normalised, and compared with a symmetric InfoNCE
(CLIP-style) loss at temperature ``tau`` (1 in the reference code)::

    logits = norm(d') @ norm(x)^T / tau            (BN, BN)
    L = 0.5 * (CE(logits, arange(BN)) + CE(logits^T, arange(BN)))

The module returns the **raw** loss; ``cfg.weight`` (0.2) is applied by the caller
(``scafusion_core/model.py``), which logs it as ``loss/cam/align``.

With ``BN == 1`` the logits are a single ``(1, 1)`` entry, so both cross-entropies are exactly
0: there are no negatives and the CAM gives no gradient. Training with one sample and one
camera therefore switches the CAM off silently; nuScenes (6 cameras) always has ``BN >= 6``.

The module is never built for the deployed model.
"""
from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F


@dataclass
class CAMConfig:
    """Configuration of :class:`ContrastiveAlignment` (defaults: nuScenes spec values).

    For a narrower model set ``depth_channels`` / ``img_channels`` to the view transform's
    ``dtransform`` output width and the camera-neck width of that preset.
    """

    depth_channels: int = 64    # channels of the depth feature d = dtransform(depth)
    mid_channels: int = 128     # width of the first dtransform1 conv
    img_channels: int = 256     # channels of the camera-neck feature x (and of d')
    tau: float = 1.0            # InfoNCE temperature
    weight: float = 0.2         # loss weight, applied by the caller (not in forward)


def symmetric_info_nce(a: torch.Tensor, b: torch.Tensor, tau: float = 1.0) -> torch.Tensor:
    """Symmetric InfoNCE between two batches of paired embeddings.

    Args:
        a: ``(N, D)`` embeddings (rows of the logits), e.g. the lifted depth features.
        b: ``(N, D)`` embeddings paired row-by-row with ``a``, e.g. the image features.
        tau: temperature.

    Returns:
        Scalar ``0.5 * (CE(a_n b_n^T / tau) + CE(b_n a_n^T / tau))`` with the diagonal as the
        positive class; ``a_n``, ``b_n`` are the L2-normalised rows. Computed in float32.
        Exactly 0 when ``N == 1``.
    """
    if a.dim() != 2 or a.shape != b.shape:
        raise ValueError(f'expected two (N, D) tensors of equal shape, got {tuple(a.shape)} '
                         f'and {tuple(b.shape)}')
    # float32 even under autocast (the reference wraps this in force_fp32)
    with torch.autocast(device_type=a.device.type, enabled=False):
        a = F.normalize(a.float(), dim=1)
        b = F.normalize(b.float(), dim=1)
        logits = a @ b.t() / tau
        labels = torch.arange(a.shape[0], device=a.device)
        return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels))


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=1, padding=1, bias=True),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ContrastiveAlignment(nn.Module):
    """Contrastive alignment between the camera-neck and the LiDAR-depth features.

    Parameters (nuScenes widths): ``dtransform1`` = Conv(64, 128, 3) + BN + ReLU ->
    Conv(128, 256, 3) + BN + ReLU, 369,792 parameters.
    """

    def __init__(self, cfg: CAMConfig = None):
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else CAMConfig()
        self.dtransform1 = nn.Sequential(
            *_conv_bn_relu(cfg.depth_channels, cfg.mid_channels),
            *_conv_bn_relu(cfg.mid_channels, cfg.img_channels),
        )

    def forward(self, img_feat: torch.Tensor, depth_feat: torch.Tensor) -> torch.Tensor:
        """Return the raw (unweighted) symmetric InfoNCE loss.

        Args:
            img_feat: ``(BN, C_img, h, w)`` camera-neck feature (256 ch for nuScenes).
            depth_feat: ``(BN, C_depth, h, w)`` depth feature from ``dtransform`` (64 ch).

        Returns:
            Scalar float32 loss; exactly 0 when ``BN == 1`` (no negatives).
        """
        cfg = self.cfg
        if img_feat.dim() != 4 or depth_feat.dim() != 4:
            raise ValueError('img_feat and depth_feat must be (BN, C, h, w)')
        if img_feat.shape[1] != cfg.img_channels or depth_feat.shape[1] != cfg.depth_channels:
            raise ValueError(
                f'channel mismatch: img_feat {img_feat.shape[1]} (expected {cfg.img_channels}), '
                f'depth_feat {depth_feat.shape[1]} (expected {cfg.depth_channels})')
        if img_feat.shape[0] != depth_feat.shape[0] or img_feat.shape[2:] != depth_feat.shape[2:]:
            raise ValueError(f'img_feat {tuple(img_feat.shape)} and depth_feat '
                             f'{tuple(depth_feat.shape)} must share BN, h and w')
        bn = img_feat.shape[0]
        d = self.dtransform1(depth_feat)
        return symmetric_info_nce(d.reshape(bn, -1), img_feat.reshape(bn, -1), cfg.tau)
