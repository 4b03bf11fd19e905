/*
 * Section-aware Coordinate Attention at inference in two passes over the fused BEV
 * (scafusion_core/models/attention.py is the specification and the fallback).
 *
 * scaf_sca_pool reads x (B, C, X, Y) once and gives every statistic both branches pool:
 * the mean along Y (B, C, X), the mean along X (B, C, Y), and the channel mean and channel
 * max (B, X, Y). The small gate networks run in torch on those. scaf_sca_apply then writes
 * y = ((x * a_x) * a_y) * a_s in one pass, the products in the order the torch path takes
 * them (so y is bit-identical given the same gates). The torch path reads x seven times and
 * writes three full-size buffers.
 *
 * Sums run in a different order than torch's reductions (equal to float rounding). Compiled
 * into the library of sparse_conv.c (see sparse_native.py); threaded on the OpenMP pool.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifdef _OPENMP
#include <omp.h>
#endif

/* Sum of n floats in LANES independent partial sums (vectorisable without reassociating
 * a single accumulator), added pairwise at the end. */
#define LANES 16
static float row_sum(const float *r, int64_t n) {
    float lane[LANES] = {0.f};
    int64_t j = 0;
    for (; j + LANES <= n; j += LANES)
        for (int l = 0; l < LANES; l++) lane[l] += r[j + l];
    for (; j < n; j++) lane[j % LANES] += r[j];
    for (int w = LANES / 2; w > 0; w /= 2)
        for (int l = 0; l < w; l++) lane[l] += lane[l + w];
    return lane[0];
}

/* x (B, C, X, Y) float32 contiguous. Outputs: px (B, C, X), py (B, C, Y), smean (B, X, Y),
 * smax (B, X, Y) float32. The rows of each sample are split into `nchunks` blocks; a block
 * keeps its own partial column sums (C, Y), added in block order afterwards, so the result
 * does not depend on the thread count. Returns 0, or -1 when out of memory. */
int scaf_sca_pool(const float *x, int64_t b, int64_t c, int64_t nx, int64_t ny, int threads,
                  float *px, float *py, float *smean, float *smax) {
    int nchunks = (int)(nx < 16 ? nx : 16);
    if (nchunks < 1) return 0;
    float *part = (float *)malloc(sizeof(float) * (size_t)nchunks * c * ny);
    if (!part) return -1;
    if (threads < 1) threads = 1;
    for (int64_t s = 0; s < b; s++) {
        const float *xs = x + s * c * nx * ny;
        float *sm = smean + s * nx * ny;
        float *sx = smax + s * nx * ny;
#ifdef _OPENMP
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
#endif
        for (int k = 0; k < nchunks; k++) {
            const int64_t i0 = nx * k / nchunks, i1 = nx * (k + 1) / nchunks;
            float *col = part + (int64_t)k * c * ny;
            memset(col, 0, sizeof(float) * c * ny);
            for (int64_t i = i0; i < i1; i++)
                for (int64_t j = 0; j < ny; j++) {
                    sm[i * ny + j] = 0.f;
                    sx[i * ny + j] = -INFINITY;
                }
            for (int64_t ch = 0; ch < c; ch++) {
                float *colc = col + ch * ny;
                for (int64_t i = i0; i < i1; i++) {
                    const float *row = xs + (ch * nx + i) * ny;
                    float *smr = sm + i * ny, *sxr = sx + i * ny;
                    for (int64_t j = 0; j < ny; j++) {
                        const float v = row[j];
                        colc[j] += v;
                        smr[j] += v;
                        sxr[j] = v > sxr[j] ? v : sxr[j];   /* NaN: fixed below */
                    }
                    px[(s * c + ch) * nx + i] = row_sum(row, ny) / (float)ny;
                }
            }
            /* A NaN in x makes its column's sum NaN; the max then is NaN too, as torch.amax
             * gives (an inf - inf sum without NaN also lands here: its mean is NaN either
             * way, and so is the gate computed from the pair). */
            for (int64_t i = i0; i < i1; i++)
                for (int64_t j = 0; j < ny; j++) {
                    const float m = sm[i * ny + j];
                    sm[i * ny + j] = m / (float)c;
                    if (m != m) sx[i * ny + j] = m;
                }
        }
        for (int64_t ch = 0; ch < c; ch++) {
            float *out = py + (s * c + ch) * ny;
            for (int64_t j = 0; j < ny; j++) {
                float acc = 0.f;
                for (int k = 0; k < nchunks; k++) acc += part[((int64_t)k * c + ch) * ny + j];
                out[j] = acc / (float)nx;
            }
        }
    }
    free(part);
    return 0;
}

/* out (B, C, X, Y) = ((x * ax[b, c, i]) * ay[b, c, j]) * as[b, i, j]; ax (B, C, X),
 * ay (B, C, Y), as (B, X, Y). out may be x. */
int scaf_sca_apply(const float *x, const float *ax, const float *ay, const float *as,
                   int64_t b, int64_t c, int64_t nx, int64_t ny, int threads, float *out) {
    if (threads < 1) threads = 1;
    const int64_t planes = b * c;
#ifdef _OPENMP
#pragma omp parallel for schedule(static) num_threads(threads)
#endif
    for (int64_t p = 0; p < planes; p++) {
        const int64_t s = p / c;
        const float *xp = x + p * nx * ny;
        float *op = out + p * nx * ny;
        const float *ayp = ay + p * ny;
        const float *asp = as + s * nx * ny;
        for (int64_t i = 0; i < nx; i++) {
            const float a = ax[p * nx + i];
            const float *xr = xp + i * ny, *asr = asp + i * ny;
            float *orow = op + i * ny;
            for (int64_t j = 0; j < ny; j++) orow[j] = ((xr[j] * a) * ayp[j]) * asr[j];
        }
    }
    return 0;
}
