"""The consistency kernels give the bits of their numpy references: a frame's lifted depth equals
``Cameras.unproject_depth``, a mask crop's voxel keys equal ``np.unique`` of the packed keys."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.consistency_kernels import crop_voxel_keys, lift_frame
from samv3d.scene import Cameras
from samv3d.synth import make_scene


def _cameras(rng, n=3, H=37, W=53):
    K = np.array([[60.0, 0.0, 26.3], [0.0, 58.5, 18.1], [0.0, 0.0, 1.0]])
    T = []
    for _ in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, rng.normal(size=3)
        T.append(M)
    return Cameras(np.stack([K] * n), np.stack(T), [(H, W)] * n)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_lift_frame_equals_unproject_depth(dtype):
    rng = np.random.default_rng(3)
    cams = _cameras(rng)
    for f in range(len(cams)):
        d = rng.uniform(0.2, 4.0, (37, 53)).astype(dtype)
        d[rng.random(d.shape) < 0.1] = 0
        d[rng.random(d.shape) < 0.05] = np.nan
        d[0, :3] = [np.inf, -1.0, -np.inf]
        a, b = lift_frame(cams, d, f), cams.unproject_depth(d, f)
        assert a.dtype == b.dtype == np.float64
        np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))  # bits, NaNs included


def test_lift_frame_on_a_synthetic_scene():
    s = make_scene(views=3, objects=3, seed=2, size=(60, 80))
    g = s.scene.geometry
    for f in range(len(g)):
        np.testing.assert_array_equal(lift_frame(g.cameras, g.depth[f], f).view(np.int64),
                                      g.cameras.unproject_depth(g.depth[f], f).view(np.int64))


def test_crop_voxel_keys_equal_the_numpy_reference():
    rng = np.random.default_rng(4)
    cams = _cameras(rng, n=1)
    d = rng.uniform(0.2, 4.0, (37, 53))
    d[rng.random(d.shape) < 0.2] = 0
    pw = cams.unproject_depth(d, 0)
    for voxel in (0.01, 0.05, 0.3):
        for y0, x0, h, w in ((0, 0, 37, 53), (5, 7, 10, 20), (30, 40, 7, 13), (3, 3, 0, 0)):
            c = rng.random((h, w)) < 0.6
            pts = pw[y0 : y0 + h, x0 : x0 + w][c]
            g = np.floor(pts[np.isfinite(pts[:, 0])] / voxel).astype(np.int64) + (1 << 20)
            ref = np.unique((g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2])
            got = crop_voxel_keys(pw, y0, x0, c, voxel)
            assert got.dtype == np.int64
            np.testing.assert_array_equal(got, ref)
    with pytest.raises(ValueError, match="2\\^21"):
        crop_voxel_keys(pw, 0, 0, np.ones((37, 53), bool), 1e-7)


def test_mask_overlap_equals_numpy(monkeypatch):
    """A mask crop against a frame's projection labels: the compiled pass gives the numpy
    reference's pixel count, own-object overlap, per-object overlaps and finite points (in
    raster order)."""
    import mapping.consistency_kernels as CK

    rng = np.random.default_rng(12)
    H, W, n_lab = 40, 60, 9
    proj = rng.integers(0, n_lab, (H, W)).astype(np.int32)
    proj[:, :10] = 0
    pw = rng.normal(size=(H, W, 3))
    pw[rng.random((H, W)) < 0.2, 0] = np.nan
    pw[rng.random((H, W)) < 0.05, 1] = np.nan  # only x decides finiteness
    cases = [(3, 5, rng.random((20, 30)) < 0.6, 4), (0, 0, np.ones((H, W), bool), 1),
             (10, 40, np.zeros((5, 5), bool), 2), (39, 59, np.ones((1, 1), bool), 3)]
    for y0, x0, crop, oid in cases:
        got = CK.mask_overlap(pw, proj, y0, x0, crop, oid, n_lab)
        monkeypatch.setattr(CK, "HAVE_NUMBA", False)
        ref = CK.mask_overlap(pw, proj, y0, x0, crop, oid, n_lab)
        monkeypatch.setattr(CK, "HAVE_NUMBA", True)
        assert got[:2] == ref[:2]
        np.testing.assert_array_equal(got[2], ref[2])
        np.testing.assert_array_equal(got[3], ref[3])
        assert got[2].dtype == np.int64 and got[3].dtype == np.float64 and got[3].shape[1:] == (3,)
    # the first case's numbers, by hand
    y0, x0, crop, oid = cases[0]
    lab = proj[y0 : y0 + 20, x0 : x0 + 30][crop]
    m, inter, others, pts = CK.mask_overlap(pw, proj, y0, x0, crop, oid, n_lab)
    assert m == crop.sum() > 200 and inter == (lab == oid).sum() > 10
    assert others[oid] == 0 and others[0] == 0 and others.sum() == ((lab > 0) & (lab != oid)).sum()
    assert len(pts) == np.isfinite(pw[y0 : y0 + 20, x0 : x0 + 30][crop][:, 0]).sum() < m
