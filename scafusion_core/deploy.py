"""Build, export and load the frozen deploy model (no training-only modules)."""
import dataclasses
import json
from typing import Optional, Sequence


from scafusion_core.checkpoint import (check_checkpoint_path, CheckpointError,
                                       deploy_state_dict, load_into, read_safetensors,
                                       read_torch, save_safetensors)
from scafusion_core.config import get_preset, SCAFusionConfig, with_camera_input
from scafusion_core.data.input_spec import InputSpec, InputSpecError, spec_from_metadata, SPEC_KEY
from scafusion_core.model import SCAFusion
from scafusion_core.models.heads.point_refine import PointRefineConfig
from scafusion_core.models.vtransform import DepthLSSTransform

SWITCHES = ('use_mona', 'use_cam', 'use_catb', 'use_sca')


def head_metadata(cfg: SCAFusionConfig) -> dict:
    """Return the decoding settings of ``cfg.head`` for the deploy file's ``head`` entry.

    ``num_proposals``: the decoder's query count (TransFusion ``num_proposals``).
    ``small_kernel_classes``: class names whose heatmap peaks are taken without the 3 x 3
    local-maximum suppression (TransFusion's small-object rule, nuScenes' pedestrians and
    cones): neighbouring rocks of a boulder field one BEV cell apart both become proposals.
    """
    return {'num_proposals': int(cfg.head.num_proposals),
            'small_kernel_classes': [cfg.class_names[i] for i in cfg.head.small_kernel_classes
                                     if 0 <= i < len(cfg.class_names)]}


def with_decoding(cfg: SCAFusionConfig, num_proposals: Optional[int] = None,
                  small_kernel_classes: Optional[Sequence[str]] = None,
                  source: str = 'decoding') -> SCAFusionConfig:
    """Return ``cfg`` with new decoding settings (:func:`head_metadata`); None keeps one."""
    head = cfg.head
    if num_proposals is not None:
        if int(num_proposals) < 1:
            raise CheckpointError(f'{source}: num_proposals must be >= 1, got {num_proposals}')
        head = dataclasses.replace(head, num_proposals=int(num_proposals))
    if small_kernel_classes is not None:
        unknown = [c for c in small_kernel_classes if c not in cfg.class_names]
        if unknown:
            raise CheckpointError(f'{source}: small_kernel_classes {unknown} are not classes '
                                  f'of the model {list(cfg.class_names)}')
        head = dataclasses.replace(head, small_kernel_classes=tuple(
            cfg.class_names.index(c) for c in small_kernel_classes))
    return dataclasses.replace(cfg, head=head)


def config_metadata(cfg: SCAFusionConfig) -> dict:
    """Metadata that rebuilds ``cfg``: the preset name, the four switches and the sweeps.

    ``data`` holds the input settings that change what the model reads (the number of past
    LiDAR sweeps; the camera input where it is not the preset's: :func:`data_metadata`);
    ``head`` the decoder's query count (TransFusion ``num_proposals``, which
    ``scafusion refine --num-proposals`` may change). A file without either (written before)
    takes the preset's. ``point_refine`` (only when the model has the second stage) holds its
    :class:`PointRefineConfig`. ``input_spec`` is the
    :class:`~scafusion_core.data.input_spec.InputSpec` of ``cfg`` (trained image size unknown;
    ``scafusion train`` writes the one with the size, which export and refine copy).
    """
    meta = {'preset': cfg.name,
            'switches': json.dumps({k: bool(getattr(cfg, k)) for k in SWITCHES}),
            'class_names': json.dumps(list(cfg.class_names)),
            'data': json.dumps(data_metadata(cfg)),
            'head': json.dumps(head_metadata(cfg)),
            SPEC_KEY: InputSpec.from_config(cfg).to_metadata(),
            'format': 'scafusion-deploy-1'}
    if cfg.point_refine is not None:
        meta['point_refine'] = json.dumps(dataclasses.asdict(cfg.point_refine))
    return meta


def data_metadata(cfg: SCAFusionConfig) -> dict:
    """Return the ``data`` metadata entry: the sweeps, and the camera input if not the preset's.

    ``image_size`` (H, W) and ``resize`` are written only for a model trained on another camera
    input than its preset (``scafusion train --image-size/--resize``), so that the files of the
    preset's input keep the entry they always had.
    """
    out = {'sweeps': int(cfg.data.sweeps)}
    try:
        preset = get_preset(cfg.name).data
    except ValueError:
        preset = None
    size = [int(v) for v in cfg.data.image_size]
    if preset is None or (tuple(size) != tuple(preset.image_size)
                          or float(cfg.data.resize_test) != float(preset.resize_test)):
        out.update(image_size=size, resize=float(cfg.data.resize_test))
    return out


