"""Fit the point score refiner (:mod:`scafusion_core.models.heads.point_refine`).

The engine of ``scafusion refine``. After the detector is trained it stays frozen; this
runs it over a training split, computes the point features of every proposal of the
refined classes, labels each proposal by greedy matching (by head score, as the devkit) to
the GT boxes within ``match_distance`` metres (BEV centre distance; the reader has already
dropped the GT that the detector's rule, ``data.gt_filter``, does not keep, as in
training), fits the class's networks (``PointRefineConfig.ensemble`` of them, seeds
``seed``, ``seed + 1``, ...) with binary cross-entropy and writes a deploy file holding the
detector and the refiner.

Before fitting, the positives (proposals matched to a GT box) of every refined class are
reported; below :data:`MIN_POSITIVES` (100) per class it warns that the fit is not to be
trusted. That minimum is a rule of thumb, not a measurement: one network has about 12k
weights, and the shipped refiner was fitted on 5,785 (stop 16) and 10,439 (stop 17)
positives; a few dozen cannot pin it down. More scenes (a repeated ``--dataroot``) are the fix.
"""
import copy
import dataclasses
from typing import Callable, Dict, Optional, Tuple

import numpy as np
import torch
from torch import nn

from scafusion_core.boxes import gravity_to_bottom
from scafusion_core.checkpoint import load_into
from scafusion_core.config import SCAFusionConfig
from scafusion_core.data.collate import collate
from scafusion_core.deploy import config_from_metadata, export_deploy, read_deploy_state
from scafusion_core.model import SCAFusion
from scafusion_core.models.heads.point_refine import (PointRefineConfig, PointScoreRefiner,
                                                      box_point_inputs)
from scafusion_core.progress import Progress

#: Matched proposals per refined class below which ``scafusion refine`` warns (docstring).
MIN_POSITIVES = 100


@dataclasses.dataclass
class RefineFitConfig:
    """How the refiner is fitted."""

    match_distance: float = 1.0   # metres, BEV centre distance to a GT of the class
    epochs: int = 30
    batch_size: int = 1024
    lr: float = 2e-3               # AdamW, one-cycle schedule to this peak
    weight_decay: float = 1e-3
    seed: int = 0


def read_detector(path: str) -> Tuple[SCAFusion, dict]:
    """Load a deploy (``.safetensors``) or training (``.pt``) checkpoint, unprepared, eval.

    Returns the model (no training branches; any point refiner the file has is dropped) and
    the file's metadata.
    """
    state, meta = read_deploy_state(path)
    cfg = config_from_metadata(meta, path)
    cfg.point_refine = None
    state = {k: v for k, v in state.items() if not k.startswith('point_refiner.')}
    model = SCAFusion(cfg, build_training_branches=False)
    load_into(model, state, strict=True, source=path)
    return model.eval().requires_grad_(False), meta


def match_labels(boxes: np.ndarray, scores: np.ndarray, gt: np.ndarray,
                 distance: float) -> np.ndarray:
    """Greedy devkit-style matching: 1 for a box matched to a free GT within ``distance``.

    Args:
        boxes: ``(N, >=2)`` predicted centres (BEV x, y first).
        scores: ``(N,)``; higher scores match first.
        gt: ``(M, >=2)`` GT centres of the same class.
        distance: largest BEV centre distance (m) of a match.
    """
    labels = np.zeros(len(boxes), np.float32)
    taken = np.zeros(len(gt), bool)
    for i in np.argsort(-scores, kind='stable'):
        if taken.all():
            break
        d = np.hypot(gt[:, 0] - boxes[i, 0], gt[:, 1] - boxes[i, 1])
        d[taken] = np.inf
        j = int(np.argmin(d))
        if d[j] < distance:
            taken[j] = True
            labels[i] = 1.0
    return labels


Proposals = Dict[str, Tuple[np.ndarray, np.ndarray, np.ndarray]]


