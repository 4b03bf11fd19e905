/*
 * CPU kernels of the SparseEncoder's sparse 3-D convolutions: rulebook construction with a
 * hash table, and convolution over real (input, output) pairs only.
 *
 * Plain C with pthreads (no torch headers, no OpenMP runtime beside torch's), compiled at first
 * use by scafusion_core/models/sparse_native.py and called through ctypes on contiguous
 * tensors' data pointers. Every function is deterministic for a given thread count; the
 * forward, the input gradient and the weight gradient give the same bits for any thread count
 * (each output row is summed by one thread, offsets in a fixed order; the weight gradient is
 * summed in fixed chunks added in order).
 *
 * Layouts (row-major):
 *   coords (N, 4) int32 (b, d0, d1, d2);   table (M, K) int64, input row or N for "none";
 *   compacted table: row_ptr (M + 1) int64 and pairs (P, 2) int32 (offset k, input row j),
 *   the real pairs of each output row in offset order;
 *   x (N, Ci) float32;  w (K, Ci, Co) float32 (offset k slowest);  out (M, Co) float32.
 */
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* ------------------------------------------------------------------ threads */
/* fn(ctx, lo, hi, chunk): rows [lo, hi) of chunk number `chunk`. */
typedef void (*range_fn)(void *ctx, int64_t lo, int64_t hi, int chunk);

typedef struct {
    range_fn fn;
    void *ctx;
    int64_t n;
    int nchunks;
    volatile int next;      /* next chunk to take (atomic) */
} chunk_pool;

static void *run_chunks(void *p) {
    chunk_pool *pool = (chunk_pool *)p;
    while (1) {
        int c = __sync_fetch_and_add(&pool->next, 1);
        if (c >= pool->nchunks) break;
        pool->fn(pool->ctx, pool->n * c / pool->nchunks, pool->n * (c + 1) / pool->nchunks, c);
    }
    return NULL;
}

/* Split [0, n) into `nchunks` contiguous chunks taken dynamically by `threads` threads (the
 * calling thread included): a thread slowed by a busy neighbour process takes fewer chunks
 * instead of holding up the others. Which thread runs a chunk never changes its result. */
static void parallel_chunks(int threads, int64_t n, int nchunks, range_fn fn, void *ctx) {
    if (nchunks < 1) nchunks = 1;
    if (threads > nchunks) threads = nchunks;
    if (threads > 64) threads = 64;
    chunk_pool pool = {fn, ctx, n, nchunks, 0};
    if (threads <= 1) {
        run_chunks(&pool);
        return;
    }
    pthread_t th[64];
    int started[64];
    for (int t = 1; t < threads; t++)
        started[t] = pthread_create(&th[t], NULL, run_chunks, &pool) == 0;
    run_chunks(&pool);
    for (int t = 1; t < threads; t++)
        if (started[t]) pthread_join(th[t], NULL);
}

/* Rows in chunks of at least min_chunk, about 8 chunks per thread. */
static void parallel_for(int threads, int64_t n, int64_t min_chunk, range_fn fn, void *ctx) {
    if (threads < 1) threads = 1;
    if (min_chunk < 1) min_chunk = 1;
    int64_t nchunks = n / min_chunk;
    if (nchunks > 8 * (int64_t)threads) nchunks = 8 * (int64_t)threads;
    if (nchunks < 1) nchunks = 1;
    parallel_chunks(threads, n, (int)nchunks, fn, ctx);
}

/* --------------------------------------------------------------- hash table */
/* Open addressing, linear probing; key and value side by side. A key is a linear site index
 * col * zdim + z; a column's sites start probing at neighbouring slots (hash of the column plus
 * z), so the three z-neighbours of a lookup usually share a cache line. */
typedef struct {
    int64_t key;     /* -1 = empty */
    int64_t val;
} slot_t;

typedef struct {
    slot_t *slots;
    uint64_t mask;
    int64_t zdim;
} hash_t;

