/*
 * CPU hard voxelization with BEVFusion's first-come rules (scafusion_core/models/voxelize.py
 * is the specification and the fallback): the points are walked in order, a point goes to
 * voxel floor((p - range_min) / voxel_size) (float32, the same formula as the torch path), a
 * voxel is created at its first point while fewer than max_voxels exist, and keeps at most
 * max_points points. Two passes: scaf_voxel_assign (sequential, a hash table of the created
 * voxels) gives every point its voxel and slot; scaf_voxel_scatter copies the points into the
 * zeroed (M, T, C) array the caller allocated for the M voxels, in parallel.
 *
 * Compiled into the same library as sparse_conv.c (see sparse_native.py).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    int64_t key;     /* -1 = empty */
    int32_t val;
} vslot_t;

static inline uint64_t vmix(uint64_t k) {
    k ^= k >> 33;
    k *= 0xff51afd7ed558ccdULL;
    k ^= k >> 33;
    return k;
}

/* pts (N, C) float32 row-major (C >= 3). vmin / vsz (3) float32, grid (3) int64.
 * Outputs: vid (N) int32 (voxel of the point, -1 = dropped), slot (N) int32 (its place in the
 * voxel, -1 = dropped), coords (room for min(N, max_voxels), 3) int32 (x, y, z) of each voxel,
 * num (same room) int32 points per voxel (capped). Returns M, the number of voxels, or -1
 * when out of memory. */
int64_t scaf_voxel_assign(const float *pts, int64_t n, int64_t c, const float *vmin,
                          const float *vsz, const int64_t *grid, int64_t max_points,
                          int64_t max_voxels, int32_t *vid, int32_t *slot, int32_t *coords,
                          int32_t *num) {
    int64_t room = n < max_voxels ? n : max_voxels;
    uint64_t cap = 16;
    while (cap < (uint64_t)(2 * room + 1)) cap <<= 1;
    vslot_t *h = (vslot_t *)malloc(cap * sizeof(vslot_t));
    if (!h) return -1;
    for (uint64_t t = 0; t < cap; t++) h[t].key = -1;
    const uint64_t mask = cap - 1;
    int64_t m = 0;
    for (int64_t i = 0; i < n; i++) {
        const float *p = pts + i * c;
        int64_t ix[3];
        int ok = 1;
        for (int a = 0; a < 3; a++) {
            const float f = floorf((p[a] - vmin[a]) / vsz[a]);
            if (!(f >= 0.f && f < (float)grid[a])) {      /* NaN and inf fail too */
                ok = 0;
                break;
            }
            ix[a] = (int64_t)f;
        }
        vid[i] = -1;
        slot[i] = -1;
        if (!ok) continue;
        const int64_t key = (ix[0] * grid[1] + ix[1]) * grid[2] + ix[2];
        uint64_t s = vmix((uint64_t)key) & mask;
        while (h[s].key != -1 && h[s].key != key) s = (s + 1) & mask;
        int32_t v;
        if (h[s].key == key) {
            v = h[s].val;
        } else {
            if (m >= max_voxels) continue;                /* no room: the point is dropped */
            v = (int32_t)m++;
            h[s].key = key;
            h[s].val = v;
            coords[3 * v] = (int32_t)ix[0];
            coords[3 * v + 1] = (int32_t)ix[1];
            coords[3 * v + 2] = (int32_t)ix[2];
            num[v] = 0;
        }
        if (num[v] < max_points) {
            vid[i] = v;
            slot[i] = num[v]++;
        }
    }
    free(h);
    return m;
}

/* voxels (M, max_points, C) float32, zeroed by the caller: voxels[vid[i], slot[i]] = pts[i]. */
int scaf_voxel_scatter(const float *pts, int64_t n, int64_t c, const int32_t *vid,
                       const int32_t *slot, int64_t max_points, float *voxels) {
    for (int64_t i = 0; i < n; i++)
        if (vid[i] >= 0)
            memcpy(voxels + ((int64_t)vid[i] * max_points + slot[i]) * c, pts + i * c,
                   sizeof(float) * c);
    return 0;
}

/* Mean of each voxel's points (BEVFusion's voxelize_reduce) without the padded array:
 * mean (M, C) float32 = (0 + p_0 + p_1 + ...) / num, the points summed in slot order. */
int scaf_voxel_mean(const float *pts, int64_t n, int64_t c, const int32_t *vid,
                    const int32_t *num, int64_t m, float *mean) {
    memset(mean, 0, sizeof(float) * m * c);
    for (int64_t i = 0; i < n; i++)
        if (vid[i] >= 0) {
            float *o = mean + (int64_t)vid[i] * c;
            const float *p = pts + i * c;
            for (int64_t a = 0; a < c; a++) o[a] += p[a];
        }
    for (int64_t v = 0; v < m; v++) {
        const float d = (float)(num[v] > 1 ? num[v] : 1);
        for (int64_t a = 0; a < c; a++) mean[v * c + a] /= d;
    }
    return 0;
}
