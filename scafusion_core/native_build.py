"""Compile a plain-C source file into a per-user cache and load it through :mod:`ctypes`.

Standard library only (no torch, no numpy): used by the sparse-convolution kernels
(:mod:`scafusion_core.models.sparse_native`) and by the PointCloud2 decoder of
:mod:`msg_adapters.pointcloud2`. A :class:`NativeLibrary` builds its source with the machine's C
compiler on first use, into a cache file keyed by the source, the flags, the compiler (path
and version) and the CPU, and loads it once per process. Where no compiler is found, the build
fails or the library is disabled, :meth:`NativeLibrary.load` returns ``None`` and
:meth:`NativeLibrary.load_error` says why (callers fall back to their Python path).

Environment:

- ``SCAFUSION_NATIVE_CACHE``: cache folder (default ``$XDG_CACHE_HOME/scafusion`` or
  ``~/.cache/scafusion``; a per-user folder in the temp dir when that is not writable).
- ``SCAFUSION_NATIVE=0``: never build or load any native library.
- ``CC``: the compiler (default ``cc``).
- ``SCAFUSION_MARCH``: build for this ``-march`` target instead of ``native`` (the flag
  ``-march=native`` of every library is replaced), e.g. ``x86-64-v3`` (AVX2 + FMA, no
  AVX-512) to run and time the kernels' AVX2 path on an AVX-512 host. torch's own kernels are
  not affected.
"""
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from typing import Dict, Optional, Sequence, Tuple, Union

DISABLE_ENV = 'SCAFUSION_NATIVE'
MARCH_ENV = 'SCAFUSION_MARCH'
Sources = Union[str, Sequence[str]]


def _sources(source: Sources) -> Tuple[str, ...]:
    return (source,) if isinstance(source, str) else tuple(source)


def cache_dir() -> str:
    """Per-user cache folder of built libraries (and exported ONNX graphs)."""
    explicit = os.environ.get('SCAFUSION_NATIVE_CACHE')
    if explicit:
        return explicit
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return os.path.join(base, 'scafusion')


def cpu_signature() -> str:
    """CPU feature line of ``/proc/cpuinfo`` (the processor name elsewhere)."""
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith(('flags', 'Features')):
                    return line.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def compiler_version(cc: str) -> str:
    """First line of ``cc --version`` ('' when it cannot be run)."""
    try:
        return subprocess.run([cc, '--version'], capture_output=True, text=True,
                              timeout=30).stdout.splitlines()[0]
    except (OSError, subprocess.SubprocessError, IndexError):
        return ''


def library_path(source: Sources, stem: str, flags: Sequence[str], cc: str) -> str:
    """Cache path ``<cache>/<stem>_<key>.so`` of ``source`` built with ``cc`` and ``flags``.

    ``source``: one ``.c`` file or several (compiled into one library, hashed in order).
    ``flags`` go through :func:`target_flags` (``SCAFUSION_MARCH``), as :func:`build`'s do.
    """
    flags = target_flags(flags)
    h = hashlib.sha256()
    for path in _sources(source):
        with open(path, 'rb') as f:
            h.update(f.read())
    for part in (' '.join(flags), cc, compiler_version(cc), cpu_signature(),
                 platform.machine()):
        h.update(part.encode())
    return os.path.join(cache_dir(), f'{stem}_{h.hexdigest()[:16]}.so')


def target_flags(flags: Sequence[str]) -> Tuple[str, ...]:
    """Return ``flags`` with ``-march=native`` replaced by ``-march=$SCAFUSION_MARCH`` if set.

    Raises:
        ValueError: ``SCAFUSION_MARCH`` is not a plain target name.
    """
    march = os.environ.get(MARCH_ENV, '').strip()
    if not march:
        return tuple(flags)
    if not all(c.isalnum() or c in '-_.' for c in march):
        raise ValueError(f'{MARCH_ENV}={march!r}: not a -march target name '
                         '(e.g. native, x86-64-v3, znver3, armv8.2-a)')
    return tuple(f'-march={march}' if f == '-march=native' else f for f in flags)