static inline uint64_t mix(uint64_t k) {
    k ^= k >> 33;
    k *= 0xff51afd7ed558ccdULL;
    k ^= k >> 33;
    return k;
}

static int hash_init(hash_t *h, int64_t n, int64_t zdim) {
    uint64_t cap = 16;
    while (cap < (uint64_t)(2 * n + 1)) cap <<= 1;
    h->slots = (slot_t *)malloc(cap * sizeof(slot_t));
    if (!h->slots) return -1;
    memset(h->slots, 0xff, cap * sizeof(slot_t));
    h->mask = cap - 1;
    h->zdim = zdim > 0 ? zdim : 1;
    return 0;
}

static void hash_free(hash_t *h) { free(h->slots); }

static inline uint64_t hash_start(const hash_t *h, int64_t col, int64_t z) {
    return (mix((uint64_t)col) + (uint64_t)z) & h->mask;
}

/* Insert key = col * zdim + z -> val unless present; returns 1 when inserted. */
static inline int hash_put(hash_t *h, int64_t col, int64_t z, int64_t val) {
    const int64_t key = col * h->zdim + z;
    uint64_t s = hash_start(h, col, z);
    while (h->slots[s].key != -1) {
        if (h->slots[s].key == key) return 0;
        s = (s + 1) & h->mask;
    }
    h->slots[s].key = key;
    h->slots[s].val = val;
    return 1;
}

static inline int64_t hash_get(const hash_t *h, int64_t col, int64_t z, int64_t missing) {
    const int64_t key = col * h->zdim + z;
    uint64_t s = hash_start(h, col, z);
    while (1) {
        int64_t k = h->slots[s].key;
        if (k == key) return h->slots[s].val;
        if (k == -1) return missing;
        s = (s + 1) & h->mask;
    }
}

static inline int64_t col_key(int64_t b, int64_t x, int64_t y, const int64_t *shape) {
    return (b * shape[0] + x) * shape[1] + y;
}

/* Kernel offsets in spconv's weight order (k0 slowest): off[3 * k + a]. */
static void kernel_offsets(const int64_t *ks, int64_t *off) {
    int64_t k = 0;
    for (int64_t a = 0; a < ks[0]; a++)
        for (int64_t b = 0; b < ks[1]; b++)
            for (int64_t d = 0; d < ks[2]; d++, k++) {
                off[3 * k] = a;
                off[3 * k + 1] = b;
                off[3 * k + 2] = d;
            }
}

/* ------------------------------------------------------------------ rulebook */
typedef struct {
    const int32_t *out_coords;
    const hash_t *h;
    const int64_t *in_shape, *off, *stride, *pad;
    int64_t n_in, K;
    int64_t *table;
} table_ctx;

static void table_rows(void *p, int64_t lo, int64_t hi, int tid) {
    (void)tid;
    const table_ctx *c = (const table_ctx *)p;
    const int64_t s0 = c->in_shape[0], s1 = c->in_shape[1], s2 = c->in_shape[2];
    for (int64_t i = lo; i < hi; i++) {
        const int32_t *oc = c->out_coords + 4 * i;
        int64_t *row = c->table + i * c->K;
        const int64_t a0 = oc[1] * c->stride[0] - c->pad[0];
        const int64_t b0 = oc[2] * c->stride[1] - c->pad[1];
        const int64_t d0 = oc[3] * c->stride[2] - c->pad[2];
        for (int64_t k = 0; k < c->K; k++) {
            const int64_t a = a0 + c->off[3 * k], b = b0 + c->off[3 * k + 1];
            const int64_t d = d0 + c->off[3 * k + 2];
            if (a < 0 || b < 0 || d < 0 || a >= s0 || b >= s1 || d >= s2) {
                row[k] = c->n_in;
                continue;
            }
            row[k] = hash_get(c->h, col_key(oc[0], a, b, c->in_shape), d, c->n_in);
        }
    }
}

/* Hash every input site (key -> row) and list the kernel offsets; the caller frees both.
 * Returns 0, or -1 when out of memory (nothing left allocated). */
