r"""``scafusion ablate``: train and evaluate the paper's Table II rows with one budget.

Example::

    scafusion ablate --preset lunar-lite --dataroot data/lunar --version v1.0-lunar \
        --train-split lunar_train --eval-split lunar_val --work-dir work/ablate \
        --rows 01,07 --epochs 8 --threads 2

Every row trains in ``WORK/row_XX`` with the same seed, data, schedule and budget
(``--max-iters`` or ``--epochs``), then ``scafusion eval --checkpoint`` runs on the eval split
into ``WORK/row_XX/eval``. The summary goes to ``WORK/ablation.md`` (mAP, NDS and per-class
AP per row) and ``WORK/ablation.json``. A row whose ``latest.pt`` already finished its schedule
is not trained again (delete the folder to retrain); an interrupted row resumes.
"""
import argparse
import json
import os
import sys
from typing import List, Optional, Sequence

from scafusion_core import checkpoint as ckpt_io
from scafusion_core import config as config_mod
from scafusion_core.data.benchmark import BENCHMARK_SPLIT

ROW_NAMES = {'01': 'BEVFusion', '02': '+CAM', '03': '+CATB', '04': '+SCA', '05': 'CAM+CATB',
             '06': 'CAM+CATB+SCA', '07': 'SCAFusion'}


