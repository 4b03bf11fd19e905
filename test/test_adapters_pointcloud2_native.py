"""The compiled PointCloud2 decoder gives the numpy path's bits on every layout, or falls back.

``read_points(native=True)`` (csrc/pointcloud2.c) against ``read_points(native=False)`` (the
numpy path): the same shape, dtype, dropped count and bytes, on random layouts (any point step,
row padding, both byte orders, all eight datatypes, count > 1, NaN / inf, float64 beyond
float32's range), the layouts of real sensors (padded xyzi, xyz + intensity + ring + time,
big-endian, float64 timestamps, uint8 / uint16 intensity), zero points, the real nuScenes and
KITTI sweeps and the cloud of a KITTI bag written from ../shared/realdata. Without a compiler or
with ``SCAFUSION_NATIVE=0`` the numpy path runs and says why.
"""
import os
import subprocess
import sys

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField

from msg_adapters import pointcloud2 as P
from msg_adapters.lidar import decode_cloud
import realdata_bags as R

NATIVE = P.native_decoder_available()
needs_native = pytest.mark.skipif(not NATIVE,
                                  reason=f'compiled decoder: {P.native_decoder_error()}')
NP = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _msg(fields, data, height, width, point_step, row_step, big, dense):
    return PointCloud2(height=height, width=width, is_bigendian=big, point_step=point_step,
                       row_step=row_step, data=bytes(data), is_dense=dense,
                       fields=[PointField(name=n, offset=o, datatype=d, count=c)
                               for n, o, d, c in fields])


def _values(rng, dt, shape, nan_rate):
    """Random values of PointField datatype ``dt`` (floats with NaN / inf / huge ones)."""
    t = np.dtype(NP[dt])
    if t.kind in 'iu':
        info = np.iinfo(t)
        return rng.integers(info.min, info.max, shape, dtype=t, endpoint=True)
    v = rng.normal(0, 50, shape).astype(t)
    special = rng.random(shape)
    v[special < nan_rate] = np.nan
    v[(special >= nan_rate) & (special < 1.5 * nan_rate)] = np.inf
    v[(special >= 1.5 * nan_rate) & (special < 2 * nan_rate)] = -np.inf
    if t == np.float64:   # beyond float32's range: inf only after the cast
        v[(special > 0.97)] = 1e39
    v[special > 0.99] = -0.0
    return v


def _random_cloud(rng, nan_rate=0.05):
    """A random valid layout: ``(msg, field names)``."""
    big = bool(rng.random() < 0.4)
    nf = int(rng.integers(1, 7))
    names = list(rng.permutation(['x', 'y', 'z', 'intensity', 'ring', 't', 'a', 'b'])[:nf])
    if rng.random() < 0.7:   # x, y, z present (the NaN check then looks at them only)
        names = ['x', 'y', 'z'] + [n for n in names if n not in 'xyz']
    fields, off = [], int(rng.integers(0, 3))
    for name in names:
        dt = int(rng.choice([7, 7, 7, 8, 1, 2, 3, 4, 5, 6]))
        count = 1 if name in 'xyz' or rng.random() < 0.8 else int(rng.integers(2, 4))
        size = np.dtype(NP[dt]).itemsize
        if rng.random() < 0.7:
            off += (-off) % size   # aligned as a C struct
        fields.append((name, off, dt, count))
        off += size * count
    point_step = off + int(rng.choice([0, 0, 1, 4, 7]))
    height = int(rng.choice([1, 1, 2, 3]))
    width = int(rng.integers(0, 700))
    row_step = point_step * width + int(rng.choice([0, 0, 3, 16]))
    order = '>' if big else '<'
    dt = np.dtype({'names': [f[0] for f in fields],
                   'formats': [(order + NP[f[2]], (f[3],)) if f[3] > 1 else order + NP[f[2]]
                               for f in fields],
                   'offsets': [f[1] for f in fields], 'itemsize': point_step})
    buf = bytearray(rng.integers(0, 256, row_step * height, dtype=np.uint8).tobytes())
    for r in range(height):
        rec = np.zeros(width, dt)
        for name, _, d, c in fields:
            rec[name] = _values(rng, d, (width, c) if c > 1 else (width,), nan_rate)
        start = r * row_step
        # padding bytes keep their random content: nothing may read them
        raw = np.frombuffer(rec.tobytes(), np.uint8).reshape(width, point_step) if width \
            else np.zeros((0, point_step), np.uint8)
        view = np.frombuffer(buf, np.uint8, count=width * point_step, offset=start)
        mask = np.zeros(point_step, bool)
        for _, o, d, c in fields:
            mask[o:o + np.dtype(NP[d]).itemsize * c] = True
        merged = np.where(mask, raw, view.reshape(width, point_step))
        buf[start:start + width * point_step] = merged.tobytes()
    dense = bool(rng.random() < 0.5)
    msg = _msg(fields, buf, height, width, point_step, row_step, big, dense)
    return msg, P.field_names(msg), [f[0] for f in fields]