static int index_sites(const int32_t *coords, int64_t n, const int64_t *shape,
                       const int64_t *ks, hash_t *h, int64_t **off) {
    *off = (int64_t *)malloc(sizeof(int64_t) * 3 * ks[0] * ks[1] * ks[2]);
    if (!*off) return -1;
    if (hash_init(h, n, shape[2])) {
        free(*off);
        return -1;
    }
    kernel_offsets(ks, *off);
    for (int64_t i = 0; i < n; i++) {
        const int32_t *c = coords + 4 * i;
        hash_put(h, col_key(c[0], c[1], c[2], shape), c[3], i);
    }
    return 0;
}

/* Neighbour table by lookup: table[i, k] = row of the input site read by output i at offset
 * k, or n_in. Offsets in spconv's weight order (k0 slowest). Used for submanifold
 * convolutions (outputs = inputs). Returns 0, or -1 when out of memory. */
int scaf_build_table(const int32_t *in_coords, int64_t n_in, const int64_t *in_shape,
                     const int32_t *out_coords, int64_t n_out, const int64_t *ks,
                     const int64_t *stride, const int64_t *pad, int64_t *table, int threads) {
    const int64_t K = ks[0] * ks[1] * ks[2];
    hash_t h;
    int64_t *off;
    if (index_sites(in_coords, n_in, in_shape, ks, &h, &off)) return -1;
    table_ctx ctx = {out_coords, &h, in_shape, off, stride, pad, n_in, K, table};
    parallel_for(threads, n_out, 2048, table_rows, &ctx);
    hash_free(&h);
    free(off);
    return 0;
}

/* Submanifold table with the kernel's point symmetry: offset k of site i reads j exactly
 * when offset K-1-k of site j reads i, so only the offsets before the centre are looked up and
 * each hit fills both entries (half the hash probes). Needs odd kernel sizes, stride 1 and
 * centred padding (a SubM convolution). */
typedef struct {
    const int32_t *coords;
    const hash_t *h;
    const int64_t *shape, *off, *pad;
    int64_t n, K;
    int64_t *table;
} subm_ctx;

static void subm_init_rows(void *p, int64_t lo, int64_t hi, int tid) {
    (void)tid;
    const subm_ctx *c = (const subm_ctx *)p;
    const int64_t centre = c->K / 2;
    for (int64_t i = lo; i < hi; i++) {
        int64_t *row = c->table + i * c->K;
        for (int64_t k = centre + 1; k < c->K; k++) row[k] = c->n;
        row[centre] = i;
    }
}

static void subm_lookup_rows(void *p, int64_t lo, int64_t hi, int tid) {
    (void)tid;
    const subm_ctx *c = (const subm_ctx *)p;
    const int64_t centre = c->K / 2;
    const int64_t s0 = c->shape[0], s1 = c->shape[1], s2 = c->shape[2];
    for (int64_t i = lo; i < hi; i++) {
        const int32_t *ic = c->coords + 4 * i;
        int64_t *row = c->table + i * c->K;
        for (int64_t k = 0; k < centre; k++) {
            const int64_t a = ic[1] - c->pad[0] + c->off[3 * k];
            const int64_t b = ic[2] - c->pad[1] + c->off[3 * k + 1];
            const int64_t d = ic[3] - c->pad[2] + c->off[3 * k + 2];
            int64_t j = c->n;
            if (a >= 0 && b >= 0 && d >= 0 && a < s0 && b < s1 && d < s2)
                j = hash_get(c->h, col_key(ic[0], a, b, c->shape), d, c->n);
            row[k] = j;
            if (j < c->n) c->table[j * c->K + (c->K - 1 - k)] = i;
        }
    }
}

