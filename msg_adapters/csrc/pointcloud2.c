/*
 * Single-pass decoder of sensor_msgs/PointCloud2 points into an (N, k) float32 / float64 array.
 *
 * Plain C (no Python headers), compiled at first use by msg_adapters/pointcloud2.py (through
 * scafusion_core/native_build.py) and called through ctypes. Each point's selected fields are
 * read at their offsets (any point_step, rows of row_step bytes), byte-swapped when the cloud's
 * byte order is not the host's, converted to the output type exactly as numpy's casts do
 * (C conversions: integers and float64 round to nearest, float64 beyond float32's range becomes
 * +-inf; float32 -> float32 and float64 -> float64 keep every bit), and written once. With
 * check columns, a point whose checked output values are not all finite is dropped in the same
 * pass (the next point overwrites its row).
 *
 * Operations (4 int32 per op: kind, source offset, output column, length):
 *   kind 1..8  one value of PointField datatype `kind` (INT8 .. FLOAT64), converted;
 *   kind 9     `length` consecutive 4-byte values copied bit for bit (float32 in and out,
 *              no byte swap);
 *   kind 10    `length` consecutive 8-byte values copied bit for bit (float64 in and out,
 *              no byte swap).
 * The caller (Python) validated the layout: every op lies inside point_step, the buffer holds
 * height * row_step bytes, row_step >= width * point_step.
 */
#include <stdint.h>
#include <string.h>
#if defined(__AVX2__)
#include <immintrin.h>
#elif defined(__ARM_NEON)
#include <arm_neon.h>
#endif

/*
 * Two kinds of loops, both built for the target the build has (-march=native on the host that
 * builds it). The point-vector path (float32 word layouts of up to 8 columns, see pv_rows: the
 * common sensor layouts) is written with GCC's 8-lane vector types: ymm registers on AVX2 and
 * AVX-512 (a few AVX2 intrinsics for the any-lane test, the blend and the check accumulator),
 * q-register pairs on NEON (vmaxvq for the any-lane test), SSE2 pairs on plain x86-64. The
 * other layouts go through block loops written for the compiler's auto-vectoriser.
 * scaf_pc2_vector_path says which target the build had: "avx512", "avx2", "neon" (AArch64) or
 * "generic" (plain x86-64 SSE2, or scalar code elsewhere). The results do not depend on it
 * (bit copies, integer shifts and C conversions only).
 */
#if defined(__AVX512F__)
#define SCAF_PC2_VECTOR_PATH "avx512"
#elif defined(__AVX2__)
#define SCAF_PC2_VECTOR_PATH "avx2"
#elif defined(__ARM_NEON)
#define SCAF_PC2_VECTOR_PATH "neon"
#else
#define SCAF_PC2_VECTOR_PATH "generic"
#endif

const char *scaf_pc2_vector_path(void)
{
    return SCAF_PC2_VECTOR_PATH;
}

enum { K_INT8 = 1, K_UINT8, K_INT16, K_UINT16, K_INT32, K_UINT32, K_FLOAT32, K_FLOAT64,
       K_COPY4, K_COPY8 };

static inline uint16_t ld16(const uint8_t *p, int swap)
{
    uint16_t v;
    memcpy(&v, p, 2);
    return swap ? __builtin_bswap16(v) : v;
}

static inline uint32_t ld32(const uint8_t *p, int swap)
{
    uint32_t v;
    memcpy(&v, p, 4);
    return swap ? __builtin_bswap32(v) : v;
}

static inline uint64_t ld64(const uint8_t *p, int swap)
{
    uint64_t v;
    memcpy(&v, p, 8);
    return swap ? __builtin_bswap64(v) : v;
}

#define BLOCK 64    /* points per block: a block's input and output stay in L1 */

/*
 * One float field of type F (raw bits U, loaded by LD) into output type T: bit for bit when
 * T is F (NaN payloads kept), else the C conversion. Uses DEFINE_OP's s, d, ps, k, cnt, i.
 */
#define FLOAT_LOOP(T, SWAP, U, F, LD)                                                      \
        for (i = 0; i < cnt; i++) {                                                        \
            U u = LD(s + i * ps, SWAP);                                                    \
            F f;                                                                           \
            memcpy(&f, &u, sizeof(U));                                                     \
            if (sizeof(T) == sizeof(F))                                                    \
                memcpy(d + i * k, &u, sizeof(U));                                          \
            else                                                                           \
                d[i * k] = (T)f;                                                           \
        }                                                                                  \
        break;

