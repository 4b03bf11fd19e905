"""PointCloud2 codec: reference decoder, layouts, real nuScenes sweep, malformed input."""
import os
import struct

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from rosbags.typesys import get_typestore, Stores
from sensor_msgs.msg import PointCloud2, PointField

from msg_adapters.pointcloud2 import (encode_cloud, read_points, read_structured,
                                      to_pointcloud2)

TS = get_typestore(Stores.ROS2_JAZZY)
FMT = {1: 'b', 2: 'B', 3: 'h', 4: 'H', 5: 'i', 6: 'I', 7: 'f', 8: 'd'}
SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
NP = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LIDAR = os.path.join(REPO, '..', 'shared', 'realdata', 'nuscenes_scene0061_sample', 'data',
                     'LIDAR_TOP',
                     'n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin')


def ref_decode(fields, data, height, width, point_step, row_step, big, names):
    """Independent per-point decoder with struct.unpack."""
    order = '>' if big else '<'
    out = []
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            row = []
            for name in names:
                f, k = fields[name]
                off = base + f[1] + k * SIZE[f[2]]
                row.append(struct.unpack_from(order + FMT[f[2]], data, off)[0])
            out.append(row)
    return np.array(out, np.float64).reshape(-1, len(names)).astype(np.float32)


def make_msg(kind, fields, data, height, width, point_step, row_step, big, dense=True):
    if kind == 'rclpy':
        return PointCloud2(height=height, width=width, is_bigendian=big, point_step=point_step,
                           row_step=row_step, data=bytes(data), is_dense=dense,
                           fields=[PointField(name=n, offset=o, datatype=d, count=c)
                                   for n, o, d, c in fields])
    PF = TS.types['sensor_msgs/msg/PointField']
    hdr = TS.types['std_msgs/msg/Header'](
        stamp=TS.types['builtin_interfaces/msg/Time'](sec=0, nanosec=0), frame_id='')
    return TS.types['sensor_msgs/msg/PointCloud2'](
        header=hdr, height=height, width=width, fields=[PF(n, o, d, c) for n, o, d, c in fields],
        is_bigendian=big, point_step=point_step, row_step=row_step,
        data=np.frombuffer(bytes(data), np.uint8).copy(), is_dense=dense)


@st.composite
def layouts(draw):
    nf = draw(st.integers(1, 5))
    fields, off = [], draw(st.integers(0, 3))
    for i in range(nf):
        dt = draw(st.integers(1, 8))
        count = draw(st.integers(1, 3))
        fields.append((f'f{i}', off, dt, count))
        off += SIZE[dt] * count + draw(st.integers(0, 5))
    point_step = off + draw(st.integers(0, 6))
    height = draw(st.integers(1, 3))
    width = draw(st.integers(0, 6))
    row_step = width * point_step + draw(st.integers(0, 7))
    big = draw(st.booleans())
    seed = draw(st.integers(0, 2 ** 31))
    return fields, point_step, height, width, row_step, big, seed


@settings(max_examples=60, deadline=None)
@given(layouts(), st.sampled_from(['rclpy', 'rosbags']))
def test_fast_path_matches_reference(layout, kind):
    fields, point_step, height, width, row_step, big, seed = layout
    rng = np.random.default_rng(seed)
    data = bytearray(rng.integers(0, 256, row_step * height, dtype=np.uint8).tobytes())
    # make float fields finite so NaN filtering does not interfere
    order = '>' if big else '<'
    for r in range(height):
        for c in range(width):
            for _, o, d, cnt in fields:
                if d in (7, 8):
                    for k in range(cnt):
                        struct.pack_into(order + FMT[d], data,
                                         r * row_step + c * point_step + o + k * SIZE[d],
                                         float(rng.normal()))
    msg = make_msg(kind, fields, data, height, width, point_step, row_step, big)
    before = bytes(msg.data)
    fmap, names = {}, []
    for n, o, d, cnt in fields:
        for k in range(cnt):
            nm = n if cnt == 1 else f'{n}_{k}'
            fmap[nm] = ((n, o, d, cnt), k)
            names.append(nm)
    got = read_points(msg, [f[0] for f in fields], remove_nans=False)
    ref = ref_decode(fmap, bytes(data), height, width, point_step, row_step, big, names)
    np.testing.assert_array_equal(got, ref)
    assert bytes(msg.data) == before
    s = read_structured(msg, organized=True)
    assert s.shape == (height, width)
    if width:
        np.testing.assert_array_equal(s[names[0]].reshape(-1).astype(np.float32), ref[:, 0])


