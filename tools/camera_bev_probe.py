"""Does a checkpoint's camera BEV light up where the rocks are?

For every ``--every``-th key frame of a dataroot (the model's own test-time input), runs the
deploy model and takes the view transform's output, the camera BEV ``(C, X, Y)``. Per frame it
compares the feature energy (the L2 norm over channels) at each BEV cell holding a GT centre
of ``--class`` with the mean at the other cells the camera sees (cell centres at ground height
that project inside the image) at the same range (within one cell), between ``--near`` and
``--far`` metres. Prints one JSON line: the median over frames of the mean ratio (1: the camera
BEV does not tell rock cells from the ground at their range; above 1: rocks stand out), the
frames scored, the mean absolute camera and LiDAR BEV values, and two checks that the image
reaches the BEV where it should: the relative L2 change of the camera BEV when the image is
blanked (0: the image does not matter), and the share of the change from blanking the image's
left half that lands on the LiDAR's left (``y > 0``; about 1 for a camera looking along ``+x``,
0 for a mirrored lift)::

    python tools/camera_bev_probe.py CKPT --dataroot data/strip_vb --version v1.0-lunar \\
        --split lunar_val
"""
import json

import numpy as np
import torch

from scafusion_core.data.collate import collate
from scafusion_core.data.dataset import build_dataset
from scafusion_core.deploy import load_deploy

from probe_cli import probe_parser  # tools/probe_cli.py (this folder)


def visible_cells(batch, grid_x, grid_y, z: float) -> torch.Tensor:
    """``(X, Y)`` bool: cell centres (at height ``z``) that project inside camera 0's image."""
    xs, ys = torch.meshgrid(grid_x, grid_y, indexing='ij')
    pts = torch.stack([xs, ys, torch.full_like(xs, z)], -1).reshape(-1, 3).double()
    l2i = batch['lidar2image'][0, 0].double()
    ia = batch['img_aug_matrix'][0, 0].double()
    cam = pts @ l2i[:3, :3].T + l2i[:3, 3]
    zc = cam[:, 2]
    uv = cam[:, :2] / zc.clamp(min=1e-5)[:, None]
    uv = uv @ ia[:2, :2].T + ia[:2, 3]
    h, w = batch['img'].shape[-2:]
    ok = (zc > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return ok.reshape(xs.shape)


def probe(model, dataset, label: int, every: int = 10, near: float = 1.0,
          far: float = 15.0) -> dict:
    """Camera-BEV energy at rock cells over that at the other seen cells, per frame."""
    got = {}
    hooks = [model.vtransform.register_forward_hook(lambda _m, _a, o: got.__setitem__('cam', o)),
             model.lidar_encoder.register_forward_hook(
                 lambda _m, _a, o: got.__setitem__('lidar', o))]
    pcr = model.cfg.geometry.point_cloud_range
    ratios, cam_abs, lidar_abs, blank_change, left_share = [], [], [], [], []
    try:
        for i in range(0, len(dataset), every):
            b = collate([dataset[i]])
            with torch.inference_mode():
                model(dict(b, img=torch.zeros_like(b['img'])))
                blank = got['cam'][0].float().clone()
                half = b['img'].clone()
                half[..., :half.shape[-1] // 2] = 0         # the image's left half
                model(dict(b, img=half))
                no_left = got['cam'][0].float().clone()
                model(b)
            cam = got['cam'][0].float()
            blank_change.append(float((cam - blank).norm() / cam.norm().clamp(min=1e-12)))
            left = (cam - no_left).pow(2).sum(0).sqrt()
            cam_abs.append(float(cam.abs().mean()))
            lidar_abs.append(float(got['lidar'][0].abs().mean()))
            nx, ny = cam.shape[-2:]
            sx, sy = (pcr[3] - pcr[0]) / nx, (pcr[4] - pcr[1]) / ny
            gx = (torch.arange(nx) + 0.5) * sx + pcr[0]
            gy = (torch.arange(ny) + 0.5) * sy + pcr[1]
            dist = torch.sqrt(gx[:, None] ** 2 + gy[None] ** 2)
            left_share.append(float(left[:, gy > 0].sum() / left.sum().clamp(min=1e-12)))
            seen = visible_cells(b, gx, gy, 0.0) & (dist >= near) & (dist <= far)
            rock = torch.zeros(nx, ny, dtype=torch.bool)
            for box, lab in zip(b['gt_boxes'][0], b['gt_labels'][0]):
                ix, iy = int((box[0] - pcr[0]) / sx), int((box[1] - pcr[1]) / sy)
                if int(lab) == label and 0 <= ix < nx and 0 <= iy < ny and seen[ix, iy]:
                    rock[ix, iy] = True
            rest = seen & ~rock
            energy = cam.pow(2).sum(0).sqrt()
            frame = []
            for ix, iy in rock.nonzero().tolist():
                # the other seen cells at the same range: LSS spreads fewer pixels per cell
                # farther out, so energy falls with range whatever the scene holds
                ring = rest & ((dist - dist[ix, iy]).abs() <= max(sx, sy))
                if ring.any():
                    frame.append(float(energy[ix, iy] / energy[ring].mean().clamp(min=1e-12)))
            if frame:
                ratios.append(float(np.mean(frame)))
    finally:
        for h in hooks:
            h.remove()
    return {'frames': len(ratios),
            'median_rock_over_other_energy': round(float(np.median(ratios)), 4)
            if ratios else None,
            'camera_bev_change_blank_image': round(float(np.median(blank_change)), 4)
            if blank_change else None,
            'left_half_blank_change_at_left': round(float(np.median(left_share)), 4)
            if left_share else None,
            'mean_abs_camera_bev': round(float(np.mean(cam_abs)), 5) if cam_abs else None,
            'mean_abs_lidar_bev': round(float(np.mean(lidar_abs)), 5) if lidar_abs else None}


def main(argv=None) -> int:
    """Run the tool."""
    p = probe_parser(__doc__, every=10)
    p.add_argument('--class', dest='cls', default='meteor', help='GT class of the rocks')
    p.add_argument('--near', type=float, default=1.0)
    p.add_argument('--far', type=float, default=15.0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = load_deploy(args.checkpoint)
    if args.cls not in model.cfg.class_names:
        print(f'camera_bev_probe: error: class {args.cls!r} not in {model.cfg.class_names}')
        return 1
    ds = build_dataset(model.cfg, args.dataroot, args.version, args.split)
    out = probe(model, ds, model.cfg.class_names.index(args.cls), max(1, args.every),
                args.near, args.far)
    print(json.dumps(dict(out, checkpoint=args.checkpoint, cls=args.cls)))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
