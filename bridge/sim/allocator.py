"""Keep freed heap memory in the process instead of handing it back to the OS.

glibc returns the top of the heap to the OS whenever more than
M_TRIM_THRESHOLD bytes of it are free (dynamically ~2x the mmap threshold,
at most 64 MB). A step of a large scene allocates its measure columns afresh
(a 1,000-agent dense frame: 14 float32 columns of 1 M pairs, 56 MB) and frees
them when the sinks are done, so with the default every step faults its pages
in again. Measured on the 2-core machine (``bridge.benchmarks.engine.
pairs_per_second``, two alternating runs each): all measures on the dense frame
15.1-16.0 M pairs/s with this, 11.0-11.3 M without (page faults 68k vs 280k);
the 10k-agent highway step (200k pairs, 0.8 MB columns, which glibc's dynamic
threshold already keeps) is unchanged within noise (47-57 ms either way; see
docs/performance.md). The cost: up to ``limit`` bytes of freed memory stay
resident.

The service's entry points (the ``risknet`` command, campaign workers) call
:func:`retain_freed_heap` once; the library itself never does (importing
risknet leaves the allocator as the application set it). A MALLOC_TRIM_THRESHOLD_
in the environment wins, and on other C libraries this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# glibc's mallopt parameter numbers (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
# Setting either turns off glibc's dynamic mmap threshold, so both are set: blocks
# up to 32 MB (glibc's largest mmap threshold on 64-bit) come from the heap, whose
# freed top is kept up to ``limit`` bytes. With the trim threshold alone, every
# block over 128 kB would be mmapped and unmapped again: more faults, not fewer.
MMAP_THRESHOLD = 32 << 20  # [bytes]
DEFAULT_LIMIT = 1 << 30  # [bytes]

_applied: int | None = None


def retain_freed_heap(limit: int = DEFAULT_LIMIT) -> bool:
    """Keep up to ``limit`` freed bytes in the heap; True when it took effect."""
    global _applied
    if _applied is not None:
        return _applied == limit
    if not sys.platform.startswith("linux") or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    if mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) != 1 or mallopt(M_TRIM_THRESHOLD, limit) != 1:
        return False
    _applied = int(limit)
    return True


__all__ = ["DEFAULT_LIMIT", "retain_freed_heap"]
