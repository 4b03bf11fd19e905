"""``sensor_msgs/Image`` and ``CompressedImage`` <-> numpy.

Colour encodings decode to RGB uint8 ``(H, W, 3)`` (alpha dropped); mono / depth / generic
``NNXCk`` encodings keep their native dtype (``(H, W)`` for one channel). Row padding
(``step > width * bpp``) is honoured, big-endian data is byte-swapped into a copy, and the
result never aliases ``msg.data``.

ROS and OpenCV name Bayer patterns differently: ROS ``bayer_rggb8`` is OpenCV ``BayerBG``,
``bggr`` -> ``BayerRG``, ``gbrg`` -> ``BayerGR``, ``grbg`` -> ``BayerGB``.
"""
import re
from typing import Optional, Tuple

import cv2
import numpy as np

from msg_adapters.backend import get_backend, header_stamp_ns

# encoding -> (dtype, channels)
_RAW = {
    'rgb8': (np.uint8, 3), 'bgr8': (np.uint8, 3), 'rgba8': (np.uint8, 4), 'bgra8': (np.uint8, 4),
    'rgb16': (np.uint16, 3), 'bgr16': (np.uint16, 3), 'rgba16': (np.uint16, 4),
    'bgra16': (np.uint16, 4), 'mono8': (np.uint8, 1), 'mono16': (np.uint16, 1),
    'bayer_rggb8': (np.uint8, 1), 'bayer_bggr8': (np.uint8, 1), 'bayer_gbrg8': (np.uint8, 1),
    'bayer_grbg8': (np.uint8, 1), 'yuv422': (np.uint8, 2), 'uyvy': (np.uint8, 2),
    'yuv422_yuy2': (np.uint8, 2), 'yuyv': (np.uint8, 2),
}
BAYER_TO_CV = {
    'bayer_rggb8': cv2.COLOR_BayerBG2RGB, 'bayer_bggr8': cv2.COLOR_BayerRG2RGB,
    'bayer_gbrg8': cv2.COLOR_BayerGR2RGB, 'bayer_grbg8': cv2.COLOR_BayerGB2RGB,
}
_YUV_TO_CV = {'yuv422': cv2.COLOR_YUV2RGB_UYVY, 'uyvy': cv2.COLOR_YUV2RGB_UYVY,
              'yuv422_yuy2': cv2.COLOR_YUV2RGB_YUY2, 'yuyv': cv2.COLOR_YUV2RGB_YUY2}
_GENERIC = re.compile(r'^(8|16|32|64)(U|S|F)(?:C(\d+))?$')
_GDT = {('8', 'U'): np.uint8, ('8', 'S'): np.int8, ('16', 'U'): np.uint16,
        ('16', 'S'): np.int16, ('32', 'S'): np.int32, ('32', 'F'): np.float32,
        ('64', 'F'): np.float64}


def encoding_layout(encoding: str):
    """``(dtype, channels)`` of a ROS image encoding; ValueError when unsupported."""
    enc = str(encoding)
    if enc.lower() in _RAW:
        dt, ch = _RAW[enc.lower()]
        return np.dtype(dt), ch
    m = _GENERIC.match(enc.upper())
    if m and (m.group(1), m.group(2)) in _GDT:
        return np.dtype(_GDT[m.group(1), m.group(2)]), int(m.group(3) or 1)
    raise ValueError(f'Image: unsupported encoding {encoding!r}')


