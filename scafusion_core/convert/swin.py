"""Load Swin-T checkpoints into :class:`scafusion_core.models.backbone.SwinTransformer`.

Two source layouts are understood (spec §6), each optionally under a ``backbone.`` prefix and
optionally wrapped in ``{'state_dict': ...}`` or ``{'model': ...}``:

* **Microsoft** (original): ``patch_embed.proj``, ``layers.{i}.blocks.{j}.attn.qkv``,
  ``mlp.fc1`` ... These are our names; ``head.*`` is dropped, the classifier's final
  ``norm.*`` and the buffers ``relative_position_index`` / ``attn_mask`` are ignored.
* **mmdet**: ``stages.{i}``, ``attn.w_msa.*``, ``ffn.layers.0.0`` / ``ffn.layers.1``,
  ``patch_embed.projection``, ``norm{i}``.  mmdet's PatchMerging uses ``nn.Unfold``
  (channel-major), so ``downsample.reduction.weight`` and ``downsample.norm.*`` are put back
  into the original ``[x0, x1, x2, x3]`` concat order (inverse of mmdet's ``swin_converter``).
"""
from collections import OrderedDict
import re
from typing import Dict, Mapping, Optional, Tuple

import torch

_PERM = [0, 2, 1, 3]  # mmdet's unfold <-> concat position permutation (an involution)
_IGNORED_SUFFIXES = ('relative_position_index', 'attn_mask')


def unfold_to_concat_reduction(w: torch.Tensor) -> torch.Tensor:
    """Reorder an mmdet ``downsample.reduction.weight (out, 4C)`` to the original layout."""
    out_ch, in_ch = w.shape
    return w.reshape(out_ch, in_ch // 4, 4).transpose(1, 2)[:, _PERM, :].reshape(out_ch, in_ch)


def unfold_to_concat_norm(v: torch.Tensor) -> torch.Tensor:
    """Reorder an mmdet ``downsample.norm.{weight,bias} (4C,)`` to the original layout."""
    in_ch = v.shape[0]
    return v.reshape(in_ch // 4, 4).transpose(0, 1)[_PERM, :].reshape(in_ch)


def _unwrap(sd: Mapping) -> Mapping:
    for key in ('state_dict', 'model'):
        if key in sd and isinstance(sd[key], Mapping):
            return sd[key]
    return sd


def detect_layout(keys) -> str:
    """Return ``'mmdet'`` or ``'microsoft'`` for a prefix-free key list."""
    for k in keys:
        if k.startswith('stages.') or '.w_msa.' in k or k.startswith('patch_embed.projection'):
            return 'mmdet'
    return 'microsoft'


def _rename_mmdet(k: str) -> str:
    k = re.sub(r'^stages\.', 'layers.', k)
    k = k.replace('.attn.w_msa.', '.attn.')
    k = k.replace('.ffn.layers.0.0.', '.mlp.fc1.')
    k = k.replace('.ffn.layers.1.', '.mlp.fc2.')
    k = re.sub(r'^patch_embed\.projection\.', 'patch_embed.proj.', k)
    return k


def convert_swin_state_dict(sd: Mapping, prefix: str = 'backbone.',
                            layout: Optional[str] = None) -> Tuple[Dict, Dict]:
    """Map a Microsoft or mmdet Swin state dict to our names.

    Returns ``(state_dict, report)``; ``report`` holds ``layout``, ``dropped`` (``head.*``),
    ``ignored`` (final ``norm.*``, index / mask buffers) and ``not_backbone`` (keys outside
    ``prefix`` when the file is prefixed), each a sorted list of source key names.
    """
    sd = _unwrap(sd)
    report = {'layout': None, 'dropped': [], 'ignored': [], 'not_backbone': []}
    if prefix and any(k.startswith(prefix) for k in sd):
        report['not_backbone'] = sorted(k for k in sd if not k.startswith(prefix))
        sd = OrderedDict((k[len(prefix):], v) for k, v in sd.items() if k.startswith(prefix))
    layout = layout or detect_layout(sd.keys())
    report['layout'] = layout
    out = OrderedDict()
    for k, v in sd.items():
        if k.startswith('head.') or k == 'head':
            report['dropped'].append(k)
            continue
        if k.endswith(_IGNORED_SUFFIXES) or k.startswith('norm.'):
            report['ignored'].append(k)
            continue
        if layout == 'mmdet':
            nk = _rename_mmdet(k)
            if '.downsample.reduction.weight' in nk:
                v = unfold_to_concat_reduction(v)
            elif '.downsample.norm.' in nk:
                v = unfold_to_concat_norm(v)
        else:
            nk = k
        out[nk] = v
    for key in ('dropped', 'ignored'):
        report[key] = sorted(report[key])
    return out, report


def load_swin_checkpoint(model: torch.nn.Module, checkpoint, prefix: str = 'backbone.',
                         strict: bool = False) -> Dict:
    """Load a checkpoint (path or state dict) into ``model``; return the named report.

    Adds ``missing`` (model keys not in the file, e.g. ``norm1..3`` and every Mona weight for
    an ImageNet file) and ``unexpected`` (converted keys the model lacks) to the converter's
    report.  Shape mismatches raise.  ``strict`` raises when either list is non-empty.
    """
    if isinstance(checkpoint, (str, bytes)) or hasattr(checkpoint, '__fspath__'):
        checkpoint = torch.load(checkpoint, map_location='cpu', weights_only=True)
    sd, report = convert_swin_state_dict(checkpoint, prefix=prefix)
    res = model.load_state_dict(sd, strict=False)
    report['missing'] = sorted(res.missing_keys)
    report['unexpected'] = sorted(res.unexpected_keys)
    report['loaded'] = len(sd) - len(res.unexpected_keys)
    if strict and (report['missing'] or report['unexpected']):
        raise RuntimeError(f"Swin checkpoint: missing {report['missing']}, "
                           f"unexpected {report['unexpected']}")
    return report
