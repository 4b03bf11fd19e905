/*
 * The hazard map's per-point passes (scafusion_ros/coverage.py): the ground model's binning and
 * its ground / obstacle test, and the LiDAR ray march. One pass over the points each, instead of
 * numpy's dozen array passes and its slow ufunc.at scatters.
 *
 * Plain C (no Python headers), compiled at first use by scafusion_ros/coverage.py (through
 * scafusion_core/native_build.py) and called through ctypes. Every result is the numpy code's,
 * bit for bit: the same IEEE double operations in the same order (built with
 * -ffp-contract=off, so that no multiply-add is fused; floor, ceil, hypot and division are
 * correctly rounded or the same libm call numpy makes). Points are (n, 3) float64, row-major;
 * grids are row-major (rows, cols), cell (j, i) at x0 + i * res, y0 + j * res.
 */
#include <math.h>
#include <stdint.h>

/* The map cell of (x, y): its flat index j * cols + i, or -1 outside (NaN too). */
static inline int64_t cell_of(double x, double y, double x0, double y0, double res,
                              int64_t rows, int64_t cols, int64_t *j_out, int64_t *i_out)
{
    double fi = floor((x - x0) / res), fj = floor((y - y0) / res);
    if (!(fi >= 0.0 && fi < (double)cols && fj >= 0.0 && fj < (double)rows))
        return -1;
    *i_out = (int64_t)fi;
    *j_out = (int64_t)fj;
    return *j_out * cols + *i_out;
}

/*
 * Ground binning: flat[p] = the map cell of point p (-1 outside); per ground cell (map cells
 * grouped factor x factor, cols / factor of them a row) the lowest and the highest z of its
 * points (zmin, zmax: the caller fills them with +inf / -inf; a NaN z propagates as in
 * np.minimum). Returns how many points lie inside.
 */
int64_t scaf_cov_bin(const double *pts, int64_t n, double x0, double y0, double res,
                     int64_t rows, int64_t cols, int64_t factor, int64_t *flat, double *zmin,
                     double *zmax)
{
    int64_t ccols = cols / factor, inside = 0;
    for (int64_t p = 0; p < n; p++) {
        int64_t j, i;
        int64_t f = cell_of(pts[3 * p], pts[3 * p + 1], x0, y0, res, rows, cols, &j, &i);
        flat[p] = f;
        if (f < 0)
            continue;
        inside++;
        int64_t c = (j / factor) * ccols + i / factor;
        double z = pts[3 * p + 2];
        if (zmin[c] == zmin[c] && !(z >= zmin[c]))
            zmin[c] = z;
        if (zmax[c] == zmax[c] && !(z <= zmax[c]))
            zmax[c] = z;
    }
    return inside;
}

/*
 * Ground / obstacle test of each point inside the map (flat[p] >= 0): the ground height
 * interpolated bilinearly between the centres of the known ground cells g (rows, cols; NaN
 * unknown) of the coarse grid (x0, y0, res), as coverage._bilinear does; a point at most tol
 * above it is ground, any other (no ground near included) an obstacle. Outside the map both
 * are 0. Returns the number of ground points.
 */
int64_t scaf_cov_classify(const double *pts, int64_t n, const int64_t *flat, const double *g,
                          double x0, double y0, double res, int64_t rows, int64_t cols,
                          double tol, uint8_t *is_ground, uint8_t *is_obstacle)
{
    int64_t n_ground = 0;
    for (int64_t p = 0; p < n; p++) {
        if (flat[p] < 0) {
            is_ground[p] = is_obstacle[p] = 0;
            continue;
        }
        double fx = (pts[3 * p] - x0) / res - 0.5;
        double fy = (pts[3 * p + 1] - y0) / res - 0.5;
        double i0 = floor(fx), j0 = floor(fy);
        i0 = i0 < -1.0 ? -1.0 : (i0 > (double)(cols - 1) ? (double)(cols - 1) : i0);
        j0 = j0 < -1.0 ? -1.0 : (j0 > (double)(rows - 1) ? (double)(rows - 1) : j0);
        double tx = fx - i0, ty = fy - j0;
        tx = tx < 0.0 ? 0.0 : (tx > 1.0 ? 1.0 : tx);
        ty = ty < 0.0 ? 0.0 : (ty > 1.0 ? 1.0 : ty);
        double ux = 1 - tx, uy = 1 - ty;
        int64_t ci = (int64_t)i0, cj = (int64_t)j0;
        double wa[4] = {ux * uy, tx * uy, ux * ty, tx * ty};
        int64_t di[4] = {0, 1, 0, 1}, dj[4] = {0, 0, 1, 1};
        double num = 0.0, den = 0.0;
        for (int q = 0; q < 4; q++) {
            int64_t a = ci + di[q], b = cj + dj[q];     /* -1 .. cols / rows: the NaN border */
            double v = 0.0, k = 0.0;
            if (a >= 0 && a < cols && b >= 0 && b < rows) {
                double h = g[b * cols + a];
                if (isfinite(h)) {
                    v = h;
                    k = 1.0;
                }
            }
            num += v * wa[q];
            den += k * wa[q];
        }
        int far = fx < -1.0 || fx > (double)cols || fy < -1.0 || fy > (double)rows;
        double ref = (den > 1e-9 && !far) ? num / (den > 1e-12 ? den : 1e-12) : NAN;
        double above = pts[3 * p + 2] - ref;
        int ground = above <= tol;
        is_ground[p] = (uint8_t)ground;
        is_obstacle[p] = (uint8_t)!ground;
        n_ground += ground;
    }
    return n_ground;
}

