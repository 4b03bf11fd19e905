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
#include <stdlib.h>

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

/* (key, elevation) pairs of one azimuth bin's occluders, sorted by key (ties in any order: only
 * their running maximum of the elevation is used). */
typedef struct {
    double key, el;
} occ_t;

static void sort_occ(occ_t *a, int64_t n)
{
    while (n > 24) {
        /* median of three, Hoare partition */
        occ_t *m = a + n / 2, *z = a + n - 1, t;
        if (m->key < a->key) { t = *m; *m = *a; *a = t; }
        if (z->key < m->key) { t = *z; *z = *m; *m = t; }
        if (m->key < a->key) { t = *m; *m = *a; *a = t; }
        double p = m->key;
        int64_t i = -1, j = n;
        for (;;) {
            do i++; while (a[i].key < p);
            do j--; while (a[j].key > p);
            if (i >= j)
                break;
            t = a[i]; a[i] = a[j]; a[j] = t;
        }
        /* the smaller side recursively, the larger one in the loop */
        if (j + 1 < n - j - 1) {
            sort_occ(a, j + 1);
            a += j + 1;
            n -= j + 1;
        } else {
            sort_occ(a + j + 1, n - j - 1);
            n = j + 1;
        }
    }
    for (int64_t i = 1; i < n; i++) {
        occ_t v = a[i];
        int64_t j = i - 1;
        for (; j >= 0 && a[j].key > v.key; j--)
            a[j + 1] = a[j];
        a[j + 1] = v;
    }
}

/*
 * One camera's coverage (coverage.camera_coverage and _not_occluded, the same bits): for every
 * map cell (j, i) of the box j0 <= j < j1, i0 <= i < i1 whose ground (ground: float32 ground
 * cells, factor map cells wide, gcols a row) is known, that lies in front of the camera (depth >
 * 0.1), within range of it, projects into the image inside its margin and whose hazard top is not
 * hidden by the occluders (the points, obstacle returns raised by tan_raise times their range
 * from the LiDAR), out[j * cols + i] is set to 1 (other cells are left as they are).
 *
 * inv: rows 0-2 of the inverse of T_odom_camera (12); kk: K00, K01, K02, K11, K12; cam: the
 * camera position (3); lid: the LiDAR position (3; with is_obstacle, which may be NULL: no
 * raise). par: x0, y0, res, w - margin, h - margin, margin, range, hazard_height, bin width,
 * pi / bin width, tan_raise, the range gap, pi. Returns the number of cells observed, -1 when
 * out of memory.
 */