def test_padded_xyzirt_roundtrip_and_zero_copy():
    n = 1000
    rng = np.random.default_rng(0)
    arrays = {'x': rng.normal(size=n).astype('f4'), 'y': rng.normal(size=n).astype('f4'),
              'z': rng.normal(size=n).astype('f4'), 'intensity': rng.random(n).astype('f4'),
              'ring': (np.arange(n) % 32).astype('u2'), 'time': rng.random(n).astype('f8')}
    for backend in (None, TS):
        msg = to_pointcloud2(arrays, 'lidar', 123, backend=backend, point_step=32)
        assert msg.point_step == 32 and msg.row_step == 32 * n
        pts = read_points(msg, ('x', 'y', 'z', 'intensity', 'ring', 'time'))
        ref = np.stack([arrays[k].astype('f4') for k in arrays], 1)
        np.testing.assert_array_equal(pts, ref)
        s = read_structured(msg)
        assert np.shares_memory(s, np.frombuffer(msg.data, np.uint8))
        assert not s.flags.writeable
        np.testing.assert_array_equal(s['time'], arrays['time'])


def test_nan_filtering_and_dense():
    xyz = np.array([[1, 2, 3], [np.nan, 0, 0], [4, 5, np.inf], [7, 8, 9]], np.float32)
    msg = to_pointcloud2({'x': xyz[:, 0], 'y': xyz[:, 1], 'z': xyz[:, 2]})
    assert msg.is_dense is False
    pts, dropped = read_points(msg, return_num_dropped=True)
    np.testing.assert_array_equal(pts, xyz[[0, 3]])
    assert dropped == 2
    # drivers lie: is_dense=True still filtered
    msg.is_dense = True
    assert len(read_points(msg)) == 2
    assert len(read_points(msg, remove_nans=False)) == 4


def test_nan_filter_precheck_edge_cases():
    """The sum-of-squares pre-check: huge finite values overflow it but drop nothing; a NaN in
    an unchecked column (intensity) keeps the point; -inf alone is caught."""
    n = 1000
    x = np.linspace(-50, 50, n).astype(np.float32)
    arrays = {'x': x.copy(), 'y': x[::-1].copy(), 'z': np.zeros(n, np.float32),
              'intensity': np.ones(n, np.float32)}
    arrays['x'][10] = 3e38                        # finite, its square overflows float32
    arrays['intensity'][20] = np.nan
    msg = to_pointcloud2(arrays)
    pts, dropped = read_points(msg, ('x', 'y', 'z', 'intensity'), return_num_dropped=True)
    assert dropped == 0 and len(pts) == n and np.isnan(pts[20, 3])
    arrays['y'][30] = -np.inf
    pts, dropped = read_points(to_pointcloud2(arrays), ('x', 'y', 'z'),
                               return_num_dropped=True)
    assert dropped == 1 and np.isfinite(pts).all() and len(pts) == n - 1


def test_big_endian_not_mutated():
    vals = np.arange(12, dtype='>f4')
    data = vals.tobytes()
    fields = [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)]
    for kind in ('rclpy', 'rosbags'):
        msg = make_msg(kind, fields, data, 1, 4, 12, 48, True)
        pts = read_points(msg)
        np.testing.assert_array_equal(pts, np.arange(12, dtype='f4').reshape(4, 3))
        assert bytes(msg.data) == data
        s = read_structured(msg)
        assert s.dtype['x'].byteorder in ('<', '=')


def test_count_and_unnamed_and_organized():
    fields = [('normal', 0, 7, 3), ('', 12, 2, 1)]
    data = b''.join(struct.pack('<fffB', i, i + .5, i + .25, i) for i in range(12))
    msg = make_msg('rclpy', fields, data, 4, 3, 13, 39, False)
    pts = read_points(msg, ('normal', 'unnamed_field_1'))
    assert pts.shape == (12, 4)
    np.testing.assert_array_equal(pts[:, 3], np.arange(12))
    org = read_points(msg, ('normal_1',), remove_nans=False, organized=True)
    assert org.shape == (4, 3, 1) and org[1, 0, 0] == 3.5
    org2 = to_pointcloud2({'x': np.zeros((4, 3), 'f4')}, organized=True)
    assert (org2.height, org2.width) == (4, 3)


def test_empty_cloud():
    msg = make_msg('rclpy', [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)], b'', 1, 0, 12, 0,
                   False)
    assert read_points(msg).shape == (0, 3)


