"""Keep freed memory in the process for reuse instead of handing it back to the kernel after every step.

A training step of the point encoder allocates activations of tens of MB (64 windows x 2 frames x 512 points x
256 channels x 4 bytes = 67 MB each). glibc serves allocations that large with mmap and unmaps them when they
are freed, so every step maps them again and the kernel zeroes every page on first touch: page faults at
tens of thousands per second, and system time that rivals the arithmetic (docs/training.md has the figures).
`retain_freed_memory()` tells glibc to serve every allocation from its heap and never to trim it, so the
next step reuses the same pages. The memory the process holds stays at its peak, which for a training loop
that allocates the same sizes every step is what it needs anyway.

A no-op (returning False) where the C library is not glibc.
"""
from __future__ import annotations

import ctypes
import ctypes.util

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def retain_freed_memory() -> bool:
    """Serve large allocations from the heap and keep freed memory (glibc); True if it took effect."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mallopt returns 1 on success; the trim threshold is an int: 2 GiB - 1 is "never trim" in practice
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def release_freed_memory() -> bool:
    """Hand the C heap's free pages back to the kernel now (glibc malloc_trim(0), every arena); True if
    any was released. For a long-running server after it drops something large (an unloaded model): the
    freed pages would otherwise stay in the process, in the arena of whichever thread allocated them."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        malloc_trim = libc.malloc_trim
    except (OSError, AttributeError):
        return False
    malloc_trim.argtypes, malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    return bool(malloc_trim(0))
