"""Build and load the CPU C kernels (``csrc/sparse_conv.c``, ``voxelize.c``, ``sca.c``).

The kernels are plain C (no torch headers, so the build takes about a second), threaded on the
OpenMP pool torch already holds (``-fopenmp``; ``libgomp.so.1`` resolves to torch's copy, so
there is one pool and torch's spinning workers do not compete with a second set of threads),
or on pthreads where that build or load fails. They are compiled with the machine's C compiler
on first use into a per-user cache keyed by the sources, the flags, the compiler and the CPU
(:mod:`scafusion_core.native_build`), and called through :mod:`ctypes` on contiguous tensors'
data pointers. Where no compiler is found, or every build fails, :func:`load` returns ``None``
(the reason is in :func:`load_error`) and the SparseEncoder falls back to the pure-torch table
path of :mod:`.sparse_conv_cpu` (the voxelizer to the torch code of :mod:`.voxelize`, SCA to
its torch form in :mod:`.attention`). Built without OpenMP, SCA's two passes run on one thread.

Environment:

- ``SCAFUSION_NATIVE_CACHE``: cache folder (default ``$XDG_CACHE_HOME/scafusion`` or
  ``~/.cache/scafusion``).
- ``SCAFUSION_NATIVE=0``: never build or load the kernels (pure-torch path).
- ``CC``: the compiler (default ``cc``).
"""
import ctypes
import os
from typing import Optional, Sequence

from scafusion_core import native_build
from scafusion_core.native_build import cache_dir  # noqa: F401 (public: onnx_deploy)

_CSRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'csrc')
# one library: the sparse convolution and the voxelizer of the LiDAR path, and SCA's two
# passes over the fused BEV (csrc/sca.c)
_SOURCES = (os.path.join(_CSRC, 'sparse_conv.c'), os.path.join(_CSRC, 'voxelize.c'),
            os.path.join(_CSRC, 'sca.c'))
_FLAGS = ('-O3', '-march=native', '-fPIC', '-shared', '-pthread', '-std=gnu99',
          '-fno-strict-aliasing')
# First choice: the kernels run on the OpenMP pool torch already holds (libgomp.so.1 resolves
# to torch's copy), so they do not compete with torch's spinning workers; else pthreads.
_OPENMP_FLAGS = ('-fopenmp',)

_P = ctypes.c_void_p
_I = ctypes.c_int64
_C = ctypes.c_int
_SIGNATURES = {
    'scaf_rulebook': ([_P, _I, _P, _P, _I, _P, _P, _P, _P, _P, _C], _I),
    'scaf_strided_mask': ([_P, _I, _P, _P, _P, _P, _P, _I, _I], _I),
    'scaf_mask_sites': ([_P, _I, _I, _P, _P], _C),
    'scaf_transpose_pairs': ([_P, _P, _I, _I, _P, _P], _C),
    'scaf_pairs_to_table': ([_P, _P, _I, _I, _I, _P], _C),
    'scaf_conv_forward': ([_P, _I, _P, _I, _P, _P, _I, _P, _P, _P, _C, _C], _C),
    'scaf_conv_weight_grad': ([_P, _I, _P, _I, _I, _P, _P, _I, _P, _C], _C),
    'scaf_uses_openmp': ([], _C),
    'scaf_voxel_assign': ([_P, _I, _I, _P, _P, _P, _I, _I, _P, _P, _P, _P], _I),
    'scaf_voxel_scatter': ([_P, _I, _I, _P, _P, _I, _P], _C),
    'scaf_voxel_mean': ([_P, _I, _I, _P, _P, _I, _P], _C),
    'scaf_kmajor': ([_P, _P, _I, _I, _I, _P, _P, _C], _C),
    'scaf_kmajor_width': ([_I], _C),
    'scaf_conv_weight_grad_kmajor': ([_P, _I, _P, _I, _I, _P, _P, _I, _P, _C], _C),
    'scaf_conv_kmajor': ([_P, _I, _P, _I, _P, _P, _I, _I, _I, _P, _P, _P, _C, _C], _C),
    'scaf_sca_pool': ([_P, _I, _I, _I, _I, _C, _P, _P, _P, _P], _C),
    'scaf_sca_apply': ([_P, _P, _P, _P, _I, _I, _I, _I, _C, _P], _C),
    'scaf_vector_path': ([], ctypes.c_char_p),
}

_LIBRARY = native_build.NativeLibrary(_SOURCES, 'sparse_conv', _FLAGS + _OPENMP_FLAGS,
                                      _SIGNATURES, fallback_flags=(_FLAGS,))


def _flags(openmp: bool) -> tuple:
    return _FLAGS + _OPENMP_FLAGS if openmp else _FLAGS


#: the C sources of the kernel library, in build order (public for benches and tests that
#: rebuild the kernels another way: an earlier commit's source, another target)
SOURCES = _SOURCES


def library_flags(openmp: bool = True) -> tuple:
    """Compiler flags of the kernel library as loaded, else its production flags."""
    return _LIBRARY.loaded_flags or native_build.target_flags(_flags(openmp))


def library_path(cc: str, openmp: bool = True, extra_flags: Sequence[str] = ()) -> str:
    """Cache path of the built kernels for compiler ``cc`` on this CPU."""
    return native_build.library_path(_SOURCES, 'sparse_conv',
                                     _flags(openmp) + tuple(extra_flags), cc)


def build(cc: Optional[str] = None, openmp: bool = True,
          extra_flags: Sequence[str] = ()) -> str:
    """Compile the kernels (if not cached) and return the shared library's path.

    ``openmp``: build with ``-fopenmp`` (chunks on the process's OpenMP pool) instead of
    pthreads. ``extra_flags``: appended to the flags (e.g. the ``-D`` switches that rebuild
    an earlier register tiling of csrc/sparse_conv.c for timing or comparison).

    Raises:
        RuntimeError: no compiler, or the compiler failed (its message included).
    """
    return _LIBRARY.build(cc, flags=_flags(openmp) + tuple(extra_flags))


def open_library(path: str) -> ctypes.CDLL:
    """Load a built kernel library at ``path`` with the kernels' signatures set."""
    lib = ctypes.CDLL(path)
    for name, (args, res) in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes = list(args)
        fn.restype = res
    return lib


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


def uses_openmp() -> bool:
    """Return True when the loaded kernels run on the OpenMP pool (False: pthreads / none)."""
    lib = load()
    return bool(lib is not None and lib.scaf_uses_openmp())


def vector_path() -> Optional[str]:
    """Vector path the loaded kernels were built with: ``avx512``, ``avx2``, ``neon``, ``generic``.

    Chosen at compile time by the build target's ``__AVX512F__`` / ``__AVX2__`` /
    ``__ARM_NEON`` (csrc/sparse_conv.c); ``None`` when the kernels are not loaded.
    """
    lib = load()
    return None if lib is None else lib.scaf_vector_path().decode()
