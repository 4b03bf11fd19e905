/*
 * Replays a trace of C-kernel calls recorded on x86 (test/test_native_aarch64.py) against the
 * kernels built for another target (aarch64 under qemu-user), so that Python need not run
 * there. The kernels are called with the argument types their ctypes signatures give (the
 * generated dispatch.c, scaf_replay_call); the buffers start with the bytes they held before
 * the first call and are passed as pointers into them.
 *
 * Usage: replay TRACE OUT. Prints "vector_path <sparse kernels> <decoder>" on stdout.
 *
 * TRACE (little-endian, every number 8 bytes):
 *   "SCAFRPL1", nbuf, ncall;
 *   nbuf x (nbytes, the bytes, zero-padded to a multiple of 8);
 *   ncall x (function index, nargs, nargs x (kind, a, b)):
 *     kind 0: the integer a (a double's bits for a double argument);  kind 1: buffer a's address + b bytes;  kind 2: NULL.
 * OUT: ncall return values (int64), then every buffer's final bytes, in order.
 */
#include <inttypes.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define MAX_ARGS 24

int64_t scaf_replay_call(int64_t fn, const int64_t *args, int64_t nargs, int *ok);
const char *scaf_vector_path(void);
const char *scaf_pc2_vector_path(void);

static int read_u64(FILE *f, uint64_t *v) {
    return fread(v, sizeof(*v), 1, f) == 1;
}

static int fail(const char *what) {
    fprintf(stderr, "replay: %s\n", what);
    return 1;
}

int main(int argc, char **argv) {
    if (argc != 3) return fail("usage: replay TRACE OUT");
    printf("vector_path %s %s\n", scaf_vector_path(), scaf_pc2_vector_path());
    fflush(stdout);
    FILE *f = fopen(argv[1], "rb");
    if (!f) return fail("cannot open the trace");
    char magic[8];
    uint64_t nbuf, ncall;
    if (fread(magic, 1, 8, f) != 8 || memcmp(magic, "SCAFRPL1", 8) || !read_u64(f, &nbuf) ||
            !read_u64(f, &ncall))
        return fail("not a trace");
    uint8_t **buf = calloc(nbuf ? nbuf : 1, sizeof(*buf));
    uint64_t *size = calloc(nbuf ? nbuf : 1, sizeof(*size));
    int64_t *ret = calloc(ncall ? ncall : 1, sizeof(*ret));
    if (!buf || !size || !ret) return fail("out of memory");
    for (uint64_t i = 0; i < nbuf; i++) {
        if (!read_u64(f, &size[i])) return fail("truncated buffer header");
        const uint64_t padded = (size[i] + 7) / 8 * 8;
        buf[i] = aligned_alloc(64, (padded + 63) / 64 * 64 + 64);
        if (!buf[i]) return fail("out of memory");
        if (fread(buf[i], 1, padded, f) != padded) return fail("truncated buffer");
    }
    for (uint64_t c = 0; c < ncall; c++) {
        uint64_t fn, nargs;
        int64_t args[MAX_ARGS];
        if (!read_u64(f, &fn) || !read_u64(f, &nargs) || nargs > MAX_ARGS)
            return fail("bad call header");
        for (uint64_t a = 0; a < nargs; a++) {
            uint64_t kind, x, y;
            if (!read_u64(f, &kind) || !read_u64(f, &x) || !read_u64(f, &y))
                return fail("truncated call");
            if (kind == 0) {
                args[a] = (int64_t)x;
            } else if (kind == 1) {
                if (x >= nbuf || y > size[x]) return fail("pointer outside the buffers");
                args[a] = (int64_t)(intptr_t)(buf[x] + y);
            } else if (kind == 2) {
                args[a] = 0;
            } else {
                return fail("bad argument kind");
            }
        }
        int ok = 0;
        ret[c] = scaf_replay_call((int64_t)fn, args, (int64_t)nargs, &ok);
        if (!ok) {
            fprintf(stderr, "replay: call %" PRIu64 ": unknown function %" PRIu64
                    " or wrong argument count %" PRIu64 "\n", c, fn, nargs);
            return 1;
        }
    }
    fclose(f);
    FILE *o = fopen(argv[2], "wb");
    if (!o) return fail("cannot write the output");
    if (ncall && fwrite(ret, sizeof(*ret), ncall, o) != ncall) return fail("write failed");
    for (uint64_t i = 0; i < nbuf; i++)
        if (size[i] && fwrite(buf[i], 1, size[i], o) != size[i]) return fail("write failed");
    if (fclose(o)) return fail("write failed");
    return 0;
}