int64_t scaf_cov_camera(const double *pts, int64_t n, const uint8_t *is_obstacle,
                        const double *lid, const float *ground, int64_t gcols, int64_t factor,
                        int64_t i0, int64_t i1, int64_t j0, int64_t j1, int64_t cols,
                        const double *inv, const double *kk, const double *cam,
                        const double *par, uint8_t *out)
{
    const double x0 = par[0], y0 = par[1], res = par[2], wm = par[3], hm = par[4];
    const double m = par[5], rng = par[6], hh = par[7], bin_w = par[8], span_lim = par[9];
    const double tan_raise = par[10], gap = par[11], pi = par[12];
    const double c0 = cam[0], c1 = cam[1], c2 = cam[2];
    int64_t nt_max = (i1 - i0) * (j1 - j0);
    if (nt_max <= 0)
        return 0;
    int64_t *t_cell = malloc(sizeof(int64_t) * nt_max), *t_bin = malloc(sizeof(int64_t) * nt_max);
    double *t_r = malloc(sizeof(double) * nt_max), *t_el = malloc(sizeof(double) * nt_max);
    int64_t *o_bin = NULL, *start = NULL;
    double *o_r = NULL, *o_el = NULL;
    occ_t *occ = NULL;
    int64_t result = -1;
    if (!t_cell || !t_bin || !t_r || !t_el)
        goto done;
    /* the targets: cells of known ground in front, in range, in the image */
    int64_t nt = 0, lo = INT64_MAX, hi = INT64_MIN;
    double rmax = -INFINITY;
    for (int64_t j = j0; j < j1; j++) {
        double y = y0 + ((double)j + 0.5) * res;
        const float *grow = ground + (j / factor) * gcols;
        for (int64_t i = i0; i < i1; i++) {
            double x = x0 + ((double)i + 0.5) * res;
            double gz = (double)grow[i / factor];
            double depth = inv[8] * x + inv[9] * y + inv[10] * gz + inv[11];
            if (!(isfinite(gz) && depth > 0.1))
                continue;
            double r_t = hypot(x - c0, y - c1);
            if (!(r_t <= rng))
                continue;
            double qx = inv[0] * x + inv[1] * y + inv[2] * gz + inv[3];
            double qy = inv[4] * x + inv[5] * y + inv[6] * gz + inv[7];
            double u = kk[0] * qx / depth + kk[1] * qy / depth + kk[2];
            double v = kk[3] * qy / depth + kk[4];
            if (!(u >= m && u < wm && v >= m && v < hm))
                continue;
            double az = atan2(y - c1, x - c0);
            int64_t b = (int64_t)floor((az + pi) / bin_w);
            t_cell[nt] = j * cols + i;
            t_bin[nt] = b;
            t_r[nt] = r_t - gap;
            t_el[nt] = atan2((gz + hh) - c2, r_t);
            lo = b < lo ? b : lo;
            hi = b > hi ? b : hi;
            rmax = r_t > rmax ? r_t : rmax;
            nt++;
        }
    }
    result = 0;
    if (!nt)
        goto done;
    o_bin = malloc(sizeof(int64_t) * (n ? n : 1));
    o_r = malloc(sizeof(double) * (n ? n : 1));
    o_el = malloc(sizeof(double) * (n ? n : 1));
    result = -1;
    if (!o_bin || !o_r || !o_el)
        goto done;
    /* the occluders: returns between 0.3 m and the farthest target, in the targets' bins when
     * those span less than half a turn. A loose test on the squared range and on the cosine to
     * the bins' middle (a bin of margin beyond their half width) goes first; the exact tests
     * follow on the points that pass it. */
    int span = (double)(hi - lo) < span_lim;
    double mid = (double)(lo + hi + 1) / 2 * bin_w - pi;
    double cm = cos(mid), sm = sin(mid), cb = cos((double)(hi - lo + 1) / 2 * bin_w + bin_w);
    double r2_hi = rmax * rmax * (1.0 + 1e-9), r2_lo = 0.09 * (1.0 - 1e-9);
    int64_t no = 0, bmin = lo, bmax = hi;
    for (int64_t p = 0; p < n; p++) {
        double dx = pts[3 * p] - c0, dy = pts[3 * p + 1] - c1;
        double d2 = dx * dx + dy * dy;
        if (!(d2 < r2_hi && d2 > r2_lo))
            continue;
        if (span && dx * cm + dy * sm < sqrt(d2) * cb - 1e-6 * (1.0 + sqrt(d2)))
            continue;
        double r_o = hypot(dx, dy);
        if (!(r_o > 0.3 && r_o < rmax))
            continue;
        int64_t b = (int64_t)floor((atan2(dy, dx) + pi) / bin_w);
        if (span && (b < lo || b > hi))
            continue;
        double z = pts[3 * p + 2];
        if (is_obstacle && is_obstacle[p])
            z += hypot(pts[3 * p] - lid[0], pts[3 * p + 1] - lid[1]) * tan_raise;
        o_bin[no] = b;
        o_r[no] = r_o;
        o_el[no] = atan2(z - c2, r_o);
        bmin = b < bmin ? b : bmin;
        bmax = b > bmax ? b : bmax;
        no++;
    }
    /* per bin, the occluders by key (bin offset * 1e4 + range, as numpy's sort key) */
    int64_t nb = bmax - bmin + 1;
    start = calloc(nb + 1, sizeof(int64_t));
    occ = malloc(sizeof(occ_t) * (no ? no : 1));
    if (!start || !occ)
        goto done;
    for (int64_t q = 0; q < no; q++)
        start[o_bin[q] - bmin + 1]++;
    for (int64_t b = 0; b < nb; b++)
        start[b + 1] += start[b];
    for (int64_t q = 0; q < no; q++) {
        int64_t b = o_bin[q] - bmin;
        double r = o_r[q];
        r = r < 0.0 ? 0.0 : (r > 1e4 - 1.0 ? 1e4 - 1.0 : r);
        occ_t *slot = occ + start[b]++;
        slot->key = (double)b * 1e4 + r;
        slot->el = o_el[q];
    }
    for (int64_t b = nb; b > 0; b--)       /* start[b] is the end of bin b - 1 now */
        start[b] = start[b - 1];
    start[0] = 0;
    for (int64_t b = 0; b < nb; b++) {
        occ_t *a = occ + start[b];
        int64_t k = start[b + 1] - start[b];
        sort_occ(a, k);
        for (int64_t q = 1; q < k; q++)     /* the running maximum of the elevation */
            a[q].el = a[q].el > a[q - 1].el ? a[q].el : a[q - 1].el;
    }
    /* a target is hidden when an occluder of its bin at a key <= its own is seen higher: the
     * horizon (el + 10 b) - 10 b, as numpy's running maximum over the bins gives it */
    int64_t seen = 0;
    for (int64_t t = 0; t < nt; t++) {
        int64_t b = t_bin[t] - bmin;
        double r = t_r[t];
        r = r < 0.0 ? 0.0 : (r > 1e4 - 1.0 ? 1e4 - 1.0 : r);
        double key = (double)b * 1e4 + r;
        const occ_t *a = occ + start[b];
        int64_t lo_q = 0, hi_q = start[b + 1] - start[b];      /* first key > key */
        while (lo_q < hi_q) {
            int64_t mq = (lo_q + hi_q) / 2;
            if (a[mq].key <= key)
                lo_q = mq + 1;
            else
                hi_q = mq;
        }
        int visible = 1;
        if (lo_q > 0) {
            double off = 10.0 * (double)t_bin[t];
            double h = (a[lo_q - 1].el + off) - off;
            visible = t_el[t] >= h;
        }
        if (visible) {
            out[t_cell[t]] = 1;
            seen++;
        }
    }
    result = seen;
done:
    free(t_cell); free(t_bin); free(t_r); free(t_el);
    free(o_bin); free(o_r); free(o_el); free(start); free(occ);
    return result;
}

