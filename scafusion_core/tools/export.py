"""``scafusion export``: training checkpoint -> deploy checkpoint, and ONNX graphs.

``--out``: safetensors without CAM/CATB; ``--onnx DIR``: a deploy or training checkpoint ->
the ONNX graphs of its dense parts (:mod:`scafusion_core.onnx_deploy`).
"""
import argparse
import sys

from scafusion_core.checkpoint import CheckpointError
from scafusion_core.training.export import export_training_checkpoint, ExportError


def main(argv=None) -> int:
    """Export ``CKPT`` (a ``scafusion train`` checkpoint) to ``OUT.safetensors``."""
    ap = argparse.ArgumentParser(prog='scafusion export', description=__doc__)
    ap.add_argument('checkpoint', help='training checkpoint (.pt) written by scafusion train')
    ap.add_argument('--out', help='output .safetensors path')
    ap.add_argument('--onnx', metavar='DIR',
                    help='write the dense parts as ONNX graphs (camera branch; BEV trunk + '
                    'head) into DIR (scafusion_core.onnx_deploy); CKPT may be a deploy '
                    'checkpoint (.safetensors)')
    ap.add_argument('--half', action='store_true',
                    help='store weights as float16 (the frustum geometry stays float32)')
    ap.add_argument('--precise-bn', type=int, default=0, metavar='N',
                    help='first recompute the BatchNorm statistics over N training samples '
                    'with the eval-mode forward (scafusion_core.training.precise_bn); needs '
                    '--dataroot / --version / --split')
    ap.add_argument('--dataroot', help='training dataroot of --precise-bn')
    ap.add_argument('--version', help='table folder of --dataroot')
    ap.add_argument('--split', help='split of --dataroot (the training split)')
    ap.add_argument('--num-proposals', type=int, default=None, metavar='K',
                    help='decoder queries stored in the output (default: the checkpoint\'s)')
    ap.add_argument('--small-kernel-classes', default=None, metavar='A,B',
                    help='classes whose heatmap peaks skip the 3x3 local-maximum suppression '
                    "('' = none; default: the checkpoint's); with a deploy CKPT (.safetensors) "
                    'and these two flags only, the file is copied with the new decoding')
    ap.add_argument('--image-size', type=int, nargs=2, metavar=('H', 'W'), default=None,
                    help='with a deploy CKPT (.safetensors) and --resize: copy it reading '
                    'another camera input (the bottom-centre crop of the image resized by '
                    '--resize; the same weights, the frustum rebuilt); measure it before use')
    ap.add_argument('--resize', type=float, default=None,
                    help='camera test resize factor of --image-size')
    args = ap.parse_args(argv)
    if (args.image_size is None) != (args.resize is None):
        ap.error('--image-size and --resize go together')
    if args.image_size is not None:
        if not (args.checkpoint.endswith('.safetensors') and args.out) or args.onnx or any(
                v is not None for v in (args.num_proposals, args.small_kernel_classes)) \
                or args.half or args.precise_bn:
            ap.error('--image-size/--resize copy a deploy checkpoint (.safetensors) to --out '
                     'and take no other option (train on another input with scafusion train '
                     '--image-size/--resize)')
        from scafusion_core.deploy import rewrite_camera_input
        try:
            spec = rewrite_camera_input(args.checkpoint, args.out, args.image_size, args.resize)
        except CheckpointError as exc:
            print(f'scafusion export: {exc}', file=sys.stderr)
            return 2
        print(f'scafusion export: wrote {args.out} (camera input {spec.image_size[0]}x'
              f'{spec.image_size[1]} at resize {spec.resize:g}, the same weights)',
              file=sys.stderr)
        return 0
    small = None if args.small_kernel_classes is None else [
        c.strip() for c in args.small_kernel_classes.split(',') if c.strip()]
    if args.checkpoint.endswith('.safetensors') and args.out and not args.onnx:
        if args.num_proposals is None and small is None:
            ap.error('a deploy checkpoint (.safetensors) is re-exported only with new decoding '
                     'settings: give --num-proposals and/or --small-kernel-classes')
        from scafusion_core.deploy import rewrite_decoding
        try:
            head = rewrite_decoding(args.checkpoint, args.out, args.num_proposals, small)
        except CheckpointError as exc:
            print(f'scafusion export: {exc}', file=sys.stderr)
            return 2
        print(f'scafusion export: wrote {args.out} (head {head})', file=sys.stderr)
        return 0
    if not args.out and not args.onnx:
        ap.error('give --out (deploy checkpoint) and/or --onnx DIR (ONNX graphs)')
    if args.onnx and not args.out:
        return export_onnx_graphs(args.checkpoint, args.onnx)
    if args.precise_bn and not (args.dataroot and args.version):
        ap.error('--precise-bn needs --dataroot and --version (and usually --split)')
    if not args.out.endswith('.safetensors'):
        print('scafusion export: --out must end in .safetensors', file=sys.stderr)
        return 2
    try:
        export_training_checkpoint(args.checkpoint, args.out, half=args.half,
                                   precise_bn=args.precise_bn, dataroot=args.dataroot,
                                   version=args.version, split=args.split)
        if args.num_proposals is not None or small is not None:
            from scafusion_core.deploy import rewrite_decoding
            rewrite_decoding(args.out, args.out, args.num_proposals, small)
    except (CheckpointError, ExportError) as exc:
        print(f'scafusion export: {exc}', file=sys.stderr)
        return 2
    if args.onnx:
        return export_onnx_graphs(args.out, args.onnx)
    return 0


def export_onnx_graphs(checkpoint: str, out_dir: str) -> int:
    """Export the ONNX graphs of ``checkpoint`` and check onnxruntime against PyTorch."""
    import time

    from scafusion_core.deploy import load_deploy
    from scafusion_core.onnx_deploy import (example_batch, export_onnx, OnnxRuntimeDetector,
                                            reference_outputs)
    try:
        model = load_deploy(checkpoint)
    except (CheckpointError, OSError) as exc:
        print(f'scafusion export: {exc}', file=sys.stderr)
        return 2
    batch = example_batch(model.cfg, seed=1)
    t0 = time.perf_counter()
    meta = export_onnx(model, out_dir, batch)
    det = OnnxRuntimeDetector(model, out_dir)
    got = det.raw_outputs(batch)
    ref = reference_outputs(model, batch)
    worst = max(float((ref[k].float() - got[k].float()).abs().max()
                      / ref[k].float().abs().max().clamp_min(1e-12)) for k in got)
    print(f'wrote {out_dir}: {", ".join(meta["graphs"].values())} (preset {meta["preset"]}, '
          f'opset {meta["opset"]}) in {time.perf_counter() - t0:.1f} s; onnxruntime vs '
          f'PyTorch head outputs: max relative difference {worst:.2e}')
    return 0
