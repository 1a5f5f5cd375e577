"""Hashed-grid radius queries answer as cKDTree does; the frustum cull keeps every frame that sees
a point; an interrupt during the consistency stage never crashes the process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mapping.neighbors import RadiusGrid


def _cloud(rng, n=4000):
    # clustered points (surfaces of a few blobs) plus scattered ones, some exact duplicates
    c = rng.normal(size=(8, 3))
    p = c[rng.integers(0, 8, n)] + 0.05 * rng.normal(size=(n, 3))
    p = np.concatenate([p, rng.uniform(-2, 2, size=(n // 4, 3))])
    return np.concatenate([p, p[:50]])


@pytest.mark.parametrize("r", [0.01, 0.03, 0.2])
def test_nearest_equals_ckdtree(r):
    rng = np.random.default_rng(1)
    P = _cloud(rng)
    Q = np.concatenate([P[::3] + 0.02 * rng.normal(size=(len(P[::3]), 3)), rng.uniform(-3, 3, (2000, 3))])
    Q[::97] = np.nan
    g = RadiusGrid(P, r)
    j = g.nearest(Q)
    ok = np.isfinite(Q[:, 0])
    d, i = cKDTree(P).query(Q[ok], distance_upper_bound=r)
    ref = np.where(np.isfinite(d), i, -1)
    got = j[ok]
    assert (j[~ok] == -1).all()
    assert ((got >= 0) == (ref >= 0)).all()
    both = (got >= 0) & (got != ref)
    # only exact ties in distance may pick another point
    dg = np.linalg.norm(P[got[both]] - Q[ok][both], axis=1)
    dr = np.linalg.norm(P[ref[both]] - Q[ok][both], axis=1)
    np.testing.assert_array_equal(dg, dr)
    assert (got >= 0).sum() > 100  # the test must exercise hits
    # labels of the nearest point, clamped at 0
    lab = rng.integers(-1, 5, len(P))
    np.testing.assert_array_equal(g.nearest_label(Q, lab)[ok][~both], np.where(ref >= 0, np.maximum(lab[ref], 0), 0)[~both])


def test_any_other_excludes_the_frames_own_voxels():
    rng = np.random.default_rng(2)
    P = rng.uniform(0, 1, (3000, 3))
    count = rng.integers(1, 3, len(P))
    only = np.where(count == 1, rng.integers(0, 4, len(P)), -1)
    Q = rng.uniform(-0.1, 1.1, (3000, 3))
    r = 0.05
    g = RadiusGrid(P, r, count, only)
    for f in range(4):
        keep = (count >= 2) | (only != f)
        d, _ = cKDTree(P[keep]).query(Q, distance_upper_bound=r)
        np.testing.assert_array_equal(g.any_other(Q, f), np.isfinite(d))
    # a voxel seen by frame 0 alone supports no mask of frame 0, but supports frame 1's
    g1 = RadiusGrid(np.zeros((1, 3)), 0.1, [1], [0])
    assert not g1.any_other(np.zeros((1, 3)), 0)[0] and g1.any_other(np.zeros((1, 3)), 1)[0]


def test_frustum_cull_keeps_every_frame_that_sees_a_point():
    from mapping.consistency import _frustum_frames
    from samv3d.scene import Cameras, Geometry, look_at

    rng = np.random.default_rng(3)
    H, W = 30, 40
    K = np.array([[40.0, 0, 19.5], [0, 40.0, 14.5], [0, 0, 1]])
    Ts = []
    for _ in range(40):
        eye = rng.uniform(-3, 3, 3)
        Ts.append(look_at(eye, eye + rng.normal(size=3), np.array([0.0, 0.0, 1.0])))
    cams = Cameras(np.repeat(K[None], 40, 0), np.stack(Ts), np.tile([H, W], (40, 1)))
    geo = Geometry(np.ones((40, H, W), np.float32), cams)
    for trial in range(20):
        pts = rng.uniform(-1, 1, (5, 3)) * 0.2 + rng.uniform(-2, 2, 3)
        keep = set(_frustum_frames(geo, pts, skip=-1))
        for gi in range(40):
            uv, z = cams.project(pts, gi)
            u, v = np.rint(uv[:, 0]), np.rint(uv[:, 1])
            sees = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            if sees.any():
                assert gi in keep, (trial, gi)
    assert len(keep) < 40  # and it culls


_CHILD = r"""
import signal, sys, numpy as np
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, whatever the parent ignores
from samv3d.synth import make_scene
from samv3d.scene import Tracks
from mapping.fuse import fuse
from mapping.config import FuseConfig
from mapping.consistency import check_consistency
s = make_scene(views=6, objects=4, seed=1, size=(120, 160))
t = Tracks.from_label_maps(s.labels)
m = fuse(s.scene.geometry, t, s.scene.frames, fuse_config=FuseConfig(voxel_size=0.01))
check_consistency(m, s.scene.geometry, t)  # compiled and warm
print("ready", flush=True)
while True:
    check_consistency(m, s.scene.geometry, t)