def _same(a, b):
    """Bitwise equality of two read_points results (arrays, or (array, dropped))."""
    if isinstance(a, tuple):
        assert a[1] == b[1], f'dropped {a[1]} != {b[1]}'
        a, b = a[0], b[0]
    assert a.shape == b.shape and a.dtype == b.dtype, (a.shape, b.shape, a.dtype, b.dtype)
    assert a.tobytes() == b.tobytes()
    assert a.flags.writeable and b.flags.writeable


def _both(msg, fields, **kw):
    return (P.read_points(msg, fields, native=True, **kw),
            P.read_points(msg, fields, native=False, **kw))


@needs_native
def test_random_layouts_bit_identical():
    rng = np.random.default_rng(12)
    checked = dropped = 0
    for _ in range(400):
        msg, expanded, bases = _random_cloud(rng)
        k = int(rng.integers(1, len(expanded) + 1))
        pick = list(rng.choice(expanded, k, replace=False))
        for fields in (pick, bases):
            for out in (np.float32, np.float64):
                for remove in (True, False):
                    a, b = _both(msg, fields, remove_nans=remove, dtype=out,
                                 return_num_dropped=True)
                    _same(a, b)
                    checked += 1
                    dropped += a[1]
                if msg.height > 1:
                    _same(*_both(msg, fields, remove_nans=False, organized=True, dtype=out))
    assert checked == 400 * 2 * 2 * 2 and dropped > 1000   # NaN rows were really dropped


def _sensor_layout(n, rng, big=False, nan_rate=0.1, **fields):
    """``encode_cloud`` layout of named arrays, optionally as big-endian bytes."""
    lay = P.encode_cloud(fields, is_dense=False)
    if big:
        dt = P.cloud_dtype([PointField(name=a, offset=o, datatype=d, count=c)
                            for a, o, d, c in lay.fields], lay.point_step)
        rec = np.frombuffer(lay.data, dt)
        big_dt = dt.newbyteorder('>')
        out = np.zeros(n, big_dt)
        for name in dt.names:
            out[name] = rec[name]
        data = out.tobytes()
    else:
        data = lay.data
    return _msg(lay.fields, data, 1, n, lay.point_step, lay.row_step, big, False)


