"""glibc's malloc told to keep the memory one request frees for the next.

By default glibc returns a freed block above its mmap threshold (128 KiB at first) straight to
the kernel, and trims the heap's free top once it passes twice that threshold. A request moves
a few MB at a time (the body, the points, the voxelizer's arrays), so every request took fresh
pages from the kernel and paid a page fault for each 4 KiB of them: about 1,900 faults and 2 ms
of the voxelize stage a KITTI frame (docs/performance.md). With blocks up to 32 MiB (glibc's
largest mmap threshold) served from the heap, and the heap trimmed only when more than 256 MiB
of it lies free, the next request reuses the same pages.

The cost: the process keeps the memory of its largest request (the heap part, up to 256 MiB
free) instead of handing it back between requests. Blocks over 32 MiB, as a 2M-point cloud's
biggest arrays are, still go back at once.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

MMAP_THRESHOLD = 32 << 20  # bytes; glibc caps it here on 64-bit systems
TRIM_THRESHOLD = 256 << 20  # bytes
# mallopt's parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# An operator's own setting of either wins (glibc reads these at start-up).
OPERATOR_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def retain_freed_memory() -> bool:
    """Set both thresholds for this process -> True; False, changing nothing, where the C
    library is not glibc (no mallopt) or the operator set MALLOC_MMAP_THRESHOLD_ or
    MALLOC_TRIM_THRESHOLD_."""
    if any(name in os.environ for name in OPERATOR_ENV):
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # glibc's own symbol: musl has a mallopt that does nothing
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
                and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
