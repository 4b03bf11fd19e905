"""Benchmark ``scafusion sim``: scene build, LiDAR scan, camera frames; prints a JSON line.

Usage: python bench/sim.py [--full-record]   (the record run: 20 s at 640x400, --camera-hz 2)
"""
import json
import os
import sys
import tempfile
import time

from scafusion_core.sim.camera import Camera, CameraConfig
from scafusion_core.sim.lidar import Lidar
from scafusion_core.sim.record import record
from scafusion_core.sim.scene import Scene


def _timeit(fn, n):
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t0) / n


def main():
    """Run the benchmark."""
    res = {}
    t0 = time.perf_counter()
    scene = Scene(0, 20.0)
    res['scene_build_s'] = round(time.perf_counter() - t0, 3)
    lidar = Lidar()
    res['lidar_scan_s'] = round(_timeit(lambda i: lidar.scan(scene, 0.1 * i, i), 5), 4)
    for w, h, n in ((640, 400, 4), (1900, 1200, 2)):
        cam = Camera(CameraConfig(width=w, height=h))
        dt = _timeit(lambda i: cam.render(scene, 0.5 * i, i), n)
        res[f'camera_{w}x{h}_fps'] = round(1.0 / dt, 3)
    if '--full-record' in sys.argv:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            record(os.path.join(d, 'bag'), 0, 20.0, 640, 400, camera_hz=2.0, progress=False)
            res['record_20s_640x400_cam2hz_s'] = round(time.perf_counter() - t0, 2)
    print(json.dumps(res))


if __name__ == '__main__':
    main()
