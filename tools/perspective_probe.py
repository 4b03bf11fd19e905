"""What a ``--stage image`` checkpoint's camera stream sees, on held-apart frames.

Runs the checkpoint's Swin, neck and perspective head (eval mode, the test-time camera input)
on every ``--every``-th key frame of a dataroot and scores the centre heatmaps against the
projected GT centres of :func:`~scafusion_core.training_only.image_pretrain.perspective_targets`
(camera-visible boxes only). Prints one JSON line: the heatmap and depth losses as training
logs them, and per class the share of GT centre cells with a predicted score >= ``--thr``
within one cell (recall), the share of predicted 3x3 peaks >= ``--thr`` with a GT centre of
that class within one cell (precision; ``chance_precision`` is the share of all cells within
one cell of such a centre, the precision of peaks placed at random), and the median relative
depth error at the GT centres. A constant map scores recall 0 or precision at chance; a
camera stream that sees the objects scores both::

    python tools/perspective_probe.py work/img/latest.pt --dataroot data/lunar18_val_b \\
        --version v1.0-lunar --split lunar_val
"""
import json

import numpy as np
import torch
import torch.nn.functional as F

from scafusion_core import checkpoint as ckpt_io
from scafusion_core.data.collate import collate
from scafusion_core.data.dataset import build_dataset
from scafusion_core.deploy import config_from_metadata
from scafusion_core.training_only.image_pretrain import (ImagePretrainer, perspective_config,
                                                         perspective_targets)

from probe_cli import probe_parser  # tools/probe_cli.py (this folder)


def load_pretrainer(path: str):
    """``(ImagePretrainer in eval mode, detector config)`` of a ``--stage image`` checkpoint."""
    ck = ckpt_io.read_torch(path)
    if not isinstance(ck, dict) or 'model' not in ck or 'meta' not in ck:
        raise ckpt_io.CheckpointError(f'{path} is not a scafusion train checkpoint')
    if ck.get('train_cfg', {}).get('stage') != 'image':
        raise ckpt_io.CheckpointError(f'{path} is not a --stage image checkpoint (stage '
                                      f'{ck.get("train_cfg", {}).get("stage")!r})')
    cfg = config_from_metadata(ck['meta'], path)
    model = ImagePretrainer(cfg.backbone, cfg.neck, perspective_config(cfg))
    ckpt_io.load_into(model, ck['model'], strict=True, source=path)
    return model.eval(), cfg


def probe(model, dataset, class_names, every: int = 5, thr: float = 0.3) -> dict:
    """Perspective-head statistics of ``model`` over every ``every``-th sample of ``dataset``."""
    k = len(class_names)
    hits, gts, tps, preds = np.zeros(k), np.zeros(k), np.zeros(k), np.zeros(k)
    near_cells, cells = np.zeros(k), 0
    rel_err = [[] for _ in range(k)]
    hm_loss, d_loss, frames = [], [], 0
    head = model.perspective_head
    for i in range(0, len(dataset), every):
        b = collate([dataset[i]])
        with torch.inference_mode():
            x = model.neck(model.backbone(b['img'].flatten(0, 1)))[0]
            out = head(x)
            targets = perspective_targets(b, out['heatmap'].shape[-2:], head.cfg)
            losses = head.loss(out, b, targets).losses
        hm_loss.append(float(losses['loss/perspective/heatmap']))
        d_loss.append(float(losses['loss/perspective/depth']))
        frames += 1
        heat, depth, peak = targets
        score = out['heatmap'].sigmoid()
        near = F.max_pool2d(score, 3, 1, 1)                         # best score within a cell
        is_peak = (score == near) & (score >= thr)
        gt_centre = heat == 1.0
        gt_near = F.max_pool2d(gt_centre.float(), 3, 1, 1) > 0
        cells += gt_near[:, 0].numel()
        for c in range(k):
            g = gt_centre[:, c]
            gts[c] += int(g.sum())
            hits[c] += int((near[:, c][g] >= thr).sum())
            preds[c] += int(is_peak[:, c].sum())
            tps[c] += int((is_peak[:, c] & gt_near[:, c]).sum())
            near_cells[c] += int(gt_near[:, c].sum())
            if g.any():
                z = depth[:, 0][g].exp()
                zp = out['depth'][:, 0][g].exp()
                rel_err[c].append(((zp - z).abs() / z).numpy())

    def share(a, n):
        return round(float(a / n), 4) if n else None

    per_class = {}
    for c, name in enumerate(class_names):
        e = np.concatenate(rel_err[c]) if rel_err[c] else np.zeros(0)
        per_class[name] = {'gt_centres': int(gts[c]), 'recall': share(hits[c], gts[c]),
                           'peaks': int(preds[c]), 'precision': share(tps[c], preds[c]),
                           'chance_precision': share(near_cells[c], cells),
                           'median_relative_depth_error': round(float(np.median(e)), 4)
                           if e.size else None}
    return {'frames': frames, 'threshold': thr,
            'heatmap_loss': round(float(np.mean(hm_loss)), 4) if hm_loss else None,
            'depth_loss': round(float(np.mean(d_loss)), 4) if d_loss else None,
            'classes': per_class}


def main(argv=None) -> int:
    """Run the tool."""
    p = probe_parser(__doc__, every=5)
    p.add_argument('--thr', type=float, default=0.3, help='heatmap score threshold')
    p.add_argument('--threads', type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        model, cfg = load_pretrainer(args.checkpoint)
    except (FileNotFoundError, ckpt_io.CheckpointError) as e:
        print(f'perspective_probe: error: {e}')
        return 1
    ds = build_dataset(cfg, args.dataroot, args.version, args.split)
    print(json.dumps(dict(probe(model, ds, cfg.class_names, max(1, args.every), args.thr),
                          checkpoint=args.checkpoint)))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
