"""How well a checkpoint's view transform knows depth, against the LiDAR depth image.

For every ``--every``-th key frame of a dataroot (the model's own input pipeline), prints one
JSON line: the mean probability of the most likely depth bin (a flat distribution gives
``1 / D``), the normalised entropy of the depth distributions (1 = flat), the depth loss of
:mod:`scafusion_core.training_only.depth_supervision` (unweighted; a flat distribution over
``D`` bins gives about ``log D + 1``), and, at the feature cells holding a LiDAR point, the
median distance of the most likely and of the expected depth from the nearest point's::

    python tools/depth_probe.py CKPT --dataroot data/lunar18_val_b --version v1.0-lunar \\
        --split lunar_val
"""
import json

import numpy as np
import torch

from scafusion_core.data.collate import collate
from scafusion_core.data.dataset import build_dataset
from scafusion_core.deploy import load_deploy
from scafusion_core.training_only.depth_supervision import depth_loss, nearest_depth

from probe_cli import probe_parser  # tools/probe_cli.py (this folder)


def probe(model, dataset, every: int = 15) -> dict:
    """Depth statistics of ``model`` over every ``every``-th sample of ``dataset``."""
    got = {}
    vt = model.vtransform
    hook = vt.depthnet.register_forward_hook(lambda _m, _a, o: got.__setitem__('y', o))
    n_bins, dbound = vt.D, tuple(vt.cfg.dbound)
    bins = torch.arange(*dbound, dtype=torch.float32)[:n_bins]
    pmax, ent, loss, d_arg, d_exp = [], [], [], [], []
    try:
        for i in range(0, len(dataset), every):
            b = collate([dataset[i]])
            with torch.inference_mode():
                model(b)
                dimg = vt.depth_image(b['points'], b['lidar2image'], b['img_aug_matrix'],
                                      b['lidar_aug_matrix'])
            y = got['y']
            p = y[:, :n_bins].softmax(1)                                # (BN, D, fH, fW)
            pmax.append(p.max(1).values.mean().item())
            ent.append((-(p * (p + 1e-9).log()).sum(1)).mean().item() / np.log(n_bins))
            bn, _, fh, fw = p.shape
            loss.append(depth_loss(p.view(1, bn, n_bins, fh, fw), dimg, dbound).item())
            near = nearest_depth(dimg, (fh, fw))
            valid = torch.isfinite(near) & (near >= dbound[0]) & (near < dbound[1])
            if valid.any():
                true = near[valid]
                arg = bins[p.argmax(1)][valid]
                exp = (p * bins.view(1, -1, 1, 1)).sum(1)[valid]
                d_arg.append((arg - true).abs())
                d_exp.append((exp - true).abs())
    finally:
        hook.remove()
    d_arg = torch.cat(d_arg) if d_arg else torch.zeros(0)
    d_exp = torch.cat(d_exp) if d_exp else torch.zeros(0)

    def median(x):
        return round(float(x.median()), 2) if x.numel() else None
    return {'frames': len(pmax), 'depth_bins': n_bins,
            'max_bin_probability': round(float(np.mean(pmax)), 4),
            'flat_max_bin_probability': round(1.0 / n_bins, 4),
            'normalised_entropy': round(float(np.mean(ent)), 4),
            'depth_loss': round(float(np.mean(loss)), 4),
            'supervised_cells': int(d_arg.numel()),
            'median_abs_error_argmax_m': median(d_arg),
            'median_abs_error_expected_m': median(d_exp)}


def main(argv=None) -> int:
    """Run the tool."""
    p = probe_parser(__doc__, every=15)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = load_deploy(args.checkpoint)
    ds = build_dataset(model.cfg, args.dataroot, args.version, args.split)
    print(json.dumps(dict(probe(model, ds, max(1, args.every)), checkpoint=args.checkpoint)))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