def _sensor_clouds():
    rng = np.random.default_rng(3)
    n = 5000
    xyz = rng.normal(0, 20, (n, 3)).astype(np.float32)
    xyz[rng.random(n) < 0.1, rng.integers(0, 3)] = np.nan
    xyz[rng.random(n) < 0.01, 2] = -np.inf
    x, y, z = xyz.T
    inten = rng.random(n).astype(np.float32) * 255
    ring = (np.arange(n) % 32).astype(np.uint16)
    t = rng.random(n).astype(np.float32)
    clouds = {
        # Velodyne-style padded xyzi: x y z _ intensity (32 B)
        'padded_xyzi': P.to_pointcloud2({'x': x, 'y': y, 'z': z, 'intensity': inten},
                                        point_step=32, is_dense=False),
        'xyz_intensity_ring_time': P.to_pointcloud2(
            {'x': x, 'y': y, 'z': z, 'intensity': inten, 'ring': ring, 'time': t},
            is_dense=False),
        'big_endian': _sensor_layout(n, rng, big=True, x=x, y=y, z=z, intensity=inten,
                                     ring=ring, time=t),
        'float64_fields': P.to_pointcloud2(
            {'x': x.astype(np.float64) * 1e30, 'y': y.astype(np.float64), 'z': z,
             'intensity': inten, 'timestamp': 1.7e9 + t.astype(np.float64)}, is_dense=False),
        'uint8_intensity': P.to_pointcloud2(
            {'x': x, 'y': y, 'z': z, 'intensity': (inten).astype(np.uint8)}, is_dense=False),
        'uint16_intensity_ouster': P.to_pointcloud2(
            {'x': x, 'y': y, 'z': z, 't': (t * 1e8).astype(np.uint32),
             'reflectivity': ring, 'intensity': (inten * 100).astype(np.uint16),
             'ring': ring.astype(np.uint8), 'range': (t * 1e5).astype(np.uint32)},
            point_step=48, is_dense=False),
        'lying_is_dense': P.to_pointcloud2({'x': x, 'y': y, 'z': z, 'intensity': inten},
                                           is_dense=True),
        'all_nan': P.to_pointcloud2({'x': np.full(n, np.nan, np.float32), 'y': y, 'z': z}),
        'zero_points': P.to_pointcloud2({'x': x[:0], 'y': y[:0], 'z': z[:0],
                                         'intensity': inten[:0]}),
        'organized': P.to_pointcloud2({'x': xyz[:4800, 0].reshape(32, 150),
                                       'y': xyz[:4800, 1].reshape(32, 150),
                                       'z': xyz[:4800, 2].reshape(32, 150)}, organized=True),
    }
    return clouds


@needs_native
@pytest.mark.parametrize('name', list(_sensor_clouds()))
def test_sensor_layouts_bit_identical(name):
    msg = _sensor_clouds()[name]
    names = P.field_names(msg)
    requests = [tuple(names), ('x', 'y', 'z'), tuple(reversed(names))]
    if 'intensity' in names:
        requests.append(('x', 'y', 'z', 'intensity'))
        requests.append(('intensity',))
    for fields in requests:
        for out in (np.float32, np.float64):
            for remove in (True, False):
                _same(*_both(msg, fields, remove_nans=remove, dtype=out,
                             return_num_dropped=True))
    # decode_cloud (what the node runs) through either path
    msg.header.stamp.sec = 1
    a = decode_cloud(msg) if 'x' in names else None
    if a is not None:
        orig = P._NATIVE._lib
        try:
            P._NATIVE._lib = None    # the module's loaded library hidden: numpy path
            b = decode_cloud(msg)
        finally:
            P._NATIVE._lib = orig
        assert a[2].tobytes() == b[2].tobytes() and a[:2] == b[:2]


@needs_native
def test_nan_rows_dropped_in_order():
    xyz = np.arange(30, dtype=np.float32).reshape(10, 3)
    xyz[[0, 3, 4, 9], [0, 1, 2, 1]] = [np.nan, np.inf, -np.inf, np.nan]
    msg = P.xyz_to_pointcloud2(xyz, intensity=np.arange(10, dtype=np.float32))
    out, dropped = P.read_points(msg, ('x', 'y', 'z', 'intensity'), native=True,
                                 return_num_dropped=True)
    assert dropped == 4
    assert out[:, 3].tolist() == [1, 2, 5, 6, 7, 8]
    assert np.array_equal(out[:, :3], xyz[[1, 2, 5, 6, 7, 8]])