def _raw_image(msg):
    """Pixel array ``(H, W, C)`` in native byte order (a view of ``msg.data`` if possible)."""
    try:
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        enc, big = msg.encoding, bool(msg.is_bigendian)
        data = msg.data
    except AttributeError as e:
        raise ValueError(f'Image: not an Image message ({e})') from None
    dt, ch = encoding_layout(enc)
    row = w * ch * dt.itemsize
    if h < 0 or w < 0:
        raise ValueError(f'Image: negative size {h}x{w}')
    if step < row:
        raise ValueError(f'Image: step {step} < width {w} * {ch} channels * {dt.itemsize} B')
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else \
        data.reshape(-1).view(np.uint8)
    if h and w and buf.size < step * (h - 1) + row:
        raise ValueError(f'Image: data has {buf.size} B, expected step*height = {step * h} B')
    if h == 0 or w == 0:
        return np.zeros((h, w, ch), dt)
    if buf.size < step * h:
        buf = np.concatenate([buf, np.zeros(step * h - buf.size, np.uint8)])
    rows = buf[:step * h].reshape(h, step)[:, :row]
    if dt.itemsize > 1 and (rows.ctypes.data % dt.itemsize or step % dt.itemsize):
        rows = np.ascontiguousarray(rows)
    order = '>' if big else '<'
    arr = rows.view(dt.newbyteorder(order)).reshape(h, w, ch)
    if dt.itemsize > 1 and big != (np.little_endian is False):
        arr = arr.byteswap().view(dt)
    return arr


def image_to_numpy(msg) -> np.ndarray:
    """Decode an Image: RGB uint8 ``(H, W, 3)`` for colour, native dtype otherwise (a copy)."""
    arr = _raw_image(msg)
    enc = str(msg.encoding).lower()
    if enc in ('rgb8', 'rgb16'):
        return np.ascontiguousarray(arr) if arr.base is None else arr.copy(order='C')
    if enc in ('bgr8', 'bgr16'):
        return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    if enc in ('rgba8', 'rgba16'):
        return cv2.cvtColor(arr, cv2.COLOR_RGBA2RGB)
    if enc in ('bgra8', 'bgra16'):
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
    if enc in BAYER_TO_CV:
        return cv2.cvtColor(np.ascontiguousarray(arr[..., 0]), BAYER_TO_CV[enc])
    if enc in _YUV_TO_CV:
        return cv2.cvtColor(np.ascontiguousarray(arr), _YUV_TO_CV[enc])
    out = arr[..., 0] if arr.shape[2] == 1 else arr
    return np.array(out, order='C', copy=True)


def _parse_format(fmt: str):
    """``(orig_encoding or None, codec, pixels_bgr, depth)`` of a CompressedImage format."""
    fmt = str(fmt or '').strip()
    low = fmt.lower()
    if 'compresseddepth' in low:
        enc = fmt.split(';')[0].strip() or '16UC1'
        return enc, ('rvl' if 'rvl' in low else 'png'), False, True
    codec = 'png' if 'png' in low else ('tiff' if 'tif' in low else 'jpeg')
    if ';' not in fmt:
        return None, codec, True, False
    enc, rest = fmt.split(';', 1)
    return enc.strip() or None, codec, 'compressed rgb' not in rest.lower(), False


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def compressed_header_size(buf) -> Tuple[str, int, int]:
    """``(codec, width, height)`` read from a JPEG (SOF marker) or PNG (IHDR) header.

    ValueError when the data is neither, or the header is truncated. Reads only the header,
    so the size can be checked before a (possibly huge) decode.
    """
    b = bytes(buf[:32]) if not isinstance(buf, (bytes, bytearray)) else bytes(buf[:32])
    if b[:8] == b'\x89PNG\r\n\x1a\n':
        if len(b) < 24 or b[12:16] != b'IHDR':
            raise ValueError('CompressedImage: truncated PNG header')
        w, h = int.from_bytes(b[16:20], 'big'), int.from_bytes(b[20:24], 'big')
        return 'png', w, h
    if b[:2] != b'\xff\xd8':
        raise ValueError('CompressedImage: data is neither JPEG nor PNG')
    data = memoryview(buf if isinstance(buf, (bytes, bytearray)) else bytes(buf))
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ValueError('CompressedImage: corrupt JPEG marker stream')
        marker = data[i + 1]
        if marker == 0xFF:        # fill byte
            i += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD8:
            i += 2
            continue
        seg = int.from_bytes(data[i + 2:i + 4], 'big')
        if marker in _SOF:
            if i + 9 > n:
                break
            h = int.from_bytes(data[i + 5:i + 7], 'big')
            w = int.from_bytes(data[i + 7:i + 9], 'big')
            return 'jpeg', w, h
        if marker == 0xDA or seg < 2:   # scan data before any frame header
            break
        i += 2 + seg
    raise ValueError('CompressedImage: JPEG without a frame header (SOF)')


