"""Image / CompressedImage codecs."""
import cv2
import numpy as np
import pytest
from rosbags.typesys import get_typestore, Stores
from sensor_msgs.msg import CompressedImage, Image

from msg_adapters.image import (compressed_to_numpy, image_to_numpy, numpy_to_compressed,
                                numpy_to_image)

TS = get_typestore(Stores.ROS2_JAZZY)
RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, (6, 10, 3), dtype=np.uint8)


def img(enc, arr, pad=0, big=False, kind='rclpy'):
    h, w = arr.shape[:2]
    row = arr.reshape(h, -1).view(np.uint8) if not big else \
        arr.astype(arr.dtype.newbyteorder('>')).reshape(h, -1).view(np.uint8)
    rows = np.concatenate([row, np.full((h, pad), 7, np.uint8)], 1)
    if kind == 'rclpy':
        return Image(height=h, width=w, encoding=enc, is_bigendian=big, step=rows.shape[1],
                     data=rows.tobytes())
    return TS.types['sensor_msgs/msg/Image'](
        header=TS.types['std_msgs/msg/Header'](
            stamp=TS.types['builtin_interfaces/msg/Time'](sec=0, nanosec=0), frame_id=''),
        height=h, width=w, encoding=enc, is_bigendian=big, step=rows.shape[1],
        data=rows.reshape(-1).copy())


@pytest.mark.parametrize('kind', ['rclpy', 'rosbags'])
@pytest.mark.parametrize('pad', [0, 5])
def test_colour_encodings(kind, pad):
    alpha = np.full((6, 10, 1), 9, np.uint8)
    cases = {'rgb8': RGB, 'bgr8': RGB[..., ::-1], 'rgba8': np.concatenate([RGB, alpha], 2),
             'bgra8': np.concatenate([RGB[..., ::-1], alpha], 2)}
    for enc, arr in cases.items():
        m = img(enc, np.ascontiguousarray(arr), pad, kind=kind)
        before = bytes(m.data)
        out = image_to_numpy(m)
        assert out.dtype == np.uint8 and out.shape == (6, 10, 3), enc
        np.testing.assert_array_equal(out, RGB, err_msg=enc)
        assert bytes(m.data) == before
        assert not np.shares_memory(out, np.frombuffer(m.data, np.uint8))


@pytest.mark.parametrize('pad', [0, 3])
@pytest.mark.parametrize('big', [False, True])
def test_mono_depth(pad, big):
    m16 = RNG.integers(0, 65535, (6, 10), dtype=np.uint16)
    f32 = RNG.random((6, 10)).astype(np.float32)
    for enc, arr in (('mono16', m16), ('16UC1', m16), ('32FC1', f32)):
        out = image_to_numpy(img(enc, arr, pad * arr.itemsize, big))
        assert out.dtype == arr.dtype and out.shape == (6, 10)
        np.testing.assert_array_equal(out, arr)
    mono = RGB[..., 0].copy()
    np.testing.assert_array_equal(image_to_numpy(img('mono8', mono, pad)), mono)


@pytest.mark.parametrize('pattern,offsets', [
    ('rggb', {'R': (0, 0), 'B': (1, 1)}), ('bggr', {'R': (1, 1), 'B': (0, 0)}),
    ('gbrg', {'R': (1, 0), 'B': (0, 1)}), ('grbg', {'R': (0, 1), 'B': (1, 0)})])
def test_bayer_pattern_mapping(pattern, offsets):
    colour = np.array([200, 100, 30], np.uint8)
    mosaic = np.full((8, 8), colour[1], np.uint8)
    ry, rx = offsets['R']
    by, bx = offsets['B']
    mosaic[ry::2, rx::2] = colour[0]
    mosaic[by::2, bx::2] = colour[2]
    out = image_to_numpy(img(f'bayer_{pattern}8', mosaic))
    np.testing.assert_allclose(out[2:-2, 2:-2].reshape(-1, 3).astype(int),
                               np.broadcast_to(colour, (16, 3)), atol=2)


