"""The one numba switch of samv3d's compiled kernels (``mapping.kernels``, ``viz.splat_kernels``).

``njit`` is ``numba.njit(cache=True, nogil=True)`` where numba imports (an optional extra) and the
identity otherwise, so a kernel module's functions stay plain Python, its numpy reference path is
what runs, and ``HAVE_NUMBA`` tells callers which one they got. Ground floor: imports nothing of
samv3d.
"""

from __future__ import annotations

__all__ = ["HAVE_NUMBA", "njit"]

try:  # pragma: no cover - exercised where numba is installed
    import numba as _nb

    njit = _nb.njit(cache=True, nogil=True)
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def njit(f):
        return f