/*
 * The returns moved into the odom frame (hazard_map._odom_points): the rows of pts (n rows of
 * stride values, float32 when is_f32 else float64; x, y, z first) whose x, y, z are finite, moved
 * by T (4 x 4, row-major) as rolling_grid.transform_points does, kept in order where their x, y
 * lie within sqrt(reach2) of T's translation, into out (n, 3). *n_finite: the finite rows.
 * Returns the number of rows kept.
 */
int64_t scaf_cov_odom(const void *pts, int64_t n, int64_t stride, int64_t is_f32,
                      const double *T, double reach2, double *out, int64_t *n_finite)
{
    const float *p32 = (const float *)pts;
    const double *p64 = (const double *)pts;
    int64_t kept = 0, fin = 0;
    for (int64_t p = 0; p < n; p++) {
        double x, y, z;
        if (is_f32) {
            x = p32[p * stride];
            y = p32[p * stride + 1];
            z = p32[p * stride + 2];
        } else {
            x = p64[p * stride];
            y = p64[p * stride + 1];
            z = p64[p * stride + 2];
        }
        if (!(isfinite(x) && isfinite(y) && isfinite(z)))
            continue;
        fin++;
        double qx = T[0] * x + T[1] * y + T[2] * z + T[3];
        double qy = T[4] * x + T[5] * y + T[6] * z + T[7];
        double qz = T[8] * x + T[9] * y + T[10] * z + T[11];
        double dx = qx - T[3], dy = qy - T[7];
        if (!(dx * dx + dy * dy <= reach2))
            continue;
        out[3 * kept] = qx;
        out[3 * kept + 1] = qy;
        out[3 * kept + 2] = qz;
        kept++;
    }
    *n_finite = fin;
    return kept;
}

/*
 * The ground model's cell heights (coverage.estimate_ground between the binning and the
 * classification): g = the lowest return of each ground cell (zmin), or the remembered height
 * (remembered: float32, NaN unknown; may be NULL) where lower, limited so that no cell lies more
 * than step above a neighbour (8-neighbourhood) -- the fixed point of numpy's Jacobi loop, each
 * cell the least of (cell k's bound + step, + step, ...) over the cells k, reached here by
 * forward and backward raster sweeps until nothing changes (x -> x + step is monotone: the same
 * fixed point); then cells whose returns span more than max_spread, or without returns, are NaN.
 * out32: the heights (float32, as numpy's astype), out64: the same as doubles. work: rows * cols
 * doubles of scratch. Returns the number of sweeps.
 */
