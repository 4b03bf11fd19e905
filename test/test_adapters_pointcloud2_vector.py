"""The compiled decoder's point-vector path: the numpy path's bits, inside its buffers.

csrc/pointcloud2.c decodes float32 word layouts of up to 8 columns (the point's words back to
back, integer fields inside their own word, no byte swap) one 8-lane vector per point, and
whole-word points (point_step = 4 k) in groups of full vectors; NaN rows are dropped by not
advancing the output row. Checked here against ``read_points(native=False)``: every column
count 1..8, point steps of whole words and with padding (also not a multiple of 4), words that
start after unselected fields, integers at each byte of their word, the widths around the
group and block sizes, rows with padding, NaN / inf patterns that switch between the grouped
and the per-point blocks. The vector loads and stores are 32 bytes wide: a cloud and an output
that end at a page with no access rights prove that nothing reads or writes past them.
"""
import ctypes
import ctypes.util
import mmap

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField

from msg_adapters import pointcloud2 as P

needs_native = pytest.mark.skipif(not P.native_decoder_available(),
                                  reason=f'compiled decoder: {P.native_decoder_error()}')
NP = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}
WIDTHS = (1, 2, 3, 5, 8, 9, 31, 63, 64, 65, 127, 129, 300)


def _layout(rng, k, lead, pad, ints):
    """Fields: ``lead`` unselected float words, then k selected columns of one word each
    (x y z first; with ``ints`` some integers at a random byte of their word), ``pad`` bytes."""
    fields, names = [('lead%d' % i, 4 * i, 7, 1) for i in range(lead)], []
    for j in range(k):
        name = 'xyz'[j] if j < 3 else 'c%d' % j
        dt = 7
        if ints and j >= 1 and rng.random() < 0.5:
            dt = int(rng.choice([1, 2, 3, 4, 5]))    # uint32 takes the general path
        size = np.dtype(NP[dt]).itemsize
        fields.append((name, 4 * (lead + j) + int(rng.integers(0, 5 - size)), dt, 1))
        names.append(name)
    return fields, names, 4 * (lead + k) + pad


