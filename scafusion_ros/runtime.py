"""Checkpoint discovery, device and thread selection, model loading (torch or onnxruntime)."""
from typing import Callable, Optional

DEFAULT_WEIGHTS = 'lunar_lite.safetensors'


class CheckpointMissing(FileNotFoundError):
    """The shipped default checkpoint is absent (and none was given)."""


def default_checkpoint() -> str:
    """Path of the shipped lunar-lite model (``scafusion_core/weights``); error if absent."""
    from importlib import resources
    try:
        path = resources.files('scafusion_core').joinpath('weights', DEFAULT_WEIGHTS)
    except ModuleNotFoundError:  # pragma: no cover
        path = None
    if path is None or not path.is_file():
        raise CheckpointMissing(
            f'the default checkpoint scafusion_core/weights/{DEFAULT_WEIGHTS} is not installed; '
            'pass a deploy checkpoint (--checkpoint / the "checkpoint" parameter), e.g. one '
            'written by "scafusion export"')
    return str(path)


def resolve_device(device: str, log: Optional[Callable[[str, str], None]] = None) -> str:
    """``device``, or ``cpu`` (with a warning) when CUDA is asked for but unavailable."""
    device = str(device or 'cpu')
    if device.startswith('cuda'):
        import torch
        if not torch.cuda.is_available():
            why = ('this torch is a CPU-only build' if torch.version.cuda is None else
                   'no CUDA device is visible')
            if log is not None:
                log('warning', f'device: {device} requested but {why} (torch '
                    f'{torch.__version__}): running on cpu; set device: cpu to silence this')
            return 'cpu'
    return device


def torch_threads() -> int:
    """Return torch's intra-op thread count (onnxruntime is given the same)."""
    import torch
    return torch.get_num_threads()


def set_threads(threads: int) -> int:
    """Use ``threads`` torch CPU threads and return the count in force.

    0 leaves torch's default (one per physical core).
    """
    import torch
    if threads < 0:
        raise ValueError(f'threads must be >= 0, got {threads}')
    if threads:
        torch.set_num_threads(threads)
    return torch.get_num_threads()


RUNTIMES = ('torch', 'onnxruntime')


def load_model(checkpoint: str = '', device: str = 'cpu', preset: str = '',
               runtime: str = 'torch', onnx_dir: str = '', log=print,
               linear_backend: str = 'auto'):
    """Load a deploy checkpoint (default: the shipped one); check its preset if given.

    ``runtime='onnxruntime'`` runs the dense parts on onnxruntime (CPU) from the graphs in
    ``onnx_dir`` (exported there, or into a cache folder when empty, on first use).
    ``linear_backend`` (runtime torch on the CPU): the library of the linear layers
    (:func:`scafusion_core.models.linear_backend.apply_linear_backend`; the choice is logged
    and kept in ``model.linear_backend``).
    """
    from scafusion_core.deploy import load_deploy
    if runtime not in RUNTIMES:
        raise ValueError(f'runtime must be one of {RUNTIMES}, got {runtime!r}')
    path = checkpoint or default_checkpoint()
    if runtime == 'onnxruntime':
        if str(device) != 'cpu':
            raise ValueError('runtime onnxruntime runs on the CPU; use device cpu')
        from scafusion_core.onnx_deploy import load_onnx_detector
        model = load_onnx_detector(path, onnx_dir, torch_threads(), log)
    else:
        model = load_deploy(path, device)
        if str(device) == 'cpu':
            from scafusion_core.models.linear_backend import apply_linear_backend
            model.linear_backend = apply_linear_backend(model, linear_backend)
            log(f'linear layers on {model.linear_backend} (linear_backend {linear_backend})')
    if preset and model.cfg.name != preset:
        raise ValueError(f'{path} holds preset {model.cfg.name!r}, parameter preset is '
                         f'{preset!r}')
    return model