def collect_proposals(model: SCAFusion, dataset, cfg: PointRefineConfig,
                      match_distance: float, progress: bool = True) -> Proposals:
    """Run ``model`` over ``dataset``; return ``{class: (features, neighbours, labels)}``.

    ``model`` must have no point refiner (its head scores are the features' first column).
    ``features`` is ``(N, cfg.num_features)``, ``neighbours`` ``(N, cfg.max_points, 8)``
    (:func:`box_point_inputs`), ``labels`` ``(N,)`` in {0, 1}.
    """
    if model.point_refiner is not None:
        raise ValueError('collect_proposals needs the detector without its point refiner')
    names = list(model.cfg.class_names)
    out: Dict[str, Tuple[list, list, list]] = {c: ([], [], []) for c in cfg.classes}
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, shuffle=False,
                                         collate_fn=collate)
    bar = Progress(len(dataset), 'proposals', progress)
    with torch.inference_mode():
        for batch in loader:
            for det, pts, gt_boxes, gt_labels in zip(model(batch), batch['points'],
                                                     batch['gt_boxes'], batch['gt_labels']):
                boxes = gravity_to_bottom(torch.from_numpy(det.boxes[:, :7]))
                scores = torch.from_numpy(det.scores)
                labels = torch.from_numpy(det.labels)
                for cls in cfg.classes:
                    k = names.index(cls)
                    sel = labels == k
                    if not bool(sel.any()):
                        continue
                    feats, neighbours = box_point_inputs(pts, boxes[sel], scores[sel], cfg)
                    gt = gt_boxes[gt_labels == k].numpy()
                    out[cls][0].append(feats.numpy())
                    out[cls][1].append(neighbours.numpy())
                    out[cls][2].append(match_labels(boxes[sel].numpy(), scores[sel].numpy(),
                                                    gt, match_distance))
            bar.update(1)
    bar.close()
    width = cfg.point_channels + 1
    return {c: (np.concatenate(f) if f else np.zeros((0, cfg.num_features), np.float32),
                np.concatenate(nb) if nb else np.zeros((0, cfg.max_points, width), np.float32),
                np.concatenate(y) if y else np.zeros(0, np.float32))
            for c, (f, nb, y) in out.items()}


