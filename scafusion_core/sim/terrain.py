"""Procedural lunar heightfield: fractal roughness, craters, mounds/hollows, ray marching, shadows.

The terrain is one float32 grid ``h[i, j]`` (``i`` indexes world x, ``j`` world y) at ``res``
metres, bilinearly interpolated. Both sensors ray-march this same function.
"""
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft


@dataclass
class TerrainConfig:
    res: float = 0.1                 # grid spacing (m)
    margin: float = 70.0             # terrain beyond the rover path bounding box (m)
    rough_rms: float = 0.35          # rms height of the fractal field (m)
    rough_beta: float = 3.1          # power-spectrum exponent, P(k) ~ k^-beta
    rough_lmax: float = 120.0        # longest wavelength (m)
    micro_rms: float = 0.012         # extra small-scale roughness (m)
    crater_density: float = 0.006    # craters with D >= d_min per m^2
    crater_d_min: float = 1.0        # m
    crater_d_max: float = 30.0       # m
    crater_slope: float = 1.9        # cumulative N(>D) ~ D^-slope
    crater_path_clear: float = 0.6   # craters with D > 6 m keep centre >= this*D from the path
    mound_density: float = 0.0025    # protrusions + depressions per m^2
    albedo: float = 0.12             # mean visible albedo of regolith


def fractal_field(rng, shape, res, beta, lmax, lmin=None):
    """Return a zero-mean, unit-rms Gaussian field with power spectrum ``k^-beta`` ``(nx, ny)``."""
    nx, ny = shape
    white = rng.standard_normal((nx, ny)).astype(np.float32)
    spec = scipy.fft.rfft2(white, workers=2)
    kx = np.fft.fftfreq(nx, d=res).astype(np.float32)[:, None]
    ky = np.fft.rfftfreq(ny, d=res).astype(np.float32)[None, :]
    k = np.sqrt(kx * kx + ky * ky)
    k = np.maximum(k, 1.0 / lmax)
    amp = k ** (-beta / 2.0)
    if lmin is not None:
        amp = amp * np.exp(-(k * lmin) ** 2)
    spec *= amp
    f = scipy.fft.irfft2(spec, s=(nx, ny), workers=2).astype(np.float32)
    f -= f.mean()
    f /= max(float(f.std()), 1e-12)
    return f


