"""``scafusion export``: training checkpoint -> deploy checkpoint (safetensors, no CAM/CATB)."""
import argparse
import sys

from scafusion_core.checkpoint import CheckpointError, load_into, read_torch
from scafusion_core.deploy import config_from_metadata, export_deploy
from scafusion_core.model import SCAFusion


def main(argv=None) -> int:
    """Export ``CKPT`` (a ``scafusion train`` checkpoint) to ``OUT.safetensors``."""
    ap = argparse.ArgumentParser(prog='scafusion export', description=__doc__)
    ap.add_argument('checkpoint', help='training checkpoint (.pt) written by scafusion train')
    ap.add_argument('--out', required=True, help='output .safetensors path')
    ap.add_argument('--half', action='store_true',
                    help='store weights as float16 (the frustum geometry stays float32)')
    args = ap.parse_args(argv)
    if not args.out.endswith('.safetensors'):
        print('scafusion export: --out must end in .safetensors', file=sys.stderr)
        return 2
    try:
        ckpt = read_torch(args.checkpoint)
        if not isinstance(ckpt, dict) or 'model' not in ckpt or 'meta' not in ckpt:
            raise CheckpointError(f'{args.checkpoint}: not a scafusion training checkpoint')
        cfg = config_from_metadata(ckpt['meta'], args.checkpoint)
        model = SCAFusion(cfg, build_training_branches=True)
        load_into(model, ckpt['model'], strict=True, source=args.checkpoint)
    except CheckpointError as exc:
        print(f'scafusion export: {exc}', file=sys.stderr)
        return 2
    n = export_deploy(model, args.out, half=args.half)
    print(f'wrote {args.out}: {n} tensors, preset {cfg.name}, no training-only modules')
    return 0


if __name__ == '__main__':
    sys.exit(main())