def make_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``scafusion ablate``."""
    p = argparse.ArgumentParser(prog='scafusion ablate', description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--preset', default='lunar-lite')
    p.add_argument('--dataroot', required=True)
    p.add_argument('--version', required=True)
    p.add_argument('--train-split', required=True)
    p.add_argument('--eval-split', required=True)
    p.add_argument('--work-dir', required=True)
    p.add_argument('--rows', default=','.join(sorted(config_mod.TABLE2_ROWS)),
                   help='comma list of Table II rows (default: all)')
    budget = p.add_mutually_exclusive_group()
    budget.add_argument('--max-iters', type=int, default=None)
    budget.add_argument('--epochs', type=int, default=None)
    p.add_argument('--batch-size', type=int, default=None)
    p.add_argument('--lr', type=float, default=None)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--threads', type=int, default=None)
    p.add_argument('--device', choices=('cpu', 'cuda'), default='cpu')
    p.add_argument('--amp', action='store_true')
    p.add_argument('--num-workers', type=int, default=0)
    p.add_argument('--pretrained-swin', default=None,
                   help='backbone init for every row (e.g. a --stage camera checkpoint)')
    p.add_argument('--no-progress', action='store_true')
    return p


def _rows(text: str) -> List[str]:
    rows = [r.strip().zfill(2) for r in text.split(',') if r.strip()]
    bad = [r for r in rows if r not in config_mod.TABLE2_ROWS]
    if bad or not rows:
        raise ValueError(f'unknown Table II rows {bad}; choose from '
                         f'{sorted(config_mod.TABLE2_ROWS)}')
    return rows


def _train_argv(args, row: str, work: str, resume: Optional[str]) -> List[str]:
    argv = ['--preset', args.preset, '--dataroot', args.dataroot, '--version', args.version,
            '--split', args.train_split, '--work-dir', work, '--row', row, '--seed',
            str(args.seed), '--device', args.device, '--num-workers', str(args.num_workers)]
    for flag, value in (('--max-iters', args.max_iters), ('--epochs', args.epochs),
                        ('--batch-size', args.batch_size), ('--lr', args.lr),
                        ('--threads', args.threads), ('--pretrained-swin', args.pretrained_swin),
                        ('--resume', resume)):
        if value is not None:
            argv += [flag, str(value)]
    if args.amp:
        argv.append('--amp')
    if args.no_progress:
        argv.append('--no-progress')
    return argv


def _finished(path: str) -> Optional[bool]:
    """Return True if finished, False if resumable, None if there is no checkpoint."""
    if not os.path.isfile(path):
        return None
    ck = ckpt_io.read_torch(path)
    return int(ck['iter']) >= int(ck['train_cfg']['max_iters'])


def markdown(rows: List[dict], class_names: Sequence[str]) -> str:
    """Return the ablation table (mAP / NDS / per-class AP in percent)."""
    head = ['Row', 'Name', 'Mona', 'CAM', 'CATB', 'SCA', 'mAP', 'NDS'] + \
        [f'AP {c}' for c in class_names]
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in rows:
        marks = ['x' if r['switches'][k] else '' for k in ('use_mona', 'use_cam', 'use_catb',
                                                           'use_sca')]
        vals = [f'{100 * r["mAP"]:.2f}', f'{100 * r["NDS"]:.2f}'] + \
            [f'{100 * r["class_ap"].get(c, float("nan")):.2f}' for c in class_names]
        lines.append('| ' + ' | '.join([r['row'], r['name']] + marks + vals) + ' |')
    return '\n'.join(lines) + '\n'


def run(args) -> List[dict]:
    """Train + evaluate every row; write the table and JSON; return the row summaries."""
    from scafusion_core.eval import cli as eval_cli
    from scafusion_core.training import train as train_mod
    if BENCHMARK_SPLIT in (args.train_split,):
        raise ValueError(f'{BENCHMARK_SPLIT!r} is held out; do not train on it')
    rows = _rows(args.rows)
    os.makedirs(args.work_dir, exist_ok=True)
    out = []
    class_names = config_mod.get_preset(args.preset).class_names
    for row in rows:
        work = os.path.join(args.work_dir, f'row_{row}')
        latest = os.path.join(work, 'latest.pt')
        state = _finished(latest)
        if not state:
            print(f'scafusion ablate: row {row} ({ROW_NAMES[row]}): training', file=sys.stderr)
            targs = train_mod.make_parser().parse_args(
                _train_argv(args, row, work, latest if state is False else None))
            train_mod.train(targs)
        eval_dir = os.path.join(work, 'eval')
        argv = ['--checkpoint', latest, '--dataroot', args.dataroot, '--version', args.version,
                '--split', args.eval_split, '--out', eval_dir, '--method-name',
                f'{row} {ROW_NAMES[row]}', '--device', args.device]
        rc = eval_cli.main(argv)
        if rc != 0:
            raise RuntimeError(f'evaluation of row {row} failed (exit {rc})')
        with open(os.path.join(eval_dir, 'metrics_summary.json')) as f:
            summary = json.load(f)
        mona, cam, catb, sca = config_mod.TABLE2_ROWS[row]
        out.append({'row': row, 'name': ROW_NAMES[row],
                    'switches': {'use_mona': mona, 'use_cam': cam, 'use_catb': catb,
                                 'use_sca': sca},
                    'mAP': summary['mean_ap'], 'NDS': summary['nd_score'],
                    'class_ap': summary.get('mean_dist_aps', {}),
                    'tp_errors': summary.get('tp_errors', {}),
                    'checkpoint': latest, 'eval_dir': eval_dir})
    table = markdown(out, class_names)
    budget = (f'{args.max_iters} iterations' if args.max_iters else
              f'{args.epochs} epochs' if args.epochs else 'the preset schedule')
    with open(os.path.join(args.work_dir, 'ablation.md'), 'w') as f:
        f.write(f'# Table II ablation: {args.preset}, train {args.train_split}, eval '
                f'{args.eval_split}, {budget}, seed {args.seed}\n\n{table}')
    with open(os.path.join(args.work_dir, 'ablation.json'), 'w') as f:
        json.dump({'preset': args.preset, 'train_split': args.train_split,
                   'eval_split': args.eval_split, 'budget': budget, 'seed': args.seed,
                   'rows': out}, f, indent=1)
    print(table)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``scafusion ablate``; return the exit code."""
    args = make_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        run(args)
    except (ValueError, FileNotFoundError, ckpt_io.CheckpointError, RuntimeError) as e:
        print(f'scafusion ablate: error: {e}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