def build(source: Sources, stem: str, flags: Sequence[str], cc: Optional[str] = None) -> str:
    """Compile ``source`` (if not cached) and return the shared library's path.

    ``flags`` go through :func:`target_flags` (``SCAFUSION_MARCH``).

    Raises:
        RuntimeError: no compiler, or the compiler failed (its message included).
        ValueError: a malformed ``SCAFUSION_MARCH``.
    """
    flags = target_flags(flags)
    cc = cc or os.environ.get('CC', 'cc')
    if shutil.which(cc) is None:
        raise RuntimeError(f'no C compiler {cc!r} on PATH')
    path = library_path(source, stem, flags, cc)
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
        proc = subprocess.run([cc, *flags, *_sources(source), '-o', tmp], capture_output=True,
                              text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f'{cc} failed on {" ".join(_sources(source))}: '
                               f'{proc.stderr.strip()[-2000:]}')
        os.replace(tmp, path)   # atomic: concurrent builders agree on the same file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


class NativeLibrary:
    """C source file(s), built on first :meth:`load` and loaded once per process.

    Args:
        source: path of the ``.c`` file, or several paths (one library).
        stem: name prefix of the cached library.
        flags: compiler flags (must make a shared library, e.g. ``-shared -fPIC``).
        signatures: function name -> ``(argtypes, restype)`` set on the loaded functions.
        fallback_flags: further flag sets tried in order when a build or load with the
            previous ones fails (e.g. without ``-fopenmp``); the errors of all are reported.
    """

    def __init__(self, source: Sources, stem: str, flags: Sequence[str],
                 signatures: Dict[str, tuple], fallback_flags: Sequence[Sequence[str]] = ()):
        self.source = _sources(source)
        self.stem = stem
        self.flags = tuple(flags)
        self.flag_sets = (self.flags,) + tuple(tuple(f) for f in fallback_flags)
        self.loaded_flags: Optional[Tuple[str, ...]] = None
        self.signatures = dict(signatures)
        self._lock = threading.Lock()
        self._lib: Optional[ctypes.CDLL] = None
        self._error: Optional[str] = None
        self._tried = False

    def library_path(self, cc: str) -> str:
        """Cache path of the library built with compiler ``cc`` on this CPU."""
        return library_path(self.source, self.stem, self.flags, cc)

    def build(self, cc: Optional[str] = None, flags: Optional[Sequence[str]] = None) -> str:
        """Compile (if not cached) and return the library's path (RuntimeError on failure)."""
        return build(self.source, self.stem, self.flags if flags is None else flags, cc)

    def load(self) -> Optional[ctypes.CDLL]:
        """Return the library, building it on first use; ``None`` if unavailable."""
        if self._tried:
            return self._lib
        with self._lock:
            if self._tried:
                return self._lib
            if os.environ.get(DISABLE_ENV, '1') == '0':
                self._error = f'disabled by {DISABLE_ENV}=0'
            else:
                errors = []
                for flags in self.flag_sets:
                    try:
                        lib = ctypes.CDLL(self.build(flags=flags))
                        for name, (args, res) in self.signatures.items():
                            fn = getattr(lib, name)
                            fn.argtypes = list(args)
                            fn.restype = res
                    except (RuntimeError, OSError, subprocess.SubprocessError,
                            AttributeError) as exc:
                        errors.append(str(exc) if len(self.flag_sets) == 1 else
                                      f'{" ".join(flags)}: {exc}')
                        continue
                    self._lib, self.loaded_flags = lib, target_flags(flags)
                    break
                if self._lib is None:
                    self._error = '; '.join(errors)
            self._tried = True
        return self._lib

    def load_error(self) -> Optional[str]:
        """Why :meth:`load` returned ``None`` (``None`` when the library is loaded)."""
        self.load()
        return self._error

    def available(self) -> bool:
        """Return True when the library is built and loaded."""
        return self.load() is not None
