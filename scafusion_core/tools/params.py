"""``scafusion params``: per-module parameter table of a preset (frozen tensors included)."""
import argparse
import json
import sys

from scafusion_core.config import get_preset, PRESETS
from scafusion_core.model import SCAFusion

DEPLOY_MODULES = ('backbone', 'neck', 'vtransform', 'lidar_encoder', 'fuser', 'attention',
                  'bev_backbone', 'bev_neck', 'head')


def count(module) -> int:
    """Sum of ``numel`` over ``module.parameters()``, frozen ones included (the paper's way)."""
    return sum(p.numel() for p in module.parameters()) if module is not None else 0


def parameter_table(preset: str) -> dict:
    """Parameter counts of the full SCAFusion and the BEVFusion baseline of ``preset``."""
    full = SCAFusion(get_preset(preset), build_training_branches=True)
    base = SCAFusion(get_preset(preset, use_mona=False, use_cam=False, use_catb=False,
                                use_sca=False), build_training_branches=False)
    modules = {name: count(getattr(full, name)) for name in DEPLOY_MODULES}
    mona = sum(p.numel() for n, p in full.backbone.named_parameters() if 'mona' in n)
    modules['backbone (of which Mona)'] = mona
    tb = full.training_branches
    frozen_vt = sum(p.numel() for p in full.vtransform.parameters() if not p.requires_grad)
    deploy = sum(count(getattr(full, n)) for n in DEPLOY_MODULES)
    return {
        'preset': preset,
        'modules': modules,
        'vtransform_frozen_parameters': frozen_vt,
        'bevfusion_baseline': count(base),
        'mona': mona,
        'sca': count(full.attention),
        'scafusion_deploy': deploy,
        'training_only': {'cam': count(tb.cam) if tb else 0, 'catb': count(tb.catb) if tb else 0},
        'training_total': count(full),
        'trainable_at_train_time': sum(p.numel() for p in full.parameters() if p.requires_grad),
    }


def main(argv=None) -> int:
    """Print the table (or JSON with ``--json``)."""
    ap = argparse.ArgumentParser(prog='scafusion params', description=__doc__)
    ap.add_argument('--preset', default='nuscenes', choices=sorted(PRESETS))
    ap.add_argument('--json', action='store_true', help='print JSON instead of a table')
    args = ap.parse_args(argv)
    table = parameter_table(args.preset)
    if args.json:
        print(json.dumps(table, indent=2))
        return 0
    w = 34
    print(f'SCAFusion parameters, preset {args.preset} (sum of numel, frozen included)')
    for name, n in table['modules'].items():
        print(f'  {name:<{w}} {n:>14,}')
    for key in ('vtransform_frozen_parameters', 'bevfusion_baseline', 'mona', 'sca',
                'scafusion_deploy'):
        print(f'{key:<{w + 2}} {table[key]:>14,}')
    for key, n in table['training_only'].items():
        print(f'{"training only: " + key:<{w + 2}} {n:>14,}')
    print(f'{"training total":<{w + 2}} {table["training_total"]:>14,}')
    print(f'{"trainable at train time":<{w + 2}} {table["trainable_at_train_time"]:>14,}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
