"""Build and load the C kernels of the CPU LiDAR path (``csrc/sparse_conv.c``, ``voxelize.c``).

The kernels are plain C (no torch headers, so the build takes about a second), threaded on the
OpenMP pool torch already holds (``-fopenmp``; ``libgomp.so.1`` resolves to torch's copy, so
there is one pool and torch's spinning workers do not compete with a second set of threads),
or on pthreads where that build or load fails. They are compiled with the machine's C compiler
on first use into a per-user cache keyed by the source, the flags, the compiler and the CPU,
and called through :mod:`ctypes` on contiguous tensors'
data pointers. Where no compiler is found, or the build fails, :func:`load` returns ``None``
(the reason is in :func:`load_error`) and the SparseEncoder falls back to the pure-torch table
path of :mod:`.sparse_conv_cpu`.

Environment:

- ``SCAFUSION_NATIVE_CACHE``: cache folder (default ``$XDG_CACHE_HOME/scafusion`` or
  ``~/.cache/scafusion``).
- ``SCAFUSION_NATIVE=0``: never build or load the kernels (pure-torch path).
- ``CC``: the compiler (default ``cc``).
"""
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from typing import Optional

_CSRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'csrc')
# one library: the sparse convolution and the voxelizer of the LiDAR path
_SOURCES = (os.path.join(_CSRC, 'sparse_conv.c'), os.path.join(_CSRC, 'voxelize.c'))
_FLAGS = ('-O3', '-march=native', '-fPIC', '-shared', '-pthread', '-std=gnu99',
          '-fno-strict-aliasing')
# First choice: the kernels run on the OpenMP pool torch already holds (libgomp.so.1 resolves
# to torch's copy), so they do not compete with torch's spinning workers; else pthreads.
_OPENMP_FLAGS = ('-fopenmp',)

_lock = threading.Lock()
_lib = None
_error: Optional[str] = None
_tried = False

_P = ctypes.c_void_p
_I = ctypes.c_int64
_SIGNATURES = {
    'scaf_rulebook': [_P, _I, _P, _P, _I, _P, _P, _P, _P, _P, ctypes.c_int],
    'scaf_strided_mask': [_P, _I, _P, _P, _P, _P, _P, _I, _I],
    'scaf_mask_sites': [_P, _I, _I, _P, _P],
    'scaf_transpose_pairs': [_P, _P, _I, _I, _P, _P],
    'scaf_pairs_to_table': [_P, _P, _I, _I, _I, _P],
    'scaf_conv_forward': [_P, _I, _P, _I, _P, _P, _I, _P, _P, _P, ctypes.c_int, ctypes.c_int],
    'scaf_conv_weight_grad': [_P, _I, _P, _I, _I, _P, _P, _I, _P, ctypes.c_int],
    'scaf_uses_openmp': [],
    'scaf_voxel_assign': [_P, _I, _I, _P, _P, _P, _I, _I, _P, _P, _P, _P],
    'scaf_voxel_scatter': [_P, _I, _I, _P, _P, _I, _P],
    'scaf_voxel_mean': [_P, _I, _I, _P, _P, _I, _P],
    'scaf_kmajor': [_P, _P, _I, _I, _I, _P, _P, ctypes.c_int],
    'scaf_kmajor_width': [_I],
    'scaf_conv_weight_grad_kmajor': [_P, _I, _P, _I, _I, _P, _P, _I, _P, ctypes.c_int],
    'scaf_conv_kmajor': [_P, _I, _P, _I, _P, _P, _I, _I, _I, _P, _P, _P, ctypes.c_int,
                         ctypes.c_int],
}
_RETURNS_INT64 = ('scaf_rulebook', 'scaf_strided_mask', 'scaf_voxel_assign')


def cache_dir() -> str:
    """Per-user cache folder of built kernels (and exported ONNX graphs)."""
    explicit = os.environ.get('SCAFUSION_NATIVE_CACHE')
    if explicit:
        return explicit
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return os.path.join(base, 'scafusion')


