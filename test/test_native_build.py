"""``scafusion_core.native_build``: C source -> per-user cache -> ctypes, with honest fallbacks."""
import ctypes
import os
import platform
import shutil

import pytest

from scafusion_core import native_build as NB
from scafusion_core.models import sparse_native

FLAGS = ('-O2', '-fPIC', '-shared')
SIG = {'twice': ([ctypes.c_int64], ctypes.c_int64)}
HAVE_CC = shutil.which('cc') is not None


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv('SCAFUSION_NATIVE_CACHE', str(tmp_path / 'cache'))
    monkeypatch.delenv('SCAFUSION_NATIVE', raising=False)
    monkeypatch.delenv('CC', raising=False)
    return tmp_path / 'cache'


def _source(tmp_path, body='return 2 * x;'):
    src = tmp_path / 'twice.c'
    src.write_text('#include <stdint.h>\nint64_t twice(int64_t x) { ' + body + ' }\n')
    return str(src)


@pytest.mark.skipif(not HAVE_CC, reason='no C compiler')
def test_build_load_and_cache_key(tmp_path, cache):
    src = _source(tmp_path)
    lib = NB.NativeLibrary(src, 'twice', FLAGS, SIG)
    assert lib.available() and lib.load_error() is None
    assert lib.load().twice(21) == 42
    path = lib.library_path('cc')
    assert path.startswith(str(cache)) and path.endswith('.so')
    assert [p.name for p in cache.iterdir()] == [path.split('/')[-1]]
    # the key follows the source and the flags; the same inputs give the same file
    assert NB.library_path(src, 'twice', FLAGS, 'cc') == path
    assert NB.library_path(src, 'twice', FLAGS + ('-g',), 'cc') != path
    _source(tmp_path, 'return 3 * x;')
    assert NB.library_path(src, 'twice', FLAGS, 'cc') != path
    fresh = NB.NativeLibrary(src, 'twice', FLAGS, SIG)
    assert fresh.load().twice(21) == 63 and len(list(cache.iterdir())) == 2


def test_no_compiler_and_disabled(tmp_path, cache, monkeypatch):
    src = _source(tmp_path)
    monkeypatch.setenv('CC', str(tmp_path / 'no-such-cc'))
    lib = NB.NativeLibrary(src, 'twice', FLAGS, SIG)
    assert lib.load() is None and 'no C compiler' in lib.load_error()
    monkeypatch.delenv('CC')
    monkeypatch.setenv('SCAFUSION_NATIVE', '0')
    off = NB.NativeLibrary(src, 'twice', FLAGS, SIG)
    assert not off.available() and off.load_error() == 'disabled by SCAFUSION_NATIVE=0'
    assert not cache.exists()   # nothing was built


@pytest.mark.skipif(not HAVE_CC, reason='no C compiler')
def test_failed_build_reports_the_compiler_error(tmp_path, cache):
    src = _source(tmp_path, 'return undefined_name;')
    lib = NB.NativeLibrary(src, 'twice', FLAGS, SIG)
    assert lib.load() is None
    assert 'failed on' in lib.load_error() and 'undefined_name' in lib.load_error()
    assert not list(cache.glob('*.so'))   # no half-written library left behind
    missing = NB.NativeLibrary(_source(tmp_path), 'twice', FLAGS,
                               {'absent': ([], ctypes.c_int)})
    assert missing.load() is None and 'absent' in missing.load_error()


def test_sparse_native_uses_the_helper():
    """The sparse kernels' library is a NativeLibrary: one build path for both."""
    assert isinstance(sparse_native._LIBRARY, NB.NativeLibrary)
    assert sparse_native.cache_dir is NB.cache_dir
    assert sparse_native.library_path('cc') == NB.library_path(
        sparse_native._SOURCES, 'sparse_conv', sparse_native._FLAGS + ('-fopenmp',), 'cc')
    assert sparse_native.library_path('cc', openmp=False) == NB.library_path(
        sparse_native._SOURCES, 'sparse_conv', sparse_native._FLAGS, 'cc')


