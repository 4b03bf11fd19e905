"""A rotating 32-beam LiDAR (Velodyne VLP-32C vertical angles) ray-cast into the scene.

Points are emitted like a real driver: each firing is expressed in the LiDAR frame at its own
firing time (no de-skew), ``time`` is the offset from the scan start (= header stamp), the
head spins clockwise seen from above starting behind the sensor (azimuth pi).
"""
from dataclasses import dataclass

import numpy as np

from scafusion_core.sim.objects import intersect_rays
from scafusion_core.sim.scene import sub_rng

VLP32C_ELEVATION_DEG = (
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148,
    -5.333, 1.333, 0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0,
    7.0, 4.667, -2.333, -2.0, 15.0, 10.333, -1.333)


@dataclass
class LidarConfig:
    hz: float = 10.0
    n_azimuth: int = 1800
    max_range: float = 100.0
    min_range: float = 1.0
    range_sigma: float = 0.015       # m, plus 0.0002 * range
    detect_threshold: float = 0.01   # refl * cos(incidence) * (50 m / r)^2 needed for a return
    dropout: float = 0.005           # random missing returns
    coarse: int = 4                  # azimuth decimation of the coarse terrain pass


class Lidar:
    """Ray-casts one scan at a time."""

    def __init__(self, cfg: LidarConfig = None):
        self.cfg = cfg = cfg or LidarConfig()
        self.elev = np.deg2rad(np.sort(np.array(VLP32C_ELEVATION_DEG)))
        self.n_ring = len(self.elev)
        c = np.arange(cfg.n_azimuth)
        self.az = np.pi - 2 * np.pi * c / cfg.n_azimuth
        self.t_col = c / (cfg.hz * cfg.n_azimuth)
        ce, se = np.cos(self.elev)[:, None], np.sin(self.elev)[:, None]
        self.dirs = np.stack([ce * np.cos(self.az)[None], ce * np.sin(self.az)[None],
                              np.broadcast_to(se, (self.n_ring, cfg.n_azimuth))], -1)

    def scan(self, scene, t_start, index):
        """Simulate the scan starting at ``t_start`` (s).

        Returns:
            dict with ``xyz (N, 3)`` float32 (LiDAR frame at firing), ``intensity (N,)``,
            ``ring (N,)`` uint16, ``time (N,)`` float32 (s from ``t_start``), ``obj (N,)`` int
            (object index, -1 = terrain; internal).
        """
        cfg = self.cfg
        nr, nc = self.n_ring, cfg.n_azimuth
        r_wl, o_wl = scene.sensor_pose(t_start + self.t_col, scene.T_base_lidar)   # (C,3,3)
        dw = np.einsum('cij,rcj->rci', r_wl, self.dirs)                            # (R,C,3)
        ow = np.broadcast_to(o_wl[None], (nr, nc, 3))
        terrain = scene.terrain
        # coarse terrain pass, then fine pass started just before the coarse neighbourhood
        k = cfg.coarse
        dc = dw[:, ::k].reshape(-1, 3)
        oc = ow[:, ::k].reshape(-1, 3)
        tc = terrain.march(oc, dc, np.zeros(len(dc)), cfg.max_range).reshape(nr, -1)
        tcf = np.where(np.isfinite(tc), tc, cfg.max_range)
        m = tcf.copy()
        for sh in (-1, 1):
            m = np.minimum(m, np.roll(tcf, sh, axis=1))
        m2 = m.copy()
        m2[1:] = np.minimum(m2[1:], m[:-1])
        m2[:-1] = np.minimum(m2[:-1], m[1:])
        start = np.repeat(m2, k, axis=1)[:, :nc] * 0.85
        t = terrain.march(ow.reshape(-1, 3), dw.reshape(-1, 3), start.ravel(),
                          cfg.max_range).reshape(nr, nc)
        obj = np.full((nr, nc), -1)
        # objects: only rays in each object's angular window
        o_mid = o_wl[nc // 2]
        r_mid = r_wl[nc // 2]
        for oi in scene.near_objects(o_mid, cfg.max_range):
            ob = scene.objects[oi]
            cl = r_mid.T @ (ob.center - o_mid)
            dist = np.linalg.norm(cl)
            rad = ob.radius + 0.25
            if dist <= rad + 0.05:
                rows, cols = slice(0, nr), np.arange(nc)
            else:
                alpha = np.arcsin(min(rad / dist, 1.0)) + 0.02
                el = np.arcsin(cl[2] / dist)
                az = np.arctan2(cl[1], cl[0])
                r0 = np.searchsorted(self.elev, el - alpha)
                r1 = np.searchsorted(self.elev, el + alpha)
                if r1 <= r0:
                    continue
                rows = slice(r0, r1)
                half = alpha / max(np.cos(abs(el) + alpha), 1e-3)
                if half >= np.pi:
                    cols = np.arange(nc)
                else:
                    c_mid = (np.pi - az) / (2 * np.pi) * nc
                    cols = np.arange(int(np.floor(c_mid - half / (2 * np.pi) * nc)) - 1,
                                     int(np.ceil(c_mid + half / (2 * np.pi) * nc)) + 2) % nc
            sub_o = ow[rows, cols].reshape(-1, 3)
            sub_d = dw[rows, cols].reshape(-1, 3)
            cur = t[rows, cols]
            th = intersect_rays(ob, sub_o, sub_d, cur.ravel()).reshape(cur.shape)
            better = th < cur
            if better.any():
                t[rows, cols] = np.where(better, th, cur)
                obj[rows, cols] = np.where(better, oi, obj[rows, cols])
        valid = np.isfinite(t) & (t >= cfg.min_range) & (t <= cfg.max_range)
        ri, ci = np.nonzero(valid)
        rng_ = t[ri, ci]
        d = dw[ri, ci]
        p = ow[ri, ci] + rng_[:, None] * d
        oid = obj[ri, ci]
        # surface properties
        normal = np.empty_like(p)
        refl = np.empty(len(p))
        ter = oid < 0
        normal[ter] = terrain.normal(p[ter, 0], p[ter, 1])
        refl[ter] = 2.0 * terrain.albedo(p[ter, 0], p[ter, 1])
        for oi in np.unique(oid[~ter]):
            sel = oid == oi
            ob = scene.objects[oi]
            normal[sel] = ob.normal(p[sel]) if ob.cls == 'meteor' else ob.normal(p[sel], d[sel])
            refl[sel] = ob.lidar_refl
        cos_inc = np.clip(-(normal * d).sum(1), 0.0, 1.0)
        rng = sub_rng(scene.seed, 10, index)
        power = refl * cos_inc * (50.0 / rng_) ** 2
        keep = (power * np.exp(rng.normal(0, 0.3, len(p))) > cfg.detect_threshold)
        keep &= rng.random(len(p)) > cfg.dropout
        noise = rng.normal(0, 1, len(p)) * (cfg.range_sigma + 0.0002 * rng_)
        r_meas = rng_ + noise
        inten = np.clip(100.0 * refl * (0.3 + 0.7 * cos_inc) * (1 + 0.05 * rng.normal(0, 1,
                                                                                      len(p))),
                        0, 255)
        sel = np.nonzero(keep)[0]
        xyz = self.dirs[ri[sel], ci[sel]] * r_meas[sel, None]
        return {
            'xyz': xyz.astype(np.float32),
            'intensity': inten[sel].astype(np.float32),
            'ring': ri[sel].astype(np.uint16),
            'time': self.t_col[ci[sel]].astype(np.float32),
            'obj': oid[sel],
        }