/* one operation over cnt points: a tight loop per kind (no dispatch per point) */
#define DEFINE_OP(NAME, T, SWAP)                                                           \
static inline __attribute__((always_inline)) void NAME(const uint8_t *p, int64_t ps, T *o, \
                                                       int64_t k, int64_t cnt,             \
                                                       const int32_t *op)                  \
{                                                                                          \
    const uint8_t *s = p + op[1];                                                          \
    T *d = o + op[2];                                                                      \
    int64_t i;                                                                             \
    switch (op[0]) {                                                                       \
    case K_INT8:                                                                           \
        for (i = 0; i < cnt; i++) d[i * k] = (T)(int8_t)s[i * ps];                         \
        break;                                                                             \
    case K_UINT8:                                                                          \
        for (i = 0; i < cnt; i++) d[i * k] = (T)s[i * ps];                                 \
        break;                                                                             \
    case K_INT16:                                                                          \
        for (i = 0; i < cnt; i++) d[i * k] = (T)(int16_t)ld16(s + i * ps, SWAP);           \
        break;                                                                             \
    case K_UINT16:                                                                         \
        for (i = 0; i < cnt; i++) d[i * k] = (T)ld16(s + i * ps, SWAP);                    \
        break;                                                                             \
    case K_INT32:                                                                          \
        for (i = 0; i < cnt; i++) d[i * k] = (T)(int32_t)ld32(s + i * ps, SWAP);           \
        break;                                                                             \
    case K_UINT32:                                                                         \
        for (i = 0; i < cnt; i++) d[i * k] = (T)ld32(s + i * ps, SWAP);                    \
        break;                                                                             \
    case K_FLOAT32:                                                                        \
        FLOAT_LOOP(T, SWAP, uint32_t, float, ld32)                                         \
    case K_FLOAT64:                                                                        \
        FLOAT_LOOP(T, SWAP, uint64_t, double, ld64)                                        \
    case K_COPY4:                                                                          \
    case K_COPY8:                                                                          \
        copy_run(s, ps, d, (int64_t)sizeof(T) * k, cnt,                                    \
                 (op[0] == K_COPY4 ? 4 : 8) * (int64_t)op[3]);                             \
        break;                                                                             \
    default:                                                                               \
        break;                                                                             \
    }                                                                                      \
}

/* bit copy of `bytes` (a multiple of 4) per point, cnt points: fixed sizes are single moves */
#define COPY_LOOP(N)                                                                       \
    for (i = 0; i < cnt; i++)                                                              \
        memcpy(d + i * dstride, s + i * ps, N);                                            \
    break;

static inline void copy_run(const uint8_t *s, int64_t ps, void *dst, int64_t dstride,
                            int64_t cnt, int64_t bytes)
{
    uint8_t *d = (uint8_t *)dst;
    int64_t i;
    if (bytes == ps && dstride == ps) {   /* whole points back to back: one block copy */
        memcpy(d, s, (size_t)(cnt * ps));
        return;
    }
    switch (bytes) {
    case 4: COPY_LOOP(4)
    case 8: COPY_LOOP(8)
    case 12: COPY_LOOP(12)
    case 16: COPY_LOOP(16)
    case 20: COPY_LOOP(20)
    case 24: COPY_LOOP(24)
    case 28: COPY_LOOP(28)
    case 32: COPY_LOOP(32)
    case 40: COPY_LOOP(40)
    case 48: COPY_LOOP(48)
    case 64: COPY_LOOP(64)
    default: COPY_LOOP((size_t)bytes)
    }
}

DEFINE_OP(op_f32, float, 0)
DEFINE_OP(op_f32_swap, float, 1)
DEFINE_OP(op_f64, double, 0)
DEFINE_OP(op_f64_swap, double, 1)

/*
 * Checked rows of a block. The block's output words are tested in one contiguous (vectorised)
 * loop against a per-word mask: a checked column's word is bad when its exponent bits are
 * all ones (mask = the exponent bits); an unchecked one (mask 0) never is. Only a block with
 * a bad word gets bad[i] per row (an 8-byte load of the row's word flags when k <= 8).
 * Without a mask (k > PATTERN_COLS) the checked columns are tested row by row. Return
 * whether any row is bad.
 */
#define PATTERN_COLS 16   /* up to this many output columns use the pattern (else per row) */

#define DEFINE_BAD(NAME, T, U, MASK)                                                       \
static int NAME(const T *o, int64_t k, int64_t cnt, const U *pm, const int32_t *check,     \
                int32_t ncheck, uint8_t *bad)                                              \
{                                                                                          \
    int64_t i, words = cnt * k;                                                            \
    uint8_t anyrow = 0;                                                                    \
    if (pm != NULL) {                                                                      \
        uint8_t wb[BLOCK * PATTERN_COLS + 8];                                              \
        uint8_t any = 0;                                                                   \
        for (i = 0; i < words; i++) {                                                      \
            U u;                                                                           \
            memcpy(&u, o + i, sizeof(U));                                                  \
            wb[i] = (uint8_t)((u & pm[i]) == MASK);                                        \
            any |= wb[i];                                                                  \
        }                                                                                  \
        if (!any)                                                                          \
            return 0;                                                                      \
        memset(wb + words, 0, 8);                                                          \
        if (k <= 8) {                                                                      \
            uint64_t low = k == 8 ? ~0ull : (1ull << (8 * k)) - 1;                         \
            for (i = 0; i < cnt; i++) {                                                    \
                uint64_t x;                                                                \
                memcpy(&x, wb + i * k, 8);                                                 \
                bad[i] = (uint8_t)((x & low) != 0);                                        \
            }                                                                              \
        } else {                                                                           \
            for (i = 0; i < cnt; i++) {                                                    \
                uint8_t b = 0;                                                             \
                for (int64_t j = 0; j < k; j++)                                            \
                    b |= wb[i * k + j];                                                    \
                bad[i] = b;                                                                \
            }                                                                              \
        }                                                                                  \
        return 1;                                                                          \
    }                                                                                      \
    for (i = 0; i < cnt; i++) {                                                            \
        uint8_t b = 0;                                                                     \
        for (int32_t c = 0; c < ncheck; c++) {                                             \
            U u;                                                                           \
            memcpy(&u, o + i * k + check[c], sizeof(U));                                   \
            b |= (uint8_t)((u & MASK) == MASK);                                            \
        }                                                                                  \
        bad[i] = b;                                                                        \
        anyrow |= b;                                                                       \
    }                                                                                      \
    return anyrow;                                                                         \
}

