r"""``scafusion ablate``: train and evaluate the paper's Table II rows with one budget.

Example (the lunar-lite table in ``docs/ablation_lunar_lite.md``)::

    scafusion ablate --preset lunar-lite --dataroot data/lunar --version v1.0-lunar \
        --train-split lunar_train --load-from work/stage1/latest.pt \
        --eval-dataroot data/lunar_bench --eval-split lunar_benchmark \
        --classes meteor:25.6,platform:25.6 --yaw-period-pi meteor --yaw-period-pi platform \
        --work-dir work/ablate --max-iters 350 --seed 1 --threads 1 --jobs 2

Every row trains in ``WORK/row_XX`` with the same seed, data, initialisation (``--load-from``),
schedule and budget (``--max-iters`` or ``--epochs``); ``--jobs N`` trains N rows at once, each
in its own process with ``--threads`` torch threads and its log in ``WORK/row_XX.log``. Then
``scafusion eval --checkpoint`` runs every row on the eval split (``--eval-dataroot``, default
the training dataroot) into ``WORK/row_XX/eval``. The summary goes to ``WORK/ablation.md``
(mAP, NDS and per-class AP per row) and ``WORK/ablation.json``.

Reuse: a row whose ``latest.pt`` finished its schedule is not trained again (delete the folder
to retrain) and an interrupted row resumes; a row trained with another budget, batch, learning
rate, seed or initialisation is refused, so the table never mixes budgets. An evaluation is
reused when its folder holds the same eval arguments and is newer than the checkpoint.
"""
import argparse
import concurrent.futures
import json
import os
import subprocess
import sys
from typing import List, Optional, Sequence

from scafusion_core import checkpoint as ckpt_io
from scafusion_core import config as config_mod
from scafusion_core.data.benchmark import NOT_FOR_FITTING
from scafusion_core.eval import bootstrap as bootstrap_mod

ROW_NAMES = {'01': 'BEVFusion', '02': '+CAM', '03': '+CATB', '04': '+SCA', '05': 'CAM+CATB',
             '06': 'CAM+CATB+SCA', '07': 'SCAFusion'}
EVAL_ARGS_FILE = 'ablate_eval_args.json'


