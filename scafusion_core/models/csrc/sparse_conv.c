/*
 * CPU kernels of the SparseEncoder's sparse 3-D convolutions: rulebook construction from a
 * column index of the sites, and convolution over real (input, output) pairs only.
 *
 * Plain C (no torch headers) on torch's OpenMP pool (or pthreads where OpenMP is missing),
 * compiled at first use by scafusion_core/models/sparse_native.py and called through ctypes on contiguous
 * tensors' data pointers. Every function is deterministic for a given thread count; the
 * forward, the input gradient and the weight gradient give the same bits for any thread count
 * (each output row is summed by one thread, offsets in a fixed order; the weight gradient is
 * summed in fixed chunks added in order).
 *
 * Layouts (row-major):
 *   coords (N, 4) int32 (b, d0, d1, d2);   table (M, K) int64, input row or N for "none";
 *   rulebook: row_ptr (M + 1) int64 and pairs (P, 2) int32 (offset k, input row j),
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

/* Split [0, n) into `nchunks` contiguous chunks taken dynamically by `threads` threads (the
 * calling thread included): a thread slowed by a busy neighbour process takes fewer chunks
 * instead of holding up the others. Which thread runs a chunk never changes its result.
 *
 * Built with -fopenmp (the default), the chunks run on the process's OpenMP pool: the loader
 * resolves libgomp.so.1 to the one torch already loaded, so the kernels and torch share one
 * set of worker threads (a second pool would compete with torch's spinning workers for the
 * same cores). Without OpenMP, pthreads started per call. */
#ifdef _OPENMP
#include <omp.h>

static void parallel_chunks(int threads, int64_t n, int nchunks, range_fn fn, void *ctx) {
    if (nchunks < 1) nchunks = 1;
    if (threads > nchunks) threads = nchunks;
    if (threads <= 1) {
        for (int c = 0; c < nchunks; c++) fn(ctx, n * c / nchunks, n * (c + 1) / nchunks, c);
        return;
    }
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
    for (int c = 0; c < nchunks; c++) fn(ctx, n * c / nchunks, n * (c + 1) / nchunks, c);
}
#else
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
#endif

/* Whether the kernels run on the OpenMP pool (1) or on their own pthreads (0). */
int scaf_uses_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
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

/* ------------------------------------------------------------ column index */
/* The sites of a sparse tensor grouped by BEV column (b, d0, d1), d2 ascending within a
 * column: the sites of column c are entries [s[c], s[c + 1]) of z / row. A neighbour lookup
 * reads one column's short, contiguous list instead of probing a hash table per offset, and
 * the columns of neighbouring sites are neighbours in memory. Built in O(N + columns). */
typedef struct {
    int32_t *s;      /* (ncol + 2) */
    int32_t *z;      /* (N) d2 of each site, in column order */
    int32_t *row;    /* (N) its row in the input */
    int64_t ncol;
} colidx_t;

static inline int64_t col_of(const int32_t *c, const int64_t *shape) {
    return ((int64_t)c[0] * shape[0] + c[1]) * shape[1] + c[2];
}

typedef struct {
    colidx_t *ci;
} sort_ctx;

static void sort_columns(void *p, int64_t lo, int64_t hi, int tid) {
    (void)tid;
    const colidx_t *ci = ((const sort_ctx *)p)->ci;
    for (int64_t c = lo; c < hi; c++) {
        const int32_t b = ci->s[c], e = ci->s[c + 1];
        for (int32_t t = b + 1; t < e; t++) {        /* insertion sort: columns are short */
            const int32_t zt = ci->z[t], rt = ci->row[t];
            int32_t u = t - 1;
            while (u >= b && ci->z[u] > zt) {
                ci->z[u + 1] = ci->z[u];
                ci->row[u + 1] = ci->row[u];
                u--;
            }
            ci->z[u + 1] = zt;
            ci->row[u + 1] = rt;
        }
    }
}

static int64_t batch_count(const int32_t *coords, int64_t n) {
    int64_t b = 0;
    for (int64_t i = 0; i < n; i++)
        if (coords[4 * i] + 1 > b) b = coords[4 * i] + 1;
    return b;
}

/* Sites sorted by (column, d2), the usual case (a strided layer's output sites are listed in
 * linear-key order): the column index is the sites in input order, so the counting sort and
 * the column sort are skipped and each chunk of sites writes its own entries and the starts
 * of the columns up to its own, in parallel. A chunk that meets a site out of order stops and
 * says so (unsorted: the serial build below redoes everything). */
typedef struct {
    colidx_t *ci;
    const int32_t *coords;
    const int64_t *shape;
    int64_t n;
    int unsorted;
} sorted_ctx;

static void colidx_sorted_rows(void *p, int64_t lo, int64_t hi, int chunk) {
    (void)chunk;
    sorted_ctx *x = (sorted_ctx *)p;
    int32_t *restrict s = x->ci->s;
    int32_t *restrict z = x->ci->z;
    int32_t *restrict row = x->ci->row;
    const int32_t *restrict coords = x->coords;
    const int64_t *shape = x->shape;
    int64_t c = 0, prev = -1;
    int32_t zprev = 0;
    if (lo) {
        prev = col_of(coords + 4 * (lo - 1), shape);
        zprev = coords[4 * (lo - 1) + 3];
        c = prev + 1;
    }
    for (int64_t i = lo; i < hi; i++) {
        const int32_t *ct = coords + 4 * i;
        const int64_t col = col_of(ct, shape);
        if (col < prev || (col == prev && ct[3] < zprev)) {
            __atomic_store_n(&x->unsorted, 1, __ATOMIC_RELAXED);
            return;
        }
        for (; c <= col; c++) s[c] = (int32_t)i;      /* the columns starting at site i */
        z[i] = ct[3];
        row[i] = (int32_t)i;
        prev = col;
        zprev = ct[3];
    }
    if (hi == x->n)
        for (; c < x->ci->ncol + 2; c++) s[c] = (int32_t)x->n;
}