class Terrain:
    """A heightfield with albedo map, slope bound, and a sun-shadow field."""

    def __init__(self, cfg: TerrainConfig, rng, bbox, path_xy=None):
        """Generate a terrain covering ``bbox = (xmin, ymin, xmax, ymax)`` plus the margin."""
        self.cfg = cfg
        r = cfg.res
        self.x0 = np.floor((bbox[0] - cfg.margin) / r) * r
        self.y0 = np.floor((bbox[1] - cfg.margin) / r) * r
        self.nx = int(np.ceil((bbox[2] + cfg.margin - self.x0) / r)) + 1
        self.ny = int(np.ceil((bbox[3] + cfg.margin - self.y0) / r)) + 1
        shape = (self.nx, self.ny)
        h = cfg.rough_rms * fractal_field(rng, shape, r, cfg.rough_beta, cfg.rough_lmax)
        h += cfg.micro_rms * fractal_field(rng, shape, r, 2.0, 2.0)
        self.craters = self._add_craters(h, rng, path_xy)
        self.n_mounds = self._add_mounds(h, rng, path_xy)
        self.h = h.astype(np.float32)
        alb = fractal_field(rng, shape, r, 2.6, 60.0)
        alb2 = fractal_field(rng, shape, r, 1.5, 4.0)
        self.albedo_map = (cfg.albedo * np.clip(1 + 0.18 * alb + 0.06 * alb2, 0.4, 1.8)
                           ).astype(np.float32)
        self._fresh_crater_albedo()
        gx = np.abs(np.diff(self.h, axis=0)).max() / r
        gy = np.abs(np.diff(self.h, axis=1)).max() / r
        self.max_slope = float(np.hypot(gx, gy))
        self.hmax = float(self.h.max())
        self.hmin = float(self.h.min())
        self.shadow = None      # set by build_shadow

    # -- generation -----------------------------------------------------------------------
    def _idx_box(self, cx, cy, rad):
        r = self.cfg.res
        i0 = max(int((cx - rad - self.x0) / r), 0)
        i1 = min(int((cx + rad - self.x0) / r) + 2, self.nx)
        j0 = max(int((cy - rad - self.y0) / r), 0)
        j1 = min(int((cy + rad - self.y0) / r) + 2, self.ny)
        return i0, i1, j0, j1

    def _coords(self, i0, i1, j0, j1):
        r = self.cfg.res
        xs = self.x0 + r * np.arange(i0, i1, dtype=np.float32)
        ys = self.y0 + r * np.arange(j0, j1, dtype=np.float32)
        return xs[:, None], ys[None, :]

    def _add_craters(self, h, rng, path_xy):
        cfg = self.cfg
        area = (self.nx * cfg.res) * (self.ny * cfg.res)
        n = rng.poisson(cfg.crater_density * area)
        u = rng.random(n)
        a, b = cfg.crater_d_min ** -cfg.crater_slope, cfg.crater_d_max ** -cfg.crater_slope
        diam = (a - u * (a - b)) ** (-1.0 / cfg.crater_slope)
        cx = self.x0 + rng.random(n) * self.nx * cfg.res
        cy = self.y0 + rng.random(n) * self.ny * cfg.res
        depth_ratio = rng.uniform(0.08, 0.2, n)
        rim_ratio = rng.uniform(0.015, 0.045, n)
        tree = None
        if path_xy is not None and len(path_xy):
            from scipy.spatial import cKDTree
            tree = cKDTree(path_xy)
        out = []
        for k in np.argsort(-diam):      # big first, small ones overprint
            d = diam[k]
            if tree is not None and d > 6.0:
                dist, _ = tree.query([cx[k], cy[k]])
                if dist < cfg.crater_path_clear * d:
                    continue
            rad = d / 2
            i0, i1, j0, j1 = self._idx_box(cx[k], cy[k], 2.5 * rad)
            if i1 <= i0 or j1 <= j0:
                continue
            xs, ys = self._coords(i0, i1, j0, j1)
            x = np.sqrt((xs - cx[k]) ** 2 + (ys - cy[k]) ** 2) / rad
            dep, rim = depth_ratio[k] * d, rim_ratio[k] * d
            inner = -dep + (dep + rim) * np.minimum(x, 1.0) ** 2
            outer = rim * (np.clip(x, 1.0, 2.5) ** -3 - 2.5 ** -3) / (1 - 2.5 ** -3)
            prof = np.where(x < 1.0, inner, outer).astype(np.float32)
            # the bowl replaces the local surface partly (older terrain is excavated)
            sub = h[i0:i1, j0:j1]
            mean = float(sub.mean())
            w = np.clip(1.2 - x, 0.0, 1.0).astype(np.float32) * 0.6
            sub += prof + w * (mean - sub)
            out.append((float(cx[k]), float(cy[k]), float(d)))
        return out

    def _add_mounds(self, h, rng, path_xy):
        cfg = self.cfg
        area = (self.nx * cfg.res) * (self.ny * cfg.res)
        n = rng.poisson(cfg.mound_density * area)
        for _ in range(n):
            cx = self.x0 + rng.random() * self.nx * cfg.res
            cy = self.y0 + rng.random() * self.ny * cfg.res
            sig = rng.uniform(1.5, 7.0)
            amp = rng.uniform(0.15, 0.25 * sig) * (1 if rng.random() < 0.5 else -1)
            i0, i1, j0, j1 = self._idx_box(cx, cy, 3 * sig)
            if i1 <= i0 or j1 <= j0:
                continue
            xs, ys = self._coords(i0, i1, j0, j1)
            h[i0:i1, j0:j1] += (amp * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sig * sig))
                                ).astype(np.float32)
        return n

    def _fresh_crater_albedo(self):
        # small fresh craters have brighter rims/ejecta
        for cx, cy, d in self.craters:
            if d > 4.0:
                continue
            i0, i1, j0, j1 = self._idx_box(cx, cy, 1.5 * d)
            xs, ys = self._coords(i0, i1, j0, j1)
            x = np.sqrt((xs - cx) ** 2 + (ys - cy) ** 2) / (d / 2)
            self.albedo_map[i0:i1, j0:j1] *= (1 + 0.25 * np.exp(-((x - 1.1) / 0.5) ** 2)
                                              ).astype(np.float32)

    # -- queries ----------------------------------------------------------------------------
    def _bilinear(self, grid, x, y):
        inv = 1.0 / self.cfg.res
        fx = (x - self.x0) * inv
        fy = (y - self.y0) * inv
        inside = (fx >= 0) & (fy >= 0) & (fx <= self.nx - 1) & (fy <= self.ny - 1)
        fx = np.minimum(np.maximum(fx, 0.0), self.nx - 1.000001)
        fy = np.minimum(np.maximum(fy, 0.0), self.ny - 1.000001)
        i = fx.astype(np.int64)
        j = fy.astype(np.int64)
        ax = fx - i
        ay = fy - j
        flat = grid.ravel()
        k = i * self.ny + j
        h00 = flat[k]
        h01 = flat[k + 1]
        k += self.ny
        h10 = flat[k]
        h11 = flat[k + 1]
        a = h00 + ay * (h01 - h00)
        v = a + ax * (h10 + ay * (h11 - h10) - a)
        return v, inside

    def height(self, x, y):
        """Return terrain height at world ``(x, y)`` (clamped outside the grid)."""
        return self._bilinear(self.h, np.asarray(x, float), np.asarray(y, float))[0]

    def height_inside(self, x, y):
        """Return ``(height, inside_grid)``."""
        return self._bilinear(self.h, np.asarray(x, float), np.asarray(y, float))

    def albedo(self, x, y):
        """Return regolith albedo at ``(x, y)``."""
        return self._bilinear(self.albedo_map, x, y)[0]

    def normal(self, x, y):
        """Return unit surface normals ``(N, 3)`` by central differences."""
        e = self.cfg.res
        hx = (self.height(x + e, y) - self.height(x - e, y)) / (2 * e)
        hy = (self.height(x, y + e) - self.height(x, y - e)) / (2 * e)
        n = np.stack([-hx, -hy, np.ones_like(hx)], -1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def in_bounds(self, x, y):
        """Return whether ``(x, y)`` lies on the grid."""
        return self._bilinear(self.h, x, y)[1]

    def march(self, o, d, t0, tmax, m_relax=0.4, max_iter=160):
        """Ray-march the heightfield.

        Args:
            o: ray origins ``(N, 3)``; d: unit directions ``(N, 3)``;
            t0: start distances ``(N,)``; tmax: scalar or ``(N,)`` far limit.

        Returns:
            ``(N,)`` hit distances, ``inf`` for a miss. Steps are ``dz / m_relax`` with a floor
            that grows with range; an overshoot below the surface is refined by bisection.
        """
        n = o.shape[0]
        t_hit = np.full(n, np.inf)
        if n == 0:
            return t_hit
        tmax = np.broadcast_to(np.asarray(tmax, float), (n,))
        idx = np.arange(n)
        t = np.asarray(t0, float).copy()
        t_prev = t.copy()
        ox, oy, oz = o[:, 0], o[:, 1], o[:, 2]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        lo_list, hi_list, id_list = [], [], []
        hmax = self.hmax
        for _ in range(max_iter):
            if idx.size == 0:
                break
            px = ox[idx] + t * dx[idx]
            py = oy[idx] + t * dy[idx]
            pz = oz[idx] + t * dz[idx]
            hz, inside = self._bilinear(self.h, px, py)
            gap = pz - hz
            tol = 0.004 + 0.0004 * t
            hit = inside & (gap < tol) & (gap >= 0)
            under = inside & (gap < 0)
            t_hit[idx[hit]] = t[hit]
            if under.any():
                lo_list.append(t_prev[under])
                hi_list.append(t[under])
                id_list.append(idx[under])
            escape = (~inside) | (t > tmax[idx]) | ((dz[idx] > 0) & (pz > hmax))
            keep = ~(hit | under | escape)
            idx = idx[keep]
            gap = gap[keep]
            t_prev = t[keep]
            tk = t_prev
            step = np.maximum(gap / m_relax, 0.01 + 0.002 * tk)
            t = tk + step
        if lo_list:
            lo = np.concatenate(lo_list)
            hi = np.concatenate(hi_list)
            ii = np.concatenate(id_list)
            for _ in range(10):
                mid = 0.5 * (lo + hi)
                hz, _ = self._bilinear(self.h, ox[ii] + mid * dx[ii], oy[ii] + mid * dy[ii])
                below = (oz[ii] + mid * dz[ii]) < hz
                hi = np.where(below, mid, hi)
                lo = np.where(below, lo, mid)
            t_hit[ii] = 0.5 * (lo + hi)
        t_hit[t_hit > tmax] = np.inf
        return t_hit

    # -- shadows ----------------------------------------------------------------------------
    def build_shadow(self, sun_az, sun_el, caster=None):
        """Precompute the sun-horizon field for hard shadows.

        For every grid node, ``S(p) = max_{s>0} C(p + s*u) - s*tan(el)`` where ``u`` is the
        horizontal direction to the sun and ``C`` the caster heightfield (terrain, optionally with
        object tops). A point at height ``z`` is in shadow iff ``z < S(x, y)``: this is a shadow
        ray towards the sun against that heightfield, swept once per scene on a grid rotated so
        that the sun lies along one axis.
        """
        c = self.h if caster is None else caster
        r = self.cfg.res
        # source image: rows = i (x), cols = j (y); cv2 point = (col, row) = (j, i)
        ux, uy = np.cos(sun_az), np.sin(sun_az)
        u = np.array([uy, ux])      # sun direction in (col, row) pixel units
        v = np.array([-ux, uy])     # perpendicular
        corners = np.array([[0, 0], [self.ny - 1, 0], [0, self.nx - 1],
                            [self.ny - 1, self.nx - 1]], float)
        pa, pb = corners @ u, corners @ v
        wa = int(np.ceil(pa.max() - pa.min())) + 3
        wb = int(np.ceil(pb.max() - pb.min())) + 3
        # dst (a, b) -> src = a*u + b*v + t0
        t0 = u * (pa.min() - 1) + v * (pb.min() - 1)
        m = np.array([[u[0], v[0], t0[0]], [u[1], v[1], t0[1]]])
        low = float(c.min()) - 100.0
        rot = cv2.warpAffine(c.astype(np.float32), m, (wa, wb),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=low)
        rot = np.ascontiguousarray(rot.T)   # rows = a (towards the sun)
        drop = np.float32(r * np.tan(sun_el))
        s = np.empty_like(rot)
        run = np.full(rot.shape[1], low, np.float32)
        for a in range(rot.shape[0] - 1, -1, -1):
            run -= drop
            s[a] = run                       # excludes the node itself
            np.maximum(run, rot[a], out=run)
        minv = cv2.invertAffineTransform(m)
        back = cv2.warpAffine(np.ascontiguousarray(s.T), minv, (self.ny, self.nx),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=low)
        self.shadow = back.astype(np.float32)
        self.sun_el = float(sun_el)

    def lit(self, p, bias=0.03):
        """Return 1.0 where points ``(N, 3)`` see the sun over the caster field, else 0.0."""
        s, inside = self._bilinear(self.shadow, p[:, 0], p[:, 1])
        return ((p[:, 2] + bias >= s) | ~inside).astype(np.float32)