int scaf_build_table_subm(const int32_t *coords, int64_t n, const int64_t *shape,
                          const int64_t *ks, int64_t *table, int threads) {
    const int64_t K = ks[0] * ks[1] * ks[2];
    const int64_t pad[3] = {ks[0] / 2, ks[1] / 2, ks[2] / 2};
    if (!(ks[0] & 1) || !(ks[1] & 1) || !(ks[2] & 1)) return -2;
    hash_t h;
    int64_t *off;
    if (index_sites(coords, n, shape, ks, &h, &off)) return -1;
    subm_ctx ctx = {coords, &h, shape, off, pad, n, K, table};
    parallel_for(threads, n, 2048, subm_init_rows, &ctx);   /* all rows before any mirror write */
    parallel_for(threads, n, 2048, subm_lookup_rows, &ctx);
    hash_free(&h);
    free(off);
    return 0;
}

/* Regular (strided) convolution, step 1: for every input and offset with in + pad - off
 * divisible by the stride and inside the output grid, the output site's first-seen id
 * (cand, (N, K) int64, -1 where none); the distinct output keys (linear index in out_shape)
 * in first-seen order into uniq (room for N * K). Returns their number M, or -1 when out of
 * memory. */
int64_t scaf_strided_outputs(const int32_t *in_coords, int64_t n_in, const int64_t *out_shape,
                             const int64_t *ks, const int64_t *stride, const int64_t *pad,
                             int64_t *cand, int64_t *uniq) {
    const int64_t K = ks[0] * ks[1] * ks[2];
    const int64_t zdim = out_shape[2];
    int64_t *off = (int64_t *)malloc(sizeof(int64_t) * 3 * K);
    if (!off) return -1;
    kernel_offsets(ks, off);
    hash_t h;
    if (hash_init(&h, n_in * 4 + 16, zdim)) {
        free(off);
        return -1;
    }
    int64_t m = 0;
    for (int64_t i = 0; i < n_in; i++) {
        const int32_t *c = in_coords + 4 * i;
        for (int64_t k = 0; k < K; k++) {
            int64_t o[3];
            int ok = 1;
            for (int a = 0; a < 3 && ok; a++) {
                const int64_t num = c[a + 1] + pad[a] - off[3 * k + a];
                if (num < 0) ok = 0;
                else if (stride[a] == 1) o[a] = num;
                else if (stride[a] == 2) {
                    if (num & 1) ok = 0;
                    o[a] = num >> 1;
                } else {
                    if (num % stride[a]) ok = 0;
                    o[a] = num / stride[a];
                }
                if (ok && o[a] >= out_shape[a]) ok = 0;
            }
            if (!ok) {
                cand[i * K + k] = -1;
                continue;
            }
            const int64_t col = col_key(c[0], o[0], o[1], out_shape);
            if (hash_put(&h, col, o[2], m)) {
                cand[i * K + k] = m;
                uniq[m++] = col * zdim + o[2];
                if ((uint64_t)(2 * m + 1) > h.mask) {   /* grow: keep the load <= 1/2 */
                    hash_t g;
                    if (hash_init(&g, 2 * m, zdim)) {
                        hash_free(&h);
                        free(off);
                        return -1;
                    }
                    for (uint64_t t = 0; t <= h.mask; t++)
                        if (h.slots[t].key != -1)
                            hash_put(&g, h.slots[t].key / zdim, h.slots[t].key % zdim,
                                     h.slots[t].val);
                    hash_free(&h);
                    h = g;
                }
            } else {
                cand[i * K + k] = hash_get(&h, col, o[2], -1);
            }
        }
    }
    hash_free(&h);
    free(off);
    return m;
}

/* Step 2: with rank[id] the sorted position of output id (from sorting uniq[:M]),
 * table[rank[cand[i, k]], k] = i, n_in elsewhere. Each (output, offset) is hit by at most one
 * input. */
int scaf_strided_table(const int64_t *cand, int64_t n_in, int64_t K, const int64_t *rank,
                       int64_t m, int64_t *table) {
    for (int64_t t = 0; t < m * K; t++) table[t] = n_in;
    for (int64_t i = 0; i < n_in; i++)
        for (int64_t k = 0; k < K; k++) {
            const int64_t id = cand[i * K + k];
            if (id >= 0) table[rank[id] * K + k] = i;
        }
    return 0;
}

