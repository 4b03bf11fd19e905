"""Which library runs the deploy model's fp32 linear layers on the CPU: MKL or oneDNN.

torch's ``nn.Linear`` on the CPU calls MKL's GEMM. MKL takes its generic code path on AMD
CPUs: on a 2-core AVX-512 AMD EPYC (Zen 5, stop 28) its 2048^2 fp32 GEMM ran at 121-210 GFLOP/s
where oneDNN, which torch also carries and uses for its convolutions, ran it at 254-464
(``bench/model.py``'s ``gemm_gflops_by_library``), and the lite forward's 53 Swin, Mona and
decoder linears took 14.7 ms on MKL against 10.6 on oneDNN (``bench/precision_ab.py``).
:func:`choose_linear_backend` therefore times both on the model's own layer shapes, once at
load, and :func:`apply_linear_backend` swaps each ``nn.Linear`` for a :class:`OneDNNLinear`
(the same weight tensors) where oneDNN was at least ``MIN_GAIN`` faster; elsewhere (MKL's
tuned path on Intel CPUs, say) the layers stay on MKL.

Inference only: :class:`OneDNNLinear` falls back to ``F.linear`` whenever autograd would need
the graph, on non-CPU or non-float32 tensors, and where this torch build lacks the oneDNN op.
Outputs agree with ``F.linear`` to float32 rounding (the two libraries sum in different orders),
not bit for bit. A model that runs on onnxruntime or is exported keeps ``nn.Linear``.
"""
import time
from typing import Dict, Iterable, List, Tuple

import torch
import torch.nn.functional as F
from torch import nn

LINEAR_BACKENDS = ('auto', 'torch', 'onednn')
# oneDNN is chosen only when it saves at least this share of the linears' time: a smaller
# difference is within the timing's noise and not worth a second code path
MIN_GAIN = 0.10


def onednn_linear_available() -> bool:
    """Whether this torch build runs oneDNN's fp32 linear (``mkldnn._linear_pointwise``)."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        a = torch.arange(12, dtype=torch.float32).view(3, 4)
        w = torch.ones(2, 4)
        return bool(torch.equal(_onednn_linear(a, w, None), a @ w.t()))
    except (RuntimeError, AttributeError):
        return False


def _onednn_linear(x: torch.Tensor, weight: torch.Tensor, bias) -> torch.Tensor:
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, 'none', [], '')


class OneDNNLinear(nn.Module):
    """``nn.Linear`` whose inference forward runs on oneDNN; shares the wrapped layer's tensors.

    Input ``(..., in_features)`` -> ``(..., out_features)``, as ``nn.Linear``.
    """

    def __init__(self, linear: nn.Linear):
        super().__init__()
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.weight = linear.weight
        self.bias = linear.bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x @ weight.T + bias``."""
        if (x.device.type != 'cpu' or x.dtype != torch.float32 or x.dim() < 2
                or self.weight.dtype != torch.float32
                or (torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad))):
            return F.linear(x, self.weight, self.bias)
        return _onednn_linear(x.contiguous(), self.weight, self.bias)

    def extra_repr(self) -> str:
        """As ``nn.Linear``'s."""
        return (f'in_features={self.in_features}, out_features={self.out_features}, '
                f'bias={self.bias is not None}')


def _linears(model: nn.Module) -> List[Tuple[nn.Module, str, nn.Module]]:
    """``(parent, attribute, layer)`` of every plain ``nn.Linear`` or :class:`OneDNNLinear`.

    Subclasses of ``nn.Linear`` (``nn.MultiheadAttention``'s ``out_proj``, whose owner reads
    its weight directly) are left alone.
    """
    out = []
    for parent in model.modules():
        for name, child in parent.named_children():
            if type(child) in (nn.Linear, OneDNNLinear):
                out.append((parent, name, child))
    return out


def layer_shapes(model: nn.Module) -> List[Tuple[int, int]]:
    """Return the distinct ``(in_features, out_features)`` of ``model``'s linear layers."""
    return sorted({(int(m.in_features), int(m.out_features)) for _, _, m in _linears(model)})


def time_linears(shapes: Iterable[Tuple[int, int]], rows: int = 1024,
                 repeats: int = 5) -> Dict[str, float]:
    """Milliseconds per library of one pass over ``shapes`` (``(in, out)`` layers, ``rows`` rows).

    Each layer is timed in both libraries alternately; the minimum of ``repeats`` is kept.
    """
    shapes = list(shapes)
    total = {'torch': 0.0, 'onednn': 0.0}
    g = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        for k, n in shapes:
            x = torch.randn(rows, k, generator=g)
            w = torch.randn(n, k, generator=g)
            b = torch.randn(n, generator=g)
            best = {'torch': float('inf'), 'onednn': float('inf')}
            for r in range(repeats + 1):
                for lib, fn in (('torch', F.linear), ('onednn', _onednn_linear)):
                    t0 = time.perf_counter()
                    fn(x, w, b)
                    if r:                       # the first round warms both up
                        best[lib] = min(best[lib], time.perf_counter() - t0)
            for lib in total:
                total[lib] += best[lib] * 1e3
    return total


def choose_linear_backend(model: nn.Module, rows: int = 1024) -> Tuple[str, Dict[str, float]]:
    """``('onednn' | 'torch', timings)``: oneDNN where it runs the model's layers 10 % faster."""
    if not onednn_linear_available():
        return 'torch', {}
    shapes = layer_shapes(model)
    if not shapes:
        return 'torch', {}
    ms = time_linears(shapes, rows)
    choice = 'onednn' if ms['onednn'] <= (1.0 - MIN_GAIN) * ms['torch'] else 'torch'
    return choice, {k: round(v, 3) for k, v in ms.items()}


def apply_linear_backend(model: nn.Module, backend: str = 'auto') -> str:
    """Run ``model``'s plain linear layers on ``backend``; returns the backend in effect.

    ``'auto'``: :func:`choose_linear_backend`; ``'torch'``: ``nn.Linear`` (undoes a swap);
    ``'onednn'``: :class:`OneDNNLinear` (``ValueError`` where this torch has no oneDNN linear).
    Only for a CPU model prepared for inference; the swap keeps the state dict's keys.
    """
    if backend not in LINEAR_BACKENDS:
        raise ValueError(f'linear backend must be one of {LINEAR_BACKENDS}, got {backend!r}')
    if backend == 'auto':
        backend, _ = choose_linear_backend(model)
    if backend == 'onednn' and not onednn_linear_available():
        raise ValueError('linear backend onednn: this torch build has no oneDNN fp32 linear '
                         '(torch.ops.mkldnn._linear_pointwise)')
    for parent, name, layer in _linears(model):
        if backend == 'onednn' and type(layer) is nn.Linear:
            setattr(parent, name, OneDNNLinear(layer))
        elif backend == 'torch' and type(layer) is OneDNNLinear:
            plain = nn.Linear(layer.in_features, layer.out_features, bias=layer.bias is not None,
                              device=layer.weight.device, dtype=layer.weight.dtype)
            plain.weight, plain.bias = layer.weight, layer.bias
            setattr(parent, name, plain)
    return backend