@pytest.mark.parametrize('mutate,match', [
    (lambda m: setattr(m, 'row_step', 5), 'row_step'),
    (lambda m: setattr(m, 'data', bytes(m.data)[:-1]), 'data has'),
    (lambda m: setattr(m, 'point_step', 8), 'exceeds point_step'),
    (lambda m: m.fields.__setitem__(0, PointField(name='x', offset=0, datatype=9, count=1)),
     'unknown datatype'),
    (lambda m: m.fields.__setitem__(1, PointField(name='x', offset=4, datatype=7, count=1)),
     'duplicate'),
])
def test_malformed(mutate, match):
    msg = to_pointcloud2({'x': np.zeros(4, 'f4'), 'y': np.zeros(4, 'f4'),
                          'z': np.zeros(4, 'f4')})
    mutate(msg)
    with pytest.raises(ValueError, match=match):
        read_points(msg)


def test_missing_field_and_inconsistent_sizes():
    msg = to_pointcloud2({'x': np.zeros(4, 'f4')})
    with pytest.raises(ValueError, match="missing field 'y'"):
        read_points(msg)
    with pytest.raises(ValueError, match='inconsistent'):
        encode_cloud({'x': np.zeros(4, 'f4'), 'y': np.zeros(5, 'f4')})
    with pytest.raises(ValueError, match='unsupported dtype'):
        encode_cloud({'x': np.zeros(4, 'c8')})
    with pytest.raises(ValueError, match='not a PointCloud2'):
        read_points(object())


@pytest.mark.skipif(not os.path.exists(LIDAR), reason='../shared real data absent')
@pytest.mark.parametrize('backend', [None, TS])
def test_real_nuscenes_sweep_bit_exact(backend):
    pts = np.fromfile(LIDAR, np.float32).reshape(-1, 5)
    names = ('x', 'y', 'z', 'intensity', 'ring')
    msg = to_pointcloud2({n: pts[:, i] for i, n in enumerate(names)}, 'LIDAR_TOP', 1,
                         backend=backend)
    if backend is not None:
        raw = TS.serialize_cdr(msg, 'sensor_msgs/msg/PointCloud2')
        msg = TS.deserialize_cdr(raw, 'sensor_msgs/msg/PointCloud2')
    out = read_points(msg, names)
    assert out.shape == (34688, 5)
    assert out.tobytes() == pts.tobytes()


# ----------------------------------------------------------------- issue 12: bounded decoding
def _pc(fields, point_step, width, data, big=False, height=1):
    return PointCloud2(height=height, width=width, point_step=point_step,
                       row_step=point_step * width, is_bigendian=big, data=data,
                       fields=[PointField(name=n, offset=o, datatype=d, count=c)
                               for n, o, d, c in fields])


def test_huge_field_count_rejected_fast():
    import time
    m = _pc([('x', 0, 7, 100000)], 400000, 1, bytes(400000))
    t = time.perf_counter()
    with pytest.raises(ValueError, match='PointCloud2: 100000 field values'):
        read_points(m, ('x',))
    assert time.perf_counter() - t < 0.5


