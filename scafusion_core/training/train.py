r"""``scafusion train``: train a preset on a nuScenes-format dataroot.

Example (lunar-lite on a ``scafusion bag2nus`` dataroot)::

    scafusion train --preset lunar-lite --dataroot data/lunar --version v1.0-lunar \
        --split lunar_train --work-dir work/lite --epochs 8 --batch-size 2 --threads 2

Outputs in ``--work-dir``: ``latest.pt`` (after every epoch, every ``--ckpt-interval``
iterations and at the end) and ``epoch_N.pt``, each ``{'model', 'optimizer', 'scheduler',
'scaler', 'epoch', 'iter', 'rng', 'meta', 'train_cfg', 'yaw_period_pi'}`` (``meta`` =
:func:`scafusion_core.deploy.config_metadata`, so ``scafusion export`` / ``scafusion eval
--checkpoint`` rebuild the model); ``log.jsonl`` (one line per iteration: every loss by name,
``loss/<branch>/<name>``, ``loss`` = their sum, the statistics as ``stat/<branch>/<name>``,
``lr``, ``grad_norm``, ``time`` and ``data_time`` in seconds); ``config.json``. A progress
bar with loss and speed goes to stderr.

Recipe (spec 3.11): AdamW (``--lr``, weight decay from the preset) over the parameters with
``requires_grad`` only, gradient clipping at 35, linear warm-up (ratio 1/3) then cosine to
``min_lr_ratio`` 1e-3 as a plain ``LambdaLR`` stepped every iteration over ``--max-iters`` or
``--epochs`` x iterations per epoch. ``--amp`` (CUDA only): ``torch.autocast`` fp16 with a
``GradScaler`` (growth interval 2000). ``--resume CKPT`` continues exactly (weights, optimiser,
schedule, scaler, RNG states and the data order inside the epoch); ``--stop-after N`` ends
this run after N iterations without changing the schedule (time-sliced jobs).

Resume keeps the saved schedule: without ``--max-iters`` / ``--epochs`` the run finishes the
length it was started with. A different length extends (or shortens) it by one rule: from
the resume iteration a new cosine starts at the learning rate reached and ends on the floor at
the new length, so the learning rate has no jump (:mod:`scafusion_core.training.schedule`);
a change inside the warm-up, a length not past the resume iteration, or a different ``--lr``
is refused with the reason.

Multi-process: ``torchrun --nproc_per_node N -m scafusion_core.cli train ...`` (see
:mod:`scafusion_core.training.distributed`); ``--batch-size`` is per process.

The recipe (the paper's stages; ``scafusion train --help`` prints it as well): ``RECIPE``.
A frozen, randomly initialised camera backbone (Mona on, or ``--freeze-backbone``, without
``--pretrained-swin`` or a ``--load-from`` that holds the Swin) is refused unless
``--allow-random-frozen-swin`` says it is meant: only the adapters and the rest would train, on
random camera features. ``--stage camera`` switches Mona off (the whole Swin trains); ``--stage
full`` needs ``--pretrained-swin``, switches Mona on and freezes every non-Mona Swin weight.
"""
import argparse
import dataclasses
import json
import math
import os
import random
import sys
import time
from typing import Dict, Optional, Sequence

import numpy as np
import torch

from scafusion_core import checkpoint as ckpt_io
from scafusion_core import config as config_mod
from scafusion_core.allocator import retain_freed_memory
from scafusion_core.data.benchmark import check_fitting_scenes, NOT_FOR_FITTING
from scafusion_core.data.collate import collate, to_device
from scafusion_core.data.dataset import build_dataset
from scafusion_core.data.input_spec import dataroot_image_sizes, InputSpec
from scafusion_core.deploy import config_from_metadata, config_metadata, SWITCHES
from scafusion_core.model import SCAFusion
from scafusion_core.models.losses import TrainingOutput
from scafusion_core.models.mona import LINEAR_INITS
from scafusion_core.progress import LineGuard
from scafusion_core.training import distributed as dist_mod
from scafusion_core.training.schedule import build_scheduler, extend_schedule
from scafusion_core.training_only.image_pretrain import ImagePretrainer, perspective_config

CKPT_FORMAT = 'scafusion-train-1'

