"""Heatmap-target helpers shared by TransFusion and the CenterHead (mmdet3d semantics)."""
import math
from typing import Sequence

import torch


def clip_sigmoid(x: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """Return the sigmoid clamped to ``[eps, 1 - eps]`` (any shape)."""
    return torch.clamp(x.sigmoid(), min=eps, max=1 - eps)


def gaussian_radius(det_size: Sequence[float], min_overlap: float = 0.1) -> float:
    """Return the CornerNet Gaussian radius as in mmdet3d ``core/utils/gaussian.py``.

    Args:
        det_size: ``(height, width)`` of the box in heatmap cells (symmetric in the two).
        min_overlap: minimum IoU a box shifted by the radius keeps with the GT.

    Returns:
        The smallest of the three CornerNet radii (a float; callers usually ``int()`` it).
    """
    height, width = float(det_size[0]), float(det_size[1])

    a1 = 1.0
    b1 = height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(max(b1 ** 2 - 4 * a1 * c1, 0.0))) / 2

    a2 = 4.0
    b2 = 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(max(b2 ** 2 - 4 * a2 * c2, 0.0))) / 2

    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(max(b3 ** 2 - 4 * a3 * c3, 0.0))) / 2
    return min(r1, r2, r3)


def gaussian_2d(shape: Sequence[int], sigma: float = 1.0, device=None,
                dtype=torch.float32) -> torch.Tensor:
    """Return an unnormalised 2-D Gaussian of ``shape`` ``(h, w)``, peak 1 at the centre."""
    m, n = [(ss - 1.0) / 2.0 for ss in shape]
    y = torch.arange(-m, m + 1, device=device, dtype=torch.float64)[:, None]
    x = torch.arange(-n, n + 1, device=device, dtype=torch.float64)[None, :]
    h = torch.exp(-(x * x + y * y) / (2 * sigma * sigma))
    h[h < torch.finfo(torch.float64).eps * h.max()] = 0
    return h.to(dtype)


def draw_heatmap_gaussian(heatmap: torch.Tensor, center: Sequence[int], radius: int,
                          k: float = 1.0) -> torch.Tensor:
    """Draw a Gaussian peak into ``heatmap`` in place, keeping the element-wise maximum.

    Same argument order as mmdet3d: ``center[0]`` indexes **dim 1** and ``center[1]`` dim 0.
    For the ``[cls, x, y]`` BEV layout, draw cell ``(ix, iy)`` with
    ``draw_heatmap_gaussian(heatmap[cls], (iy, ix), radius)`` (mmdet3d's ``center_int[[1, 0]]``).
    Centres outside the map draw nothing.

    Args:
        heatmap: ``(X, Y)`` tensor (a view into the class plane), modified in place.
        center: integer ``(c1, c0)`` position.
        radius: Gaussian radius in cells; the kernel is ``2 * radius + 1`` wide, sigma = d / 6.
        k: peak value multiplier.

    Returns:
        ``heatmap`` (the same tensor).
    """
    radius = int(radius)
    diameter = 2 * radius + 1
    gaussian = gaussian_2d((diameter, diameter), sigma=diameter / 6, device=heatmap.device,
                           dtype=heatmap.dtype)
    x, y = int(center[0]), int(center[1])
    height, width = heatmap.shape[0:2]
    if x < 0 or y < 0 or x >= width or y >= height:
        return heatmap
    left, right = min(x, radius), min(width - x, radius + 1)
    top, bottom = min(y, radius), min(height - y, radius + 1)
    masked_heatmap = heatmap[y - top:y + bottom, x - left:x + right]
    masked_gaussian = gaussian[radius - top:radius + bottom, radius - left:radius + right]
    if min(masked_gaussian.shape) > 0 and min(masked_heatmap.shape) > 0:
        torch.max(masked_heatmap, masked_gaussian * k, out=masked_heatmap)
    return heatmap
