"""Process allocator setting for CPU inference and training: keep freed tensor memory.

torch's CPU tensors come from ``malloc``. glibc serves blocks above its mmap threshold
(128 KB at start, adapting up to 32 MB) with fresh ``mmap`` pages and gives them back on
``free``, so every large activation of every frame is page-faulted and zeroed by the kernel
again: a lunar-preset forward took about 110,000 minor faults and 0.25 s of system time
per frame (``bench/model.py`` prints the counts). Raising the mmap and trim thresholds makes
freed blocks stay in the heap and be reused by the next frame (about 0 faults and 0.015 s).
The price is that the process keeps its peak heap (the frame's peak, reached every frame
anyway) instead of returning it between frames.

Only glibc has ``mallopt``; elsewhere :func:`retain_freed_memory` does nothing and says so.
"""
import ctypes
import ctypes.util
import os
import platform

M_TRIM_THRESHOLD = -1   # glibc malloc.h
M_MMAP_THRESHOLD = -3

#: Blocks below this come from the heap (and are reused); larger ones are still mmapped.
MMAP_THRESHOLD = 256 << 20
#: Free memory at the heap's top above this is returned to the system.
TRIM_THRESHOLD = 512 << 20
#: Set to ``0`` to leave the allocator at glibc's defaults.
ENV = 'SCAFUSION_RETAIN_FREED_MEMORY'


def retain_freed_memory(mmap_threshold: int = MMAP_THRESHOLD,
                        trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Raise glibc's mmap/trim thresholds for this process; return whether they were set.

    Idempotent; affects allocations made after the call. Off when the environment sets
    ``SCAFUSION_RETAIN_FREED_MEMORY=0`` or the C library is not glibc.
    """
    if os.environ.get(ENV, '1').strip() in ('0', 'false', 'no', 'off'):
        return False
    if platform.libc_ver()[0] != 'glibc':
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok_mmap = mallopt(M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok_trim = mallopt(M_TRIM_THRESHOLD, int(trim_threshold)) == 1
    return ok_mmap and ok_trim
