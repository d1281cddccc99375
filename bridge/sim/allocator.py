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

Kept freed memory fragments, though: the Parquet row groups' buffers (MBs,
allocated and freed every few dozen steps among long-lived small objects) left
holes that glibc cannot trim from the top, and a run's peak grew by 15-35 MiB
(docs/performance.md, "A run's memory"). So a run may give the free pages back
after each row group (:func:`give_back_freed_heap`, glibc's ``malloc_trim``), and
does once its resident memory has grown past the level of the last give-back by
:data:`GIVE_BACK_GROWTH`. Giving them back after every group cost more than the
steps in between save: the next group faults the same pages in again (the default
city: 262,000 page faults against 37,000 without giving back, and 9.2-9.8 s
against 8.5 s for the run), while a steady working set does not raise the peak.
"""

from __future__ import annotations

import ctypes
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
_trim = None  # glibc's malloc_trim, once retain_freed_heap took effect


def retain_freed_heap(limit: int = DEFAULT_LIMIT) -> bool:
    """Keep up to ``limit`` freed bytes in the heap; True when it took effect."""
    global _applied, _trim
    if _applied is not None:
        return _applied == limit
    if not sys.platform.startswith("linux") or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return False
    try:
        # glibc's soname, not find_library: that runs ldconfig in a subprocess (~2 ms)
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has neither the name nor mallopt)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    if mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) != 1 or mallopt(M_TRIM_THRESHOLD, limit) != 1:
        return False
    _applied = int(limit)
    trim = getattr(libc, "malloc_trim", None)
    if trim is not None:
        trim.argtypes = (ctypes.c_size_t,)
        trim.restype = ctypes.c_int
        _trim = trim
    return True


#: [bytes] how far resident memory grows past its level at the last give-back before
#: the next one: with 4 MiB a default city run gave back 8 times in 90 row groups and
#: peaked 252 MiB (248 when giving back after every group, 264-267 never)
GIVE_BACK_GROWTH = 4 << 20
_resident_at_give_back = 0  # [bytes] resident memory just before the last give-back


def _resident_bytes() -> int:
    with open("/proc/self/statm", encoding="ascii") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def give_back_freed_heap(growth: int | None = GIVE_BACK_GROWTH) -> bool:
    """Return the heap's free pages to the OS, where :func:`retain_freed_heap` keeps
    them (glibc's ``malloc_trim(0)``, which also releases whole free pages inside
    the heap), once resident memory has grown more than ``growth`` bytes past its
    level before the last give-back (so the first call always gives back; None:
    whatever the growth); True when it did. Nothing where the heap is not retained."""
    global _resident_at_give_back
    if _trim is None:
        return False
    resident = _resident_bytes()
    if growth is not None and resident <= _resident_at_give_back + growth:
        return False
    _trim(0)
    _resident_at_give_back = resident
    return True


__all__ = ["DEFAULT_LIMIT", "GIVE_BACK_GROWTH", "give_back_freed_heap", "retain_freed_heap"]