/* Returns 0, or -1 when out of memory (nothing left allocated). */
static int colidx_build(colidx_t *ci, const int32_t *coords, int64_t n, int64_t batch,
                        const int64_t *shape, int threads) {
    ci->ncol = batch * shape[0] * shape[1];
    ci->s = (int32_t *)malloc(sizeof(int32_t) * ((size_t)ci->ncol + 2));
    ci->z = (int32_t *)malloc(sizeof(int32_t) * (n > 0 ? n : 1));
    ci->row = (int32_t *)malloc(sizeof(int32_t) * (n > 0 ? n : 1));
    if (!ci->s || !ci->z || !ci->row) {
        free(ci->s);
        free(ci->z);
        free(ci->row);
        return -1;
    }
    /* a first site out of order is usually near the start: the unsorted case costs little */
    sorted_ctx sc = {ci, coords, shape, n, 0};
    parallel_for(threads, n, 1 << 13, colidx_sorted_rows, &sc);
    if (!sc.unsorted) return 0;
    int32_t *s = ci->s;
    memset(s, 0, sizeof(int32_t) * ((size_t)ci->ncol + 2));
    for (int64_t i = 0; i < n; i++) s[col_of(coords + 4 * i, shape) + 2]++;
    for (int64_t c = 0; c < ci->ncol; c++) s[c + 2] += s[c + 1];
    for (int64_t i = 0; i < n; i++) {          /* s[c + 1]: cursor from start(c) to end(c) */
        const int32_t e = s[col_of(coords + 4 * i, shape) + 1]++;
        ci->z[e] = coords[4 * i + 3];
        ci->row[e] = (int32_t)i;
    }
    sort_ctx st = {ci};
    parallel_for(threads, ci->ncol, 1 << 16, sort_columns, &st);
    return 0;
}

static void colidx_free(colidx_t *ci) {
    free(ci->s);
    free(ci->z);
    free(ci->row);
}

/* ------------------------------------------------------------------ rulebook */
/* Real pairs of a sparse convolution (dilation 1): output site o at (b, o0, o1, o2) reads the
 * input site at o * stride - pad + (a, b', d) with kernel offset k = (a * ks1 + b') * ks2 + d
 * (spconv's weight order, k0 slowest). Each output row's pairs are written in offset order
 * into its chunk's region (the chunk's first row * K), then the regions are moved together. */
typedef struct {
    const colidx_t *ci;
    const int32_t *out_coords;
    const int64_t *in_shape, *ks, *stride, *pad;
    int64_t K, nchunks, m;
    int64_t *row_ptr;        /* row_ptr[i + 1]: first counted from the chunk's start */
    int32_t *pairs;
    int64_t *chunk_len;      /* pairs per chunk, then each chunk's first pair */
} rule_ctx;

/* Columns of at most RULE_SHORT sites in all (the k1 neighbouring columns of one x offset
 * together) are scanned without branching on the data: every site is written and only those
 * inside the kernel are counted, so the sites of all k1 columns are one loop, with no exit
 * and no d < 0 / d >= k2 branch per column to mispredict (the lite model's columns hold 1.2-3.3
 * sites on average, 7 at most; its row passes took 20-50 % less time). Longer ones
 * (tall, dense columns) take the per-column loop, which stops at the kernel's top. Both list
 * the same pairs in the same order. */
enum { RULE_SHORT = 24 };

static void rule_rows(void *p, int64_t lo, int64_t hi, int chunk) {
    const rule_ctx *r = (const rule_ctx *)p;
    /* locals, so the compiler need not reload them after every store to out */
    const int32_t *restrict cs = r->ci->s;
    const int32_t *restrict cz = r->ci->z;
    const int32_t *restrict crow = r->ci->row;
    const int32_t *restrict oc_all = r->out_coords;
    int64_t *restrict row_ptr = r->row_ptr;
    const int64_t s0 = r->in_shape[0], s1 = r->in_shape[1];
    const int64_t k0 = r->ks[0], k1 = r->ks[1], k2 = r->ks[2];
    const int64_t st0 = r->stride[0], st1 = r->stride[1], st2 = r->stride[2];
    const int64_t p0 = r->pad[0], p1 = r->pad[1], p2 = r->pad[2];
    int32_t *restrict out = r->pairs + 2 * lo * r->K;
    /* a site outside the kernel is written at e and not counted: only where e is inside the
     * chunk's room (always, but for a last row that already has all K pairs) */
    const int64_t cap = (hi - lo) * r->K;
    int64_t e = 0;
    for (int64_t i = lo; i < hi; i++) {
        const int32_t *oc = oc_all + 4 * i;
        const int64_t x0 = (int64_t)oc[1] * st0 - p0;
        const int64_t y0 = (int64_t)oc[2] * st1 - p1;
        const int32_t z0 = (int32_t)((int64_t)oc[3] * st2 - p2);
        const int64_t cb = (int64_t)oc[0] * s0;
        /* the kernel's y offsets inside the grid: columns y0 + [b_lo, b_hi) */
        const int64_t b_lo = y0 < 0 ? -y0 : 0;
        const int64_t b_hi = s1 - y0 < k1 ? s1 - y0 : k1;
        for (int64_t a = 0; a < k0; a++) {
            const int64_t x = x0 + a;
            if (x < 0 || x >= s0 || b_lo >= b_hi) continue;
            const int32_t *col = cs + (cb + x) * s1 + y0 + b_lo;   /* col[0..b_hi - b_lo] */
            const int32_t t0 = col[0], t1 = col[b_hi - b_lo];
            int32_t kb = (int32_t)((a * k1 + b_lo) * k2);
            if (t1 - t0 <= RULE_SHORT && b_hi - b_lo <= 3) {
                /* column of site t: b_lo + (t >= col[1]) + (t >= col[2]) */
                const int32_t c1 = b_hi - b_lo > 1 ? col[1] : t1;
                const int32_t c2 = b_hi - b_lo > 2 ? col[2] : t1;
                for (int32_t t = t0; t < t1; t++) {
                    const int32_t d = cz[t] - z0;
                    const int32_t k = kb + (int32_t)k2 * ((t >= c1) + (t >= c2)) + d;
                    if (e < cap) {
                        out[2 * e] = k;
                        out[2 * e + 1] = crow[t];
                    }
                    e += (uint32_t)d < (uint32_t)k2;
                }
                continue;
            }
            for (int64_t bb = b_lo; bb < b_hi; bb++, kb += (int32_t)k2) {
                const int32_t end = col[bb - b_lo + 1];
                for (int32_t t = col[bb - b_lo]; t < end; t++) {
                    const int32_t d = cz[t] - z0;
                    if (d < 0) continue;
                    if (d >= k2) break;
                    out[2 * e] = kb + d;
                    out[2 * e + 1] = crow[t];
                    e++;
                }
            }
        }
        row_ptr[i + 1] = e;
    }
    r->chunk_len[chunk] = e;
}