def make_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``scafusion ablate``."""
    p = argparse.ArgumentParser(prog='scafusion ablate', description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--preset', default='lunar-lite')
    p.add_argument('--dataroot', required=True, help='training dataroot')
    p.add_argument('--version', required=True)
    p.add_argument('--train-split', required=True)
    p.add_argument('--eval-split', required=True)
    p.add_argument('--eval-dataroot', default=None, help='default: --dataroot')
    p.add_argument('--eval-version', default=None, help='default: --version')
    p.add_argument('--classes', default=None,
                   help='eval classes name:range_m,... (default: the model classes)')
    p.add_argument('--yaw-period-pi', action='append', default=[], metavar='CLASS',
                   help='evaluate the orientation of CLASS modulo pi (repeatable)')
    p.add_argument('--work-dir', required=True)
    p.add_argument('--rows', default=','.join(sorted(config_mod.TABLE2_ROWS)),
                   help='comma list of Table II rows (default: all)')
    budget = p.add_mutually_exclusive_group()
    budget.add_argument('--max-iters', type=int, default=None)
    budget.add_argument('--epochs', type=int, default=None)
    p.add_argument('--batch-size', type=int, default=None)
    p.add_argument('--lr', type=float, default=None)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--threads', type=int, default=None, help='torch threads per training')
    p.add_argument('--jobs', type=int, default=1, help='rows trained at the same time')
    p.add_argument('--device', choices=('cpu', 'cuda'), default='cpu')
    p.add_argument('--amp', action='store_true')
    p.add_argument('--num-workers', type=int, default=0)
    p.add_argument('--load-from', default=None, metavar='CKPT',
                   help='initialise every row from this checkpoint (e.g. the stage-1 model)')
    p.add_argument('--pretrained-swin', default=None,
                   help='backbone init for every row (e.g. a --stage camera checkpoint)')
    p.add_argument('--allow-random-frozen-swin', action='store_true',
                   help='let Mona rows train on a random frozen Swin (no --pretrained-swin; '
                   'refused otherwise, see scafusion train --help)')
    p.add_argument('--precise-bn', type=int, default=0, metavar='N',
                   help='also evaluate every row after recomputing its BatchNorm statistics '
                   'over N training samples (the table then reports that result)')
    p.add_argument('--bootstrap', type=int, default=1000, metavar='N',
                   help='paired bootstrap rounds for the row-vs-baseline intervals (0: none)')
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
                        ('--threads', args.threads), ('--load-from', args.load_from),
                        ('--pretrained-swin', args.pretrained_swin), ('--resume', resume)):
        if value is not None:
            argv += [flag, str(value)]
    if args.amp:
        argv.append('--amp')
    if args.allow_random_frozen_swin:
        argv.append('--allow-random-frozen-swin')
    if args.no_progress:
        argv.append('--no-progress')
    return argv


def _real_paths(value) -> List[str]:
    """Return a path or list of paths (``train --load-from`` takes several) as real paths."""
    if not value:
        return []
    return [os.path.realpath(v) for v in ([value] if isinstance(value, str) else value)]


def _state(path: str, args) -> Optional[bool]:
    """Return True if finished, False if resumable, None if there is no checkpoint.

    Raises ValueError when the checkpoint was trained with another budget or initialisation
    (``--load-from`` / ``--pretrained-swin``) than ``args``.
    """
    if not os.path.isfile(path):
        return None
    ck = ckpt_io.read_torch(path)
    cfg = ck['train_cfg']
    want = {'max_iters': args.max_iters, 'epochs': args.epochs if not args.max_iters else None,
            'batch_size': args.batch_size, 'lr': args.lr, 'seed': args.seed}
    diff = {k: (cfg.get(k), v) for k, v in want.items() if v is not None and cfg.get(k) != v}
    run_cfg = os.path.join(os.path.dirname(path), 'config.json')
    if os.path.isfile(run_cfg):         # the initialisation is in the run's argv
        with open(run_cfg) as f:
            argv = json.load(f).get('argv', {})
        for k in ('load_from', 'pretrained_swin'):
            have, asked = argv.get(k), getattr(args, k)
            if _real_paths(have) != _real_paths(asked):
                diff[k] = (have, asked)
    if diff:
        text = ', '.join(f'{k} {have} (asked {v})' for k, (have, v) in diff.items())
        raise ValueError(f'{path} was trained with another budget: {text}; delete its folder '
                         f'to retrain it')
    return int(ck['iter']) >= int(cfg['max_iters'])


def _train_rows(args, todo: List[tuple]) -> None:
    """Train ``[(row, work, resume), ...]``, ``args.jobs`` at a time."""
    from scafusion_core.training import train as train_mod
    if args.jobs <= 1:
        for row, work, resume in todo:
            print(f'scafusion ablate: row {row} ({ROW_NAMES[row]}): training', file=sys.stderr)
            train_mod.train(train_mod.make_parser().parse_args(
                _train_argv(args, row, work, resume)))
        return

    def one(item):
        row, work, resume = item
        log = f'{work}.log'
        print(f'scafusion ablate: row {row} ({ROW_NAMES[row]}): training, log {log}',
              file=sys.stderr)
        cmd = [sys.executable, '-m', 'scafusion_core.cli', 'train'] + \
            _train_argv(args, row, work, resume)
        with open(log, 'a') as f:
            rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
        if rc != 0:
            raise RuntimeError(f'training row {row} failed (exit {rc}); see {log}')

    with concurrent.futures.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for fut in [pool.submit(one, item) for item in todo]:
            fut.result()


def _eval_argv(args, row: str, latest: str) -> List[str]:
    argv = ['--checkpoint', latest, '--dataroot', args.eval_dataroot or args.dataroot,
            '--version', args.eval_version or args.version, '--split', args.eval_split,
            '--method-name', f'{row} {ROW_NAMES[row]}', '--device', args.device]
    if args.classes:
        argv += ['--classes', args.classes]
    for name in args.yaw_period_pi:
        argv += ['--yaw-period-pi', name]
    return argv


def _evaluate(args, row: str, latest: str, eval_dir: str) -> dict:
    """Evaluate one row (or reuse a current evaluation); return its metrics summary."""
    from scafusion_core.eval import cli as eval_cli
    argv = _eval_argv(args, row, latest)
    summary_path = os.path.join(eval_dir, 'metrics_summary.json')
    args_path = os.path.join(eval_dir, EVAL_ARGS_FILE)
    fresh = False
    if os.path.isfile(summary_path) and os.path.isfile(args_path):
        with open(args_path) as f:
            fresh = json.load(f) == argv and \
                os.path.getmtime(summary_path) >= os.path.getmtime(latest)
    if not fresh:
        rc = eval_cli.main(argv + ['--out', eval_dir])
        if rc != 0:
            raise RuntimeError(f'evaluation of row {row} failed (exit {rc})')
        with open(args_path, 'w') as f:
            json.dump(argv, f)
    with open(summary_path) as f:
        return json.load(f)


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


def _precise_bn_export(args, latest: str, work: str) -> str:
    """``WORK/row_XX/precise_bn.safetensors`` (rebuilt when older than the checkpoint)."""
    from scafusion_core.checkpoint import CheckpointError
    from scafusion_core.training.export import export_training_checkpoint, ExportError
    path = os.path.join(work, 'precise_bn.safetensors')
    if os.path.isfile(path) and os.path.getmtime(path) >= os.path.getmtime(latest):
        return path
    try:
        export_training_checkpoint(latest, path, precise_bn=args.precise_bn,
                                   dataroot=args.dataroot, version=args.version,
                                   split=args.train_split)
    except (CheckpointError, ExportError) as exc:
        raise RuntimeError(f'precise BN export of {latest} failed: {exc}') from exc
    return path


def _bootstrap(args, out: List[dict], class_names: Sequence[str]) -> dict:
    """Paired bootstrap of every row against the baseline row (01, else the first)."""
    from scafusion_core.eval import cli as eval_cli
    argv = _eval_argv(args, out[0]['row'], 'CKPT') + ['--out', '-']
    eargs = eval_cli.make_parser().parse_args(argv)
    eargs.classes = eargs.classes or ','.join(class_names)
    cfg = eval_cli.build_config(eargs)
    results = {f'{r["row"]} {r["name"]}': os.path.join(r['eval_dir'], 'results_nusc.json')
               for r in out}
    ref = next((k for k in results if k.startswith('01 ')), next(iter(results)))
    return eval_cli.bootstrap_results(results, eargs.dataroot, eargs.version, eargs.split, cfg,
                                      args.bootstrap, seed=args.seed, reference=ref)


def _bootstrap_note(boot: dict) -> str:
    pct = 100 * boot['level']
    return (f'Row minus {boot["reference"]}, percentage points, with the {pct:.0f}% '
            f'interval of a paired bootstrap over the {boot["samples"]} eval samples '
            f'({boot["n"]} rounds; consecutive key frames are correlated, so the intervals are '
            f'if anything too narrow):\n')


def run(args) -> List[dict]:
    """Train + evaluate every row; write the table and JSON; return the row summaries."""
    if args.train_split in NOT_FOR_FITTING:
        raise ValueError(f'{args.train_split!r} is held out or validation; do not train on it')
    if args.jobs < 1:
        raise ValueError(f'--jobs must be >= 1, got {args.jobs}')
    rows = _rows(args.rows)
    os.makedirs(args.work_dir, exist_ok=True)
    class_names = config_mod.get_preset(args.preset).class_names
    todo = []
    for row in rows:
        work = os.path.join(args.work_dir, f'row_{row}')
        latest = os.path.join(work, 'latest.pt')
        state = _state(latest, args)
        if not state:
            todo.append((row, work, latest if state is False else None))
    _train_rows(args, todo)
    out, as_trained = [], []
    for row in rows:
        work = os.path.join(args.work_dir, f'row_{row}')
        latest = os.path.join(work, 'latest.pt')
        evaluated = [(latest, os.path.join(work, 'eval'))]
        if args.precise_bn:
            evaluated.append((_precise_bn_export(args, latest, work),
                              os.path.join(work, 'eval_precise_bn')))
        mona, cam, catb, sca = config_mod.TABLE2_ROWS[row]
        for ckpt, eval_dir in evaluated:
            summary = _evaluate(args, row, ckpt, eval_dir)
            rec = {'row': row, 'name': ROW_NAMES[row],
                   'switches': {'use_mona': mona, 'use_cam': cam, 'use_catb': catb,
                                'use_sca': sca},
                   'mAP': summary['mean_ap'], 'NDS': summary['nd_score'],
                   'class_ap': summary.get('mean_dist_aps', {}),
                   'tp_errors': summary.get('tp_errors', {}),
                   'checkpoint': ckpt, 'eval_dir': eval_dir}
            if ckpt == latest:
                as_trained.append(rec)
        out.append(rec)             # the precise-BN result when asked, else as trained
    table = markdown(out, class_names)
    if args.precise_bn:
        table = (f'With precise BN ({args.precise_bn} training samples):\n\n{table}\n'
                 f'As trained (running BatchNorm statistics of training):\n\n'
                 f'{markdown(as_trained, class_names)}')
    boot = None
    if args.bootstrap and len(out) > 1:
        boot = _bootstrap(args, out, class_names)
        table += '\n' + _bootstrap_note(boot) + '\n' + bootstrap_mod.markdown(
            boot, ['mAP', 'NDS'] + [f'AP {c}' for c in class_names])
    budget = (f'{args.max_iters} iterations' if args.max_iters else
              f'{args.epochs} epochs' if args.epochs else 'the preset schedule')
    init = f', init {args.load_from}' if args.load_from else ''
    with open(os.path.join(args.work_dir, 'ablation.md'), 'w') as f:
        f.write(f'# Table II ablation: {args.preset}, train {args.train_split}, eval '
                f'{args.eval_split}, {budget}{init}, seed {args.seed}\n\n{table}')
    with open(os.path.join(args.work_dir, 'ablation.json'), 'w') as f:
        json.dump({'preset': args.preset, 'train_split': args.train_split,
                   'eval_split': args.eval_split, 'budget': budget, 'seed': args.seed,
                   'load_from': args.load_from,
                   'eval': {'dataroot': args.eval_dataroot or args.dataroot,
                            'classes': args.classes, 'yaw_period_pi': args.yaw_period_pi},
                   'precise_bn': args.precise_bn, 'rows': out, 'rows_as_trained': as_trained,
                   'bootstrap': boot}, f, indent=1)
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