def _cloud(rng, fields, point_step, height, width, row_pad, nan):
    """PointCloud2 of random values (padding bytes random too) with a NaN / inf pattern."""
    row_step = point_step * width + row_pad
    buf = np.frombuffer(bytearray(rng.integers(0, 256, row_step * height, dtype=np.uint8)),
                        np.uint8)
    n = height * width
    for name, off, dt, _ in fields:
        t = np.dtype('<' + NP[dt])
        if t.kind in 'iu':
            info = np.iinfo(t)
            v = rng.integers(info.min, info.max, n, dtype=t, endpoint=True)
        else:
            v = rng.normal(0, 30, n).astype(t)
            if name in 'xyz':
                if nan == 'sparse':
                    v[rng.random(n) < 0.002] = np.nan
                elif nan == 'ten':
                    v[rng.random(n) < 0.1 / 3] = np.nan
                elif nan == 'bursts':   # runs of bad points between long clean runs
                    run = (np.arange(n) // 97) % 3 == 1
                    v[run & (rng.random(n) < 0.5)] = np.inf
                elif nan == 'all':
                    v[:] = -np.inf
        raw = np.frombuffer(v.tobytes(), np.uint8).reshape(n, t.itemsize)
        for r in range(height):
            start = r * row_step
            rows = buf[start:start + width * point_step].reshape(width, point_step)
            rows[:, off:off + t.itemsize] = raw[r * width:(r + 1) * width]
    return PointCloud2(height=height, width=width, is_bigendian=False, point_step=point_step,
                       row_step=row_step, data=buf.tobytes(), is_dense=bool(rng.random() < .5),
                       fields=[PointField(name=a, offset=o, datatype=d, count=c)
                               for a, o, d, c in fields])


def _same(a, b):
    assert a[1] == b[1], f'dropped {a[1]} != {b[1]}'
    assert a[0].shape == b[0].shape and a[0].dtype == b[0].dtype
    assert a[0].tobytes() == b[0].tobytes()


@needs_native
@pytest.mark.parametrize('k', range(1, 9))
def test_point_vector_layouts_bit_identical(k):
    rng = np.random.default_rng(100 + k)
    runs = 0
    for lead in (0, 1):
        for pad in (0, 1, 4, 7):
            for ints in (False, True):
                fields, names, step = _layout(rng, k, lead, pad, ints)
                for width in WIDTHS:
                    nan = ('none', 'sparse', 'ten', 'bursts', 'all')[runs % 5]
                    height, row_pad = (1, 0) if runs % 3 else (int(rng.integers(2, 4)),
                                                               int(rng.choice([0, 3, 16])))
                    msg = _cloud(rng, fields, step, height, width, row_pad, nan)
                    for remove in (True, False):
                        kw = dict(remove_nans=remove, return_num_dropped=True)
                        _same(P.read_points(msg, names, native=True, **kw),
                              P.read_points(msg, names, native=False, **kw))
                    runs += 1
    assert runs == 2 * 4 * 2 * len(WIDTHS)


@needs_native
def test_long_whole_word_cloud_switches_block_modes():
    """A 32-beam-sized cloud of the bench's layout (x y z intensity f4, ring u2, time f4):
    clean stretches (streamed blocks), a stretch with 10 % NaN (per-point blocks), single NaN
    points at each place of a block between clean ones; all six fields (whole words, groups of
    4 points), x y z intensity (padded: one point per vector) and x y z."""
    rng = np.random.default_rng(9)
    n = 57600
    arrays = {c: rng.normal(size=n).astype(np.float32) for c in ('x', 'y', 'z', 'intensity')}
    arrays['ring'] = (np.arange(n) % 32).astype(np.uint16)
    arrays['time'] = rng.random(n).astype(np.float32)
    x = arrays['x']
    x[20000:30000][rng.random(10000) < 0.1] = np.nan
    x[[0, 63, 64, 40000, n - 1]] = np.nan
    x[30080 + 64 * 5 * np.arange(64) + np.arange(64)] = np.nan   # one at each place of a block
    msg = P.to_pointcloud2(arrays, 'lidar', 1)
    assert msg.point_step == 24
    names = ('x', 'y', 'z', 'intensity', 'ring', 'time')
    for fields in (names, names[:4], names[:3]):
        kw = dict(return_num_dropped=True)
        a = P.read_points(msg, fields, native=True, **kw)
        _same(a, P.read_points(msg, fields, native=False, **kw))
        assert a[1] == int(np.isnan(x).sum())


class _Guarded:
    """``size`` bytes that end where a page without access rights begins (libc mmap)."""

    def __init__(self, size):
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6', use_errno=True)
        libc.mmap.restype = ctypes.c_void_p
        libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int,
                              ctypes.c_int, ctypes.c_long]
        libc.mprotect.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        libc.munmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
        self.libc, page = libc, mmap.PAGESIZE
        self.pages = (size + page - 1) // page + 1
        self.base = libc.mmap(None, self.pages * page, mmap.PROT_READ | mmap.PROT_WRITE,
                              mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS, -1, 0)
        assert self.base not in (None, ctypes.c_void_p(-1).value)
        guard = self.base + (self.pages - 1) * page
        assert libc.mprotect(guard, page, 0) == 0     # PROT_NONE
        self.addr = guard - size

    def close(self):
        self.libc.munmap(self.base, self.pages * mmap.PAGESIZE)


@needs_native
@pytest.mark.parametrize('k', [1, 3, 4, 6, 8])
def test_no_access_past_the_cloud_or_the_output(k):
    """The decoder reads the cloud and writes the (n, k) output up to their last byte only
    (both end at a page without access rights): a stray 32-byte vector load or store would
    crash the test."""
    rng = np.random.default_rng(k)
    lib = P._NATIVE.load()
    for pad in (0, 1, 4):
        fields, names, step = _layout(rng, k, 0, pad, True)
        for width in (1, 2, 3, 7, 64, 65, 130):
            for height, row_pad in ((1, 0), (2, 3)):
                msg = _cloud(rng, fields, step, height, width, row_pad, 'ten')
                data = bytes(msg.data)
                ref, dropped = P.read_points(msg, names, native=False,
                                             return_num_dropped=True)
                dtype = P.cloud_dtype(msg.fields, step)
                plan = P._read_plan(dtype, tuple(names), step, False, np.dtype(np.float32),
                                    True)
                src, dst = _Guarded(len(data)), _Guarded(4 * k * height * width)
                try:
                    ctypes.memmove(src.addr, data, len(data))
                    m = lib.scaf_pc2_decode(src.addr, height, width, step, msg.row_step,
                                            plan.prog_ptr, dst.addr)
                    assert m == height * width - dropped
                    got = ctypes.string_at(dst.addr, 4 * k * m)
                finally:
                    src.close()
                    dst.close()
                assert got == ref.tobytes()