DEFINE_BAD(bad_f32, float, uint32_t, 0x7f800000u)
DEFINE_BAD(bad_f64, double, uint64_t, 0x7ff0000000000000ull)

/* the mask pattern of BLOCK rows of k columns (k <= PATTERN_COLS) */
#define DEFINE_PATTERN(NAME, U, MASK)                                                      \
static void NAME(int64_t k, const int32_t *check, int32_t ncheck, U *pm)                  \
{                                                                                          \
    for (int64_t j = 0; j < k; j++)                                                        \
        pm[j] = 0;                                                                         \
    for (int32_t c = 0; c < ncheck; c++)                                                   \
        pm[check[c]] = MASK;                                                               \
    for (int64_t i = 1; i < BLOCK; i++)                                                    \
        memcpy(pm + i * k, pm, (size_t)k * sizeof(U));                                     \
}

DEFINE_PATTERN(pattern_f32, uint32_t, 0x7f800000u)
DEFINE_PATTERN(pattern_f64, uint64_t, 0x7ff0000000000000ull)

/*
 * Copy cnt whole points (words of U, back to back in input and output) and test the checked
 * words in the same loop; return whether a checked word is not finite.
 */
#define DEFINE_COPY_CHECK(NAME, U, MASK)                                                   \
static inline int NAME(const uint8_t *p, void *o, int64_t words, const U *pm)              \
{                                                                                          \
    U any = 0;                                                                             \
    uint8_t *d = (uint8_t *)o;                                                             \
    for (int64_t i = 0; i < words; i++) {                                                  \
        U u;                                                                               \
        memcpy(&u, p + i * sizeof(U), sizeof(U));                                          \
        memcpy(d + i * sizeof(U), &u, sizeof(U));                                          \
        any |= (U)((u & pm[i]) == MASK);                                                   \
    }                                                                                      \
    return any != 0;                                                                       \
}

DEFINE_COPY_CHECK(copy_check_f32, uint32_t, 0x7f800000u)
DEFINE_COPY_CHECK(copy_check_f64, uint64_t, 0x7ff0000000000000ull)

/*
 * Move the kept rows (bad[i] == 0) of a block of cnt rows of `bytes` bytes down over the
 * dropped ones, in order; return how many are kept. Branch-free: every row from the first
 * dropped one on is copied to the next free slot, which only advances past a kept row (the
 * slot is always below the row, so they never overlap).
 */
#define COMPACT_LOOP(N)                                                                    \
    for (; i < cnt; i++) {                                                                 \
        memcpy(d + w * (N), d + i * (N), N);                                               \
        w += !bad[i];                                                                      \
    }                                                                                      \
    break;

static int64_t compact(void *o, int64_t bytes, int64_t cnt, const uint8_t *bad)
{
    uint8_t *d = (uint8_t *)o;
    int64_t i = 0, w;
    while (i < cnt && !bad[i])
        i++;
    w = i;
    switch (bytes) {
    case 4: COMPACT_LOOP(4)
    case 8: COMPACT_LOOP(8)
    case 12: COMPACT_LOOP(12)
    case 16: COMPACT_LOOP(16)
    case 20: COMPACT_LOOP(20)
    case 24: COMPACT_LOOP(24)
    case 28: COMPACT_LOOP(28)
    case 32: COMPACT_LOOP(32)
    case 40: COMPACT_LOOP(40)
    case 48: COMPACT_LOOP(48)
    case 56: COMPACT_LOOP(56)
    case 64: COMPACT_LOOP(64)
    default:
        for (; i < cnt; i++) {
            if (w != i)
                memmove(d + w * bytes, d + i * bytes, (size_t)bytes);
            w += !bad[i];
        }
    }
    return w;
}

/*
 * 1 when the first op copies whole points back to back (point_step = k values of the output
 * type) and no later op writes a checked column: the copy can test the checked words itself.
 */