/* row_ptr[i + 1] of a chunk's rows, counted from the chunk's start by rule_rows, plus the
 * chunk's first pair (chunk_len[chunk] by then; 0 for the first chunk). */
static void rule_offsets(void *p, int64_t lo, int64_t hi, int chunk) {
    const rule_ctx *r = (const rule_ctx *)p;
    const int64_t first = r->chunk_len[chunk];
    int64_t *restrict row_ptr = r->row_ptr;
    for (int64_t i = lo; i < hi; i++) row_ptr[i + 1] += first;
}

/* Compacted rulebook: row_ptr (M + 1) int64 and pairs (room for M * K pairs) (k, j) int32 of
 * the outputs out_coords (M, 4) over the inputs in_coords (N, 4) (unique sites) in grid
 * in_shape. Returns the number of pairs P (pairs[:P] valid), or -1 when out of memory. */
int64_t scaf_rulebook(const int32_t *in_coords, int64_t n_in, const int64_t *in_shape,
                      const int32_t *out_coords, int64_t m, const int64_t *ks,
                      const int64_t *stride, const int64_t *pad, int64_t *row_ptr,
                      int32_t *pairs, int threads) {
    const int64_t K = ks[0] * ks[1] * ks[2];
    row_ptr[0] = 0;
    if (m == 0) return 0;
    int64_t batch = batch_count(in_coords, n_in);
    const int64_t bo = batch_count(out_coords, m);
    if (bo > batch) batch = bo;
    colidx_t ci;
    if (colidx_build(&ci, in_coords, n_in, batch, in_shape, threads)) return -1;
    if (threads < 1) threads = 1;
    /* one thread: one chunk, whose pairs need no moving together (the same pairs) */
    int64_t nchunks = threads == 1 ? 1 : m / 1024;
    if (nchunks > 8 * (int64_t)threads) nchunks = 8 * (int64_t)threads;
    if (nchunks < 1) nchunks = 1;
    int64_t *chunk_len = (int64_t *)malloc(sizeof(int64_t) * nchunks);
    if (!chunk_len) {
        colidx_free(&ci);
        return -1;
    }
    rule_ctx r = {&ci, out_coords, in_shape, ks, stride, pad, K, nchunks, m, row_ptr, pairs,
                  chunk_len};
    parallel_chunks(threads, m, (int)nchunks, rule_rows, &r);
    int64_t total = 0;
    for (int64_t c = 0; c < nchunks; c++) {
        const int64_t lo = m * c / nchunks;
        if (total != lo * K)
            memmove(pairs + 2 * total, pairs + 2 * lo * K, sizeof(int32_t) * 2 * chunk_len[c]);
        const int64_t len = chunk_len[c];
        chunk_len[c] = total;            /* now the chunk's first pair */
        total += len;
    }
    /* a few microseconds: on the calling thread, not worth a parallel region */
    for (int64_t c = 1; c < nchunks; c++)
        rule_offsets(&r, m * c / nchunks, m * (c + 1) / nchunks, (int)c);
    free(chunk_len);
    colidx_free(&ci);
    return total;
}

/* The outputs of a strided axis an input coordinate u reaches, o = (u + pad - off) / stride
 * exactly for off in [0, ks), 0 <= o < out: the consecutive range [*lo, *hi] (empty: lo > hi). */
static inline void strided_range(int64_t u, int64_t pad, int64_t ks, int64_t stride,
                                 int64_t out, int32_t *lo, int32_t *hi) {
    const int64_t top = u + pad, bottom = top - ks + 1 > 0 ? top - ks + 1 : 0;
    int64_t l = (bottom + stride - 1) / stride, h = top < 0 ? -1 : top / stride;
    if (h > out - 1) h = out - 1;
    if (l > h) {
        l = 1;
        h = 0;
    }
    *lo = (int32_t)l;
    *hi = (int32_t)h;
}

/* Output sites of a regular (strided) convolution: every output reached by some input,
 * o = (in + pad - off) / stride exactly, inside out_shape. Marks them in a bitmask of
 * words uint64 per output column (mask, zeroed by the caller, (B * O0 * O1 * words)); then
 * scaf_mask_sites lists them. Returns the number of output sites, or -2 for a kernel wider
 * than 32 along an axis (-1: out of memory). */