def camera_input_from_metadata(meta: dict, cfg: SCAFusionConfig,
                               source: str) -> SCAFusionConfig:
    """Apply the ``data`` entry's ``image_size`` / ``resize`` to ``cfg`` (absent: the preset's)."""
    try:
        obj = json.loads(meta.get('data', '{}'))
    except (TypeError, ValueError):
        obj = None
    if not isinstance(obj, dict) or ('image_size' not in obj and 'resize' not in obj):
        return cfg
    size, resize = obj.get('image_size'), obj.get('resize')
    ok = (isinstance(size, list) and len(size) == 2 and all(type(v) is int for v in size)
          and isinstance(resize, (int, float)) and not isinstance(resize, bool))
    if not ok:
        raise CheckpointError(f'{source}: metadata "data" must hold "image_size" [H, W] '
                              f'(integers) with "resize" (a number), got {meta.get("data")!r}')
    try:
        return with_camera_input(cfg, size, float(resize))
    except ValueError as exc:
        raise CheckpointError(f'{source}: metadata "data": {exc}') from exc


def point_refine_from_metadata(text, source: str) -> PointRefineConfig:
    """Parse the ``point_refine`` metadata; a malformed entry raises a CheckpointError."""
    try:
        raw = json.loads(text)
        fields = {f.name for f in dataclasses.fields(PointRefineConfig)}
        if not isinstance(raw, dict) or set(raw) - fields:
            raise ValueError(f'unknown keys {sorted(set(raw) - fields)}'
                             if isinstance(raw, dict) else 'not an object')
        return PointRefineConfig(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in raw.items()})
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f'{source}: malformed "point_refine" metadata ({exc}): '
                              f'{text!r}') from exc


def _int_metadata(meta: dict, entry: str, key: str, default: int, minimum: int,
                  source: str) -> int:
    """``meta[entry]`` (a JSON object) ``[key]``: an int >= ``minimum`` (absent: ``default``)."""
    try:
        obj = json.loads(meta.get(entry, '{}'))
    except (TypeError, ValueError):
        obj = None
    value = obj.get(key, default) if isinstance(obj, dict) else None
    if type(value) is not int or value < minimum:
        kind = {0: 'non-negative', 1: 'positive'}.get(minimum, f'>= {minimum}')
        raise CheckpointError(f'{source}: metadata "{entry}" must hold a {kind} integer '
                              f'"{key}", got {meta.get(entry)!r}')
    return value


def config_from_metadata(meta: dict, source: str = 'checkpoint') -> SCAFusionConfig:
    """Inverse of :func:`config_metadata`."""
    if 'preset' not in meta:
        raise CheckpointError(f'{source} has no "preset" metadata; not a SCAFusion checkpoint')
    switches = json.loads(meta.get('switches', '{}'))
    cfg = get_preset(meta['preset'], **{k: bool(v) for k, v in switches.items()
                                        if k in SWITCHES})
    sweeps = _int_metadata(meta, 'data', 'sweeps', cfg.data.sweeps, 0, source)
    cfg.data = dataclasses.replace(cfg.data, sweeps=sweeps)
    cfg = camera_input_from_metadata(meta, cfg, source)
    k = _int_metadata(meta, 'head', 'num_proposals', cfg.head.num_proposals, 1, source)
    small = json.loads(meta.get('head', '{}')).get('small_kernel_classes')
    if small is not None and not (isinstance(small, list)
                                  and all(isinstance(c, str) for c in small)):
        raise CheckpointError(f'{source}: metadata "head" must hold a list of class names '
                              f'"small_kernel_classes", got {meta.get("head")!r}')
    cfg = with_decoding(cfg, k, small, source)
    if meta.get('point_refine'):
        cfg.point_refine = point_refine_from_metadata(meta['point_refine'], source)
        unknown = [c for c in cfg.point_refine.classes if c not in cfg.class_names]
        if unknown:
            raise CheckpointError(f'{source}: "point_refine" rescores {unknown}, which are not '
                                  f'classes of preset {cfg.name} {list(cfg.class_names)}')
    try:        # the file's input spec must fit the model; its resize is the one read with
        spec = spec_from_metadata(meta, cfg, source)
    except InputSpecError as exc:
        raise CheckpointError(str(exc)) from exc
    cfg.data = dataclasses.replace(cfg.data, resize_test=spec.resize,
                                   max_sweep_age=spec.max_sweep_age,
                                   remove_close=spec.remove_close)
    return cfg


def read_input_spec(path: str) -> InputSpec:
    """Return the :class:`~scafusion_core.data.input_spec.InputSpec` of a deploy / training file.

    Files written before the spec existed get the preset's (trained image size unknown).
    Pair it with :func:`scafusion_core.data.input_spec.resize_for` for each incoming camera
    image size.
    """
    if str(path).endswith('.safetensors'):
        from safetensors import safe_open
        check_checkpoint_path(path)
        try:
            with safe_open(path, framework='pt') as f:
                meta = f.metadata() or {}
        except Exception as exc:  # safetensors raises several error types
            raise CheckpointError(f'{path} is not a readable safetensors file: {exc}') from exc
    else:
        _, meta = read_deploy_state(path)
    cfg = config_from_metadata(meta, path)
    return spec_from_metadata(meta, cfg, path)