static int fusable(const int32_t *ops, int32_t nops, const int32_t *check, int32_t ncheck,
                   int64_t k, int64_t ps, int64_t size)
{
    if (nops < 1 || ncheck < 1 || ops[1] != 0 || ops[2] != 0 || ops[3] != k ||
            ps != k * size || ops[0] != (size == 4 ? K_COPY4 : K_COPY8))
        return 0;
    for (int32_t j = 1; j < nops; j++)
        for (int32_t c = 0; c < ncheck; c++)
            if (ops[4 * j + 2] == check[c])
                return 0;
    return 1;
}

/*
 * Word layouts into float32 (no byte swap) of 9..16 columns (up to 8 take the point-vector
 * path, pv_rows): the first op copies all k 4-byte words of a point
 * (point_step = 4k) and every later op converts one integer field that lies inside its own
 * output column's word. Then one vectorisable loop per block copies, converts and checks:
 * each word of the block's pattern has a mode (0: bit copy, 1: signed, 2: unsigned integer)
 * and the two shifts that bring its field's bytes down ((w << ls) >> rs, arithmetic for signed).
 * The conversions are C's (round to nearest), as numpy's casts.
 */
static int word_fusable(const int32_t *ops, int32_t nops, int64_t k, int64_t ps)
{
    static const int size[] = {0, 1, 1, 2, 2, 4, 4};
    if (nops < 2 || k > PATTERN_COLS || ops[0] != K_COPY4 || ops[1] != 0 || ops[2] != 0 ||
            ops[3] != k || ps != 4 * k)
        return 0;
    for (int32_t j = 1; j < nops; j++) {
        const int32_t *op = ops + 4 * j;
        int32_t b = op[1] - 4 * op[2];
        if (op[0] < K_INT8 || op[0] > K_UINT32 || op[3] != 1 || op[2] < 0 || op[2] >= k ||
                b < 0 || b + size[op[0]] > 4)
            return 0;
    }
    return 1;
}

static void word_tables(const int32_t *ops, int32_t nops, int64_t k, uint32_t *mode,
                        uint32_t *ls, uint32_t *rs)
{
    static const int size[] = {0, 1, 1, 2, 2, 4, 4};
    for (int64_t j = 0; j < k; j++)
        mode[j] = ls[j] = rs[j] = 0;
    for (int32_t j = 1; j < nops; j++) {
        const int32_t *op = ops + 4 * j;
        int32_t c = op[2], sz = size[op[0]], b = op[1] - 4 * c;
        mode[c] = (op[0] == K_INT8 || op[0] == K_INT16 || op[0] == K_INT32) ? 1 : 2;
        ls[c] = (uint32_t)(32 - 8 * (b + sz));
        rs[c] = (uint32_t)(32 - 8 * sz);
    }
    for (int64_t i = 1; i < BLOCK; i++) {
        memcpy(mode + i * k, mode, (size_t)k * sizeof(uint32_t));
        memcpy(ls + i * k, ls, (size_t)k * sizeof(uint32_t));
        memcpy(rs + i * k, rs, (size_t)k * sizeof(uint32_t));
    }
}

/* copy + convert + check `words` words of whole points; return whether a checked word is bad */
static inline int copy_conv_check_f32(const uint8_t *p, void *o, int64_t words,
                                      const uint32_t *pm, const uint32_t *mode,
                                      const uint32_t *ls, const uint32_t *rs)
{
    uint32_t any = 0;
    uint8_t *d = (uint8_t *)o;
    for (int64_t i = 0; i < words; i++) {
        uint32_t u, t, bs, bu, v;
        memcpy(&u, p + 4 * i, 4);
        any |= (uint32_t)((u & pm[i]) == 0x7f800000u);
        t = u << ls[i];
        float fs = (float)((int32_t)t >> rs[i]), fu = (float)(t >> rs[i]);
        memcpy(&bs, &fs, 4);
        memcpy(&bu, &fu, 4);
        /* mode: 0 copy, 1 signed, 2 unsigned; selected with masks (a branch stops the
           vectoriser) */
        uint32_t keep = (uint32_t)0 - (uint32_t)(mode[i] == 0);
        uint32_t sgn = (uint32_t)0 - (uint32_t)(mode[i] == 1);
        v = (u & keep) | (((bs & sgn) | (bu & ~sgn)) & ~keep);
        memcpy(d + 4 * i, &v, 4);
    }
    return any != 0;
}

/*
 * Rows of a block are decoded straight into their place in the output (row m onwards), then
 * checked; a block with dropped rows is compacted in place (runs of kept rows move down).
 */