/* Inverse table: inv[j, k] = the output row i with table[i, k] = j, or n_out. (M, K) -> (N, K). */
int scaf_invert_table(const int64_t *table, int64_t n_out, int64_t K, int64_t n_in,
                      int64_t *inv) {
    for (int64_t t = 0; t < n_in * K; t++) inv[t] = n_out;
    for (int64_t i = 0; i < n_out; i++)
        for (int64_t k = 0; k < K; k++) {
            int64_t j = table[i * K + k];
            if (j < n_in) inv[j * K + k] = i;
        }
    return 0;
}

/* Compact a table to its real pairs, row by row: row_ptr (M + 1) and pairs (P, 2) int32
 * (offset k, input row j). Call with pairs NULL to get row_ptr only (P = row_ptr[M]); then
 * again with pairs (room for P) to fill them. Counting and filling are split over threads. */
typedef struct {
    const int64_t *table;
    int64_t K, n_in;
    int64_t *row_ptr;
    int32_t *pairs;
} compact_ctx;

static void compact_count(void *p, int64_t lo, int64_t hi, int tid) {
    (void)tid;
    const compact_ctx *c = (const compact_ctx *)p;
    for (int64_t i = lo; i < hi; i++) {
        const int64_t *row = c->table + i * c->K;
        int64_t cnt = 0;
        for (int64_t k = 0; k < c->K; k++) cnt += row[k] < c->n_in;
        c->row_ptr[i + 1] = cnt;
    }
}

static void compact_fill(void *p, int64_t lo, int64_t hi, int tid) {
    (void)tid;
    const compact_ctx *c = (const compact_ctx *)p;
    for (int64_t i = lo; i < hi; i++) {
        const int64_t *row = c->table + i * c->K;
        int64_t e = c->row_ptr[i];
        for (int64_t k = 0; k < c->K; k++)
            if (row[k] < c->n_in) {
                c->pairs[2 * e] = (int32_t)k;
                c->pairs[2 * e + 1] = (int32_t)row[k];
                e++;
            }
    }
}

int scaf_compact(const int64_t *table, int64_t n_out, int64_t K, int64_t n_in,
                 int64_t *row_ptr, int32_t *pairs, int threads) {
    compact_ctx ctx = {table, K, n_in, row_ptr, pairs};
    if (!pairs) {
        row_ptr[0] = 0;
        parallel_for(threads, n_out, 4096, compact_count, &ctx);
        for (int64_t i = 0; i < n_out; i++) row_ptr[i + 1] += row_ptr[i];
    } else {
        parallel_for(threads, n_out, 4096, compact_fill, &ctx);
    }
    return 0;
}

/* --------------------------------------------------------------- convolution */
typedef struct {
    const float *x;
    const float *w;
    const int64_t *row_ptr;
    const int32_t *pairs;
    float *out;
    int64_t ci, co;
    const float *bias;       /* (Co) or NULL */
    const float *residual;   /* (M, Co) or NULL */
    int relu;
} conv_ctx;

/* out = relu?(acc + bias + residual[i]) for one output row (the fused inference epilogue). */
static inline void epilogue(const conv_ctx *c, int64_t i, float *row) {
    const int64_t co = c->co;
    if (c->bias)
        for (int64_t o = 0; o < co; o++) row[o] += c->bias[o];
    if (c->residual) {
        const float *r = c->residual + i * co;
        for (int64_t o = 0; o < co; o++) row[o] += r[o];
    }
    if (c->relu)
        for (int64_t o = 0; o < co; o++) row[o] = row[o] > 0.f ? row[o] : 0.f;
}

/* VW floats, unaligned loads allowed: GCC / Clang vector extension (AVX-512, AVX, NEON, or
 * scalar code where the target has no such registers). */
typedef float v8f __attribute__((vector_size(32), aligned(4)));
typedef float v16f __attribute__((vector_size(64), aligned(4)));