def _cpu_signature() -> str:
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith(('flags', 'Features')):
                    return line.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _compiler_version(cc: str) -> str:
    try:
        return subprocess.run([cc, '--version'], capture_output=True, text=True,
                              timeout=30).stdout.splitlines()[0]
    except (OSError, subprocess.SubprocessError, IndexError):
        return ''


def _flags(openmp: bool) -> tuple:
    return _FLAGS + _OPENMP_FLAGS if openmp else _FLAGS


def library_path(cc: str, openmp: bool = True) -> str:
    """Cache path of the built kernels for compiler ``cc`` on this CPU."""
    h = hashlib.sha256()
    for source in _SOURCES:
        with open(source, 'rb') as f:
            h.update(f.read())
    for part in (' '.join(_flags(openmp)), cc, _compiler_version(cc), _cpu_signature(),
                 platform.machine()):
        h.update(part.encode())
    return os.path.join(cache_dir(), f'sparse_conv_{h.hexdigest()[:16]}.so')


def build(cc: Optional[str] = None, openmp: bool = True) -> str:
    """Compile the kernels (if not cached) and return the shared library's path.

    ``openmp``: build with ``-fopenmp`` (chunks on the process's OpenMP pool) instead of
    pthreads.

    Raises:
        RuntimeError: no compiler, or the compiler failed (its message included).
    """
    cc = cc or os.environ.get('CC', 'cc')
    if shutil.which(cc) is None:
        raise RuntimeError(f'no C compiler {cc!r} on PATH')
    path = library_path(cc, openmp)
    if os.path.exists(path):
        return path
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        if not os.access(os.path.dirname(path), os.W_OK):
            raise PermissionError(os.path.dirname(path))
    except OSError:   # read-only home: a per-user folder in the temp dir
        path = os.path.join(tempfile.gettempdir(), f'scafusion-{os.getuid()}',
                            os.path.basename(path))
        if os.path.exists(path):
            return path
        os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix='.so', dir=os.path.dirname(path))
    os.close(fd)
    try:
        proc = subprocess.run([cc, *_flags(openmp), *_SOURCES, '-o', tmp], capture_output=True,
                              text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f'{cc} failed on {" ".join(_SOURCES)}: '
                               f'{proc.stderr.strip()[-2000:]}')
        os.replace(tmp, path)   # atomic: concurrent builders agree on the same file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _open(path: str) -> ctypes.CDLL:
    lib = ctypes.CDLL(path)
    for name, args in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes = args
        fn.restype = ctypes.c_int64 if name in _RETURNS_INT64 else ctypes.c_int
    return lib


def uses_openmp() -> bool:
    """Return True when the loaded kernels run on the OpenMP pool (False: pthreads / none)."""
    lib = load()
    return bool(lib is not None and lib.scaf_uses_openmp())


def load() -> Optional[ctypes.CDLL]:
    """Return the kernels as a :class:`ctypes.CDLL`, building them on first use.

    ``None`` if they are unavailable (see :func:`load_error`).
    """
    global _lib, _error, _tried
    if _tried:
        return _lib
    with _lock:
        if _tried:
            return _lib
        if os.environ.get('SCAFUSION_NATIVE', '1') == '0':
            _error = 'disabled by SCAFUSION_NATIVE=0'
        else:
            errors = []
            for openmp in (True, False):
                try:
                    _lib = _open(build(openmp=openmp))
                    break
                except (RuntimeError, OSError, AttributeError,
                        subprocess.SubprocessError) as exc:
                    errors.append(f'{"openmp" if openmp else "pthreads"} build: {exc}')
            if _lib is None:
                _error = '; '.join(errors)
        _tried = True
    return _lib


def load_error() -> Optional[str]:
    """Why :func:`load` returned ``None`` (``None`` when the kernels are loaded)."""
    load()
    return _error


def available() -> bool:
    """Return True when the C kernels are built and loaded."""
    return load() is not None
