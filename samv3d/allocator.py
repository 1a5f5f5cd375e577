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

The settings are the process's own and last as long as it does (the heap is never handed back),
so only a one-shot command that owns its process sets them: ``samv3d map`` run from the shell (not
``samv3d.cli.main([...])`` called from Python, not ``view`` nor ``map --view`` (servers) nor ``map-batch``,
whose scenes report their own peak memory). Importing or calling samv3d as a library changes
nothing. Results do not depend on it: where memory comes from changes no value. Ground floor:
imports nothing of samv3d but its errors.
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

#: SAMV3D_MALLOC values: "keep" (the default) sets them, "default" keeps glibc's
_CHOICES = ("keep", "default")


def _user_tuned() -> bool:
    """Whether the user tuned glibc's malloc themselves (any ``MALLOC_*`` variable, e.g.
    ``MALLOC_ARENA_MAX`` or ``MALLOC_TOP_PAD_``, or a ``glibc.malloc`` tunable)."""
    return any(k.startswith("MALLOC_") for k in os.environ) or (
        "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", ""))


def keep_freed_memory() -> bool:
    """Set glibc's malloc to keep freed blocks for reuse (see the module docstring).

    Does nothing, and returns False, off Linux / glibc, with ``SAMV3D_MALLOC=default``, or when
    the user tuned malloc themselves (any ``MALLOC_*`` variable or a ``glibc.malloc`` entry in
    ``GLIBC_TUNABLES``: theirs win). Returns True when all three settings were made; the first
    one glibc refuses stops it (the others are then not made). Raises
    :class:`samv3d.errors.InputError` for another ``SAMV3D_MALLOC`` value.
    """
    choice = os.environ.get("SAMV3D_MALLOC", "keep").strip().lower() or "keep"
    if choice not in _CHOICES:
        from samv3d.errors import InputError

        raise InputError(f"SAMV3D_MALLOC must be one of {', '.join(_CHOICES)}, got {os.environ['SAMV3D_MALLOC']!r}")
    if choice == "default" or not sys.platform.startswith("linux") or _user_tuned():
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    for param, value in ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_TOP_PAD, TOP_PAD)):
        if mallopt(param, value) != 1:
            return False
    return True