# Frozen view-transform geometry (pixel / metre coordinates): kept in float32 by ``half``.
_GEOMETRY_KEYS = ('vtransform.frustum', 'vtransform.dx', 'vtransform.bx', 'vtransform.nx')


def export_deploy(model: SCAFusion, path: str, extra_metadata: Optional[dict] = None,
                  half: bool = False) -> int:
    """Write the deploy weights of ``model`` (safetensors); return the tensor count.

    With ``half`` every float32 tensor except the frozen frustum geometry is stored as float16
    (half the file size); loading casts back to the model's float32 parameters.
    """
    state = deploy_state_dict(model)
    if half:
        state = {k: (v.half() if v.is_floating_point() and k not in _GEOMETRY_KEYS else v)
                 for k, v in state.items()}
    meta = config_metadata(model.cfg)
    meta['stored_dtype'] = 'float16' if half else 'float32'
    meta.update(extra_metadata or {})
    save_safetensors(path, state, meta)
    return len(state)


def rewrite_decoding(path: str, out: str, num_proposals: Optional[int] = None,
                     small_kernel_classes: Optional[Sequence[str]] = None) -> dict:
    """Copy the deploy file ``path`` to ``out`` with new decoding settings; return ``head``.

    The tensors and every other metadata entry are copied unchanged (no retraining: the
    decoding settings choose which heatmap peaks become queries, :func:`head_metadata`).
    """
    state, meta = read_safetensors(path)
    cfg = with_decoding(config_from_metadata(meta, path), num_proposals, small_kernel_classes,
                        path)
    head = head_metadata(cfg)
    save_safetensors(out, state, dict(meta, head=json.dumps(head)))
    return head


def rewrite_camera_input(path: str, out: str, image_size: Sequence[int],
                         resize: float) -> InputSpec:
    """Copy the deploy file ``path`` to ``out`` reading another camera input; return its spec.

    The weights are copied unchanged; the view transform's frustum (the input's pixel grid,
    not a learned weight) is rebuilt for ``image_size`` (H, W) and the ``data`` and
    ``input_spec`` metadata name the new input (:func:`~scafusion_core.config.
    with_camera_input`). No retraining: a crop of the sky keeps the same pixels of the ground,
    another resize shows the backbone objects at a scale it was not trained on, so measure
    the copy before using it.
    """
    state, meta = read_safetensors(path)
    old = config_from_metadata(meta, path)
    try:
        cfg = with_camera_input(old, image_size, resize)
    except ValueError as exc:
        raise CheckpointError(f'{path}: {exc}') from exc
    key = 'vtransform.frustum'
    if key not in state:
        raise CheckpointError(f'{path} holds no {key}: not a SCAFusion deploy file')
    state = dict(state, **{key: DepthLSSTransform(cfg.vtransform).frustum.detach().to(
        state[key].dtype).contiguous()})
    spec = dataclasses.replace(spec_from_metadata(meta, old, path),
                               image_size=tuple(cfg.data.image_size),
                               resize=float(cfg.data.resize_test))
    save_safetensors(out, state, dict(meta, data=json.dumps(data_metadata(cfg)),
                                      **{SPEC_KEY: spec.to_metadata()}))
    return spec


def read_deploy_state(path: str):
    """Return ``(state, metadata)`` of a deploy (``.safetensors``) or training (``.pt``) file.

    Training-only tensors (CAM, CATB) are left out of ``state``.
    """
    if path.endswith('.safetensors'):
        state, meta = read_safetensors(path)
    else:
        ckpt = read_torch(path)
        if not isinstance(ckpt, dict) or 'model' not in ckpt or 'meta' not in ckpt:
            raise CheckpointError(f'{path}: expected a SCAFusion training checkpoint with '
                                  '"model" and "meta" entries')
        state, meta = ckpt['model'], ckpt['meta']
    return {k: v for k, v in state.items() if not k.startswith('training_branches.')}, meta


def load_deploy(path: str, device: str = 'cpu', prepare: bool = True) -> SCAFusion:
    """Load a deploy checkpoint (safetensors) or a training checkpoint (``.pt``) for inference.

    The returned model is in eval mode, has ``requires_grad=False`` everywhere and builds no
    training-only module. With ``prepare`` (default) it is also turned into the lean deploy
    graph (:meth:`SCAFusion.prepare_for_inference`: BatchNorms folded). ``model.input_spec`` is
    the file's :class:`~scafusion_core.data.input_spec.InputSpec` (:func:`read_input_spec`).
    """
    state, meta = read_deploy_state(path)
    cfg = config_from_metadata(meta, path)
    model = SCAFusion(cfg, build_training_branches=False)
    model.input_spec = spec_from_metadata(meta, cfg, path)
    load_into(model, state, strict=True, source=path)
    model.eval().requires_grad_(False)
    if prepare:
        model.prepare_for_inference()
    return model.to(device)