/* out[i, :] = sum over row i's pairs (k, j) of x[j, :] @ w[k] for a compile-time width CO
 * (a multiple of the vector width VW): NS pairs at a time, each into its own accumulator set,
 * so that NS * CO/VW independent FMA chains hide the FMA latency at small widths whatever
 * C_in is. Only real pairs are visited. */
#define DEFINE_CONV_VEC(CO, VT, VW, NS)                                                     \
    static void conv_rows_##CO(void *p, int64_t lo, int64_t hi, int tid) {                  \
        (void)tid;                                                                          \
        enum { NV = (CO) / (VW) };                                                          \
        const conv_ctx *c = (const conv_ctx *)p;                                            \
        const int64_t ci = c->ci;                                                           \
        for (int64_t i = lo; i < hi; i++) {                                                 \
            VT acc[NS][NV];                                                                 \
            for (int s = 0; s < NS; s++)                                                    \
                for (int n = 0; n < NV; n++) acc[s][n] = (VT){0};                           \
            int64_t e = c->row_ptr[i];                                                      \
            const int64_t end = c->row_ptr[i + 1];                                          \
            for (; e + NS <= end; e += NS) {                                                \
                const float *xr[NS];                                                        \
                const float *wk[NS];                                                        \
                for (int s = 0; s < NS; s++) {                                              \
                    xr[s] = c->x + (int64_t)c->pairs[2 * (e + s) + 1] * ci;                 \
                    wk[s] = c->w + (int64_t)c->pairs[2 * (e + s)] * ci * (CO);              \
                }                                                                           \
                for (int64_t q = 0; q < ci; q++)                                            \
                    for (int s = 0; s < NS; s++) {                                          \
                        const float v = xr[s][q];                                           \
                        const VT *wr = (const VT *)(wk[s] + q * (CO));                      \
                        for (int n = 0; n < NV; n++) acc[s][n] += v * wr[n];                \
                    }                                                                       \
            }                                                                               \
            for (int s = 0; e < end; e++, s++) {                                            \
                const float *xr = c->x + (int64_t)c->pairs[2 * e + 1] * ci;                 \
                const float *wk = c->w + (int64_t)c->pairs[2 * e] * ci * (CO);              \
                for (int64_t q = 0; q < ci; q++) {                                          \
                    const float v = xr[q];                                                  \
                    const VT *wr = (const VT *)(wk + q * (CO));                             \
                    for (int n = 0; n < NV; n++) acc[s][n] += v * wr[n];                    \
                }                                                                           \
            }                                                                               \
            for (int s = 1; s < NS; s++)                                                    \
                for (int n = 0; n < NV; n++) acc[0][n] += acc[s][n];                        \
            memcpy(c->out + i * (CO), acc[0], sizeof(acc[0]));                              \
            epilogue(c, i, c->out + i * (CO));                                              \
        }                                                                                   \
    }

/* 16-wide where AVX-512 has the registers, 8-wide otherwise; 8 or more chains at each width. */
DEFINE_CONV_VEC(8, v8f, 8, 4)
#if defined(__AVX512F__)
DEFINE_CONV_VEC(16, v16f, 16, 4)
DEFINE_CONV_VEC(32, v16f, 16, 4)
DEFINE_CONV_VEC(64, v16f, 16, 2)
DEFINE_CONV_VEC(128, v16f, 16, 1)
#else
DEFINE_CONV_VEC(16, v8f, 8, 4)
DEFINE_CONV_VEC(32, v8f, 8, 2)
DEFINE_CONV_VEC(64, v8f, 8, 2)
DEFINE_CONV_VEC(128, v8f, 8, 1)
#endif

/* Any width: accumulate straight into the output row. */
static void conv_rows_any(void *p, int64_t lo, int64_t hi, int tid) {
    (void)tid;
    const conv_ctx *c = (const conv_ctx *)p;
    const int64_t ci = c->ci, co = c->co;
    for (int64_t i = lo; i < hi; i++) {
        float *acc = c->out + i * co;
        for (int64_t o = 0; o < co; o++) acc[o] = 0.f;
        for (int64_t e = c->row_ptr[i]; e < c->row_ptr[i + 1]; e++) {
            const float *xr = c->x + (int64_t)c->pairs[2 * e + 1] * ci;
            const float *wk = c->w + (int64_t)c->pairs[2 * e] * ci * co;
            for (int64_t q = 0; q < ci; q++) {
                const float v = xr[q];
                const float *wr = wk + q * co;
                for (int64_t o = 0; o < co; o++) acc[o] += v * wr[o];
            }
        }
        epilogue(c, i, acc);
    }
}