def test_no_fields_requested():
    m = to_pointcloud2({'x': np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match='no fields requested'):
        read_points(m, ())


def test_values_near_float32_max_no_overflow_warning():
    xyz = np.full((5, 3), 3e38, np.float32)
    m = to_pointcloud2({'x': xyz[:, 0], 'y': xyz[:, 1], 'z': xyz[:, 2]})
    with np.errstate(over='raise', invalid='raise'):
        out = read_points(m, ('x', 'y', 'z'))
    assert out.shape == (5, 3) and np.all(out == np.float32(3e38))
    big = to_pointcloud2({'x': np.array([1e300, 1.0]), 'y': np.zeros(2), 'z': np.zeros(2)})
    with np.errstate(over='raise', invalid='raise'):
        out = read_points(big, ('x', 'y', 'z'))
    assert out.tolist() == [[1.0, 0.0, 0.0]]    # the overflowing point is dropped (inf)


def test_big_endian_overlapping_fields_read_structured():
    # 'a' (u4 at 0) overlaps 'lo' (u2 at 2) and 'b' (u2 at 0)
    data = struct.pack('>I', 0x11223344) * 2
    m = _pc([('a', 0, 6, 1), ('b', 0, 4, 1), ('lo', 2, 4, 1)], 4, 2, data, big=True)
    arr = read_structured(m)
    assert arr['a'].tolist() == [0x11223344] * 2
    assert arr['b'].tolist() == [0x1122] * 2 and arr['lo'].tolist() == [0x3344] * 2


@pytest.mark.parametrize('case', ['list', 'noncontig', 'step31', 'step0'])
def test_odd_data_and_steps_give_pointcloud2_messages(case):
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    good = to_pointcloud2({'x': xyz[:, 0], 'y': xyz[:, 1], 'z': xyz[:, 2]})
    if case == 'list':
        m = make_msg('rosbags', [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)],
                     bytes(good.data), 1, 4, 12, 48, False)
        m.data = list(bytes(good.data))
        assert np.array_equal(read_points(m, ('x', 'y', 'z')), xyz)   # accepted
        m.data = [300] * 48
        with pytest.raises(ValueError, match='PointCloud2: unusable data'):
            read_points(m, ('x',))
        return
    if case == 'noncontig':
        m = make_msg('rosbags', [('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)],
                     bytes(good.data), 1, 4, 12, 48, False)
        m.data = np.frombuffer(bytes(good.data) * 2, np.uint8)[::2]   # strided
        read_points(m, ('x',))   # decodes (the values are whatever the bytes say)
        return
    if case == 'step31':
        m = _pc([('x', 0, 7, 1)], 2 ** 31, 1, bytes(16))
        with pytest.raises(ValueError, match='PointCloud2: point_step'):
            read_points(m, ('x',))
        return
    m = _pc([], 0, 4, bytes(16))
    with pytest.raises(ValueError, match='PointCloud2: point_step 0'):
        read_structured(m)


def test_float64_fields_kept_on_request():
    ts = 1.7e9 + np.arange(4) * 1e-6
    m = to_pointcloud2({'x': np.zeros(4, np.float32), 'y': np.zeros(4, np.float32),
                        'z': np.zeros(4, np.float32), 'timestamp': ts})
    out = read_points(m, ('x', 'timestamp'), dtype=np.float64)
    assert out.dtype == np.float64 and np.array_equal(out[:, 1], ts)
    assert read_points(m, ('timestamp',))[:, 0].dtype == np.float32


def test_nan_removal_matches_isfinite_rows():
    rng = np.random.default_rng(3)
    n = 1000
    a = {k: rng.normal(size=n).astype(np.float32) for k in ('x', 'y', 'z', 'intensity')}
    a['ring'] = (np.arange(n) % 32).astype(np.uint16)
    a['x'][rng.random(n) < 0.1] = np.nan
    a['y'][rng.random(n) < 0.05] = np.inf
    a['intensity'][:10] = np.nan     # not a coordinate: kept
    m = to_pointcloud2(a)
    out, dropped = read_points(m, ('x', 'y', 'z', 'intensity', 'ring'), return_num_dropped=True)
    full = np.stack([a[k].astype(np.float32) for k in ('x', 'y', 'z', 'intensity', 'ring')], 1)
    keep = np.isfinite(full[:, :3]).all(1)
    assert dropped == n - keep.sum()
    assert np.array_equal(out, full[keep], equal_nan=True)


@pytest.mark.parametrize('point_step', [None, 32])
@pytest.mark.parametrize('out_dtype', [np.float32, np.float64])
def test_is_dense_only_orders_the_work(point_step, out_dtype):
    """The flag picks mask-first (not dense) or copy-first (dense): the same points either way,
    a lying flag included; a float64 beyond float32's range is dropped (inf) only in float32."""
    rng = np.random.default_rng(5)
    n = 500
    a = {k: rng.normal(size=n).astype(np.float32) for k in ('x', 'y', 'z', 'intensity')}
    a['ring'] = (np.arange(n) % 32).astype(np.uint16)
    a['t'] = rng.random(n)
    a['x'][rng.random(n) < 0.1] = np.nan
    a['z'][rng.random(n) < 0.05] = -np.inf
    a['y'][7] = 3e38
    a['intensity'][3] = np.nan
    names = ('x', 'y', 'z', 'intensity', 'ring', 't')
    full = np.stack([a[k].astype(out_dtype) for k in names], 1)
    keep = np.isfinite(full[:, :3]).all(1)
    for flag in (False, True):
        m = to_pointcloud2(a, point_step=point_step, is_dense=flag)
        out, dropped = read_points(m, names, return_num_dropped=True, dtype=out_dtype)
        assert out.dtype == out_dtype and dropped == n - keep.sum()
        assert np.array_equal(out, full[keep], equal_nan=True)
    big = dict(a, x=a['x'].astype(np.float64))
    big['x'][11] = 1e300
    for flag in (False, True):
        m = to_pointcloud2(big, point_step=point_step, is_dense=flag)
        out = read_points(m, names, dtype=out_dtype)
        assert (len(out) == keep.sum() - 1) == (out_dtype == np.float32)
        assert np.isfinite(out[:, :3]).all()
