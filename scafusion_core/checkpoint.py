"""Safe checkpoint I/O: safetensors for deploy weights, ``weights_only=True`` for training state.

A mismatch between a checkpoint and a model is reported by name (missing and unexpected keys,
and shape mismatches), never silently ignored.
"""
import json
import os
from typing import Dict, Iterable, Optional, Tuple

import torch
from torch import nn

# Prefixes of the training-only modules; a deploy checkpoint carries none of them.
TRAINING_ONLY_PREFIXES = ('training_branches.',)


class CheckpointError(ValueError):
    """A checkpoint file is unreadable or does not match the model."""


def _short(keys: Iterable[str], limit: int = 20) -> str:
    keys = sorted(keys)
    text = ', '.join(keys[:limit])
    return text + (f', ... ({len(keys) - limit} more)' if len(keys) > limit else '')


def check_state_dict(model: nn.Module, state: Dict[str, torch.Tensor],
                     ignore_prefixes: Tuple[str, ...] = ()) -> Dict[str, list]:
    """Compare ``state`` against ``model``; return missing / unexpected / shape-mismatch keys."""
    return _compare(model.state_dict(), state, ignore_prefixes)


def _compare(own: Dict[str, torch.Tensor], state: Dict[str, torch.Tensor],
             ignore_prefixes: Tuple[str, ...]) -> Dict[str, list]:
    missing = [k for k in own if k not in state and not k.startswith(ignore_prefixes)]
    unexpected = [k for k in state if k not in own]
    mismatched = [f'{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}'
                  for k in state if k in own and tuple(state[k].shape) != tuple(own[k].shape)]
    return {'missing': missing, 'unexpected': unexpected, 'shape_mismatch': mismatched}


def load_into(model: nn.Module, state: Dict[str, torch.Tensor], strict: bool = True,
              ignore_prefixes: Tuple[str, ...] = (), source: str = 'checkpoint'
              ) -> Dict[str, list]:
    """Load ``state`` into ``model``; with ``strict`` any mismatch raises naming the keys."""
    own = model.state_dict()
    report = _compare(own, state, ignore_prefixes)
    if strict and any(report.values()):
        parts = []
        for kind in ('missing', 'unexpected', 'shape_mismatch'):
            if report[kind]:
                parts.append(f'{kind} keys ({len(report[kind])}): {_short(report[kind])}')
        raise CheckpointError(f'{source} does not match the model: ' + '; '.join(parts))
    bad_shape = {m.split(':')[0] for m in report['shape_mismatch']}
    usable = {k: v for k, v in state.items() if k in own and k not in bad_shape}
    model.load_state_dict(usable, strict=False)
    return report


def check_checkpoint_path(path, what: str = 'checkpoint') -> str:
    """Return ``path`` (a str) if it is a file; else raise :class:`CheckpointError` with the fix.

    A directory (e.g. a ``--work-dir``) is named as one, with the checkpoint files inside it;
    a missing path says so. Call it before any slow work (reading a bag) to fail early.
    """
    path = os.fspath(path) if path is not None else ''
    if not path:
        raise CheckpointError(f'no {what} given: pass a deploy .safetensors file or a training '
                              '.pt checkpoint')
    if os.path.isdir(path):
        inside = sorted(n for n in os.listdir(path) if n.endswith(('.pt', '.safetensors')))
        hint = (f'; it holds {", ".join(inside[:6])}' + (' ...' if len(inside) > 6 else '')
                + f', e.g. pass {os.path.join(path, inside[0])}' if inside
                else '; it holds no .pt or .safetensors file')
        raise CheckpointError(f'{what} {path} is a directory, not a checkpoint file{hint} '
                              '(scafusion export turns a training .pt into a deploy '
                              '.safetensors)')
    if not os.path.exists(path):
        raise CheckpointError(f'{what} not found: {path}')
    if not os.path.isfile(path):
        raise CheckpointError(f'{what} {path} is not a regular file')
    return path


def save_safetensors(path: str, state: Dict[str, torch.Tensor],
                     metadata: Optional[Dict[str, str]] = None) -> None:
    """Write tensors (contiguous, CPU) and string metadata atomically to ``path``."""
    from safetensors.torch import save_file
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    tmp = path + '.tmp'
    save_file(tensors, tmp, metadata={k: str(v) for k, v in (metadata or {}).items()})
    os.replace(tmp, path)


def read_safetensors(path: str) -> Tuple[Dict[str, torch.Tensor], Dict[str, str]]:
    """Read tensors and metadata from a safetensors file, with a clear error if unreadable."""
    from safetensors import safe_open
    check_checkpoint_path(path)
    try:
        with safe_open(path, framework='pt') as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # safetensors raises several error types
        raise CheckpointError(f'{path} is not a readable safetensors file: {exc}') from exc
    return state, meta


def read_torch(path: str) -> dict:
    """``torch.load`` with ``weights_only=True`` (no pickled code is ever executed)."""
    check_checkpoint_path(path)
    try:
        return torch.load(path, map_location='cpu', weights_only=True)
    except Exception as exc:
        raise CheckpointError(f'{path} could not be loaded safely: {exc}') from exc


def deploy_state_dict(model: nn.Module) -> Dict[str, torch.Tensor]:
    """Return the model's state dict without any training-only module."""
    if getattr(model, 'inference_prepared', False):
        raise CheckpointError('cannot export a model prepared for inference (its BatchNorms '
                              'are folded); export the trained model instead')
    return {k: v for k, v in model.state_dict().items()
            if not k.startswith(TRAINING_ONLY_PREFIXES)}


def config_to_json(cfg) -> str:
    """Serialise a :class:`SCAFusionConfig` (a dataclass) for checkpoint metadata."""
    return json.dumps(cfg.to_dict(), sort_keys=True)
