"""``scafusion refine``: fit the point score refiner of a trained detector; write a deploy file.

The detector stays frozen. Its proposals on ``--split`` (the training split: the benchmark
and validation scenes are never used) are labelled by greedy matching to the GT that the
detector's own GT rule keeps (``data.gt_filter`` of its file: ``seen`` for the lunar presets,
a LiDAR point in the merged sweeps or enough visible camera pixels; ``lidar`` for nuScenes,
the devkit's), and one MLP per ``--classes`` class learns the refined score from the
points around each box (:mod:`scafusion_core.models.heads.point_refine`). The output is a
deploy checkpoint (detector + refiner) that eval, export, replay and the node load as any
other.

``--dataroot`` may be repeated (more simulated scenes than one conversion holds): the
proposals of every dataroot are pooled. ``--split`` is then given once (for all) or once per
dataroot. ``--num-proposals K`` changes the detector's query count (TransFusion
``num_proposals``) before the proposals are collected; the output file keeps ``K``.
"""
import argparse
import sys
import time

from scafusion_core.checkpoint import CheckpointError
from scafusion_core.data.benchmark import check_fitting_scenes, NOT_FOR_FITTING
from scafusion_core.models.heads.point_refine import PointRefineConfig
from scafusion_core.training.refine import refine_checkpoint, RefineFitConfig


def main(argv=None) -> int:
    """Fit a refiner for ``CKPT`` on ``--dataroot`` / ``--split`` and write ``--out``."""
    ap = argparse.ArgumentParser(prog='scafusion refine', description=__doc__)
    ap.add_argument('checkpoint', help='detector: deploy (.safetensors) or training (.pt) file')
    ap.add_argument('--dataroot', required=True, action='append',
                    help='nuScenes-format training dataroot (repeat to pool several)')
    ap.add_argument('--version', required=True, help='table folder of --dataroot')
    ap.add_argument('--split', action='append',
                    help='split of --dataroot (default: every sample); once, or once per '
                         '--dataroot')
    ap.add_argument('--num-proposals', type=int,
                    help="detector queries (default: the checkpoint's); kept in --out")
    ap.add_argument('--out', required=True, help='output deploy file (.safetensors)')
    ap.add_argument('--classes', default='meteor',
                    help='comma list of classes to rescore (default: meteor)')
    ap.add_argument('--match-distance', type=float, default=1.0,
                    help='BEV centre distance (m) at which a proposal counts as a hit')
    ap.add_argument('--epochs', type=int, default=30)
    ap.add_argument('--ensemble', type=int, default=3,
                    help='MLPs per class, fitted with seeds SEED, SEED+1, ... (averaged)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--threads', type=int, default=0,
                    help='torch CPU threads (0: torch default)')
    dtype = ap.add_mutually_exclusive_group()
    dtype.add_argument('--half', dest='half', action='store_true', default=None,
                       help='store float16 (default: as the input file)')
    dtype.add_argument('--float32', dest='half', action='store_false')
    ap.add_argument('--quiet', action='store_true', help='no progress bar')
    args = ap.parse_args(argv)
    if not args.out.endswith('.safetensors'):
        ap.error('--out must end in .safetensors')
    classes = tuple(c for c in args.classes.split(',') if c)
    if not classes:
        ap.error('--classes is empty')
    if args.epochs < 1 or args.ensemble < 1 or args.match_distance <= 0:
        ap.error('--epochs and --ensemble must be >= 1 and --match-distance > 0')
    if args.num_proposals is not None and args.num_proposals < 1:
        ap.error('--num-proposals must be >= 1')
    splits = args.split or [None]
    if len(splits) == 1:
        splits = splits * len(args.dataroot)
    elif len(splits) != len(args.dataroot):
        ap.error(f'--split given {len(splits)} times for {len(args.dataroot)} --dataroot: '
                 'give it once or once per --dataroot')
    held = sorted(set(splits) & set(NOT_FOR_FITTING))
    if held:
        ap.error(f'{held[0]!r} is held out or validation (benchmark / confirmation scenes, or '
                 'the split choices are made on); fit on a training split')
    import torch
    if args.threads:
        torch.set_num_threads(args.threads)

    from scafusion_core.data.dataset import build_dataset

    def dataset_fn(cfg):
        parts = [build_dataset(cfg, root, args.version, split)
                 for root, split in zip(args.dataroot, splits)]
        for part in parts:
            check_fitting_scenes(part.scenes_read(), part.splits, 'scafusion refine')
        return parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)

    t0 = time.perf_counter()
    try:
        summary = refine_checkpoint(
            args.checkpoint, dataset_fn, args.out,
            PointRefineConfig(classes=classes, ensemble=args.ensemble),
            RefineFitConfig(match_distance=args.match_distance, epochs=args.epochs,
                            seed=args.seed),
            half=args.half, progress=not args.quiet, num_proposals=args.num_proposals,
            provenance=', '.join(f'{root} {args.version} {split or "all"}'
                                 for root, split in zip(args.dataroot, splits))
            + f'; seed {args.seed}, {args.epochs} epochs')
    except (CheckpointError, OSError, KeyError, ValueError) as exc:
        print(f'scafusion refine: {exc}', file=sys.stderr)
        return 2
    warns = summary.pop('warnings', [])
    print(f'refine: {summary} in {time.perf_counter() - t0:.0f} s')
    for line in warns:              # again at the end, where it is seen
        print(f'scafusion refine: warning: {line}', file=sys.stderr)
    return 0