def compressed_to_numpy(msg, max_pixels: Optional[int] = None,
                        max_size: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """Decode a CompressedImage (jpeg/png, compressedDepth png): as :func:`image_to_numpy`.

    With ``max_pixels`` (and / or ``max_size = (width, height)``) the size in the JPEG / PNG
    header is checked *before* decoding (ValueError beyond it; other codecs are refused).
    """
    try:
        fmt, data = msg.format, msg.data
    except AttributeError as e:
        raise ValueError(f'CompressedImage: not a CompressedImage message ({e})') from None
    enc, codec, bgr, depth = _parse_format(fmt)
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else \
        data.reshape(-1).view(np.uint8)
    if depth:
        if codec == 'rvl':
            raise ValueError('CompressedImage: compressedDepth rvl is not supported')
        if buf.size <= 12:
            raise ValueError('CompressedImage: compressedDepth payload shorter than its header')
        header = buf[:12].copy()
        buf = buf[12:]
    if buf.size == 0:
        raise ValueError('CompressedImage: empty data')
    if max_pixels is not None or max_size is not None:
        _, w, h = compressed_header_size(buf)
        if w == 0 or h == 0:
            raise ValueError(f'CompressedImage: header size {w}x{h} is empty')
        if max_pixels is not None and w * h > int(max_pixels):
            raise ValueError(f'CompressedImage: header size {w}x{h} exceeds {int(max_pixels)} '
                             'pixels (not decoded)')
        if max_size is not None and (w > max_size[0] or h > max_size[1]):
            raise ValueError(f'CompressedImage: header size {w}x{h} exceeds '
                             f'{max_size[0]}x{max_size[1]} (camera_info; not decoded)')
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f'CompressedImage: could not decode {codec} data (format {fmt!r})')
    if depth:
        if enc.upper() == '32FC1':
            quant = header[4:12].view('<f4')
            inv = img.astype(np.float32)
            with np.errstate(divide='ignore'):
                out = quant[0] / (inv - quant[1])
            out[img == 0] = np.nan
            return out.astype(np.float32)
        return img
    if img.ndim == 2:
        if enc and enc.lower() in ('rgb8', 'bgr8', 'rgba8', 'bgra8'):
            return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        return img
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if bgr else cv2.COLOR_RGBA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if bgr else np.ascontiguousarray(img)


def numpy_to_image(img, frame_id: str = '', stamp_ns: int = 0, backend=None,
                   encoding: str = None):
    """Build an Image from a numpy array.

    ``(H, W, 3)`` uint8 is taken as RGB (``rgb8``); ``(H, W)`` gives mono8 / mono16 / 32FC1 by
    dtype unless ``encoding`` is given (it must match the layout).
    """
    img = np.asarray(img)
    if encoding is None:
        if img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8:
            encoding = 'rgb8'
        elif img.ndim == 3 and img.shape[2] == 4 and img.dtype == np.uint8:
            encoding = 'rgba8'
        elif img.ndim == 2:
            encoding = {np.dtype(np.uint8): 'mono8', np.dtype(np.uint16): 'mono16',
                        np.dtype(np.float32): '32FC1'}.get(img.dtype)
        if encoding is None:
            raise ValueError(f'numpy_to_image: cannot infer an encoding for {img.shape} '
                             f'{img.dtype}')
    dt, ch = encoding_layout(encoding)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] != ch or img.dtype != dt:
        raise ValueError(f'numpy_to_image: {encoding} needs (H, W, {ch}) {dt}, got '
                         f'{img.shape} {img.dtype}')
    h, w = img.shape[:2]
    data = np.ascontiguousarray(img, dtype=dt.newbyteorder('<')).tobytes()
    be = get_backend(backend)
    return be.new('sensor_msgs/msg/Image', header=be.header(frame_id, stamp_ns), height=h,
                  width=w, encoding=encoding, is_bigendian=False,
                  step=w * ch * dt.itemsize, data=data)