/*
 * The LiDAR's observations (coverage.lidar_coverage): obs[cell] = 1 where a ground return
 * within free_range of the origin lands; per map cell with ground returns one ray (to its last
 * ground return) sampled every res / 2 back towards the origin (at most 1.5 * hazard_height *
 * r / drop, max_segment or r), up to its first sample more than hazard_height above the nearest
 * ground cell of ground (crows, ccols; NaN unknown: too high); samples within free_range observe
 * their cell, and each (ray, cell) pair except the return's own cell adds 1 to crossed. last is
 * scratch of rows * cols. Returns the number of samples that observed a cell.
 */
int64_t scaf_cov_rays(const double *pts, int64_t n, const int64_t *flat,
                      const uint8_t *is_ground, const double *ground, double x0, double y0,
                      double res, int64_t rows, int64_t cols, double cres, int64_t crows,
                      int64_t ccols, const double *origin, double hazard_height,
                      double max_segment, double free_range, int64_t *last, uint8_t *obs,
                      int64_t *crossed)
{
    const double ox = origin[0], oy = origin[1], oz = origin[2];
    const double step = 0.5 * res, lift = 1.5 * hazard_height;
    int64_t ncell = rows * cols, samples = 0;
    for (int64_t c = 0; c < ncell; c++)
        last[c] = -1;
    for (int64_t p = 0; p < n; p++) {
        if (!is_ground[p] || flat[p] < 0)
            continue;
        last[flat[p]] = p;
        if (hypot(pts[3 * p] - ox, pts[3 * p + 1] - oy) <= free_range)
            obs[flat[p]] = 1;
    }
    for (int64_t cell = 0; cell < ncell; cell++) {
        int64_t p = last[cell];
        if (p < 0)
            continue;
        double px = pts[3 * p], py = pts[3 * p + 1], pz = pts[3 * p + 2];
        double d0 = px - ox, d1 = py - oy;
        double r = hypot(d0, d1), drop = oz - pz;
        if (!(r > res && drop > 1e-3))
            continue;
        double length = lift * r / drop;
        length = length < max_segment ? length : max_segment;
        length = length < r ? length : r;
        int64_t count = (int64_t)ceil(length / step);
        if (!(r - (double)count * step <= free_range))
            continue;
        double ux = d0 / r, uy = d1 / r, rise = drop / r;
        int64_t prev = -1;
        for (int64_t k = 1; k <= count; k++) {
            double s = (double)k * step;
            double x = px - ux * s, y = py - uy * s, z = pz + rise * s;
            double gi = floor((x - x0) / cres), gj = floor((y - y0) / cres);
            double gz = NAN;
            if (gi >= 0.0 && gi < (double)ccols && gj >= 0.0 && gj < (double)crows)
                gz = ground[(int64_t)gj * ccols + (int64_t)gi];
            if (!((z - gz) <= hazard_height))
                break;                   /* too high, or unknown ground: the stretch ends */
            if (!(r - s <= free_range))
                continue;
            int64_t j, i;
            int64_t f = cell_of(x, y, x0, y0, res, rows, cols, &j, &i);
            if (f < 0)
                continue;
            samples++;
            obs[f] = 1;
            if (f != prev && f != cell)
                crossed[f] += 1;
            prev = f;
        }
    }
    return samples;
}