int64_t scaf_cov_ground(const double *zmin, const double *zmax, const float *remembered,
                        int64_t rows, int64_t cols, double step, double max_spread,
                        double *work, float *out32, double *out64)
{
    double *g = work;
    for (int64_t c = 0; c < rows * cols; c++) {
        double v = zmin[c];
        if (remembered) {
            double r = (double)remembered[c];
            r = isfinite(r) ? r : INFINITY;
            v = v != v ? r : (v < r ? v : r);          /* fmin */
        }
        g[c] = v;
    }
    int64_t sweeps = 0, changed = 1;
    while (changed) {
        changed = 0;
        sweeps++;
        for (int64_t j = 0; j < rows; j++)       /* forward: the neighbours already swept */
            for (int64_t i = 0; i < cols; i++) {
                double m = INFINITY, *row = g + j * cols;
                if (i > 0 && row[i - 1] < m) m = row[i - 1];
                if (j > 0) {
                    const double *up = row - cols;
                    if (i > 0 && up[i - 1] < m) m = up[i - 1];
                    if (up[i] < m) m = up[i];
                    if (i + 1 < cols && up[i + 1] < m) m = up[i + 1];
                }
                double v = m + step;
                if (v < row[i]) {
                    row[i] = v;
                    changed = 1;
                }
            }
        for (int64_t j = rows - 1; j >= 0; j--)  /* backward */
            for (int64_t i = cols - 1; i >= 0; i--) {
                double m = INFINITY, *row = g + j * cols;
                if (i + 1 < cols && row[i + 1] < m) m = row[i + 1];
                if (j + 1 < rows) {
                    const double *dn = row + cols;
                    if (i + 1 < cols && dn[i + 1] < m) m = dn[i + 1];
                    if (dn[i] < m) m = dn[i];
                    if (i > 0 && dn[i - 1] < m) m = dn[i - 1];
                }
                double v = m + step;
                if (v < row[i]) {
                    row[i] = v;
                    changed = 1;
                }
            }
    }
    for (int64_t c = 0; c < rows * cols; c++) {
        double v = g[c];
        if (!(zmax[c] - zmin[c] <= max_spread) || !isfinite(zmin[c]) || !isfinite(v))
            v = NAN;
        out32[c] = (float)v;
        out64[c] = (double)out32[c];
    }
    return sweeps;
}

/*
 * coverage.fill_ground: up to `cells` times, every NaN cell of h (rows, cols float32, in place)
 * whose 3 x 3 neighbourhood holds a known height takes the least of them (all cells from the
 * previous round's heights). work: rows * cols floats of scratch. Returns the rounds done.
 */
int64_t scaf_cov_fill(float *h, int64_t rows, int64_t cols, int64_t cells, float *work)
{
    int64_t round = 0;
    for (; round < cells; round++) {
        int64_t holes = 0, filled = 0;
        for (int64_t c = 0; c < rows * cols; c++)
            holes += h[c] != h[c];
        if (!holes)
            break;
        for (int64_t c = 0; c < rows * cols; c++)
            work[c] = h[c];
        for (int64_t j = 0; j < rows; j++)
            for (int64_t i = 0; i < cols; i++) {
                if (work[j * cols + i] == work[j * cols + i])
                    continue;
                float m = INFINITY;
                for (int64_t b = j > 0 ? j - 1 : 0; b <= j + 1 && b < rows; b++)
                    for (int64_t a = i > 0 ? i - 1 : 0; a <= i + 1 && a < cols; a++) {
                        float v = work[b * cols + a];
                        if (v < m)           /* NaN: never less */
                            m = v;
                    }
                if (isfinite(m)) {
                    h[j * cols + i] = m;
                    filled++;
                }
            }
        (void)filled;
    }
    return round;
}

/*
 * The LiDAR-frame map's free cells (map_raster.lidar_frame_grid): out (rows, cols) int8 is
 * free_value where the odom cell nearest to the LiDAR-frame cell centre (x_min + (i + 0.5) *
 * res, likewise y; moved by T, rows 0-1 of T_odom_lidar: 8 values) lies in the odom grid (gx0,
 * gy0, gres, grows, gcols) and holds free_value there, else unknown_value. Returns the number
 * of free cells.
 */
int64_t scaf_cov_resample(const int8_t *odom, int64_t grows, int64_t gcols, double gx0,
                          double gy0, double gres, const double *T, double x_min, double y_min,
                          double res, int64_t rows, int64_t cols, int64_t free_value,
                          int64_t unknown_value, int8_t *out)
{
    int64_t n_free = 0;
    for (int64_t j = 0; j < rows; j++) {
        double y = y_min + ((double)j + 0.5) * res;
        double ay = T[1] * y, by = T[5] * y;
        for (int64_t i = 0; i < cols; i++) {
            double x = x_min + ((double)i + 0.5) * res;
            double fi = floor(((T[0] * x + ay) + T[3] - gx0) / gres);
            double fj = floor(((T[4] * x + by) + T[7] - gy0) / gres);
            int8_t v = (int8_t)unknown_value;
            if (fi >= 0.0 && fi < (double)gcols && fj >= 0.0 && fj < (double)grows &&
                odom[(int64_t)fj * gcols + (int64_t)fi] == free_value) {
                v = (int8_t)free_value;
                n_free++;
            }
            out[j * cols + i] = v;
        }
    }
    return n_free;
}
