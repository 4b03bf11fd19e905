"""Build and load the C kernels of the CPU sparse convolution (``csrc/sparse_conv.c``).

The kernels are plain C with pthreads (no torch headers, so the build takes about a second),
compiled with the machine's C compiler on first use into a per-user cache keyed by the source,
the flags, the compiler and the CPU, and called through :mod:`ctypes` on contiguous tensors'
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

_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'csrc', 'sparse_conv.c')
_FLAGS = ('-O3', '-march=native', '-fPIC', '-shared', '-pthread', '-std=gnu99',
          '-fno-strict-aliasing')

_lock = threading.Lock()
_lib = None
_error: Optional[str] = None
_tried = False

_P = ctypes.c_void_p
_I = ctypes.c_int64
_SIGNATURES = {
    'scaf_build_table': [_P, _I, _P, _P, _I, _P, _P, _P, _P, ctypes.c_int],
    'scaf_build_table_subm': [_P, _I, _P, _P, _P, ctypes.c_int],
    'scaf_strided_outputs': [_P, _I, _P, _P, _P, _P, _P, _P],
    'scaf_strided_table': [_P, _I, _I, _P, _I, _P],
    'scaf_invert_table': [_P, _I, _I, _I, _P],
    'scaf_compact': [_P, _I, _I, _I, _P, _P, ctypes.c_int],
    'scaf_conv_forward': [_P, _I, _P, _I, _P, _P, _I, _P, _P, _P, ctypes.c_int, ctypes.c_int],
    'scaf_conv_weight_grad': [_P, _I, _P, _I, _I, _P, _P, _I, _P, ctypes.c_int],
}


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


def library_path(cc: str) -> str:
    """Cache path of the built kernels for compiler ``cc`` on this CPU."""
    with open(_SOURCE, 'rb') as f:
        src = f.read()
    h = hashlib.sha256(src)
    for part in (' '.join(_FLAGS), cc, _compiler_version(cc), _cpu_signature(),
                 platform.machine()):
        h.update(part.encode())
    return os.path.join(cache_dir(), f'sparse_conv_{h.hexdigest()[:16]}.so')


def build(cc: Optional[str] = None) -> str:
    """Compile the kernels (if not cached) and return the shared library's path.

    Raises:
        RuntimeError: no compiler, or the compiler failed (its message included).
    """
    cc = cc or os.environ.get('CC', 'cc')
    if shutil.which(cc) is None:
        raise RuntimeError(f'no C compiler {cc!r} on PATH')
    path = library_path(cc)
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
        proc = subprocess.run([cc, *_FLAGS, _SOURCE, '-o', tmp], capture_output=True,
                              text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f'{cc} failed on {_SOURCE}: {proc.stderr.strip()[-2000:]}')
        os.replace(tmp, path)   # atomic: concurrent builders agree on the same file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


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
            try:
                lib = ctypes.CDLL(build())
                for name, args in _SIGNATURES.items():
                    fn = getattr(lib, name)
                    fn.argtypes = args
                    fn.restype = ctypes.c_int64 if name == 'scaf_strided_outputs' \
                        else ctypes.c_int
                _lib = lib
            except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
                _error = str(exc)
        _tried = True
    return _lib


def load_error() -> Optional[str]:
    """Why :func:`load` returned ``None`` (``None`` when the kernels are loaded)."""
    load()
    return _error


def available() -> bool:
    """Return True when the C kernels are built and loaded."""
    return load() is not None