# The recipe of the shipped model (scafusion_core/weights/MODEL_CARD.md has every stage and
# the data commands); printed by ``scafusion train --help`` and quoted by the README.
RECIPE = '''recipe (the shipped lunar-lite model; every stage, data and timing: MODEL_CARD.md):
  Mona needs a pretrained Swin and none can be downloaded here, so train in two stages.
  1. camera backbone: BEVFusion (row 01, or --stage camera), the whole Swin trains:
     scafusion train --preset lunar-lite --row 01 --dataroot data/lunar --version v1.0-lunar \\
         --split lunar_train --work-dir work/r15/stage1 --max-iters 600 --threads 2 --seed 0
  2. SCAFusion (row 07): Swin from stage 1 and frozen, Mona / SCA / CAM / CATB train:
     scafusion train --preset lunar-lite --row 07 --stage full \\
         --pretrained-swin work/r15/stage1/latest.pt --load-from work/r15/stage1/latest.pt \\
         --dataroot data/lunar --version v1.0-lunar --split lunar_train \\
         --work-dir work/r15/scafusion --max-iters 1200 --threads 1 --seed 1
     (the shipped model ran three more such cycles from the last checkpoint at half the
     learning rate each: MODEL_CARD.md stages 3-5)
  3. deploy file: scafusion export work/r15/scafusion/latest.pt --out model.safetensors --half
  4. the shipped model (stop 18): one more row-07 cycle from that file on GT that some sensor
     saw (the lunar presets' 'seen' targets; data with per-sensor GT, docs/simulator.md),
     800 iterations at lr 2.5e-4, exported, then decoded with 256 queries and no local-max
     suppression of rock peaks:
     scafusion train --preset lunar-lite --row 07 --stage full \\
         --pretrained-swin model.safetensors --load-from model.safetensors \\
         --dataroot data/lunar18 --version v1.0-lunar --split lunar_train \\
         --work-dir work/seen --max-iters 800 --threads 1 --lr 2.5e-4 --seed 5
     scafusion export work/seen/latest.pt --out seen.safetensors --half
     scafusion export seen.safetensors --out lunar_lite.safetensors --num-proposals 256 \\
         --small-kernel-classes meteor
  optional second stage on the frozen detector, the point score refiner (the stop-17 file
  had one; the shipped file has none, docs/detection_quality.md):
     scafusion refine model.safetensors --dataroot data/lunar --version v1.0-lunar \\
         --split lunar_train --out model_refined.safetensors
  Mona on without --pretrained-swin (or a --load-from holding the Swin) would freeze a random
  backbone: refused unless --allow-random-frozen-swin.
  Multi-process: torchrun --nproc_per_node N -m scafusion_core.cli train ... (--batch-size is
  per process).'''