def test_yuv422():
    bgr = cv2.cvtColor(RGB[:, :10], cv2.COLOR_RGB2BGR)
    yuv = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV)
    y, u, v = yuv[..., 0], yuv[..., 1], yuv[..., 2]
    uyvy = np.zeros((6, 10, 2), np.uint8)
    uyvy[..., 1] = y
    uyvy[:, 0::2, 0] = u[:, 0::2]
    uyvy[:, 1::2, 0] = v[:, 0::2]
    yuyv = uyvy[..., ::-1].copy()
    ref = cv2.cvtColor(uyvy, cv2.COLOR_YUV2RGB_UYVY)
    for enc, arr in (('yuv422', uyvy), ('uyvy', uyvy), ('yuv422_yuy2', yuyv), ('yuyv', yuyv)):
        np.testing.assert_array_equal(image_to_numpy(img(enc, arr, 4)), ref, err_msg=enc)


@pytest.mark.parametrize('backend', [None, TS])
def test_builders_roundtrip(backend):
    m = numpy_to_image(RGB, 'cam', 5, backend=backend)
    assert m.encoding == 'rgb8' and m.step == 30
    np.testing.assert_array_equal(image_to_numpy(m), RGB)
    d = RNG.random((4, 5)).astype(np.float32)
    np.testing.assert_array_equal(image_to_numpy(numpy_to_image(d, backend=backend)), d)
    smooth = np.zeros((32, 32, 3), np.uint8)
    smooth[..., 0], smooth[..., 1], smooth[..., 2] = 200, 120, 40
    c = numpy_to_compressed(smooth, 'cam', 5, backend=backend)
    assert c.format == 'rgb8; jpeg compressed bgr8'
    assert np.abs(compressed_to_numpy(c).astype(int) - smooth).max() <= 3
    p = numpy_to_compressed(RGB, backend=backend, codec='png')
    np.testing.assert_array_equal(compressed_to_numpy(p), RGB)


def test_compressed_formats():
    bgr = cv2.cvtColor(RGB, cv2.COLOR_RGB2BGR)
    png_bgr = cv2.imencode('.png', bgr)[1].tobytes()
    for fmt in ('', 'png', 'bgr8; png compressed bgr8', 'rgb8; png compressed bgr8'):
        out = compressed_to_numpy(CompressedImage(format=fmt, data=png_bgr))
        np.testing.assert_array_equal(out, RGB, err_msg=fmt)
    png_rgb = cv2.imencode('.png', RGB)[1].tobytes()
    out = compressed_to_numpy(CompressedImage(format='rgb8; png compressed rgb8', data=png_rgb))
    np.testing.assert_array_equal(out, RGB)
    depth = RNG.integers(0, 65535, (6, 10), dtype=np.uint16)
    payload = bytes(12) + cv2.imencode('.png', depth)[1].tobytes()
    out = compressed_to_numpy(CompressedImage(format='16UC1; compressedDepth png',
                                              data=payload))
    np.testing.assert_array_equal(out, depth)


def test_malformed_images():
    with pytest.raises(ValueError, match='unsupported encoding'):
        image_to_numpy(Image(height=1, width=1, encoding='weird', step=1, data=b'\0'))
    with pytest.raises(ValueError, match='step'):
        image_to_numpy(Image(height=2, width=4, encoding='rgb8', step=4, data=bytes(24)))
    with pytest.raises(ValueError, match='data has'):
        image_to_numpy(Image(height=2, width=4, encoding='rgb8', step=12, data=bytes(20)))
    with pytest.raises(ValueError, match='could not decode'):
        compressed_to_numpy(CompressedImage(format='jpeg', data=b'notajpeg'))
    with pytest.raises(ValueError, match='empty'):
        compressed_to_numpy(CompressedImage(format='jpeg', data=b''))
    with pytest.raises(ValueError, match='needs'):
        numpy_to_image(np.zeros((2, 2, 3), np.float32), encoding='rgb8')