int64_t scaf_strided_mask(const int32_t *in_coords, int64_t n_in, const int64_t *out_shape,
                          const int64_t *ks, const int64_t *stride, const int64_t *pad,
                          uint64_t *mask, int64_t words, int64_t batch) {
    if (ks[0] > 32 || ks[1] > 32 || ks[2] > 32) return -2;
    /* per axis, the output range of every input coordinate u in [0, len[a]) (those that reach
     * any output, for pad >= 0), looked up instead of divided per input; the outputs of one
     * axis are consecutive, so an input's z outputs are one run of bits in at most two words
     * (ks <= 32). Others are computed directly. */
    int64_t len[3];
    for (int a = 0; a < 3; a++)
        len[a] = out_shape[a] > 0 ? (out_shape[a] - 1) * stride[a] + ks[a] : 0;
    int32_t *tab = (int32_t *)malloc(sizeof(int32_t) * 2 * (len[0] + len[1] + len[2] + 1));
    if (!tab) return -1;
    int32_t *rng[3] = {tab, tab + 2 * len[0], tab + 2 * (len[0] + len[1])};
    for (int a = 0; a < 3; a++)
        for (int64_t u = 0; u < len[a]; u++)
            strided_range(u, pad[a], ks[a], stride[a], out_shape[a], rng[a] + 2 * u,
                          rng[a] + 2 * u + 1);
    for (int64_t i = 0; i < n_in; i++) {
        const int32_t *c = in_coords + 4 * i;
        int32_t lo[3], hi[3];
        for (int a = 0; a < 3; a++) {
            const int64_t u = c[a + 1];
            if (u >= 0 && u < len[a]) {
                lo[a] = rng[a][2 * u];
                hi[a] = rng[a][2 * u + 1];
            } else {
                strided_range(u, pad[a], ks[a], stride[a], out_shape[a], lo + a, hi + a);
            }
        }
        if (lo[2] > hi[2]) continue;
        const int64_t w0 = lo[2] >> 6, w1 = hi[2] >> 6;
        const uint64_t top = ~0ULL >> (63 - (hi[2] & 63));
        const uint64_t m0 = (~0ULL << (lo[2] & 63)) & (w0 == w1 ? top : ~0ULL);
        const uint64_t m1 = w0 == w1 ? 0 : top;
        for (int64_t x = lo[0]; x <= hi[0]; x++) {
            uint64_t *row = mask + (((int64_t)c[0] * out_shape[0] + x) * out_shape[1] + lo[1])
                * words + w0;
            for (int64_t y = lo[1]; y <= hi[1]; y++, row += words) {
                row[0] |= m0;
                if (m1) row[1] |= m1;
            }
        }
    }
    free(tab);
    int64_t m = 0;
    const int64_t nw = batch * out_shape[0] * out_shape[1] * words;
    for (int64_t t = 0; t < nw; t++) m += __builtin_popcountll(mask[t]);
    return m;
}

/* The marked sites (b, o0, o1, o2) in linear-key order into out_coords (M, 4) int32. */
int scaf_mask_sites(const uint64_t *mask, int64_t words, int64_t batch,
                    const int64_t *out_shape, int32_t *out_coords) {
    int64_t e = 0;
    for (int64_t b = 0; b < batch; b++)
        for (int64_t x = 0; x < out_shape[0]; x++)
            for (int64_t y = 0; y < out_shape[1]; y++) {
                const uint64_t *w = mask + ((b * out_shape[0] + x) * out_shape[1] + y) * words;
                for (int64_t t = 0; t < words; t++) {
                    uint64_t v = w[t];
                    while (v) {
                        const int bit = __builtin_ctzll(v);
                        v &= v - 1;
                        int32_t *oc = out_coords + 4 * e++;
                        oc[0] = (int32_t)b;
                        oc[1] = (int32_t)x;
                        oc[2] = (int32_t)y;
                        oc[3] = (int32_t)(t * 64 + bit);
                    }
                }
            }
    return 0;
}

/* Transposed rulebook (for the input gradient): inv_row_ptr (N + 1) and inv_pairs (P, 2)
 * (k, i) with input j's entries in offset order. Each (j, k) has at most one output. */
int scaf_transpose_pairs(const int64_t *row_ptr, const int32_t *pairs, int64_t m, int64_t n_in,
                         int64_t *inv_row_ptr, int32_t *inv_pairs) {
    const int64_t total = row_ptr[m];
    memset(inv_row_ptr, 0, sizeof(int64_t) * (n_in + 1));
    for (int64_t e = 0; e < total; e++) inv_row_ptr[pairs[2 * e + 1] + 1]++;
    for (int64_t j = 0; j < n_in; j++) inv_row_ptr[j + 1] += inv_row_ptr[j];
    int64_t *cur = (int64_t *)malloc(sizeof(int64_t) * (n_in > 0 ? n_in : 1));
    if (!cur) return -1;
    memcpy(cur, inv_row_ptr, sizeof(int64_t) * n_in);
    for (int64_t i = 0; i < m; i++)
        for (int64_t e = row_ptr[i]; e < row_ptr[i + 1]; e++) {
            const int64_t t = cur[pairs[2 * e + 1]]++;
            inv_pairs[2 * t] = pairs[2 * e];
            inv_pairs[2 * t + 1] = (int32_t)i;
        }
    free(cur);
    for (int64_t j = 0; j < n_in; j++) {          /* offset order within each input row */
        const int64_t b = inv_row_ptr[j], end = inv_row_ptr[j + 1];
        for (int64_t t = b + 1; t < end; t++) {
            const int32_t k = inv_pairs[2 * t], i = inv_pairs[2 * t + 1];
            int64_t u = t - 1;
            while (u >= b && inv_pairs[2 * u] > k) {
                inv_pairs[2 * (u + 1)] = inv_pairs[2 * u];
                inv_pairs[2 * (u + 1) + 1] = inv_pairs[2 * u + 1];
                u--;
            }
            inv_pairs[2 * (u + 1)] = k;
            inv_pairs[2 * (u + 1) + 1] = i;
        }
    }
    return 0;
}

