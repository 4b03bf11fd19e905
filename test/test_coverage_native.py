"""The hazard map's C point passes (``scafusion_ros/csrc/coverage.c``) equal the numpy code.

:func:`estimate_ground` and :func:`lidar_coverage` run their per-point passes in C when the
library is built, else in numpy. Both must give the same bits: the same ground model, the same
ground / obstacle returns, the same observed cells and ray crossings. The scenes: a 32-beam
scan of a rock field (``scafusion_core.testing.lunar_scan``) with remembered ground, points
outside the grid, a NaN ground cell region, no points, float32 points (numpy's path).
"""
import numpy as np
import pytest

from scafusion_core.testing.lunar_scan import front_camera, pose, scan
from scafusion_ros import coverage as C
from scafusion_ros.rolling_grid import GridGeometry

pytestmark = pytest.mark.skipif(not C.native_coverage_available(),
                                reason='no C compiler or SCAFUSION_NATIVE=0: numpy only')


def _numpy(monkeypatch, fn, *args):
    with monkeypatch.context() as m:
        m.setattr(C._NATIVE, 'load', lambda: None)
        return fn(*args)


def _same(a, b):
    for name in ('height', 'is_ground', 'is_obstacle', 'flat_cell'):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=True), name


def _scene(seed):
    rng = np.random.default_rng(seed)
    rocks = [(rng.uniform(-5, 20), rng.uniform(-10, 10), s, s, 0.6 * s)
             for s in rng.uniform(0.2, 0.7, 15)]
    T = pose(1.3, -0.4, yaw=0.2)
    pts = scan(T, rocks, n_azimuth=900, noise=0.02, rng=rng)
    odom = (T[:3, :3] @ pts.T).T + T[:3, 3]
    return T, np.ascontiguousarray(odom, np.float64)


@pytest.mark.parametrize('seed', [0, 1])
def test_ground_and_lidar_coverage_equal_numpy(monkeypatch, seed):
    T, pts = _scene(seed)
    # the grid does not hold every return (some fall outside it)
    geom = GridGeometry(-20.0, -18.0, 0.2, 180, 200)
    cfg, cov = C.GroundConfig(), C.CoverageConfig()
    rng = np.random.default_rng(seed + 10)
    remembered = np.where(rng.random(geom.coarse(2).shape) < 0.3,
                          rng.normal(0, 0.05, geom.coarse(2).shape), np.nan).astype(np.float32)
    for mem in (None, remembered):
        est = C.estimate_ground(pts, geom, cfg, mem)
        ref = _numpy(monkeypatch, C.estimate_ground, pts, geom, cfg, mem)
        _same(est, ref)
        assert (est.flat_cell < 0).any() and est.is_ground.any() and est.is_obstacle.any()
        ground = C.fill_ground(est.height, 3)
        ground[:10, :10] = np.nan              # unknown ground: a ray stretch ends there
        got = C.lidar_coverage(pts, est, ground, geom, 2, T[:3, 3], cov)
        want = _numpy(monkeypatch, C.lidar_coverage, pts, ref, ground, geom, 2, T[:3, 3], cov)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert got[0].any() and got[1].any()


def test_empty_and_float32_points(monkeypatch):
    geom = GridGeometry(-10.0, -10.0, 0.2, 100, 100)
    cfg, cov = C.GroundConfig(), C.CoverageConfig()
    empty = np.zeros((0, 3))
    est = C.estimate_ground(empty, geom, cfg)
    _same(est, _numpy(monkeypatch, C.estimate_ground, empty, geom, cfg))
    obs, crossed = C.lidar_coverage(empty, est, est.height, geom, 2, np.zeros(3), cov)
    assert not obs.any() and not crossed.any()
    T, pts = _scene(3)
    p32 = pts.astype(np.float32)            # numpy computes in float32 then: so do we
    _same(C.estimate_ground(p32, geom, cfg), _numpy(monkeypatch, C.estimate_ground, p32, geom,
                                                    cfg))


def _camera(T, tilt_deg, f=500.0, skew=0.0, size=(640, 480)):
    """``(K, T_odom_camera, size)``: the front camera pitched ``tilt_deg`` down (90: the nadir)."""
    K, T_lc, _, _ = front_camera(size[0], size[1], f, tilt_deg)
    K = K.copy()
    K[0, 1] = skew
    return K, T @ T_lc, size