@needs_native
def test_blocks_with_every_drop_pattern():
    """Drops at block edges, whole blocks dropped, runs of one (the C works in blocks)."""
    n = 2000
    rng = np.random.default_rng(5)
    for pattern in ('first_last', 'whole_block', 'alternate', 'random'):
        xyz = rng.normal(size=(n, 3)).astype(np.float32)
        if pattern == 'first_last':
            xyz[[0, 127, 128, 255, 256, n - 1], 0] = np.nan
        elif pattern == 'whole_block':
            xyz[128:512, 1] = np.nan
        elif pattern == 'alternate':
            xyz[::2, 2] = np.inf
        else:
            xyz[rng.random(n) < 0.3, 0] = np.nan
        for extra in ({}, {'ring': np.arange(n, dtype=np.uint16)}):
            msg = P.xyz_to_pointcloud2(xyz, **extra)
            _same(*_both(msg, P.field_names(msg), return_num_dropped=True))


@needs_native
@pytest.mark.parametrize('dt', [1, 2, 3, 4, 5, 6])
def test_small_integers_inside_float_words(dt):
    """x y z float32 + a 1-, 2- or 4-byte integer at each byte of its own word (a point step
    of whole words: the copy converts the integers in the same vector loop, signed and
    unsigned, uint32 beyond 2**31 and int32 beyond float32's 24-bit mantissa rounding as
    numpy's cast), every extreme value."""
    rng = np.random.default_rng(dt)
    n = 1000
    size = np.dtype(NP[dt]).itemsize
    for r in range(0, 5 - size):
        for tail in (False, True):
            fields = [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1), ('v', 12 + r, dt, 1)]
            if tail:
                fields.append(('t', 16, 7, 1))
            step = 16 + 4 * tail
            rec = np.zeros(n, np.dtype({'names': [f[0] for f in fields],
                                        'formats': ['<' + NP[f[2]] for f in fields],
                                        'offsets': [f[1] for f in fields],
                                        'itemsize': step}))
            for name, _, d, _ in fields:
                rec[name] = _values(rng, d, (n,), 0.1)
            info = np.iinfo(NP[dt])
            rec['v'][:4] = [info.min, info.max, 0, -1 if info.min else 1]
            raw = bytearray(rng.integers(0, 256, n * step, dtype=np.uint8).tobytes())
            mask = np.zeros(step, bool)
            for _, o, d, _ in fields:
                mask[o:o + np.dtype(NP[d]).itemsize] = True
            merged = np.where(mask, np.frombuffer(rec.tobytes(), np.uint8).reshape(n, step),
                              np.frombuffer(raw, np.uint8).reshape(n, step))
            msg = _msg(fields, merged.tobytes(), 1, n, step, n * step, False, False)
            for remove in (True, False):
                a, b = _both(msg, [f[0] for f in fields], remove_nans=remove,
                             return_num_dropped=True)
                _same(a, b)
                if not remove:   # the extremes, exactly
                    assert a[0][:4, 3].tolist() == rec['v'][:4].astype(np.float32).tolist()


@needs_native
@pytest.mark.parametrize('count', [5, 12, 40])
def test_many_columns(count):
    """Up to 8, up to 16 and more output columns (the C decoder's three check paths)."""
    rng = np.random.default_rng(count)
    n = 700
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    xyz[rng.random(n) < 0.2, 1] = np.nan
    extra = rng.normal(size=(n, count)).astype(np.float32)
    extra[rng.random((n, count)) < 0.05] = np.inf     # not checked: x, y, z are there
    for arrays in ({'x': xyz[:, 0], 'y': xyz[:, 1], 'z': xyz[:, 2], 'v': extra},
                   {'v': extra, 'w': extra[:, 0].astype(np.float64)}):
        msg = P.to_pointcloud2(arrays)
        for out in (np.float32, np.float64):
            a, b = _both(msg, P.field_names(msg), dtype=out, return_num_dropped=True)
            _same(a, b)
            assert a[1] > 0