@pytest.mark.skipif(not HAVE_CC, reason='no C compiler')
def test_several_sources_and_fallback_flags(tmp_path, cache):
    """Two files make one library; a flag set that fails falls back to the next one."""
    a = tmp_path / 'a.c'
    b = tmp_path / 'b.c'
    a.write_text('#include <stdint.h>\nint64_t helper(int64_t x);\n'
                 'int64_t twice(int64_t x) { return helper(x) * 2; }\n')
    b.write_text('#include <stdint.h>\nint64_t helper(int64_t x) { return x + 1; }\n')
    lib = NB.NativeLibrary([str(a), str(b)], 'two', ('-fno-such-flag',) + FLAGS, SIG,
                           fallback_flags=[FLAGS])
    assert lib.load().twice(20) == 42 and lib.loaded_flags == FLAGS
    assert NB.library_path(str(a), 'one', FLAGS, 'cc') != \
        NB.library_path([str(a), str(b)], 'one', FLAGS, 'cc')
    bad = NB.NativeLibrary([str(a)], 'alone', ('-fno-such-flag',) + FLAGS, SIG,
                           fallback_flags=[FLAGS])
    assert bad.load() is None      # helper undefined: both flag sets fail, both reported
    assert bad.load_error().count('failed on') + bad.load_error().count('undefined') >= 2


def _expected_vector_path():
    """The path the kernels must choose on this host (from /proc/cpuinfo and the machine)."""
    flags = NB.cpu_signature().split()
    if platform.machine() in ('aarch64', 'arm64'):
        return 'neon'
    if 'avx512f' in flags:
        return 'avx512'
    if 'avx2' in flags:
        return 'avx2'
    return 'generic'


@pytest.mark.skipif(not HAVE_CC, reason='no C compiler')
@pytest.mark.skipif(bool(os.environ.get(NB.MARCH_ENV)), reason='SCAFUSION_MARCH is set')
def test_kernels_report_the_vector_path_of_this_host(cache):
    """-march=native builds the path the CPU has; both libraries say which (bench JSON keys)."""
    from msg_adapters import pointcloud2
    if not sparse_native.available():
        pytest.fail(f'compiler present, kernels not loaded: {sparse_native.load_error()}')
    assert pointcloud2.native_decoder_available(), pointcloud2.native_decoder_error()
    want = _expected_vector_path()
    assert sparse_native.vector_path() == want
    assert pointcloud2.native_decoder_vector_path() == want


@pytest.mark.skipif(not HAVE_CC, reason='no C compiler')
@pytest.mark.skipif(platform.machine() != 'x86_64' or 'avx2' not in NB.cpu_signature().split(),
                    reason='needs an x86-64 host with AVX2')
def test_scafusion_march_builds_another_target(cache, monkeypatch):
    """SCAFUSION_MARCH=x86-64-v3 builds the AVX2 path, on an AVX-512 host too (for timing it)."""
    import msg_adapters.pointcloud2 as pc2
    src = os.path.join(os.path.dirname(pc2.__file__), 'csrc', 'pointcloud2.c')
    flags = ('-O3', '-march=native', '-fPIC', '-shared', '-std=gnu99')
    sig = {'scaf_pc2_vector_path': ([], ctypes.c_char_p)}
    monkeypatch.setenv(NB.MARCH_ENV, 'x86-64-v3')
    lib = NB.NativeLibrary(src, 'pc2_march', flags, sig)
    assert lib.load() is not None, lib.load_error()
    assert lib.load().scaf_pc2_vector_path().decode() == 'avx2'
    assert '-march=x86-64-v3' in lib.loaded_flags and '-march=native' not in lib.loaded_flags
    monkeypatch.delenv(NB.MARCH_ENV)
    native = NB.NativeLibrary(src, 'pc2_march', flags, sig)
    assert native.load().scaf_pc2_vector_path().decode() == _expected_vector_path()


def test_scafusion_march_must_be_a_target_name(monkeypatch):
    monkeypatch.setenv(NB.MARCH_ENV, 'native -O0; rm')
    with pytest.raises(ValueError, match='SCAFUSION_MARCH'):
        NB.target_flags(('-O3', '-march=native'))
    monkeypatch.setenv(NB.MARCH_ENV, 'znver3')
    assert NB.target_flags(('-O3', '-march=native')) == ('-O3', '-march=znver3')
    monkeypatch.delenv(NB.MARCH_ENV)
    assert NB.target_flags(('-O3', '-march=native')) == ('-O3', '-march=native')