/* out (M, Co) = gather-GEMM over the real pairs (row_ptr, pairs) of a compacted table, then
 * optionally + bias (Co), + residual (M, Co) and ReLU (inference epilogue; NULL / 0 = none).
 * Also the input gradient, called with the compacted inverse table, the output gradient as x
 * and w transposed to (K, Co, Ci). */
int scaf_conv_forward(const float *x, int64_t ci, const float *w, int64_t co,
                      const int64_t *row_ptr, const int32_t *pairs, int64_t n_out, float *out,
                      const float *bias, const float *residual, int relu, int threads) {
    conv_ctx ctx = {x, w, row_ptr, pairs, out, ci, co, bias, residual, relu};
    range_fn fn;
    switch (co) {
        case 8: fn = conv_rows_8; break;
        case 16: fn = conv_rows_16; break;
        case 32: fn = conv_rows_32; break;
        case 64: fn = conv_rows_64; break;
        case 128: fn = conv_rows_128; break;
        default: fn = conv_rows_any; break;
    }
    parallel_for(threads, n_out, 512, fn, &ctx);
    return 0;
}

/* Weight gradient gw (K, Ci, Co) = sum over pairs (i; k, j) of x[j]^T grad_out[i]. */
typedef struct {
    const float *x, *go;
    const int64_t *row_ptr;
    const int32_t *pairs;
    float *bufs;          /* threads x (K * Ci * Co) */
    int64_t ci, co, K;
} wgrad_ctx;

static void wgrad_rows(void *p, int64_t lo, int64_t hi, int chunk) {
    const wgrad_ctx *c = (const wgrad_ctx *)p;
    const int64_t ci = c->ci, co = c->co, K = c->K;
    float *g = c->bufs + (int64_t)chunk * K * ci * co;
    memset(g, 0, sizeof(float) * K * ci * co);
    for (int64_t i = lo; i < hi; i++) {
        const float *gr = c->go + i * co;
        for (int64_t e = c->row_ptr[i]; e < c->row_ptr[i + 1]; e++) {
            const float *xr = c->x + (int64_t)c->pairs[2 * e + 1] * ci;
            float *gk = g + (int64_t)c->pairs[2 * e] * ci * co;
            for (int64_t q = 0; q < ci; q++) {
                const float v = xr[q];
                float *gq = gk + q * co;
                for (int64_t o = 0; o < co; o++) gq[o] += v * gr[o];
            }
        }
    }
}

int scaf_conv_weight_grad(const float *x, int64_t ci, const float *go, int64_t co, int64_t K,
                          const int64_t *row_ptr, const int32_t *pairs, int64_t n_out,
                          float *gw, int threads) {
    /* a fixed number of chunks (not threads), each summed into its own buffer and the buffers
     * added in chunk order: the result does not depend on the thread count */
    int64_t nchunks = n_out / 1024;
    if (nchunks > 16) nchunks = 16;
    if (nchunks < 1) nchunks = 1;
    const int64_t sz = K * ci * co;
    float *bufs = (float *)malloc(sizeof(float) * sz * nchunks);
    if (!bufs) return -1;
    wgrad_ctx ctx = {x, go, row_ptr, pairs, bufs, ci, co, K};
    parallel_chunks(threads, n_out, (int)nchunks, wgrad_rows, &ctx);
    memcpy(gw, bufs, sizeof(float) * sz);
    for (int64_t t = 1; t < nchunks; t++)
        for (int64_t e = 0; e < sz; e++) gw[e] += bufs[t * sz + e];
    free(bufs);
    return 0;
}