def numpy_to_compressed(rgb, frame_id: str = '', stamp_ns: int = 0, backend=None,
                        codec: str = 'jpeg', quality: int = 90):
    """Build a CompressedImage from RGB uint8 ``(H, W, 3)`` (or mono8 ``(H, W)``).

    ``format`` follows compressed_image_transport: ``"rgb8; jpeg compressed bgr8"``.
    """
    img = np.asarray(rgb)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f'numpy_to_compressed: expected (H, W, 3) or (H, W) uint8, got '
                         f'{img.shape} {img.dtype}')
    if codec not in ('jpeg', 'png'):
        raise ValueError(f'numpy_to_compressed: codec must be jpeg or png, got {codec!r}')
    if img.ndim == 3:
        src, enc, fmt = cv2.cvtColor(img, cv2.COLOR_RGB2BGR), 'rgb8', 'bgr8'
    else:
        src, enc, fmt = img, 'mono8', 'mono8'
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if codec == 'jpeg' else []
    ok, out = cv2.imencode('.jpg' if codec == 'jpeg' else '.png', src, params)
    if not ok:
        raise ValueError('numpy_to_compressed: encoding failed')
    be = get_backend(backend)
    return be.new('sensor_msgs/msg/CompressedImage', header=be.header(frame_id, stamp_ns),
                  format=f'{enc}; {codec} compressed {fmt}', data=out.tobytes())


def to_rgb8(img: np.ndarray, min_side: int = 1) -> np.ndarray:
    """RGB uint8 ``(H, W, 3)`` (contiguous) of a decoded camera image; ValueError otherwise.

    The one conversion of camera images into model input colours (node, replay, bag2nus):
    RGB uint8 as is, mono replicated to three channels, 16-bit scaled by ``>> 8``. Float and
    signed images are refused: their value range is not known from the data (a depth or
    disparity image is not a camera image). Images with a side under ``min_side`` px are
    refused (the resize to the model input would be empty).
    """
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f'image of shape {img.shape} is not RGB or mono')
    if img.shape[0] < min_side or img.shape[1] < min_side:
        raise ValueError(f'image of {img.shape[1]}x{img.shape[0]} px is smaller than '
                         f'{min_side}x{min_side}')
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ValueError(f'image of dtype {img.dtype}: a camera image must be 8- or 16-bit '
                         'unsigned (float / signed encodings have no known range)')
    return np.ascontiguousarray(img)


def decode_camera_image(msg, max_pixels: Optional[int] = None,
                        max_size: Optional[Tuple[int, int]] = None, min_side: int = 1):
    """``(stamp_ns, RGB uint8 (H, W, 3))`` of an Image or CompressedImage (ValueError if bad).

    The size is checked against ``max_pixels`` (and, for a compressed image, ``max_size =
    (width, height)``) before decoding; then :func:`to_rgb8`.
    """
    stamp = header_stamp_ns(msg)
    if hasattr(msg, 'format'):
        img = compressed_to_numpy(msg, max_pixels=max_pixels, max_size=max_size)
    else:
        try:
            h, w = int(msg.height), int(msg.width)
        except (AttributeError, TypeError, ValueError) as e:
            raise ValueError(f'Image: not an Image message ({e})') from None
        if max_pixels is not None and h * w > max_pixels:
            raise ValueError(f'Image: {w}x{h} exceeds max_image_pixels {max_pixels}')
        img = image_to_numpy(msg)
    return stamp, to_rgb8(img, min_side)