# ---------------------------------------------------------------------------- config
def make_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``scafusion train``."""
    p = argparse.ArgumentParser(prog='scafusion train', description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=RECIPE)
    p.add_argument('--preset', required=True, help=f'one of {sorted(config_mod.PRESETS)}')
    p.add_argument('--dataroot', required=True, help='nuScenes-format dataroot')
    p.add_argument('--version', required=True, help='table folder, e.g. v1.0-lunar')
    p.add_argument('--split', default=None, help='split of <version>/splits.json '
                   '(default: every sample)')
    p.add_argument('--work-dir', required=True, help='checkpoints and log go here')
    p.add_argument('--epochs', type=int, default=None, help='default: the preset')
    p.add_argument('--batch-size', type=int, default=None, help='per process; default: preset')
    p.add_argument('--lr', type=float, default=None, help='default: the preset')
    p.add_argument('--max-iters', type=int, default=None,
                   help='schedule length in iterations (overrides --epochs)')
    p.add_argument('--stop-after', type=int, default=None,
                   help='stop this run after N iterations (schedule unchanged)')
    p.add_argument('--resume', default=None, metavar='CKPT', help='continue a training run')
    p.add_argument('--load-from', default=None, metavar='CKPT', nargs='+',
                   help='initialise matching weights from checkpoints (not the optimiser); '
                   'with several, later files win where they share a tensor (e.g. a detector '
                   'file, then a --stage image checkpoint for the Swin and neck)')
    p.add_argument('--row', default=None, choices=sorted(config_mod.TABLE2_ROWS),
                   help="the paper's Table II row (switch set)")
    for name in ('mona', 'cam', 'catb', 'sca'):
        p.add_argument(f'--no-{name}', action='store_true', help=f'switch {name.upper()} off')
    p.add_argument('--object-point-dropout', type=float, default=None, metavar='P',
                   help='probability that a camera-seen GT box loses its LiDAR points in a '
                        'training sample (per-object modality dropout; default: the preset, 0)')
    p.add_argument('--sweeps', type=int, default=None,
                   help='past LiDAR sweeps fused with each key frame (default: the preset); '
                   'stored in the checkpoint, so eval and export read the same')
    p.add_argument('--image-size', type=int, nargs=2, metavar=('H', 'W'), default=None,
                   help='camera model input (H W, multiples of 32) after the resize and the '
                        "bottom-centre crop (default: the preset's); with --resize; stored in "
                        'the checkpoint, so eval, export and the node read the same')
    p.add_argument('--resize', type=float, default=None,
                   help="camera test resize factor for --image-size (default: the preset's); "
                        'training samples around it with the preset\'s relative spread')
    p.add_argument('--no-yaw-canonical', action='store_true',
                   help="regress GT yaw over the full circle (drop the preset's "
                   'yaw_period_pi classes; an ablation)')
    p.add_argument('--pretrained-swin', default=None, metavar='CKPT',
                   help='backbone weights: a training checkpoint of this project or a Swin file')
    p.add_argument('--freeze-backbone', action='store_true',
                   help='freeze every non-Mona Swin weight')
    p.add_argument('--catb-weight', type=float, default=None, metavar='W',
                   help="scale of every CATB loss (default: the preset's, 0.05 as the spec); "
                   'the camera-only branch trains the camera BEV through it')
    p.add_argument('--depth-loss-weight', type=float, default=None, metavar='W',
                   help='supervise the view transform\'s depth with the LiDAR depth image '
                   '(BEVDepth\'s loss, training only; default 0 = off, the spec\'s recipe): '
                   'scafusion_core/training_only/depth_supervision.py')
    p.add_argument('--depth-input-dropout', type=float, default=None, metavar='P',
                   help='in training, hide each feature cell\'s LiDAR depth from the view '
                   'transform\'s depth net with probability P (the depth loss still uses it), '
                   'so that depth is learned from the image where the LiDAR has no point; '
                   'default 0 (off)')
    p.add_argument('--lidar-dropout', type=float, default=None, metavar='P',
                   help='in training, zero a sample\'s LiDAR BEV and hide its LiDAR depth from '
                   'the depth net with probability P (the targets stay: the head must find the '
                   'boxes from the camera); default 0 (off)')
    p.add_argument('--camera-dropout', type=float, default=None, metavar='P',
                   help='in training, blank each image (black, as tools/blank_camera.py) with '
                   'probability P; the LiDAR, its depth input and the targets (camera-only '
                   'ones included) stay. On the lunar recipe 0.3 raised the false positives, '
                   'with either --camera-dropout-targets (docs/detection_quality.md); '
                   'default 0 (off)')
    p.add_argument('--camera-dropout-targets', choices=('all', 'lidar'), default=None,
                   help='with --camera-dropout: what a sample whose images are all blanked '
                   'keeps of its targets: all (default) or only those with a LiDAR point '
                   'inside (its camera-only boxes are no positives then)')
    p.add_argument('--train-backbone', action='store_true',
                   help='train every Swin weight as well, Mona on (with --stage full: the '
                   'adapters and the backbone train together); the recipe freezes the Swin '
                   'because Mona assumes a pretrained one, which this project trains itself')
    p.add_argument('--allow-random-frozen-swin', action='store_true',
                   help='accept a frozen camera backbone that is randomly initialised (Mona on '
                   'or --freeze-backbone without --pretrained-swin; refused otherwise)')
    p.add_argument('--mona-init', choices=LINEAR_INITS, default=None,
                   help="Mona Linear init: 'trunc_normal' (default: std 0.02, zero bias, as "
                   "the Mona reference code) or 'torch' (PyTorch's default, as SCAFusion's code)")
    p.add_argument('--stage', choices=('camera', 'full', 'image'), default=None,
                   help='recipe stage: camera (Mona off, the whole Swin trains) or full (Mona '
                   'on, needs --pretrained-swin; the Swin is frozen); see the recipe below. '
                   'image: pretrain the camera stream alone (Swin + neck, Mona off) on '
                   'image-plane targets, the projected GT centres and their depth '
                   '(scafusion_core/training_only/image_pretrain.py); no view transform, '
                   'LiDAR branch or BEV, and a fraction of a detector iteration\'s cost. '
                   'With --freeze-backbone only the neck and head train: a probe of what '
                   'a Swin\'s features hold')
    p.add_argument('--device', choices=('cpu', 'cuda'), default='cpu')
    p.add_argument('--amp', action='store_true', help='mixed precision (CUDA only)')
    p.add_argument('--sync-bn', action='store_true', help='SyncBatchNorm under DDP (CUDA)')
    p.add_argument('--find-unused-parameters', action='store_true',
                   help='DDP find_unused_parameters (only for configs that need it)')
    p.add_argument('--num-workers', type=int, default=0)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--threads', type=int, default=None, help='torch CPU threads')
    p.add_argument('--ckpt-interval', type=int, default=0,
                   help='also write latest.pt every N iterations (0: epochs only)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    return p


def config_from_args(args) -> config_mod.SCAFusionConfig:
    """Preset + Table II row / switches + stage + train overrides -> config."""
    off = {f'use_{n}': False for n in ('mona', 'cam', 'catb', 'sca') if getattr(args, f'no_{n}')}
    if args.row and off:
        raise ValueError('--row and --no-* switches are exclusive')
    if args.row:
        mona, cam, catb, sca = config_mod.TABLE2_ROWS[args.row]
        switches = dict(use_mona=mona, use_cam=cam, use_catb=catb, use_sca=sca)
    else:
        switches = off
    if args.train_backbone and args.freeze_backbone:
        raise ValueError('--train-backbone and --freeze-backbone are exclusive')
    if args.stage in ('camera', 'image'):
        switches['use_mona'] = False
    elif args.stage == 'full':
        if switches.get('use_mona', True) is False:
            raise ValueError('--stage full trains Mona; it cannot be switched off')
        if not args.pretrained_swin and not args.resume:
            raise ValueError('--stage full needs --pretrained-swin (the stage-1 checkpoint)')
        switches['use_mona'] = True
    cfg = config_mod.get_preset(args.preset, **switches)
    over = {k: v for k, v in (('lr', args.lr), ('epochs', args.epochs),
                              ('batch_size', args.batch_size)) if v is not None}
    cfg.train = dataclasses.replace(cfg.train, **over)
    if args.object_point_dropout is not None:
        if not 0.0 <= args.object_point_dropout <= 1.0:
            raise ValueError(f'--object-point-dropout must be in [0, 1], got '
                             f'{args.object_point_dropout}')
        cfg.data = dataclasses.replace(cfg.data, object_point_dropout=args.object_point_dropout)
    if args.catb_weight is not None:
        if not args.catb_weight >= 0.0:
            raise ValueError(f'--catb-weight must be >= 0, got {args.catb_weight}')
        cfg.catb = dataclasses.replace(cfg.catb, weight=float(args.catb_weight))
    if args.depth_loss_weight is not None:
        if not args.depth_loss_weight >= 0.0:
            raise ValueError(f'--depth-loss-weight must be >= 0, got {args.depth_loss_weight}')
        cfg.depth_supervision = dataclasses.replace(cfg.depth_supervision,
                                                    weight=float(args.depth_loss_weight))
    if args.depth_input_dropout is not None:
        if not 0.0 <= args.depth_input_dropout < 1.0:
            raise ValueError(f'--depth-input-dropout must be in [0, 1), got '
                             f'{args.depth_input_dropout}')
        cfg.depth_supervision = dataclasses.replace(
            cfg.depth_supervision, input_dropout=float(args.depth_input_dropout))
    if args.lidar_dropout is not None:
        if not 0.0 <= args.lidar_dropout < 1.0:
            raise ValueError(f'--lidar-dropout must be in [0, 1), got {args.lidar_dropout}')
        cfg.modality_dropout = dataclasses.replace(cfg.modality_dropout,
                                                   lidar=float(args.lidar_dropout))
    if args.camera_dropout is not None:
        if not 0.0 <= args.camera_dropout < 1.0:
            raise ValueError(f'--camera-dropout must be in [0, 1), got {args.camera_dropout}')
        cfg.modality_dropout = dataclasses.replace(cfg.modality_dropout,
                                                   camera=float(args.camera_dropout))
    if args.camera_dropout_targets is not None:
        cfg.modality_dropout = dataclasses.replace(cfg.modality_dropout,
                                                   camera_targets=args.camera_dropout_targets)
    if args.sweeps is not None:
        if args.sweeps < 0:
            raise ValueError(f'--sweeps must be >= 0, got {args.sweeps}')
        cfg.data = dataclasses.replace(cfg.data, sweeps=args.sweeps)
    if args.image_size is not None or args.resize is not None:
        cfg = config_mod.with_camera_input(
            cfg, args.image_size if args.image_size is not None else cfg.data.image_size,
            args.resize if args.resize is not None else cfg.data.resize_test)
    if args.no_yaw_canonical:
        cfg.data = dataclasses.replace(cfg.data, yaw_period_pi=())
    if args.mona_init:
        cfg.backbone = dataclasses.replace(cfg.backbone, mona_cfg=dataclasses.replace(
            cfg.backbone.mona_cfg, linear_init=args.mona_init))
    return cfg


# ---------------------------------------------------------------------------- weights
def load_backbone(backbone: torch.nn.Module, path: str) -> Dict[str, list]:
    """Load Swin weights from a training / deploy checkpoint of this project or a Swin file.

    Missing Mona weights are expected (a Mona-free source); any other missing or unexpected
    key raises :class:`~scafusion_core.checkpoint.CheckpointError`.
    """
    if path.endswith('.safetensors'):
        state, _ = ckpt_io.read_safetensors(path)
        src = state
    else:
        src = ckpt_io.read_torch(path)
        if isinstance(src, dict) and 'model' in src and 'meta' in src:
            state = src['model']
        else:
            state = None
    if state is not None:
        sd = {k[len('backbone.'):]: v for k, v in state.items() if k.startswith('backbone.')}
        if not sd:
            raise ckpt_io.CheckpointError(f'{path} holds no backbone.* weights')
        try:
            res = backbone.load_state_dict(sd, strict=False)
        except RuntimeError as exc:
            raise ckpt_io.CheckpointError(f'{path}: {exc}') from exc
        report = {'missing': sorted(res.missing_keys), 'unexpected': sorted(res.unexpected_keys)}
    else:
        from scafusion_core.convert.swin import load_swin_checkpoint
        report = load_swin_checkpoint(backbone, src)
    bad = [k for k in report['missing'] if 'mona' not in k and not k.startswith('norm')]
    if bad or report['unexpected']:
        raise ckpt_io.CheckpointError(
            f'{path} does not match the backbone: missing {bad[:10]}, '
            f'unexpected {report["unexpected"][:10]}')
    return report


def load_model_weights(model: torch.nn.Module, path: str) -> Dict[str, list]:
    """Initialise every matching weight from a checkpoint (``--load-from``); named report."""
    if path.endswith('.safetensors'):
        state, _ = ckpt_io.read_safetensors(path)
    else:
        src = ckpt_io.read_torch(path)
        state = src['model'] if isinstance(src, dict) and 'model' in src else src
    # the view transform's frustum is the camera input's pixel grid, not a learned weight: a
    # source trained on another input size (--image-size) keeps the model's own
    own = model.state_dict()
    state = {k: v for k, v in state.items()
             if not (k.endswith('vtransform.frustum') and k in own and v.shape != own[k].shape)}
    report = ckpt_io.load_into(model, state, strict=False, source=path)
    if report['shape_mismatch']:
        raise ckpt_io.CheckpointError(f'{path}: shape mismatch {report["shape_mismatch"][:5]}')
    return report


def check_backbone_init(model: torch.nn.Module, cfg: config_mod.SCAFusionConfig) -> None:
    """Refuse a frozen camera backbone that no checkpoint initialised (ValueError with the fix).

    Call it only when neither ``--pretrained-swin`` nor ``--load-from`` loaded Swin weights.
    """
    frozen = [n for n, p in model.backbone.named_parameters()
              if not p.requires_grad and 'mona' not in n]
    if not frozen:
        return
    n_train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    n_all = sum(p.numel() for p in model.parameters())
    why = 'Mona on' if cfg.use_mona else '--freeze-backbone'
    raise ValueError(
        f'the camera backbone would be frozen ({why}: {len(frozen)} Swin tensors) and randomly '
        f'initialised (no --pretrained-swin): only {n_train:,} of {n_all:,} parameters would '
        'train, on random camera features. Train the two stages of the recipe (scafusion '
        'train --help): first --row 01 (or --stage camera) --work-dir work/stage1, then '
        '--row 07 --stage full --pretrained-swin work/stage1/latest.pt --load-from '
        'work/stage1/latest.pt; or --no-mona to train the whole Swin; or add '
        '--allow-random-frozen-swin if a random frozen backbone is meant (an ablation)')


def build_optimizer(model: torch.nn.Module, tcfg) -> torch.optim.AdamW:
    """Build AdamW over the parameters with ``requires_grad`` (frozen ones are left out)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError('no trainable parameters')
    return torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)