@needs_native
def test_real_sweeps_bit_identical(tmp_path):
    if not R.HAVE_NUS or not R.HAVE_KITTI:
        pytest.skip('../shared/realdata not present')
    _, _, _, files, _ = R.nuscenes_tables()
    nus = np.fromfile(files['LIDAR_TOP'], np.float32).reshape(-1, 5)
    kitti = np.fromfile(R.KITTI / 'velodyne' / '000001.bin', np.float32).reshape(-1, 4)
    msgs = [P.to_pointcloud2({n: nus[:, i] for i, n in enumerate(
        ('x', 'y', 'z', 'intensity', 'ring'))}),
        P.to_pointcloud2({n: kitti[:, i] for i, n in enumerate(('x', 'y', 'z', 'i'))}),
        _sensor_layout(len(nus), None, big=True, x=nus[:, 0], y=nus[:, 1], z=nus[:, 2],
                       intensity=nus[:, 3], ring=nus[:, 4].astype(np.uint16))]
    # the cloud as a recorded bag holds it (rosbags deserialisation, numpy data)
    from rosbags.highlevel import AnyReader
    bag = tmp_path / 'kitti'
    R.write_kitti_bag(bag)
    with AnyReader([bag]) as reader:
        for conn, _, raw in reader.messages():
            if conn.msgtype == 'sensor_msgs/msg/PointCloud2':
                msgs.append(reader.deserialize(raw, conn.msgtype))
    assert len(msgs) == 4
    for msg in msgs:
        names = P.field_names(msg)
        for fields in (tuple(names), tuple(names[:4])):
            for out in (np.float32, np.float64):
                a, b = _both(msg, fields, dtype=out, return_num_dropped=True)
                _same(a, b)
                assert len(a[0]) > 1000
    assert np.array_equal(P.read_points(msgs[0], ('x', 'y', 'z', 'intensity', 'ring')), nus)
    assert np.array_equal(P.read_points(msgs[3], ('x', 'y', 'z', 'i')), kitti)


@needs_native
def test_malformed_clouds_fail_the_same_way():
    """Validation comes first: both paths give the same PointCloud2 errors."""
    good = P.xyz_to_pointcloud2(np.zeros((4, 3), np.float32))
    for change in ({'data': b'\0' * 10}, {'row_step': 4}, {'point_step': 0}):
        msg = _msg([(f.name, f.offset, f.datatype, f.count) for f in good.fields],
                   change.get('data', bytes(good.data)), 1, 4,
                   change.get('point_step', good.point_step),
                   change.get('row_step', good.row_step), False, True)
        errors = []
        for native in (True, False):
            with pytest.raises(ValueError, match='PointCloud2') as e:
                P.read_points(msg, native=native)
            errors.append(str(e.value))
        assert errors[0] == errors[1]