@pytest.mark.parametrize('seed', [0, 1])
def test_camera_coverage_equals_numpy(monkeypatch, seed):
    """The C camera pass gives numpy's cells: front, wide, skewed and nadir cameras.

    The nadir camera sees cells around itself in every azimuth (no bin span filter); the
    obstacle returns are raised by the C pass itself or by :func:`occluders` first.
    """
    T, pts = _scene(seed)
    geom = GridGeometry(-20.0, -18.0, 0.2, 180, 200)
    cfg, cov = C.GroundConfig(), C.CoverageConfig()
    est = C.estimate_ground(pts, geom, cfg)
    ground = C.fill_ground(est.height, 3)
    ground[40:50, 100:140] = np.nan                  # unknown ground: no target there
    occ = C.occluders(pts, est, T[:3, 3], cov)
    cams = [_camera(T, 8.0), _camera(T, 3.0, f=250.0, skew=2.0), _camera(T, 90.0, f=150.0),
            _camera(T, 40.0, size=(1280, 720))]
    for K, T_cam, size in cams:
        want = _numpy(monkeypatch, C.camera_coverage, K, T_cam, size, occ, ground, geom, 2,
                      cov)
        assert want.sum() > 200
        got = C.camera_coverage(K, T_cam, size, occ, ground, geom, 2, cov)
        assert np.array_equal(got, want)
        got = C.camera_coverage(K, T_cam, size, pts, ground, geom, 2, cov,
                                raise_obstacles=(est.is_obstacle, T[:3, 3]))
        assert np.array_equal(got, want)
        with monkeypatch.context() as m:     # numpy with the raise done in camera_coverage
            m.setattr(C._NATIVE, 'load', lambda: None)
            got = C.camera_coverage(K, T_cam, size, pts, ground, geom, 2, cov,
                                    raise_obstacles=(est.is_obstacle, T[:3, 3]))
        assert np.array_equal(got, want)
        seen = np.zeros(geom.shape, bool)
        seen[:5] = True                           # out: cells set, others left as they are
        C.camera_coverage(K, T_cam, size, occ, ground, geom, 2, cov, out=seen)
        assert np.array_equal(seen, want | (np.arange(geom.rows) < 5)[:, None])
    # a camera looking away from every cell, and one outside the grid
    K, T_cam, size = _camera(T, -80.0)
    assert not C.camera_coverage(K, T_cam, size, occ, ground, geom, 2, cov).any()
    far = T.copy()
    far[:2, 3] += 200.0
    K, T_cam, size = _camera(far, 8.0)
    assert not C.camera_coverage(K, T_cam, size, occ, ground, geom, 2, cov).any()


def test_odom_points_equal_numpy(monkeypatch):
    """The returns moved into the odom frame and cut to the reach: numpy's rows, in order.

    float64 and float32 clouds with an intensity column, NaN / inf returns, a strided view.
    """
    from scafusion_ros import hazard_map as H
    T, pts = _scene(4)
    rng = np.random.default_rng(4)
    cloud = np.concatenate([pts, rng.random((len(pts), 1))], 1)
    cloud[rng.random(len(cloud)) < 0.02, rng.integers(0, 3)] = np.nan
    cloud[rng.random(len(cloud)) < 0.01, 1] = np.inf
    for p in (cloud, cloud.astype(np.float32), cloud[::2], cloud[:, :3], cloud[:0]):
        got = H._odom_points(p, T, 12.5)
        want = _numpy(monkeypatch, H._odom_points, p, T, 12.5)
        assert got[1] == want[1] and got[0].dtype == want[0].dtype
        assert got[0].tobytes() == want[0].tobytes()
        assert len(p) == 0 or 0 < len(got[0]) < got[1] < len(p)


def test_slope_limit_and_fill_equal_numpy(monkeypatch):
    """The ground's slope-limit fixed point and the hole filling: numpy's heights.

    Sparse returns at random heights (the slope limit carries far), remembered heights in
    float32 and float64 (numpy's path for the latter), fills of 0 to 40 rounds.
    """
    rng = np.random.default_rng(7)
    geom = GridGeometry(-6.0, -5.0, 0.2, 50, 70)
    pts = np.stack([rng.uniform(-7, 9, 700), rng.uniform(-6, 6, 700),
                    rng.normal(0, 1.0, 700)], 1)
    cfg = C.GroundConfig()
    rem = np.where(rng.random(geom.coarse(2).shape) < 0.2,
                   rng.normal(-1, 1, geom.coarse(2).shape), np.nan).astype(np.float32)
    for mem in (None, rem, rem.astype(np.float64)):
        est = C.estimate_ground(pts, geom, cfg, mem)
        _same(est, _numpy(monkeypatch, C.estimate_ground, pts, geom, cfg, mem))
        assert np.isnan(est.height).any() and np.isfinite(est.height).any()
        for cells in (0, 1, 3, 40):
            got = C.fill_ground(est.height, cells)
            want = _numpy(monkeypatch, C.fill_ground, est.height, cells)
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


def test_lidar_frame_resample_equals_numpy():
    """The LiDAR-frame map's free / unknown cells: numpy's, for a turned and shifted pose."""
    from msg_adapters.hazards import FREE, HazardGridConfig, UNKNOWN
    from scafusion_ros import map_raster as R
    rng = np.random.default_rng(5)
    geom = GridGeometry(-12.4, -9.6, 0.2, 120, 140)
    odom = np.where(rng.random(geom.shape) < 0.6, FREE, UNKNOWN).astype(np.int8)
    odom[rng.random(geom.shape) < 0.05] = 100
    grid = HazardGridConfig(size_x=30.0, size_y=24.0, x_min=-15.0, y_min=-12.0,
                            resolution=0.2, sensor_range=None)
    for yaw in (0.0, 0.3, -2.1):
        T = pose(1.7, -0.9, yaw=yaw)
        got = C.resample_free_native(odom, geom, T, grid.x_min, grid.y_min, grid.resolution,
                                     grid.shape(), FREE, UNKNOWN)
        want = R._resample_free(odom, geom, T, grid)
        assert got.dtype == want.dtype and np.array_equal(got, want)
        assert (got == FREE).any() and (got == UNKNOWN).any()