#define DEFINE_ROWS(NAME, T, U, OP, BAD, PATTERN, COPY_CHECK, WORD)                       \
static int64_t NAME(const uint8_t *data, int64_t height, int64_t width, int64_t ps,        \
                    int64_t row_step, const int32_t *ops, int32_t nops, const int32_t *check, \
                    int32_t ncheck, int64_t k, T *out)                                      \
{                                                                                          \
    uint8_t bad[BLOCK];                                                                    \
    int pattern = ncheck > 0 && k <= PATTERN_COLS;                                         \
    U pm[pattern ? BLOCK * k : 1];    /* on the stack: at most BLOCK * PATTERN_COLS words */ \
    if (pattern)                                                                           \
        PATTERN(k, check, ncheck, pm);                                                     \
    int fused = pattern && fusable(ops, nops, check, ncheck, k, ps, (int64_t)sizeof(T));   \
    int word = WORD && word_fusable(ops, nops, k, ps);                                     \
    uint32_t wpm[word ? BLOCK * k : 1], wmode[word ? BLOCK * k : 1];                       \
    uint32_t wls[word ? BLOCK * k : 1], wrs[word ? BLOCK * k : 1];                         \
    if (word) {                                                                            \
        word_tables(ops, nops, k, wmode, wls, wrs);                                        \
        if (pattern)                                                                       \
            memcpy(wpm, pm, sizeof(wpm));                                                  \
        else                                                                               \
            memset(wpm, 0, sizeof(wpm));    /* nothing checked: no word is ever bad */     \
    }                                                                                      \
    int64_t m = 0;                                                                         \
    for (int64_t r = 0; r < height; r++) {                                                 \
        const uint8_t *row = data + r * row_step;                                          \
        for (int64_t c0 = 0; c0 < width; c0 += BLOCK) {                                    \
            int64_t cnt = width - c0 < BLOCK ? width - c0 : BLOCK;                         \
            const uint8_t *p = row + c0 * ps;                                              \
            T *o = out + m * k;                                                            \
            int any;                                                                       \
            if (word) {                                                                    \
                any = copy_conv_check_f32(p, o, cnt * k, wpm, wmode, wls, wrs);            \
                if (any)                                                                   \
                    any = BAD(o, k, cnt, pm, check, ncheck, bad);                          \
            } else if (fused) {                                                            \
                any = COPY_CHECK(p, o, cnt * k, pm);                                       \
                for (int32_t j = 1; j < nops; j++)                                         \
                    OP(p, ps, o, k, cnt, ops + 4 * j);                                     \
                if (any)                                                                   \
                    any = BAD(o, k, cnt, pm, check, ncheck, bad);                          \
            } else {                                                                       \
                for (int32_t j = 0; j < nops; j++)                                         \
                    OP(p, ps, o, k, cnt, ops + 4 * j);                                     \
                any = ncheck > 0 && BAD(o, k, cnt, pattern ? pm : NULL, check, ncheck, bad); \
            }                                                                              \
            if (!any) {                                                                    \
                m += cnt;                                                                  \
                continue;                                                                  \
            }                                                                              \
            m += compact(o, k * (int64_t)sizeof(T), cnt, bad);                             \
        }                                                                                  \
    }                                                                                      \
    return m;                                                                              \
}

DEFINE_ROWS(rows_f32, float, uint32_t, op_f32, bad_f32, pattern_f32, copy_check_f32, 1)
DEFINE_ROWS(rows_f32_swap, float, uint32_t, op_f32_swap, bad_f32, pattern_f32, copy_check_f32, 0)
DEFINE_ROWS(rows_f64, double, uint64_t, op_f64, bad_f64, pattern_f64, copy_check_f64, 0)
DEFINE_ROWS(rows_f64_swap, double, uint64_t, op_f64_swap, bad_f64, pattern_f64, copy_check_f64, 0)

/*
 * Point-vector path (float32 output, no byte swap, k <= 8): the first op copies the point's k
 * consecutive 4-byte words (from byte op[1], any point_step) and every later op converts one
 * integer field of at most 2 bytes, or an int32, inside its own output column's word. Each
 * point is one 8-lane vector of 32-bit words: loaded at once (lanes k..7 read the bytes after
 * the words, ignored), its integer words converted in the register, its checked words tested
 * (exponent bits all ones), and stored whole at the next free output row, which advances only
 * past a kept point: NaN rows are dropped in the same pass, without a second one. The store
 * writes lanes k..7 over the first words of the next row, which the next kept point overwrites
 * (or which lie past the kept rows). Points whose 32-byte load or store would leave the buffers
 * (the last few) go through a 32-byte copy on the stack, the same vector code in between.
 * Written with GCC vector types: AVX2 / AVX-512VL ymm, two q registers on NEON, SSE2 pairs.
 */
typedef uint32_t v8u __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
typedef float v8f __attribute__((vector_size(32)));

typedef struct {
    v8u pm;       /* exponent mask on checked words, 0 elsewhere */
    v8u ls, rs;   /* (w << ls) >> rs (arithmetic) brings a field's bytes down, sign-extended */
    v8u um;       /* then & um: all ones (signed), the field's low bits (unsigned) */
    v8i keep;     /* -1: bit copy, 0: converted */
    int conv;     /* any converted word */
} pv_tables;

static int pv_fusable(const int32_t *ops, int32_t nops, int64_t k)
{
    static const int size[] = {0, 1, 1, 2, 2, 4, 4};
    if (nops < 1 || k > 8 || ops[0] != K_COPY4 || ops[2] != 0 || ops[3] != k)
        return 0;
    for (int32_t j = 1; j < nops; j++) {
        const int32_t *op = ops + 4 * j;
        int32_t b = op[1] - ops[1] - 4 * op[2];
        /* uint32 needs an unsigned conversion: the general path */
        if (op[0] < K_INT8 || op[0] > K_INT32 || op[3] != 1 || op[2] < 1 || op[2] >= k ||
                b < 0 || b + size[op[0]] > 4)
            return 0;
    }
    return 1;
}