@needs_native
def test_validated_requests_take_the_fast_path(monkeypatch):
    """A request validated once on an rclpy layout is decoded again without the validation
    (the same bits and dropped counts); sizes are still checked, and anything the fast path
    does not know goes through the validated path with its errors."""
    rng = np.random.default_rng(7)
    for _ in range(30):
        msg, names, _ = _random_cloud(rng)
        for remove in (True, False):
            first = P.read_points(msg, tuple(names), remove_nans=remove, native=True,
                                  return_num_dropped=True)
            again = P.read_points(msg, tuple(names), remove_nans=remove, native=True,
                                  return_num_dropped=True)
            ref = P.read_points(msg, tuple(names), remove_nans=remove, native=False,
                                return_num_dropped=True)
            _same(first, ref)
            _same(again, ref)
    good = P.xyz_to_pointcloud2(rng.normal(size=(50, 3)).astype(np.float32))
    P.read_points(good, ('x', 'y', 'z'))        # validated: registered
    key = P._fast_request(good, ('x', 'y', 'z'), True, np.float32)[0]
    assert key in P._VALIDATED_REQUESTS

    def no_validation(msg):
        raise AssertionError('validated path taken')
    ref = P.read_points(good, ('x', 'y', 'z'), native=False)
    with monkeypatch.context() as m:     # the registered request skips _validated ...
        m.setattr(P, '_validated', no_validation)
        assert np.array_equal(P.read_points(good, ('x', 'y', 'z')), ref)
        with pytest.raises(AssertionError, match='validated path'):   # ... a new one not
            P.read_points(good, ('x', 'y'))
    fields = [(f.name, f.offset, f.datatype, f.count) for f in good.fields]
    for data, step, row in ((bytes(good.data)[:100], 12, 600), (bytes(good.data), 12, 4),
                            (bytes(good.data), 0, 600)):
        bad = _msg(fields, data, 1, 50, step, row, False, True)
        errors = []
        for native in (True, False):
            with pytest.raises(ValueError, match='PointCloud2') as e:
                P.read_points(bad, ('x', 'y', 'z'), native=native)
            errors.append(str(e.value))
        assert errors[0] == errors[1]
    empty = _msg(fields, b'', 1, 0, 12, 0, False, True)
    assert P.read_points(empty, ('x', 'y', 'z')).shape == (0, 3)
    assert P.read_points(good, ['x', 'y', 'z']).shape == (50, 3)      # a list: not hashable
    unchecked = _msg(fields, bytes(good.data), 1, 50, 12, 600, False, True)
    unchecked._check_fields = False       # rclpy's setters accept anything then
    unchecked.height = -1
    with pytest.raises(ValueError, match='PointCloud2: negative size'):
        P.read_points(unchecked, ('x', 'y', 'z'))
    assert P.cloud_dtype(iter(good.fields), 12).names == ('x', 'y', 'z')   # any iterable


def _probe(env_extra, tmp_path):
    """Run the decoder in a fresh process; return (available, error, sha of a result)."""
    code = ('import hashlib, numpy as np\n'
            'from msg_adapters import pointcloud2 as P\n'
            'rng = np.random.default_rng(1)\n'
            'xyz = rng.normal(size=(3000, 3)).astype(np.float32)\n'
            'xyz[::7, 1] = np.nan\n'
            'msg = P.xyz_to_pointcloud2(xyz, ring=(np.arange(3000) % 32).astype(np.uint16))\n'
            'out = P.read_points(msg, ("x", "y", "z", "ring"))\n'
            'print(P.native_decoder_available())\n'
            'print(P.native_decoder_error())\n'
            'print(hashlib.sha256(out.tobytes()).hexdigest(), out.shape)\n')
    env = dict(os.environ, PYTHONPATH=REPO, SCAFUSION_NATIVE_CACHE=str(tmp_path / 'cache'),
               **env_extra)
    r = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.splitlines()


def test_fallback_without_compiler_or_when_disabled(tmp_path):
    disabled = _probe({'SCAFUSION_NATIVE': '0'}, tmp_path)
    no_cc = _probe({'CC': str(tmp_path / 'no-such-cc')}, tmp_path)
    assert disabled[:2] == ['False', 'disabled by SCAFUSION_NATIVE=0']
    assert no_cc[0] == 'False' and 'no C compiler' in no_cc[1]
    assert disabled[2] == no_cc[2]
    if NATIVE:   # the compiled decoder (built into the empty cache) gives the same bits
        built = _probe({}, tmp_path)
        assert built[:2] == ['True', 'None'] and built[2] == disabled[2]
        assert list((tmp_path / 'cache').glob('pointcloud2_*.so'))


def test_native_true_raises_when_unavailable(monkeypatch):
    lib = P.NativeLibrary(P._NATIVE_SOURCE, 'pointcloud2', P._NATIVE_FLAGS, {})
    monkeypatch.setenv('SCAFUSION_NATIVE', '0')
    monkeypatch.setattr(P, '_NATIVE', lib)
    msg = P.xyz_to_pointcloud2(np.zeros((3, 3), np.float32))
    with pytest.raises(RuntimeError, match='SCAFUSION_NATIVE=0'):
        P.read_points(msg, native=True)
    assert P.read_points(msg).shape == (3, 3)    # the default falls back
    assert not P.native_decoder_available()