"""


def test_interrupt_during_consistency_never_crashes(tmp_path):
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    for delay in (0.05, 0.3, 0.7):
        p = subprocess.Popen([sys.executable, "-c", _CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
        try:
            assert p.stdout.readline().strip() == "ready"
            time.sleep(delay)
            p.send_signal(signal.SIGINT)
            _, err = p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                p.kill()
        # Python ends an uncaught KeyboardInterrupt by re-raising SIGINT (-2); a crash is -11 / -6
        assert p.returncode in (1, -signal.SIGINT) and "KeyboardInterrupt" in err, (delay, p.returncode, err[-500:])


def test_threaded_queries_equal_one_thread(monkeypatch):
    """A large query is cut into pieces for worker threads: the same answers as one kernel call."""
    from concurrent.futures import ThreadPoolExecutor

    import mapping.neighbors as nb

    if not nb.HAVE_NUMBA:
        pytest.skip("threads only on the numba path")
    rng = np.random.default_rng(5)
    P = _cloud(rng, 20000)
    Q = np.concatenate([P + 0.01 * rng.normal(size=P.shape)] * 12)[: 5 * nb._MIN_PIECE + 123]
    Q[::101] = np.nan
    count = rng.integers(1, 3, len(P))
    only = np.where(count == 1, rng.integers(0, 4, len(P)), -1)
    g = RadiusGrid(P, 0.03, count, only)
    lab = rng.integers(-1, 9, len(P))
    with ThreadPoolExecutor(3) as pool:
        monkeypatch.setattr(nb, "_POOL", [(os.getpid(), pool)])
        many = g.nearest(Q), g.any_other(Q, 1), g.nearest_label(Q, lab)
    monkeypatch.setattr(nb, "_POOL", [(os.getpid(), None)])
    one = g.nearest(Q), g.any_other(Q, 1), g.nearest_label(Q, lab)
    for a, b in zip(many, one):
        np.testing.assert_array_equal(a, b)
    assert (one[0] >= 0).sum() > len(Q) // 2


def test_forked_child_gets_its_own_query_pool():
    """A child forked after the pool started has none of its threads: it must make its own
    (else a threaded query would wait forever)."""
    import mapping.neighbors as nb

    if not nb.HAVE_NUMBA or not hasattr(os, "fork"):
        pytest.skip("fork / numba")
    rng = np.random.default_rng(6)
    P = _cloud(rng, 5000)
    Q = np.concatenate([P] * 60)[: 3 * nb._MIN_PIECE]
    g = RadiusGrid(P, 0.03)
    ref = g.nearest(Q)  # starts the parent's pool (with more than one thread)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - child
        os.close(r)
        ok = bool(np.array_equal(g.nearest(Q), ref))
        os.write(w, b"1" if ok else b"0")
        os._exit(0)
    os.close(w)
    deadline = time.time() + 60
    while time.time() < deadline:
        done, _ = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        pytest.fail("the forked child's query hung")
    assert os.read(r, 1) == b"1"


@pytest.mark.parametrize("r", [0.01, 0.07, 0.5])
def test_grid_layout_kernels_equal_numpy(r, monkeypatch):
    """The compiled grid build (cell keys, layout, cell starts, block keys) gives the numpy
    reference's arrays exactly, and so the same table; points outside the cell range raise."""
    import mapping.neighbors as N

    if not N.HAVE_NUMBA:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(3)
    P = _cloud(rng)
    P[:30] = P[30:60]  # exact duplicates: the stable order keeps them in input order
    P[-5:] = [0.0, 0.0, 0.0]
    P[100:110] = -P[100:110] * 3  # negative cells and blocks
    count = rng.integers(1, 4, len(P))
    only = np.where(count == 1, rng.integers(0, 9, len(P)), -1)
    grids = {}
    for k in (True, False):
        monkeypatch.setattr(N, "_BUILD_KERNELS", k)
        grids[k] = RadiusGrid(P, r, count, only)
    a, b = grids[True], grids[False]
    for name in ("order", "_pts", "_count", "_only", "_cstart", "_tab"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(a, name).dtype == getattr(b, name).dtype, name
    nb = len(b._cstart)
    assert nb > 10 and b._cstart[-1, 64] == len(P) and (np.diff(b._cstart.reshape(-1)) >= 0).all()
    Q = P[::7] + 0.3 * r * rng.normal(size=(len(P[::7]), 3))
    np.testing.assert_array_equal(a.nearest(Q), b.nearest(Q))
    # nearest_label: the one-pass kernel gives the numpy lookup's labels (negative ones as 0)
    lab = rng.integers(-1, 9, len(P))
    want = np.where(b.nearest(Q) >= 0, np.maximum(lab[np.maximum(b.nearest(Q), 0)], 0), 0)
    assert (want > 0).sum() > 100 and (want == 0).sum() > 10
    for k in (True, False):
        monkeypatch.setattr(N, "_BUILD_KERNELS", k)
        got = a.nearest_label(Q, lab)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, want)
    for k in (True, False):
        monkeypatch.setattr(N, "_BUILD_KERNELS", k)
        assert RadiusGrid(np.zeros((0, 3)), r).nearest(Q[:4]).tolist() == [-1] * 4
        for bad in (np.nan, np.inf, 1e9):
            Pb = P.copy()
            Pb[7, 1] = bad
            with pytest.raises(ValueError, match="2\\^21 cells"):
                RadiusGrid(Pb, r)