def fit_score_net(net: nn.Module, feats: np.ndarray, neighbours: np.ndarray,
                  labels: np.ndarray, fit: RefineFitConfig) -> float:
    """Fit one :class:`ScoreNet` in place (standardisation, then BCE); return the last loss.

    AdamW with a one-cycle schedule to ``fit.lr`` over ``fit.epochs`` epochs.
    """
    if len(feats) == 0 or labels.min() == labels.max():
        raise ValueError(f'cannot fit a score refiner on {len(feats)} proposals with '
                         f'{int(labels.sum())} positives: it needs both matched and '
                         'unmatched proposals')
    gen = torch.Generator().manual_seed(fit.seed)
    x = torch.as_tensor(feats, dtype=torch.float32)
    nb = torch.as_tensor(neighbours, dtype=torch.float32)
    y = torch.as_tensor(labels, dtype=torch.float32)
    valid = nb[..., -1] > 0
    pts = nb[..., :-1][valid] if bool(valid.any()) else nb.new_zeros((2, nb.shape[-1] - 1))
    net.feature_mean.copy_(x.mean(0))
    net.feature_std.copy_(x.std(0).nan_to_num(1.0).clamp(min=1e-6))
    net.point_mean.copy_(pts.mean(0))
    net.point_std.copy_(pts.std(0).nan_to_num(1.0).clamp(min=1e-6))
    with torch.random.fork_rng():
        torch.manual_seed(fit.seed)
        for layer in net.modules():
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
    net.train().requires_grad_(True)
    opt = torch.optim.AdamW(net.parameters(), lr=fit.lr, weight_decay=fit.weight_decay)
    steps = fit.epochs * ((len(x) + fit.batch_size - 1) // fit.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, fit.lr, total_steps=steps)
    loss = torch.zeros(())
    for _ in range(fit.epochs):
        perm = torch.randperm(len(x), generator=gen)
        for i in range(0, len(x), fit.batch_size):
            idx = perm[i:i + fit.batch_size]
            loss = nn.functional.binary_cross_entropy_with_logits(net(x[idx], nb[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    net.eval().requires_grad_(False)
    return float(loss.detach())


def positives_report(data: 'Proposals', classes, minimum: int = MIN_POSITIVES
                     ) -> Tuple[list, list]:
    """``(lines, warnings)``: positives / negatives of each class, a warning below ``minimum``."""
    lines, warns = [], []
    for cls in classes:
        labels = data[cls][2]
        pos = int(labels.sum())
        lines.append(f'refiner {cls}: {pos} positives (proposals matched to GT), '
                     f'{len(labels) - pos} negatives')
        if pos < minimum:
            warns.append(f'refiner {cls}: only {pos} positives, below the minimum of {minimum} '
                         '(scafusion_core.training.refine.MIN_POSITIVES): the fitted scores are '
                         'not to be trusted; fit on more scenes (repeat --dataroot, or a larger '
                         'split)')
    return lines, warns


def fit_refiner(model_cfg: SCAFusionConfig, data: Proposals,
                cfg: PointRefineConfig, fit: RefineFitConfig,
                log: Callable[[str], None] = print) -> PointScoreRefiner:
    """Return a :class:`PointScoreRefiner` fitted on ``data`` (from :func:`collect_proposals`)."""
    refiner = PointScoreRefiner(cfg, model_cfg.class_names)
    for cls, ensemble in zip(cfg.classes, refiner.score_mlps):
        feats, neighbours, labels = data[cls]
        losses = [fit_score_net(net, feats, neighbours, labels,
                                dataclasses.replace(fit, seed=fit.seed + i))
                  for i, net in enumerate(ensemble.members)]
        log(f'refiner {cls}: {len(labels)} proposals, {int(labels.sum())} matched, final BCE '
            + ' / '.join(f'{v:.4f}' for v in losses))
    return refiner


def refine_checkpoint(checkpoint: str, dataset_fn: Callable[[SCAFusionConfig], object],
                      out: str, cfg: PointRefineConfig, fit: RefineFitConfig,
                      half: Optional[bool] = None, provenance: str = '',
                      log: Callable[[str], None] = print, progress: bool = True,
                      num_proposals: Optional[int] = None) -> dict:
    """Fit a refiner for ``checkpoint`` on ``dataset_fn(model.cfg)`` and write ``out``.

    ``half``: store float16 (default: as the input file was stored). ``num_proposals``:
    the detector's query count (default: the file's), used for the proposals and written to
    ``out``. Returns a summary dict.
    """
    model, meta = read_detector(checkpoint)
    if num_proposals is not None:
        model.cfg.head.num_proposals = model.head.num_proposals = int(num_proposals)
    dataset = dataset_fn(model.cfg)
    if len(dataset) == 0:
        raise ValueError('scafusion refine: the split has no samples')
    fast = copy.deepcopy(model).prepare_for_inference()   # BatchNorms folded, for speed
    data = collect_proposals(fast, dataset, cfg, fit.match_distance, progress=progress)
    lines, warns = positives_report(data, cfg.classes)
    for line in lines:
        log(line)
    for line in warns:
        log('warning: ' + line)
    refiner = fit_refiner(model.cfg, data, cfg, fit, log=log)
    model.cfg.point_refine = cfg
    model.point_refiner = refiner
    if half is None:
        half = meta.get('stored_dtype') == 'float16'
    summary = {'samples': len(dataset), 'num_proposals': int(model.head.num_proposals),
               **{f'{c}_proposals': int(len(data[c][2])) for c in cfg.classes},
               **{f'{c}_matched': int(data[c][2].sum()) for c in cfg.classes}}
    extra = {'point_refine_fit': f'{provenance} {summary}'.strip()}
    summary['warnings'] = warns
    for key in ('precise_bn', 'input_spec'):        # what the detector was trained on
        if key in meta:
            extra[key] = meta[key]
    n = export_deploy(model, out, half=half, extra_metadata=extra)
    log(f'wrote {out}: {n} tensors (detector of {checkpoint} + point refiner for '
        f'{list(cfg.classes)})')
    return summary