/* Dense (M, K) table from the pairs: table[i, k] = j, n_in where output i has no input at k. */
int scaf_pairs_to_table(const int64_t *row_ptr, const int32_t *pairs, int64_t m, int64_t K,
                        int64_t n_in, int64_t *table) {
    for (int64_t t = 0; t < m * K; t++) table[t] = n_in;
    for (int64_t i = 0; i < m; i++)
        for (int64_t e = row_ptr[i]; e < row_ptr[i + 1]; e++)
            table[i * K + pairs[2 * e]] = pairs[2 * e + 1];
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
typedef float v4f __attribute__((vector_size(16), aligned(4)));
typedef float v8f __attribute__((vector_size(32), aligned(4)));
typedef float v16f __attribute__((vector_size(64), aligned(4)));

/* The vector path, chosen by the target the library is built for (-march=native on the
 * host that builds it):
 *   avx512   16-wide tiles in zmm registers (32 of them);
 *   avx2     8-wide tiles in ymm registers (16 of them);
 *   neon     4-wide tiles in q registers (32 of them; AArch64 always has them);
 *   generic  the 8-wide code of the avx2 path, lowered by the compiler to what the target
 *            has (SSE2 pairs on plain x86-64, scalar code elsewhere).
 * Every path sums each output in the same order (the lanes are independent outputs), so the
 * paths differ in speed, not in their sums; only where the compiler fuses a multiply and an
 * add (FMA) may a result differ from another target's in its last bit. */
#if defined(__AVX512F__)
#define SCAF_VECTOR_PATH "avx512"
#elif defined(__AVX2__)
#define SCAF_VECTOR_PATH "avx2"
#elif defined(__ARM_NEON)
#define SCAF_VECTOR_PATH "neon"
#else
#define SCAF_VECTOR_PATH "generic"
#endif

/* Which of the paths above this library was built with ("avx512", "avx2", "neon" or
 * "generic"); voxelize.c and sca.c are auto-vectorised for the same target. */
const char *scaf_vector_path(void) {
    return SCAF_VECTOR_PATH;
}

/* row-major kernel of C_out = 8 (below): one 8-wide vector, or two NEON vectors */
#if defined(__ARM_NEON)
#define CV_VT v4f
#define CV_VW 4
#else
#define CV_VT v8f
#define CV_VW 8
#endif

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

/* Widths that are multiples of the vector width go through the offset-major kernel below
 * (scaf_kmajor_width); the row-major kernel keeps 8 (below AVX-512's 16) and any other width. */
DEFINE_CONV_VEC(8, CV_VT, CV_VW, 4)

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

/* ---------------------------------------------------- offset-major convolution */
/* The same convolution with the pairs of each chunk of output rows grouped by offset:
 * kptr (nchunks * (K + 1)) int64 and kpairs (P, 2) int32 (output row i, input row j); chunk c
 * owns rows [m * c / nchunks, m * (c + 1) / nchunks) and its offset-k pairs are
 * kpairs[kptr[c * (K + 1) + k] : kptr[c * (K + 1) + k + 1]], rows ascending. For wide layers
 * the kernel walks one offset at a time: a tile of W_k stays in L1 and every weight vector
 * loaded serves R pairs (R output rows) at once, where the row-major kernel reloads all 27
 * weight matrices (up to 1.7 MB) for each output row. Each output row is still summed by one
 * chunk in offset order, so the result does not depend on the thread count. */
typedef struct {
    const int64_t *row_ptr;
    const int32_t *pairs;
    int64_t m, K, nchunks;
    int64_t *kptr;
    int32_t *kpairs;
} kmajor_ctx;

static void kmajor_chunk(void *p, int64_t lo_unused, int64_t hi_unused, int c) {
    (void)lo_unused;
    (void)hi_unused;
    const kmajor_ctx *r = (const kmajor_ctx *)p;
    const int64_t K = r->K, lo = r->m * c / r->nchunks, hi = r->m * (c + 1) / r->nchunks;
    /* locals: built with -fno-strict-aliasing, every int32 store below could otherwise alias
     * r's fields and force them to be reloaded per pair */
    const int64_t *restrict row_ptr = r->row_ptr;
    const int32_t *restrict pairs = r->pairs;
    int32_t *restrict kpairs = r->kpairs;
    int64_t *restrict kp = r->kptr + (int64_t)c * (K + 1);
    /* the count in four interleaved histograms: every row has the centre offset, so one
     * histogram's counter for it is incremented every few pairs, a chain of stores and
     * reloads */
    const int64_t e0 = row_ptr[lo], e1 = row_ptr[hi];
    int32_t h[4][K > 0 ? K : 1];
    memset(h, 0, sizeof(h));
    int64_t e4 = e0;
    for (; e4 + 4 <= e1; e4 += 4) {
        h[0][pairs[2 * e4]]++;
        h[1][pairs[2 * e4 + 2]]++;
        h[2][pairs[2 * e4 + 4]]++;
        h[3][pairs[2 * e4 + 6]]++;
    }
    for (; e4 < e1; e4++) h[0][pairs[2 * e4]]++;
    kp[0] = e0;
    for (int64_t k = 0; k < K; k++) kp[k + 1] = kp[k] + h[0][k] + h[1][k] + h[2][k] + h[3][k];
    int64_t cur[K > 0 ? K : 1];
    for (int64_t k = 0; k < K; k++) cur[k] = kp[k];
    int64_t e = row_ptr[lo];
    for (int64_t i = lo; i < hi; i++) {
        const int64_t end = row_ptr[i + 1];
        for (; e < end; e++) {      /* a pair in one load and one store (memcpy) */
            int32_t pr[2];
            memcpy(pr, pairs + 2 * e, sizeof(pr));
            const int64_t t = cur[pr[0]]++;
            pr[0] = (int32_t)i;
            memcpy(kpairs + 2 * t, pr, sizeof(pr));
        }
    }
}

int scaf_kmajor(const int64_t *row_ptr, const int32_t *pairs, int64_t m, int64_t K,
                int64_t nchunks, int64_t *kptr, int32_t *kpairs, int threads) {
    if (K > 4096) return -2;
    kmajor_ctx ctx = {row_ptr, pairs, m, K, nchunks, kptr, kpairs};
    parallel_chunks(threads, m, (int)nchunks, kmajor_chunk, &ctx);
    return 0;
}

typedef struct {
    const float *x, *w;
    const int64_t *kptr;
    const int32_t *kpairs;
    float *out;
    int64_t ci, co, K, m, nchunks;
    const float *bias, *residual;
    int relu;
} kconv_ctx;

/* KM_PIN(v): keep a weight vector in a register (an empty asm that claims to change it), so
 * the compiler cannot fold its load into every FMA that uses it as a memory operand;
 * KM_USE_FULL(ci, co): whether a layer takes the full tile. Both set per vector path below
 * (the AVX2 path only; elsewhere no-ops). Neither changes an operation or its order. */
#if defined(__AVX2__) && !defined(__AVX512F__) && !defined(SCAF_AVX2_KM_NO_PIN)
#define KM_PIN(v) __asm__("" : "+x"(v))
#else
#define KM_PIN(v) ((void)0)
#endif

/* One tile of NV vectors (NV * VW outputs starting at column o0) for R pairs at a time; PIN:
 * the weight vectors through KM_PIN. */
#define DEFINE_KMAJOR(NAME, VT, VW, NV, R, PIN)                                             \
    static void NAME(const kconv_ctx *c, const int32_t *kp, int64_t n, const float *wk,     \
                     int64_t o0) {                                                          \
        const int64_t ci = c->ci, co = c->co;                                               \
        int64_t e = 0;                                                                      \
        for (; e + (R) <= n; e += (R)) {                                                    \
            VT acc[R][NV];                                                                  \
            const float *xr[R];                                                             \
            float *orow[R];                                                                 \
            for (int r = 0; r < (R); r++) {                                                 \
                orow[r] = c->out + (int64_t)kp[2 * (e + r)] * co + o0;                      \
                xr[r] = c->x + (int64_t)kp[2 * (e + r) + 1] * ci;                           \
                for (int v = 0; v < (NV); v++) acc[r][v] = *(const VT *)(orow[r] + v * (VW)); \
            }                                                                               \
            for (int64_t q = 0; q < ci; q++) {                                              \
                const VT *wr = (const VT *)(wk + q * co + o0);                              \
                VT wv[NV];                                                                  \
                for (int v = 0; v < (NV); v++) {                                            \
                    wv[v] = wr[v];                                                          \
                    if (PIN) KM_PIN(wv[v]);                                                 \
                }                                                                           \
                for (int r = 0; r < (R); r++) {                                             \
                    const float b = xr[r][q];                                               \
                    for (int v = 0; v < (NV); v++) acc[r][v] += b * wv[v];                  \
                }                                                                           \
            }                                                                               \
            for (int r = 0; r < (R); r++)                                                   \
                for (int v = 0; v < (NV); v++) *(VT *)(orow[r] + v * (VW)) = acc[r][v];     \
        }                                                                                   \
        for (; e < n; e++) {                                                                \
            float *orow = c->out + (int64_t)kp[2 * e] * co + o0;                            \
            const float *xr = c->x + (int64_t)kp[2 * e + 1] * ci;                           \
            VT acc[NV];                                                                     \
            for (int v = 0; v < (NV); v++) acc[v] = *(const VT *)(orow + v * (VW));         \
            for (int64_t q = 0; q < ci; q++) {                                              \
                const VT *wr = (const VT *)(wk + q * co + o0);                              \
                const float b = xr[q];                                                      \
                for (int v = 0; v < (NV); v++) acc[v] += b * wr[v];                         \
            }                                                                               \
            for (int v = 0; v < (NV); v++) *(VT *)(orow + v * (VW)) = acc[v];               \
        }                                                                                   \
    }

/* Tiles of NV vectors x R pairs (accumulators NV * R, plus NV weight vectors, within the
 * register file). The tile is 64 floats wide on AVX-512 and 32 elsewhere, so C_out must be a
 * multiple of 16 (AVX-512) or 8 (every other path) for the offset-major kernel. */
#if defined(__AVX512F__)
enum { KM_VW = 16, KM_NV = 4 };
DEFINE_KMAJOR(kmajor_tile, v16f, 16, 4, 4, 0)
DEFINE_KMAJOR(kmajor_tile_half, v16f, 16, 2, 6, 0)
DEFINE_KMAJOR(kmajor_tile_quarter, v16f, 16, 1, 12, 0)
#elif defined(__ARM_NEON)
/* 16 + 8 of the 32 q registers in the full tile */
enum { KM_VW = 4, KM_NV = 8 };
DEFINE_KMAJOR(kmajor_tile, v4f, 4, 8, 2, 0)
DEFINE_KMAJOR(kmajor_tile_half, v4f, 4, 4, 4, 0)
DEFINE_KMAJOR(kmajor_tile_quarter, v4f, 4, 2, 8, 0)
#elif defined(__AVX2__)
/* 16 ymm registers: the full tile 4 x 2 (8 accumulators + 4 weight vectors); the half tile
 * 2 x 6 as on AVX-512 (12 accumulators + 2 weight vectors + the broadcast x value); the
 * quarter tile stays 1 x 8 (1 x 12 runs out of general registers for the row pointers and
 * reloads them from the stack).
 * Timed on Zen 3 (2 cores, the shipped lite model's 13 convolutions replayed one thread,
 * interleaved, CPU time): GCC 12 folds the weight loads into the FMAs as memory operands,
 * 10 loads per 8 FMAs in the full tile's inner loop and load-bound; with the weight vectors
 * held in registers (KM_PIN; full tile only, the half tile gained nothing) 6 loads, and
 * the 64 x 64 layers run 22 % faster, the 32 x 32 ones 15-20 %. Where C_in < C_out (the strided 16 -> 32 and 32 -> 64 layers) four half tiles
 * beat two full ones by 10-20 %, so those layers skip the full tile (KM_USE_FULL). Full tile
 * 4 x 3 spills (+50 % on 64 x 64), 4 x 1 is 20 % slower, half tile 2 x 4 is 5-30 % slower
 * than 2 x 6. -DSCAF_AVX2_KM_{FULL,HALF,QUARTER}_R=n, -DSCAF_AVX2_KM_NO_PIN and
 * -DSCAF_AVX2_KM_ALWAYS_FULL rebuild the alternatives for timing. */
#ifndef SCAF_AVX2_KM_ALWAYS_FULL
#define KM_USE_FULL(ci, co) ((ci) >= (co))
#endif
#ifndef SCAF_AVX2_KM_FULL_R
#define SCAF_AVX2_KM_FULL_R 2
#endif
#ifndef SCAF_AVX2_KM_HALF_R
#define SCAF_AVX2_KM_HALF_R 6
#endif
#ifndef SCAF_AVX2_KM_QUARTER_R
#define SCAF_AVX2_KM_QUARTER_R 8
#endif
enum { KM_VW = 8, KM_NV = 4 };
DEFINE_KMAJOR(kmajor_tile, v8f, 8, 4, SCAF_AVX2_KM_FULL_R, 1)
DEFINE_KMAJOR(kmajor_tile_half, v8f, 8, 2, SCAF_AVX2_KM_HALF_R, 0)
DEFINE_KMAJOR(kmajor_tile_quarter, v8f, 8, 1, SCAF_AVX2_KM_QUARTER_R, 0)
#else
enum { KM_VW = 8, KM_NV = 4 };
DEFINE_KMAJOR(kmajor_tile, v8f, 8, 4, 2, 0)
DEFINE_KMAJOR(kmajor_tile_half, v8f, 8, 2, 4, 0)
DEFINE_KMAJOR(kmajor_tile_quarter, v8f, 8, 1, 8, 0)
#endif

#ifndef KM_USE_FULL
#define KM_USE_FULL(ci, co) 1
#endif

static void kconv_chunk(void *p, int64_t lo_unused, int64_t hi_unused, int c) {
    (void)lo_unused;
    (void)hi_unused;
    const kconv_ctx *x = (const kconv_ctx *)p;
    const int64_t K = x->K, co = x->co, ci = x->ci;
    const int64_t lo = x->m * c / x->nchunks, hi = x->m * (c + 1) / x->nchunks;
    memset(x->out + lo * co, 0, sizeof(float) * (hi - lo) * co);
    const int64_t *kp = x->kptr + (int64_t)c * (K + 1);
    const int64_t tile = KM_NV * KM_VW;
    for (int64_t k = 0; k < K; k++) {
        const int64_t n = kp[k + 1] - kp[k];
        if (!n) continue;
        const int32_t *pk = x->kpairs + 2 * kp[k];
        const float *wk = x->w + k * ci * co;
        int64_t o0 = 0;
        if (KM_USE_FULL(ci, co))
            for (; o0 + tile <= co; o0 += tile) kmajor_tile(x, pk, n, wk, o0);
        for (; o0 + tile / 2 <= co; o0 += tile / 2) kmajor_tile_half(x, pk, n, wk, o0);
        for (; o0 + tile / 4 <= co; o0 += tile / 4) kmajor_tile_quarter(x, pk, n, wk, o0);
    }
    const conv_ctx ep = {x->x, x->w, NULL, NULL, x->out, ci, co, x->bias, x->residual,
                         x->relu};
    for (int64_t i = lo; i < hi; i++) epilogue(&ep, i, x->out + i * co);
}

/* Whether scaf_conv_kmajor takes C_out = co (a multiple of a quarter of its tile, i.e. of
 * the vector width). */
int scaf_kmajor_width(int64_t co) {
    return co > 0 && co % (KM_NV * KM_VW / 4) == 0;
}

/* out (M, Co) over the offset-major pairs (kptr, kpairs, nchunks chunks), then the same
 * optional epilogue as scaf_conv_forward. Returns -2 for an unsupported C_out. */
int scaf_conv_kmajor(const float *x, int64_t ci, const float *w, int64_t co,
                     const int64_t *kptr, const int32_t *kpairs, int64_t K, int64_t nchunks,
                     int64_t m, float *out, const float *bias, const float *residual, int relu,
                     int threads) {
    if (!scaf_kmajor_width(co)) return -2;
    kconv_ctx ctx = {x, w, kptr, kpairs, out, ci, co, K, m, nchunks, bias, residual, relu};
    parallel_chunks(threads, m, (int)nchunks, kconv_chunk, &ctx);
    return 0;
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

/* Weight gradient over the offset-major pairs (kptr, kpairs of the forward rulebook):
 * gw[k] (Ci, Co) = sum over offset k's pairs (i, j) of x[j]^T go[i]. One offset per work item,
 * its pairs visited chunk by chunk in order, so every entry is summed in the same order at any
 * thread count. Register tiles of Q input channels x NV vectors of output channels; the pairs
 * in segments of KW_SEG, so that a segment's rows stay in L2 while every tile passes over
 * them. Needs C_out a multiple of the vector width (scaf_kmajor_width). */
typedef struct {
    const float *x, *go;
    const int64_t *kptr;
    const int32_t *kpairs;
    int64_t ci, co, K, nchunks;
    float *gw;
} kwgrad_ctx;

enum { KW_SEG = 1024 };

#define DEFINE_WGRAD(NAME, VT, VW, Q, NV)                                                   \
    static void NAME(const kwgrad_ctx *c, const int32_t *kp, int64_t n, float *gk,          \
                     int64_t q0, int64_t o0) {                                              \
        const int64_t ci = c->ci, co = c->co;                                               \
        VT acc[Q][NV];                                                                      \
        for (int r = 0; r < (Q); r++)                                                       \
            for (int v = 0; v < (NV); v++)                                                  \
                acc[r][v] = *(const VT *)(gk + (q0 + r) * co + o0 + v * (VW));              \
        for (int64_t e = 0; e < n; e++) {                                                   \
            const float *g = c->go + (int64_t)kp[2 * e] * co + o0;                          \
            const float *xr = c->x + (int64_t)kp[2 * e + 1] * ci + q0;                      \
            VT gv[NV];                                                                      \
            for (int v = 0; v < (NV); v++) gv[v] = *(const VT *)(g + v * (VW));             \
            for (int r = 0; r < (Q); r++) {                                                 \
                const float b = xr[r];                                                      \
                for (int v = 0; v < (NV); v++) acc[r][v] += b * gv[v];                      \
            }                                                                               \
        }                                                                                   \
        for (int r = 0; r < (Q); r++)                                                       \
            for (int v = 0; v < (NV); v++)                                                  \
                *(VT *)(gk + (q0 + r) * co + o0 + v * (VW)) = acc[r][v];                    \
    }

#if defined(__AVX512F__)
#define KW_VT v16f
#define KW_NV_MAX 4
#elif defined(__AVX2__)
/* 6 x 4 ymm accumulators (24) do not fit the 16 registers: GCC keeps half of them on the
 * stack inside the pair loop. The widest tile is 6 x 2 (12 accumulators + 2 + 1). */
#define KW_VT v8f
#define KW_NV_MAX 2
#elif defined(__ARM_NEON)
#define KW_VT v4f      /* 6 x 4 accumulators + 4 of the 32 q registers */
#define KW_NV_MAX 4
#else
#define KW_VT v8f
#define KW_NV_MAX 4
#endif
DEFINE_WGRAD(wgrad_6x4, KW_VT, KM_VW, 6, 4)
DEFINE_WGRAD(wgrad_6x2, KW_VT, KM_VW, 6, 2)
DEFINE_WGRAD(wgrad_6x1, KW_VT, KM_VW, 6, 1)
DEFINE_WGRAD(wgrad_1x4, KW_VT, KM_VW, 1, 4)
DEFINE_WGRAD(wgrad_1x2, KW_VT, KM_VW, 1, 2)
DEFINE_WGRAD(wgrad_1x1, KW_VT, KM_VW, 1, 1)

static void kwgrad_offset(void *p, int64_t lo_unused, int64_t hi_unused, int k) {
    (void)lo_unused;
    (void)hi_unused;
    const kwgrad_ctx *c = (const kwgrad_ctx *)p;
    const int64_t ci = c->ci, co = c->co, K = c->K;
    float *gk = c->gw + (int64_t)k * ci * co;
    memset(gk, 0, sizeof(float) * ci * co);
    for (int64_t ch = 0; ch < c->nchunks; ch++) {
        const int64_t *kp = c->kptr + ch * (K + 1);
        for (int64_t s = kp[k]; s < kp[k + 1]; s += KW_SEG) {
            const int64_t n = kp[k + 1] - s < KW_SEG ? kp[k + 1] - s : KW_SEG;
            const int32_t *seg = c->kpairs + 2 * s;
            int64_t q0 = 0;
            for (; q0 + 6 <= ci; q0 += 6) {
                int64_t o0 = 0;
                if (KW_NV_MAX >= 4)
                    for (; o0 + 4 * KM_VW <= co; o0 += 4 * KM_VW)
                        wgrad_6x4(c, seg, n, gk, q0, o0);
                for (; o0 + 2 * KM_VW <= co; o0 += 2 * KM_VW) wgrad_6x2(c, seg, n, gk, q0, o0);
                for (; o0 + KM_VW <= co; o0 += KM_VW) wgrad_6x1(c, seg, n, gk, q0, o0);
            }
            for (; q0 < ci; q0++) {
                int64_t o0 = 0;
                for (; o0 + 4 * KM_VW <= co; o0 += 4 * KM_VW) wgrad_1x4(c, seg, n, gk, q0, o0);
                for (; o0 + 2 * KM_VW <= co; o0 += 2 * KM_VW) wgrad_1x2(c, seg, n, gk, q0, o0);
                for (; o0 + KM_VW <= co; o0 += KM_VW) wgrad_1x1(c, seg, n, gk, q0, o0);
            }
        }
    }
}

int scaf_conv_weight_grad_kmajor(const float *x, int64_t ci, const float *go, int64_t co,
                                 int64_t K, const int64_t *kptr, const int32_t *kpairs,
                                 int64_t nchunks, float *gw, int threads) {
    if (co % KM_VW) return -2;
    kwgrad_ctx ctx = {x, go, kptr, kpairs, ci, co, K, nchunks, gw};
    parallel_chunks(threads, K, (int)K, kwgrad_offset, &ctx);
    return 0;
}