# ---------------------------------------------------------------------------- RNG
def get_rng_state() -> dict:
    """Torch, CUDA, numpy and Python RNG states (``weights_only``-loadable types only)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {'torch': torch.get_rng_state(),
             'numpy': {'kind': kind, 'keys': torch.from_numpy(keys.astype(np.int64)),
                       'pos': int(pos), 'has_gauss': int(has_gauss), 'cached': float(cached)},
             'python': random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state['cuda'] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Inverse of :func:`get_rng_state`."""
    torch.set_rng_state(state['torch'])
    n = state['numpy']
    np.random.set_state((n['kind'], n['keys'].numpy().astype(np.uint32), n['pos'],
                         n['has_gauss'], n['cached']))
    py = state['python']
    random.setstate((py[0], tuple(py[1]), py[2]))
    if 'cuda' in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state['cuda'])


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and Python."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2 ** 32))
    random.seed(seed)


# ---------------------------------------------------------------------------- I/O
def save_checkpoint(path: str, state: dict) -> None:
    """Write ``state`` atomically (temporary file + rename)."""
    tmp = path + '.tmp'
    torch.save(state, tmp)
    os.replace(tmp, path)


class Progress:
    """A one-line progress bar on stderr: iteration, loss, speed and ETA."""

    def __init__(self, total: int, start: int = 0, enabled: bool = True, width: int = 24):
        self.total, self.enabled, self.width = max(int(total), 1), enabled, width
        self.stream = sys.stderr
        self.tty = self.stream.isatty()
        self.start = start
        self.t0 = time.time()
        # on a terminal, other stderr text (warnings, log lines) ends the bar's line first
        self.guard = LineGuard.install(self.stream) if enabled and self.tty else None

    def update(self, it: int, loss: float, sec_per_iter: float) -> None:
        """Redraw for ``it`` completed iterations."""
        if not self.enabled:
            return
        frac = min(it / self.total, 1.0)
        fill = int(round(frac * self.width))
        done = it - self.start
        avg = (time.time() - self.t0) / max(done, 1)
        eta = avg * (self.total - it)
        line = (f'[{"#" * fill}{"." * (self.width - fill)}] {it}/{self.total} '
                f'loss {loss:.4f} {sec_per_iter:.2f} s/it eta {eta / 60:.1f} min')
        if self.tty:
            self.stream.write('\r' + line + '\x1b[K')
            if self.guard is not None:
                self.guard.open = True
        elif done == 1 or it == self.total or done % 10 == 0:
            self.stream.write(line + '\n')
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line (and put the original stderr back)."""
        if self.enabled and self.tty and (self.guard is None or self.guard.open):
            self.stream.write('\n')
            self.stream.flush()
        if self.guard is not None:
            self.guard.remove()


# ---------------------------------------------------------------------------- step
def loss_terms(out: TrainingOutput) -> torch.Tensor:
    """Return the training loss: the sum of ``out.losses`` (statistics are not part of it)."""
    return out.total()


def forward_backward(model, batch, scaler, amp: bool, device_type: str):
    """One forward + backward; return ``(total loss tensor, dict of floats)``."""
    with torch.autocast(device_type, dtype=torch.float16, enabled=amp):
        out = model(batch)
    total = loss_terms(out)
    if torch.isfinite(total):
        scaler.scale(total).backward()
    values = out.log_values()
    values['loss'] = float(total.detach())
    return total, values


# ---------------------------------------------------------------------------- train
def train(args, info: Optional[dist_mod.DistInfo] = None) -> dict:
    """Run training from parsed ``args``; return a summary dict (rank 0 writes the files)."""
    own_group = info is None
    if info is None:
        info = dist_mod.init_from_env(args.device)
    try:
        return _train(args, info)
    finally:
        if own_group:
            dist_mod.cleanup(info)


def _train(args, info: dist_mod.DistInfo) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    retain_freed_memory()
    if args.split in NOT_FOR_FITTING:
        raise ValueError(f'{args.split!r} is held out or validation (benchmark / confirmation '
                         'scenes, or the split choices are made on); do not train on it')
    if args.amp and args.device != 'cuda':
        raise ValueError('--amp needs --device cuda')
    cfg = config_from_args(args)
    tcfg = cfg.train
    device = info.device
    device_type = 'cuda' if device.startswith('cuda') else 'cpu'
    seed_everything(args.seed + info.rank)
    resume = ckpt_io.read_torch(args.resume) if args.resume else None
    stage = args.stage
    if resume is not None:
        saved_stage = resume.get('train_cfg', {}).get('stage')
        if 'image' in (saved_stage, stage) and args.stage is not None and saved_stage != stage:
            raise ValueError(f'--stage {stage}: {args.resume} is a --stage {saved_stage} run; '
                             'resume it with the same stage')
        stage = saved_stage if args.stage is None else stage
    if resume is not None and resume.get('meta', {}).get('preset') != cfg.name:
        raise ckpt_io.CheckpointError(f'{args.resume} was trained with preset '
                                      f'{resume.get("meta", {}).get("preset")!r}')
    if resume is not None:
        # switches and sweeps from the checkpoint's metadata, the yaw classes from its key
        yaw = tuple(resume.get('yaw_period_pi', cfg.data.yaw_period_pi))
        asked = cfg
        cfg = config_from_metadata(resume['meta'], args.resume)
        if args.sweeps is not None and args.sweeps != cfg.data.sweeps:
            raise ValueError(f'--sweeps {args.sweeps}: {args.resume} was trained with '
                             f'{cfg.data.sweeps} sweeps')
        if (args.image_size is not None or args.resize is not None) and (
                tuple(cfg.data.image_size) != tuple(asked.data.image_size)
                or cfg.data.resize_test != asked.data.resize_test):
            raise ValueError(f'--image-size/--resize: {args.resume} was trained on camera '
                             f'input {tuple(cfg.data.image_size)} at {cfg.data.resize_test}')
        cfg.data = dataclasses.replace(cfg.data, yaw_period_pi=yaw)
        saved_tb = bool(resume.get('train_cfg', {}).get('train_backbone', False))
        if saved_tb != bool(args.train_backbone):
            raise ValueError(f'--train-backbone: {args.resume} was trained '
                             f'{"with" if saved_tb else "without"} it, and its optimizer holds '
                             'those parameters; resume with the same setting')
        # training-only settings the deploy metadata does not hold: from the run's train_cfg
        saved = resume.get('train_cfg', {})
        for flag, key, value in (('--catb-weight', 'catb_weight', args.catb_weight),
                                 ('--depth-loss-weight', 'depth_loss_weight',
                                  args.depth_loss_weight),
                                 ('--object-point-dropout', 'object_point_dropout',
                                  args.object_point_dropout),
                                 ('--depth-input-dropout', 'depth_input_dropout',
                                  args.depth_input_dropout),
                                 ('--lidar-dropout', 'lidar_dropout', args.lidar_dropout),
                                 ('--camera-dropout', 'camera_dropout', args.camera_dropout)):
            if saved.get(key) is None:
                continue
            if value is not None and float(value) != float(saved[key]):
                raise ValueError(f'{flag} {value}: {args.resume} was trained with '
                                 f'{saved[key]}; resume continues it')
        if saved.get('catb_weight') is not None:
            cfg.catb = dataclasses.replace(cfg.catb, weight=float(saved['catb_weight']))
        if saved.get('depth_loss_weight') is not None:
            cfg.depth_supervision = dataclasses.replace(
                cfg.depth_supervision, weight=float(saved['depth_loss_weight']))
        if saved.get('lidar_dropout') is not None:
            cfg.modality_dropout = dataclasses.replace(
                cfg.modality_dropout, lidar=float(saved['lidar_dropout']))
        if saved.get('camera_dropout') is not None:
            cfg.modality_dropout = dataclasses.replace(
                cfg.modality_dropout, camera=float(saved['camera_dropout']))
        saved_targets = saved.get('camera_dropout_targets')
        if saved_targets is not None:
            if args.camera_dropout_targets not in (None, saved_targets):
                raise ValueError(f'--camera-dropout-targets {args.camera_dropout_targets}: '
                                 f'{args.resume} was trained with {saved_targets}; resume '
                                 'continues it')
            cfg.modality_dropout = dataclasses.replace(cfg.modality_dropout,
                                                       camera_targets=saved_targets)
        if saved.get('depth_input_dropout') is not None:
            cfg.depth_supervision = dataclasses.replace(
                cfg.depth_supervision, input_dropout=float(saved['depth_input_dropout']))
        if saved.get('object_point_dropout') is not None:
            cfg.data = dataclasses.replace(
                cfg.data, object_point_dropout=float(saved['object_point_dropout']))
        saved_lr = resume.get('train_cfg', {}).get('lr')
        if saved_lr is not None:
            if args.lr is not None and float(args.lr) != float(saved_lr):
                raise ValueError(f'--lr {args.lr}: {args.resume} was trained with lr {saved_lr} '
                                 'and resume continues its schedule; leave --lr out, or start '
                                 f'a new run with --load-from {args.resume} --lr {args.lr}')
            tcfg = dataclasses.replace(tcfg, lr=float(saved_lr))
        cfg.train = tcfg

    dataset = build_dataset(cfg, args.dataroot, args.version, args.split, train=True,
                            seed=args.seed)
    if len(dataset) == 0:
        raise ValueError(f'no samples in split {args.split!r} of {args.dataroot}')
    check_fitting_scenes(dataset.scenes_read(), dataset.splits, 'scafusion train')
    # the input the model is trained on, with the dataroot's camera image size (input_spec.py)
    sizes = dataroot_image_sizes(dataset)
    spec = InputSpec.from_config(cfg, sizes.get(cfg.data.cameras[0]) if cfg.data.cameras
                                 else None)
    meta = dict(config_metadata(cfg), input_spec=spec.to_metadata())
    bs = int(tcfg.batch_size)
    drop_last = len(dataset) >= bs * info.world_size
    sampler = dist_mod.ResumableSampler(len(dataset), info, shuffle=True, seed=args.seed)
    ipe = sampler.epoch_len // bs if drop_last else math.ceil(sampler.epoch_len / bs)
    ipe = max(ipe, 1)
    total = int(args.max_iters) if args.max_iters else int(tcfg.epochs) * ipe
    segments = [(0, total)]
    if resume is not None and resume.get('train_cfg', {}).get('max_iters'):
        saved = resume['train_cfg']
        segments = [tuple(s) for s in saved.get('schedule') or [(0, saved['max_iters'])]]
        asked = total if (args.max_iters or args.epochs is not None) else segments[-1][1]
        at = int(resume['iter'])
        old = segments[-1][1]
        segments = extend_schedule(segments, at, asked, tcfg.warmup_iters)
        total = segments[-1][1]
        if total != old and info.is_main:
            print(f'scafusion train: schedule length {old} -> {total} from iteration {at}: a '
                  'cosine from the learning rate reached down to the floor at '
                  f'{total} (no jump; scafusion_core/training/schedule.py)', file=sys.stderr)

    if stage == 'image':
        model = ImagePretrainer(cfg.backbone, cfg.neck, perspective_config(cfg))
    else:
        model = SCAFusion(cfg, build_training_branches=True)
    backbone_init = None
    if resume is None:
        n_model = len(model.state_dict())
        never = set(model.state_dict())     # tensors no --load-from file supplied
        for path in args.load_from or ():
            rep = load_model_weights(model, path)
            if any(k.startswith('backbone.') and 'mona' not in k and k not in rep['missing']
                   for k in model.state_dict()):
                backbone_init = path
            never &= set(rep['missing'])
            if info.is_main:
                print(f'scafusion train: --load-from {path}: '
                      f'{n_model - len(rep["missing"])} of {n_model} tensors loaded, '
                      f'{len(never)} new so far, {len(rep["unexpected"])} unused',
                      file=sys.stderr)
        if args.pretrained_swin:
            load_backbone(model.backbone, args.pretrained_swin)
            backbone_init = args.pretrained_swin
    if stage == 'image':
        # the whole Swin trains, or (--freeze-backbone) none of it: a probe of its features
        model.backbone.requires_grad_(not args.freeze_backbone)
    elif args.train_backbone:
        model.backbone.requires_grad_(True)
    elif args.freeze_backbone or stage == 'full':
        model.backbone.freeze_non_mona()
    if resume is None and backbone_init is None and not args.allow_random_frozen_swin:
        check_backbone_init(model, cfg)
    model.to(device).train()
    optimizer = build_optimizer(model, tcfg)
    scheduler = build_scheduler(optimizer, total, tcfg.warmup_iters, tcfg.warmup_ratio,
                                tcfg.min_lr_ratio, segments)
    scaler = torch.amp.GradScaler(device_type, enabled=bool(args.amp), growth_interval=2000)
    it = 0
    if resume is not None:
        ckpt_io.load_into(model, resume['model'], strict=True, source=args.resume)
        optimizer.load_state_dict(resume['optimizer'])
        scheduler.load_state_dict(resume['scheduler'])
        if resume.get('scaler'):
            scaler.load_state_dict(resume['scaler'])
        it = int(resume['iter'])
        rng = resume['rng']
        if info.distributed:
            rng = rng.get('per_rank', {}).get(info.rank, rng)
        set_rng_state(rng)
    ddp = dist_mod.wrap_model(model, info, args.find_unused_parameters, args.sync_bn)
    params = [p for p in model.parameters() if p.requires_grad]

    train_cfg = dict(dataclasses.asdict(tcfg), max_iters=total, iters_per_epoch=ipe,
                     schedule=[list(s) for s in segments],
                     world_size=info.world_size, seed=args.seed, split=args.split,
                     dataroot=str(args.dataroot), version=args.version, stage=stage,
                     train_backbone=bool(args.train_backbone),
                     catb_weight=float(cfg.catb.weight),
                     depth_loss_weight=float(cfg.depth_supervision.weight),
                     depth_input_dropout=float(cfg.depth_supervision.input_dropout),
                     lidar_dropout=float(cfg.modality_dropout.lidar),
                     camera_dropout=float(cfg.modality_dropout.camera),
                     camera_dropout_targets=cfg.modality_dropout.camera_targets,
                     object_point_dropout=float(cfg.data.object_point_dropout),
                     amp=bool(args.amp), format=CKPT_FORMAT)
    work = args.work_dir
    log = None
    if info.is_main:
        os.makedirs(work, exist_ok=True)
        with open(os.path.join(work, 'config.json'), 'w') as f:
            json.dump({'model': cfg.to_dict(), 'train': train_cfg, 'argv': vars(args)}, f,
                      indent=1, default=str)
        log = open(os.path.join(work, 'log.jsonl'), 'a')
        n_train = sum(p.numel() for p in params)
        n_all = sum(p.numel() for p in model.parameters())
        parts = ('camera stream + perspective head (--stage image)' if stage == 'image'
                 else dict((k, getattr(cfg, k)) for k in SWITCHES))
        print(f'scafusion train: {cfg.name} {parts}, '
              f'{len(dataset)} samples, {ipe} it/epoch, {total} iterations, '
              f'{n_train:,} / {n_all:,} parameters trainable, start at {it}', file=sys.stderr)

    def state(epoch_done):
        rng = get_rng_state()
        if info.distributed:
            per = [None] * info.world_size
            torch.distributed.all_gather_object(per, rng)
            rng = dict(per[0], per_rank=dict(enumerate(per)))
        return {'model': model.state_dict(), 'optimizer': optimizer.state_dict(),
                'scheduler': scheduler.state_dict(), 'scaler': scaler.state_dict(),
                'epoch': epoch_done, 'iter': it, 'rng': rng, 'meta': meta,
                'train_cfg': train_cfg, 'yaw_period_pi': list(cfg.data.yaw_period_pi)}

    def checkpoint(names):
        s = state(it // ipe)
        if info.is_main:
            for name in names:
                save_checkpoint(os.path.join(work, name), s)
        dist_mod.barrier(info)

    bar = Progress(total, it, enabled=info.is_main and not args.no_progress)
    start_it = it
    stop_at = total if args.stop_after is None else min(total, it + int(args.stop_after))
    last = {}
    skipped = 0
    while it < stop_at:
        epoch, in_epoch = divmod(it, ipe)
        dataset.set_epoch(epoch)
        sampler.set_epoch(epoch, in_epoch * bs)
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=bs, sampler=sampler, collate_fn=collate, drop_last=drop_last,
            num_workers=args.num_workers, pin_memory=device_type == 'cuda',
            generator=torch.Generator().manual_seed(args.seed * 100003 + epoch))
        t_data = time.time()
        for batch in loader:
            batch = to_device(batch, device)
            t_step = time.time()
            optimizer.zero_grad(set_to_none=True)
            total_loss, values = forward_backward(ddp, batch, scaler, bool(args.amp),
                                                  device_type)
            if torch.isfinite(total_loss):
                scaler.unscale_(optimizer)
                gnorm = float(torch.nn.utils.clip_grad_norm_(params, tcfg.grad_clip))
                scaler.step(optimizer)
                scaler.update()
            else:
                gnorm = float('nan')
                skipped += 1
                if info.is_main:
                    print(f'scafusion train: non-finite loss at iteration {it}; step '
                          'skipped', file=sys.stderr)
            lr = optimizer.param_groups[0]['lr']
            scheduler.step()
            it += 1
            now = time.time()
            values = dist_mod.reduce_mean(values, info)
            rec = {'iter': it, 'epoch': epoch, 'lr': lr, 'grad_norm': gnorm,
                   'time': now - t_data, 'data_time': t_step - t_data}
            rec.update(values)
            last = rec
            if log is not None:
                log.write(json.dumps(rec) + '\n')
                log.flush()
            bar.update(it, values['loss'], now - t_data)
            if it % ipe == 0:
                checkpoint([f'epoch_{it // ipe}.pt', 'latest.pt'])
            elif args.ckpt_interval and it % args.ckpt_interval == 0:
                checkpoint(['latest.pt'])
            t_data = time.time()
            if it >= stop_at:
                break
    if it % ipe != 0 or it == start_it:
        checkpoint(['latest.pt'])
    bar.close()
    if log is not None:
        log.close()
    return {'iter': it, 'total': total, 'iters_per_epoch': ipe, 'last': last,
            'skipped': skipped, 'latest': os.path.join(work, 'latest.pt')}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``scafusion train``; return the exit code."""
    p = make_parser()
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        summary = train(args)
    except (ValueError, FileNotFoundError, ckpt_io.CheckpointError) as e:
        print(f'scafusion train: error: {e}', file=sys.stderr)
        return 1
    if int(os.environ.get('RANK', '0')) == 0:
        print(json.dumps({k: summary[k] for k in ('iter', 'total', 'latest')}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