static void pv_make_tables(const int32_t *ops, int32_t nops, const int32_t *check,
                           int32_t ncheck, pv_tables *t)
{
    static const int size[] = {0, 1, 1, 2, 2, 4, 4};
    uint32_t pm[8] = {0}, ls[8] = {0}, rs[8] = {0}, um[8], keep[8];
    for (int j = 0; j < 8; j++)
        um[j] = keep[j] = ~0u;
    for (int32_t c = 0; c < ncheck; c++)
        if (check[c] >= 0 && check[c] < 8)
            pm[check[c]] = 0x7f800000u;
    t->conv = nops > 1;
    for (int32_t j = 1; j < nops; j++) {
        const int32_t *op = ops + 4 * j;
        int32_t c = op[2], sz = size[op[0]], b = op[1] - ops[1] - 4 * c;
        int sgn = op[0] == K_INT8 || op[0] == K_INT16 || op[0] == K_INT32;
        ls[c] = (uint32_t)(32 - 8 * (b + sz));
        rs[c] = (uint32_t)(32 - 8 * sz);
        um[c] = sgn || sz == 4 ? ~0u : (1u << (8 * sz)) - 1;
        keep[c] = 0;
    }
    memcpy(&t->pm, pm, 32);
    memcpy(&t->ls, ls, 32);
    memcpy(&t->rs, rs, 32);
    memcpy(&t->um, um, 32);
    memcpy(&t->keep, keep, 32);
}

#define PV_INLINE static inline __attribute__((always_inline))
#define PV_EXP 0x7f800000u

/*
 * Lane helpers: pv_any8 (whether any lane is not zero), pv_sel8 (per lane keep ? u : f, keep
 * all ones or zero) and the check accumulator of a group, pv_acc8 / pv_accbad8 (the words
 * masked by their exponent mask, 0 when unchecked; a word is bad when it equals the mask).
 * AVX2 keeps the lanes' unsigned maximum (one op per vector: a masked word never exceeds
 * PV_EXP) and compares once per group; elsewhere each vector's comparison is or-ed in. Both
 * say whether some word equals PV_EXP. Without AVX2 they are macros: x86-64 without AVX
 * would pass 32-byte vectors to functions in a changed ABI (GCC says so at every build).
 */
#if defined(__AVX2__)
PV_INLINE int pv_any8(v8u m)
{
    __m256i x;
    memcpy(&x, &m, 32);
    return !_mm256_testz_si256(x, x);
}

PV_INLINE v8u pv_sel8(v8u keep, v8u u, v8u f)
{
    __m256i k, x, y;
    memcpy(&k, &keep, 32);
    memcpy(&x, &u, 32);
    memcpy(&y, &f, 32);
    x = _mm256_blendv_epi8(y, x, k);
    memcpy(&u, &x, 32);
    return u;
}

PV_INLINE v8u pv_acc8(v8u acc, v8u masked)
{
    __m256i a, x;
    memcpy(&a, &acc, 32);
    memcpy(&x, &masked, 32);
    a = _mm256_max_epu32(a, x);
    memcpy(&acc, &a, 32);
    return acc;
}

#define pv_accbad8(acc) pv_any8((v8u)((acc) == PV_EXP))
#else
#if defined(__ARM_NEON)
#define pv_any8(m) __extension__({                                                         \
        v8u m_ = (m);                                                                      \
        uint32x4_t lo_, hi_;                                                               \
        memcpy(&lo_, &m_, 16);                                                             \
        memcpy(&hi_, (const uint8_t *)&m_ + 16, 16);                                       \
        vmaxvq_u32(vorrq_u32(lo_, hi_)) != 0; })
#else
#define pv_any8(m) __extension__({                                                         \
        v8u m_ = (m);                                                                      \
        uint32_t a_[8];                                                                    \
        memcpy(a_, &m_, 32);                                                               \
        ((a_[0] | a_[1] | a_[2] | a_[3]) | (a_[4] | a_[5] | a_[6] | a_[7])) != 0; })
#endif
#define pv_sel8(keep, u, f) (((u) & (keep)) | ((f) & ~(keep)))
#define pv_acc8(acc, masked) ((acc) | (v8u)((masked) == PV_EXP))
#define pv_accbad8(acc) pv_any8(acc)
#endif

/* the integer words of a loaded vector u converted to float32 in the register: each lane
   shifted left by ls and arithmetically right by rs (sign extension), masked by um, then
   converted; lanes where keep is set stay as loaded */
#define PV_CONVERT8(u, ls, rs, um, keep) do {                                              \
        v8i s_ = ((v8i)((u) << (ls)) >> (v8i)(rs)) & (v8i)(um);                            \
        v8f f_ = __builtin_convertvector(s_, v8f);                                         \
        (u) = pv_sel8((v8u)(keep), (u), (v8u)f_);                                          \
    } while (0)

