"""Benchmark of the msg_adapters codecs; prints one JSON line at the end.

PointCloud2: a 32-beam cloud (57,600 points, x y z intensity f4, ring u2, time f4; 24 B
per point); every ratio divides by a memcpy of the cloud's bytes (``np.copy``), timed
interleaved with that decode alone, 300 times each, medians. Targets (issue 12; issue 27:
on AVX2 hosts as well): ``pointcloud_decode_over_memcpy`` <= 1.5 (all six fields, dense) and
``pointcloud_decode_nan_over_memcpy`` <= 4 (10 % of the points NaN, removed). The memcpy copies
the cloud's bytes (57,600 x 24 B), as many as the dense decode writes (57,600 x 6 float32).
``pointcloud_decoder`` says which decoder ran: ``c`` (msg_adapters/csrc/pointcloud2.c) or
``numpy (<why the C decoder is not used>)``; ``pointcloud_decoder_vector_path`` the vector ISA
the C decoder was built for (``avx512``, ``avx2``, ``neon``, ``generic``; null with numpy).
``outputs_200_boxes_ms``: the markers and the one-frame hazard grid of 200 boxes (rclpy);
``markers_200_tracks_ms`` / ``_rosbags_ms``: the markers of 200 tracked boxes alone (rclpy /
rosbags backend), medians of 10.
"""
import json
import time

import numpy as np

from msg_adapters.detections import Detections
from msg_adapters.hazards import hazard_grid_msg
from msg_adapters.image import image_to_numpy, numpy_to_image
from msg_adapters.markers import MarkerPublisherState
from msg_adapters.pointcloud2 import (native_decoder_available, native_decoder_error,
                                      native_decoder_vector_path, read_points, to_pointcloud2)
from scafusion_core.allocator import retain_freed_memory


def best(fn, reps):
    """Median of ``reps`` timings of ``fn`` (seconds), after one warm-up call."""
    return interleaved({'fn': fn}, reps)['fn']


def interleaved(fns, reps):
    """Median timing (seconds) of each function, the functions timed in turn ``reps`` times.

    Interleaving makes the ratios between them comparable on a shared machine: a slow phase
    of a neighbouring job hits every function alike, instead of one block of repetitions.
    """
    for fn in fns.values():
        fn()
    ts = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            ts[name].append(time.perf_counter() - t)
    return {name: float(np.median(v)) for name, v in ts.items()}


def main():
    retain_freed_memory()     # as the node runs (scafusion_core/allocator.py)
    rng = np.random.default_rng(0)
    n = 57600  # 32 beams x 1800 azimuths
    arrays = {k: rng.normal(size=n).astype(np.float32) for k in ('x', 'y', 'z', 'intensity')}
    arrays['ring'] = (np.arange(n) % 32).astype(np.uint16)
    arrays['time'] = rng.random(n).astype(np.float32)
    cloud = to_pointcloud2(arrays, 'lidar', 1)
    assert cloud.point_step == 24
    buf = np.frombuffer(cloud.data, np.uint8)
    fields = ('x', 'y', 'z', 'intensity', 'ring', 'time')
    # the same cloud with 10 % of the points NaN (x): NaN removal in the loop
    nan_arrays = dict(arrays, x=np.where(rng.random(n) < 0.1, np.float32(np.nan),
                                         arrays['x']).astype(np.float32))
    cloud_nan = to_pointcloud2(nan_arrays, 'lidar', 1)
    assert len(read_points(cloud_nan, fields)) < n
    nan_buf = np.frombuffer(cloud_nan.data, np.uint8)
    # each ratio from its own interleaved pair: the copy and the decode alternate, so both
    # get the block the other just freed (a longer rotation hands them different blocks,
    # some still in cache and some not, and the ratio then measures the allocator's order)
    pairs = {
        'dense': (buf, lambda: read_points(cloud, fields)),
        'raw': (buf, lambda: read_points(cloud, fields, remove_nans=False)),
        'nan': (nan_buf, lambda: read_points(cloud_nan, fields)),
        # what the node reads: x, y, z, intensity of the padded 24-byte layout
        'xyzi': (buf, lambda: read_points(cloud, ('x', 'y', 'z', 'intensity'))),
    }
    pc, pc_copy = {}, {}
    for name, (src, fn) in pairs.items():
        r = interleaved({'copy': lambda src=src: np.copy(src), name: fn}, 300)
        pc[name], pc_copy[name] = r[name], r['copy']

    bgr = rng.integers(0, 256, (1200, 1900, 3), dtype=np.uint8)
    img = numpy_to_image(bgr, encoding='bgr8')
    ibuf = np.frombuffer(img.data, np.uint8)
    im = interleaved({'decode': lambda: image_to_numpy(img), 'copy': lambda: np.copy(ibuf)}, 50)

    m = 200
    boxes = np.c_[rng.uniform(-45, 45, (m, 2)), rng.uniform(-1, 1, m),
                  rng.uniform(0.5, 5, (m, 3)), rng.uniform(-3, 3, m), np.zeros((m, 2))]
    dets = Detections(boxes, rng.random(m), rng.integers(0, 10, m),
                      tuple(f'c{i}' for i in range(10)), 'lidar', 1)
    state = MarkerPublisherState()
    t_out = best(lambda: (state.build(dets), hazard_grid_msg(dets)), 10)
    # the markers alone, rclpy and rosbags backends, tracked boxes (3 markers per track)
    from rosbags.typesys import get_typestore, Stores
    ids = np.arange(1, m + 1)
    t_mk = best(lambda: state.build(dets, track_ids=ids), 10)
    bag_state = MarkerPublisherState(backend=get_typestore(Stores.ROS2_JAZZY))
    t_mk_bag = best(lambda: bag_state.build(dets, track_ids=ids), 10)
    result = {
        'pointcloud_decode_over_memcpy': round(pc['dense'] / pc_copy['dense'], 2),
        'pointcloud_decode_ms': round(pc['dense'] * 1e3, 3),
        'pointcloud_memcpy_ms': round(pc_copy['dense'] * 1e3, 3),
        'pointcloud_decode_no_nan_filter_over_memcpy': round(pc['raw'] / pc_copy['raw'], 2),
        'pointcloud_decode_nan_over_memcpy': round(pc['nan'] / pc_copy['nan'], 2),
        'pointcloud_decode_xyzi_over_memcpy': round(pc['xyzi'] / pc_copy['xyzi'], 2),
        'image_decode_over_memcpy': round(im['decode'] / im['copy'], 2),
        'image_decode_ms': round(im['decode'] * 1e3, 3),
        'outputs_200_boxes_ms': round(t_out * 1e3, 1),
        'markers_200_tracks_ms': round(t_mk * 1e3, 1),
        'markers_200_tracks_rosbags_ms': round(t_mk_bag * 1e3, 1),
        'pointcloud_decoder': 'c' if native_decoder_available() else
        f'numpy ({native_decoder_error()})',
        'pointcloud_decoder_vector_path': native_decoder_vector_path(),
    }
    print(json.dumps(result))


if __name__ == '__main__':
    main()
