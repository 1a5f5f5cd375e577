"""samv3d.jit.preload: kernels loaded from numba's cache ahead of their first call, nothing
compiled, helpers only other kernels call left out, a stop event honoured."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("numba")

REPO = Path(__file__).resolve().parents[1]


def _run(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=REPO,
                       env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.strip()


def test_preload_loads_cached_kernels_and_compiles_nothing():
    # a first process calls the kernels (compiled and cached, or loaded from the cache)
    _run("""
        import numpy as np
        from samv3d.io.register import register_depth
        K = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
        register_depth(np.full((24, 32), 1.5), K, K, np.eye(4), (24, 32))
    """)
    out = _run("""
        import threading
        from samv3d import jit
        from samv3d.io import register
        n = jit.preload(["samv3d.io.register"])
        ks = [register._lift_valid, register._project_front, register._splat_min]
        print(n, all(len(k.overloads) >= 1 for k in ks), sum(sum(k._cache_misses.values()) for k in ks))
        stop = threading.Event(); stop.set()
        print(jit.preload(["mapping.kernels"], stop))
    """)
    first, second = out.splitlines()
    n, loaded, misses = first.split()
    assert int(n) >= 3 and loaded == "True" and misses == "0"
    assert second == "0"


def test_entry_kernels_leave_out_kernel_only_helpers():
    import mapping.kernels as mk
    from samv3d.jit import _entry_kernels

    names = {d.py_func.__name__ for d in _entry_kernels(mk)}
    assert "_insert" in names and "_pt_add_frame" in names  # called from Python
    assert "_slot" not in names and "_uf_find" not in names  # only ever called from kernels