/* one point: src -> dst (32 bytes each); return whether a checked word is not finite */
PV_INLINE int pv_point(const uint8_t *src, uint8_t *dst, const pv_tables *t, int conv,
                       int checked)
{
    v8u u;
    memcpy(&u, src, 32);
    if (conv)
        PV_CONVERT8(u, t->ls, t->rs, t->um, t->keep);
    int bad = checked ? pv_any8((v8u)((u & t->pm) == PV_EXP)) : 0;
    memcpy(dst, &u, 32);
    return bad;
}

/*
 * Whole points back to back (point_step = 4k, so the words start at byte 0): groups of G
 * points fill V = G * k / 8 vectors exactly (k 6: 4 points in 3 vectors), converted and
 * tested word by word with the lane tables of the group (the point's tables repeated) and
 * stored contiguously at the next free row. A group with a non-finite checked word is done
 * again point by point over its own rows (the kept ones move down). Same bits either way.
 */
#define PV_MAXV 7
#define PV_BLOCK 64   /* a multiple of every group size (1, 2, 4, 8 points) */

typedef struct {
    v8u pm[PV_MAXV], ls[PV_MAXV], rs[PV_MAXV], um[PV_MAXV];
    v8i keep[PV_MAXV];
} pv_group_tables;

static void pv_make_group(const pv_tables *t, int64_t k, int V, pv_group_tables *g)
{
    uint32_t pm[8], ls[8], rs[8], um[8], keep[8], w[5][8 * PV_MAXV];
    memcpy(pm, &t->pm, 32);
    memcpy(ls, &t->ls, 32);
    memcpy(rs, &t->rs, 32);
    memcpy(um, &t->um, 32);
    memcpy(keep, &t->keep, 32);
    for (int i = 0; i < 8 * V; i++) {
        int64_t j = i % k;
        w[0][i] = pm[j];
        w[1][i] = ls[j];
        w[2][i] = rs[j];
        w[3][i] = um[j];
        w[4][i] = keep[j];
    }
    for (int v = 0; v < V; v++) {
        memcpy(&g->pm[v], w[0] + 8 * v, 32);
        memcpy(&g->ls[v], w[1] + 8 * v, 32);
        memcpy(&g->rs[v], w[2] + 8 * v, 32);
        memcpy(&g->um[v], w[3] + 8 * v, 32);
        memcpy(&g->keep[v], w[4] + 8 * v, 32);
    }
}

/* G points of V vectors from src to dst; their masked checked words go into *acc (vectors
   by pointer: no 32-byte vector crosses a function boundary on x86-64 without AVX) */
PV_INLINE void pv_group(const uint8_t *src, uint8_t *dst, const pv_group_tables *g, int V,
                        int conv, int checked, v8u *acc)
{
    for (int v = 0; v < V; v++) {
        v8u u;
        memcpy(&u, src + 32 * v, 32);
        if (conv)
            PV_CONVERT8(u, g->ls[v], g->rs[v], g->um[v], g->keep[v]);
        if (checked)
            *acc = pv_acc8(*acc, u & g->pm[v]);
        memcpy(dst + 32 * v, &u, 32);
    }
}

/* one point from src to dst, its masked checked words into *acc (no test of its own) */
PV_INLINE void pv_point_acc(const uint8_t *src, uint8_t *dst, const pv_tables *t, int conv,
                            int checked, v8u *acc)
{
    v8u u;
    memcpy(&u, src, 32);
    if (conv)
        PV_CONVERT8(u, t->ls, t->rs, t->um, t->keep);
    if (checked)
        *acc = pv_acc8(*acc, u & t->pm);
    memcpy(dst, &u, 32);
}

