"""Detection losses in plain PyTorch (mmdet semantics).

Every loss is computed element-wise, multiplied by an optional ``weight`` (broadcast to the
loss shape) and reduced like mmdet's ``weight_reduce_loss``:

- ``avg_factor`` given: ``loss.sum() / avg_factor`` (reduction ``'mean'``);
- otherwise ``reduction`` ``'mean'`` (default), ``'sum'`` or ``'none'``.

A training forward returns a :class:`TrainingOutput`: the weighted losses, named
``loss/<branch>/<name>`` and summed for backward, and the statistics (logged, never summed) in
their own dict.
"""
from dataclasses import dataclass, field
from typing import Dict, Optional

import torch
import torch.nn.functional as F

_EPS = 1e-12


@dataclass
class TrainingOutput:
    """What a training forward returns: losses to optimise and statistics to log, apart.

    Attributes:
        losses: ``loss/<branch>/<name>`` -> scalar tensor, already weighted; ``branch`` is
            ``object`` (TransFusion head), ``cam`` (contrastive alignment), ``catb``
            (camera auxiliary branch) or ``depth`` (depth supervision). Their sum is the
            training loss.
        stats: ``<branch>/<name>`` -> detached scalar tensor (e.g. ``object/matched_ious``);
            logged as ``stat/<branch>/<name>``, never part of the loss.
    """

    losses: Dict[str, torch.Tensor] = field(default_factory=dict)
    stats: Dict[str, torch.Tensor] = field(default_factory=dict)

    def update(self, other: 'TrainingOutput') -> 'TrainingOutput':
        """Add ``other``'s losses and statistics (names must not repeat); return ``self``."""
        for mine, theirs in ((self.losses, other.losses), (self.stats, other.stats)):
            clash = set(mine) & set(theirs)
            if clash:
                raise ValueError(f'duplicate training output names {sorted(clash)}')
            mine.update(theirs)
        return self

    def total(self) -> torch.Tensor:
        """Return the sum of the losses as a float32 scalar tensor."""
        return torch.stack([v.float() for v in self.losses.values()]).sum()

    def log_values(self) -> Dict[str, float]:
        """Return every loss by name and every statistic as ``stat/<branch>/<name>`` (floats)."""
        out = {k: float(v.detach()) for k, v in self.losses.items()}
        out.update({f'stat/{k}': float(v.detach()) for k, v in self.stats.items()})
        return out


def _weight_reduce(loss: torch.Tensor, weight: Optional[torch.Tensor],
                   avg_factor: Optional[float], reduction: str) -> torch.Tensor:
    """Apply ``weight`` and reduce ``loss`` as mmdet's ``weight_reduce_loss`` does."""
    if weight is not None:
        weight = weight.to(loss.dtype)
        if weight.shape != loss.shape and weight.dim() == 1 and loss.dim() > 1 \
                and weight.shape[0] == loss.shape[0]:
            weight = weight.view(-1, *([1] * (loss.dim() - 1)))
        loss = loss * weight
    if reduction == 'none':
        return loss
    if avg_factor is None:
        return loss.sum() if reduction == 'sum' else loss.mean()
    if reduction != 'mean':
        raise ValueError('avg_factor can only be used with reduction="mean"')
    return loss.sum() / (avg_factor + torch.finfo(torch.float32).eps)


def gaussian_focal_loss(pred: torch.Tensor, target: torch.Tensor, alpha: float = 2.0,
                        gamma: float = 4.0, weight: Optional[torch.Tensor] = None,
                        avg_factor: Optional[float] = None,
                        reduction: str = 'mean') -> torch.Tensor:
    """Compute the CornerNet / CenterNet Gaussian focal loss (mmdet ``GaussianFocalLoss``).

    Args:
        pred: probabilities of any shape, e.g. ``(B, C, X, Y)`` (already ``clip_sigmoid``-ed).
        target: Gaussian heatmap of the same shape; cells equal to 1 are positives.
        alpha: focusing exponent on the prediction.
        gamma: exponent of the ``(1 - target)`` negative down-weighting.
        weight: optional element weights, broadcast to ``pred``.
        avg_factor: divisor of the summed loss (the number of peaks in TransFusion).
        reduction: ``'mean'``, ``'sum'`` or ``'none'``.

    Returns:
        Scalar loss (or the element-wise loss with ``reduction='none'``).
    """
    target = target.to(pred.dtype)
    pos_weights = target.eq(1).to(pred.dtype)
    neg_weights = (1 - target).pow(gamma)
    pos_loss = -(pred + _EPS).log() * (1 - pred).pow(alpha) * pos_weights
    neg_loss = -(1 - pred + _EPS).log() * pred.pow(alpha) * neg_weights
    return _weight_reduce(pos_loss + neg_loss, weight, avg_factor, reduction)


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0,
                       alpha: float = 0.25, weight: Optional[torch.Tensor] = None,
                       avg_factor: Optional[float] = None,
                       reduction: str = 'mean') -> torch.Tensor:
    """Compute the sigmoid focal loss (RetinaNet; mmdet ``py_sigmoid_focal_loss``).

    Args:
        logits: ``(N, C)`` raw scores.
        target: ``(N, C)`` one-hot (float) targets. For convenience an integer ``(N,)`` label
            vector is accepted too, label ``C`` (or any value outside ``[0, C)``) = background.
        gamma: focusing exponent.
        alpha: positive / negative balance.
        weight: ``(N,)`` (per sample) or ``(N, C)`` weights.
        avg_factor: divisor of the summed loss (``num_pos`` in TransFusion).
        reduction: ``'mean'``, ``'sum'`` or ``'none'``.

    Returns:
        Scalar loss (or ``(N, C)`` with ``reduction='none'``).
    """
    if target.dim() == logits.dim() - 1 and not target.is_floating_point():
        num_classes = logits.shape[-1]
        valid = (target >= 0) & (target < num_classes)
        onehot = F.one_hot(torch.where(valid, target, torch.full_like(target, num_classes)),
                           num_classes + 1)
        target = onehot[..., :num_classes]
    target = target.to(logits.dtype)
    prob = logits.sigmoid()
    pt = (1 - prob) * target + prob * (1 - target)
    focal_weight = (alpha * target + (1 - alpha) * (1 - target)) * pt.pow(gamma)
    loss = F.binary_cross_entropy_with_logits(logits, target, reduction='none') * focal_weight
    return _weight_reduce(loss, weight, avg_factor, reduction)


def l1_loss(pred: torch.Tensor, target: torch.Tensor, weight: Optional[torch.Tensor] = None,
            avg_factor: Optional[float] = None, reduction: str = 'mean') -> torch.Tensor:
    """Compute the element-wise L1 loss, weighted and reduced like mmdet's ``L1Loss``.

    Args:
        pred: ``(..., D)`` predictions.
        target: same shape as ``pred``.
        weight: optional weights broadcast to ``pred`` (e.g. ``bbox_weights * code_weights``).
        avg_factor: divisor of the summed loss.
        reduction: ``'mean'``, ``'sum'`` or ``'none'``.

    Returns:
        Scalar loss (or the element-wise loss with ``reduction='none'``).
    """
    if target.numel() == 0:
        return pred.sum() * 0
    loss = (pred - target.to(pred.dtype)).abs()
    return _weight_reduce(loss, weight, avg_factor, reduction)
