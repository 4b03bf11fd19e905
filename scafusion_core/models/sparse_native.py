"""Build and load the C kernels of the CPU sparse convolution (``csrc/sparse_conv.c``).

The kernels are plain C with pthreads (no torch headers, so the build takes about a second),
compiled with the machine's C compiler on first use into a per-user cache keyed by the source,
the flags, the compiler and the CPU (:mod:`scafusion_core.native_build`), and called through
:mod:`ctypes` on contiguous tensors' data pointers. Where no compiler is found, or the build
fails, :func:`load` returns ``None`` (the reason is in :func:`load_error`) and the
SparseEncoder falls back to the pure-torch table path of :mod:`.sparse_conv_cpu`.

Environment:

- ``SCAFUSION_NATIVE_CACHE``: cache folder (default ``$XDG_CACHE_HOME/scafusion`` or
  ``~/.cache/scafusion``).
- ``SCAFUSION_NATIVE=0``: never build or load the kernels (pure-torch path).
- ``CC``: the compiler (default ``cc``).
"""
import ctypes
import os
from typing import Optional

from scafusion_core import native_build
from scafusion_core.native_build import cache_dir  # noqa: F401 (public: onnx_deploy)

_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'csrc', 'sparse_conv.c')
_FLAGS = ('-O3', '-march=native', '-fPIC', '-shared', '-pthread', '-std=gnu99',
          '-fno-strict-aliasing')

_P = ctypes.c_void_p
_I = ctypes.c_int64
_C = ctypes.c_int
_SIGNATURES = {
    'scaf_build_table': ([_P, _I, _P, _P, _I, _P, _P, _P, _P, _C], _C),
    'scaf_build_table_subm': ([_P, _I, _P, _P, _P, _C], _C),
    'scaf_strided_outputs': ([_P, _I, _P, _P, _P, _P, _P, _P], _I),
    'scaf_strided_table': ([_P, _I, _I, _P, _I, _P], _C),
    'scaf_invert_table': ([_P, _I, _I, _I, _P], _C),
    'scaf_compact': ([_P, _I, _I, _I, _P, _P, _C], _C),
    'scaf_conv_forward': ([_P, _I, _P, _I, _P, _P, _I, _P, _P, _P, _C, _C], _C),
    'scaf_conv_weight_grad': ([_P, _I, _P, _I, _I, _P, _P, _I, _P, _C], _C),
}

_LIBRARY = native_build.NativeLibrary(_SOURCE, 'sparse_conv', _FLAGS, _SIGNATURES)


def library_path(cc: str) -> str:
    """Cache path of the built kernels for compiler ``cc`` on this CPU."""
    return _LIBRARY.library_path(cc)


def build(cc: Optional[str] = None) -> str:
    """Compile the kernels (if not cached) and return the shared library's path.

    Raises:
        RuntimeError: no compiler, or the compiler failed (its message included).
    """
    return _LIBRARY.build(cc)


def load() -> Optional[ctypes.CDLL]:
    """Return the kernels as a :class:`ctypes.CDLL`, building them on first use.

    ``None`` if they are unavailable (see :func:`load_error`).
    """
    return _LIBRARY.load()


def load_error() -> Optional[str]:
    """Why :func:`load` returned ``None`` (``None`` when the kernels are loaded)."""
    return _LIBRARY.load_error()


def available() -> bool:
    """Return True when the C kernels are built and loaded."""
    return _LIBRARY.available()
