"""The C allocator's settings for a samv3d process: freed memory is kept for reuse.

glibc's malloc hands large blocks back to the kernel when they are freed (``munmap`` above its
mmap threshold, heap trimming below it), so the next frame's, stage's or call's arrays of the same
sizes come back as fresh pages: each is faulted in and zeroed by the kernel again. samv3d's
stages allocate and free arrays of a few MB per frame (label maps, per-frame vote tables, lifted
points), and the kernel's page clearing was 9 % of a fusion's CPU samples (``perf``, the 7-Scenes
kitchen, 30 frames). :func:`keep_freed_memory` raises the thresholds so that blocks up to 32 MB
come from the heap and the heap is not trimmed; blocks above 32 MB are still mapped and returned.
On the kitchen, ``samv3d map`` then spent 1.4-1.5 instead of 2.2-3.0 s in the kernel (0.24-0.26 M
instead of 0.51-0.53 M page faults), 16.0-16.8 instead of 17.8 s of CPU in all, for a peak RSS
of 1.52-1.56 instead of 1.36-1.54 GB (2 cores at load 4-5, two runs each; the outputs are the
same bytes).

The settings are the process's own, so only entry points that own the process call this (the
``samv3d`` command); importing samv3d as a library changes nothing. Results do not depend on it:
where memory comes from changes no value. Ground floor: imports nothing of samv3d.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["keep_freed_memory"]

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

#: blocks up to this size come from the heap (glibc's largest mmap threshold on 64-bit: half of
#: its 64 MB heap size)
MMAP_THRESHOLD = 32 << 20
#: the heap is trimmed only when this much is free at its top (mallopt takes an int)
TRIM_THRESHOLD = (1 << 31) - 1
#: the heap grows by at least this much (fewer brk calls)
TOP_PAD = 64 << 20

_USER_SET = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")


def keep_freed_memory() -> bool:
    """Set glibc's malloc to keep freed blocks for reuse (see the module docstring).

    Does nothing, and returns False, off Linux / glibc, when ``SAMV3D_MALLOC=default`` is set, or
    when the user tuned malloc themselves (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``,
    ``MALLOC_TOP_PAD_`` or a ``glibc.malloc`` entry in ``GLIBC_TUNABLES``: theirs win). Returns
    True when all three settings were made.
    """
    if not sys.platform.startswith("linux") or os.environ.get("SAMV3D_MALLOC", "").strip().lower() == "default":
        return False
    if any(v in os.environ for v in _USER_SET) or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    ok &= mallopt(_M_TOP_PAD, TOP_PAD) == 1
    return bool(ok)