static inline __attribute__((always_inline)) int64_t pv_rows_impl(
        const uint8_t *data, int64_t height, int64_t width, int64_t ps, int64_t row_step,
        int64_t off, int64_t k, const pv_tables *t, const pv_group_tables *g, int G, int V,
        float *out, int conv, int checked)
{
    int64_t n = height * width, m = 0;
    int64_t in_end = height * row_step;
    int64_t out_end = n * k;   /* floats */
    int per_point = 0;
    for (int64_t r = 0; r < height; r++) {
        const uint8_t *row = data + r * row_step + off;
        int64_t c = 0;
        /* points whose 32-byte load and store stay inside the buffers */
        int64_t safe = width;
        int64_t last_in = in_end - (r * row_step + off) - 32;   /* largest safe c * ps */
        if (last_in < 0)
            safe = 0;
        else if (last_in / ps + 1 < safe)
            safe = last_in / ps + 1;
        int64_t out_safe = out_end < 8 ? 0 : (out_end - 8) / k + 1 - r * width;
        if (out_safe < safe)
            safe = out_safe < 0 ? 0 : out_safe;
        /* blocks of PV_BLOCK points. While the previous block kept every point, a block is
           streamed to rows m.. (no store waits for a check) and tested once at its end; a
           block with a dropped point is done again point by point (its input is in L1), and
           so is the next one, until a block keeps every point again. */
        while (c + PV_BLOCK <= safe) {
            const uint8_t *p = row + c * ps;
            int64_t m0 = m;
            c += PV_BLOCK;
            if (!per_point) {
                v8u acc = {0, 0, 0, 0, 0, 0, 0, 0};
                uint8_t *o = (uint8_t *)(out + m * k);
                if (V > 0)
                    for (int i = 0; i < PV_BLOCK; i += G)
                        pv_group(p + i * ps, o + 4 * k * i, g, V, conv, checked, &acc);
                else
                    for (int i = 0; i < PV_BLOCK; i++)
                        pv_point_acc(p + i * ps, o + 4 * k * i, t, conv, checked, &acc);
                if (!checked || !pv_accbad8(acc)) {
                    m += PV_BLOCK;
                    continue;
                }
            }
            for (int i = 0; i < PV_BLOCK; i++) {
                int bad = pv_point(p + i * ps, (uint8_t *)(out + m * k), t, conv, checked);
                m += !bad;
            }
            per_point = m - m0 != PV_BLOCK;
        }
        for (; c < safe; c++) {
            int bad = pv_point(row + c * ps, (uint8_t *)(out + m * k), t, conv, checked);
            m += !bad;
        }
        for (; c < width; c++) {
            uint8_t a[32] = {0}, b[32];
            int64_t avail = in_end - (r * row_step + off + c * ps);
            memcpy(a, row + c * ps, (size_t)(avail < 32 ? avail : 32));
            int bad = pv_point(a, b, t, conv, checked);
            memcpy(out + m * k, b, (size_t)(4 * k));
            m += !bad;
        }
    }
    return m;
}

#define PV_CALL(G, V, CONV, CHECKED) \
    pv_rows_impl(data, height, width, ps, row_step, off, k, &t, &g, G, V, out, CONV, CHECKED)
#define PV_CHECKED(G, V, CONV) (ncheck ? PV_CALL(G, V, CONV, 1) : PV_CALL(G, V, CONV, 0))
#define PV_CONV(G, V) (t.conv ? PV_CHECKED(G, V, 1) : PV_CHECKED(G, V, 0))

static int64_t pv_rows(const uint8_t *data, int64_t height, int64_t width, int64_t ps,
                       int64_t row_step, const int32_t *ops, int32_t nops,
                       const int32_t *check, int32_t ncheck, int64_t k, float *out)
{
    pv_tables t;
    pv_group_tables g;
    pv_make_tables(ops, nops, check, ncheck, &t);
    int64_t off = ops[1];
    int V = 0;
    if (ps == 4 * k) {   /* whole points back to back: groups of whole vectors */
        V = (int)k;
        while (V % 2 == 0)
            V /= 2;      /* V = k / gcd(k, 8): 1, 3, 5, 7 */
        pv_make_group(&t, k, V, &g);
    }
    int G = V ? 8 * V / (int)k : 0;
    switch (V) {
    case 1: return PV_CONV(G, 1);
    case 3: return PV_CONV(G, 3);
    case 5: return PV_CONV(G, 5);
    case 7: return PV_CONV(G, 7);
    default: return PV_CONV(0, 0);
    }
}

/*
 * Decode height x width points into out ((height * width, k), row-major). prog (int32):
 * [k, out_f64, swap, nops, ncheck, check[ncheck], ops[4 * nops]]: out_f64 1 for float64
 * output (else float32), swap 1 when the cloud's byte order is not the host's, check the
 * output columns that must be finite for a point to be kept (ncheck 0: keep all). Return the
 * number of rows written (the kept points, in order); -1 on bad arguments.
 */
int64_t scaf_pc2_decode(const uint8_t *data, int64_t height, int64_t width, int64_t point_step,
                        int64_t row_step, const int32_t *prog, void *out)
{
    int32_t k = prog[0], out_f64 = prog[1], swap = prog[2], nops = prog[3], ncheck = prog[4];
    const int32_t *check = prog + 5, *ops = prog + 5 + ncheck;
    if (height < 0 || width < 0 || point_step < 0 || row_step < width * point_step ||
            nops < 0 || ncheck < 0 || k <= 0)
        return -1;
    if (!out_f64 && !swap && pv_fusable(ops, nops, k))
        return pv_rows(data, height, width, point_step, row_step, ops, nops, check, ncheck, k,
                       (float *)out);
    if (out_f64)
        return swap ? rows_f64_swap(data, height, width, point_step, row_step, ops, nops,
                                    check, ncheck, k, (double *)out)
                    : rows_f64(data, height, width, point_step, row_step, ops, nops, check,
                               ncheck, k, (double *)out);
    return swap ? rows_f32_swap(data, height, width, point_step, row_step, ops, nops, check,
                                ncheck, k, (float *)out)
                : rows_f32(data, height, width, point_step, row_step, ops, nops, check,
                           ncheck, k, (float *)out);
}
