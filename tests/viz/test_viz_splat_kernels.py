"""The compiled splat kernels (viz.splat_kernels) give the numpy reference's bits."""

import numpy as np
import pytest

import viz.splat as S
from samv3d.camera import project
from samv3d.scene import Cameras
from viz import splat_kernels as K

pytestmark = pytest.mark.skipif(not K.available(), reason="numba not installed")


def _cloud(n, seed):
    rng = np.random.default_rng(seed)
    uv = np.c_[rng.uniform(-30, 110, n), rng.uniform(-30, 90, n)]
    z = rng.uniform(-0.5, 4.0, n)
    z[:50] = 1.0            # equal depths: ties by index
    uv[50:100] = uv[:50]    # same pixel, same depth
    z[100:110] = np.nan
    uv[110:120, 0] = np.inf
    uv[120:130, 1] = np.nan
    z[130:140] = 1e-7       # nearer than ``near``
    return uv, z, rng


@pytest.mark.parametrize("seed", [0, 1])
def test_splat_kernel_equals_numpy(seed, monkeypatch):
    n = 4000
    uv, z, rng = _cloud(n, seed)
    fps = [rng.uniform(0.2, 6.0, n), 2.5, 40.0, np.where(rng.random(n) < 0.02, np.nan, rng.uniform(0.5, 20, n))]
    ks = [1, 3, rng.integers(1, 20, n)]
    cases = [dict(footprint=f) for f in fps] + [dict(k=k) for k in ks] + [dict(footprint=fps[0], index_bits=20)]
    for kw in cases:
        monkeypatch.setattr(S, "_KERNELS", True)
        a = S.splat(uv, z, (60, 80), **kw)
        monkeypatch.setattr(S, "_KERNELS", False)
        b = S.splat(uv, z, (60, 80), **kw)
        assert (a >= 0).mean() > 0.1
        np.testing.assert_array_equal(a, b, err_msg=str({k: np.shape(v) for k, v in kw.items()}))
    with pytest.raises(ValueError, match=">= 1"):
        S.splat(uv, z, (60, 80), k=0)


def test_project_cull_equals_camera_project():
    rng = np.random.default_rng(2)
    xyz = np.c_[rng.uniform(-4, 4, 5000), rng.uniform(-3, 3, 5000), rng.uniform(-1, 6, 5000)]
    xyz[:10] = np.nan
    T = np.eye(4)
    a = 0.3
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [0.1, -0.2, 0.5]
    Km = np.array([[80.3, 0.7, 41.2], [0, 79.1, 29.8], [0, 0, 1]])
    for P in (xyz, xyz.astype(np.float32)):
        keep, uv, z = K.project_cull(P, Km, T, (60, 80), 17)
        uv0, z0 = project(Km, T, P)
        with np.errstate(invalid="ignore"):
            inside = (z0 > 0) & np.isfinite(z0) & (uv0[:, 0] > -17) & (uv0[:, 0] < 97) & (uv0[:, 1] > -17) & (uv0[:, 1] < 77)
        assert 0.2 < inside.mean() < 0.9
        np.testing.assert_array_equal(keep, np.flatnonzero(inside))
        np.testing.assert_array_equal(uv, uv0[inside])
        np.testing.assert_array_equal(z, z0[inside])


def test_render_points_same_with_and_without_kernels(monkeypatch):
    rng = np.random.default_rng(4)
    n = 20_000
    xyz = np.c_[rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 5, n)].astype(np.float32)
    ids = rng.integers(-1, 12, n).astype(np.int32)
    cams = Cameras(np.array([[[70.0, 0, 40], [0, 70, 30], [0, 0, 1]]]), np.eye(4)[None], np.array([[60, 80]]))
    for kw in (dict(voxel_size=0.03), dict(voxel_size=0.03, mode="shaded", splat_scale=1.5), dict(point_size=3)):
        monkeypatch.setattr(S, "_KERNELS", True)
        a = S.render_points(xyz, cams, 0, ids=ids, **kw)
        monkeypatch.setattr(S, "_KERNELS", False)
        b = S.render_points(xyz, cams, 0, ids=ids, **kw)
        assert (a.ids != 0).mean() > 0.3
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    # no ids (-1 where drawn), colours given, every point in view (nothing culled)
    cols = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    near = xyz[(np.abs(xyz[:, 0]) < 0.5) & (np.abs(xyz[:, 1]) < 0.4) & (xyz[:, 2] > 2)]
    for pts, c in ((xyz, cols), (near, cols[: len(near)]), (near, None)):
        monkeypatch.setattr(S, "_KERNELS", True)
        a = S.render_points(pts, cams, 0, colors=c, voxel_size=0.03)
        monkeypatch.setattr(S, "_KERNELS", False)
        b = S.render_points(pts, cams, 0, colors=c, voxel_size=0.03)
        assert (a.ids == -1).mean() > 0.05
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


def test_landing_pixels_kernel_equals_numpy(monkeypatch):
    rng = np.random.default_rng(11)
    H, W, M = 40, 60, 5000
    uv = rng.uniform(-3, 63, (M, 2))
    uv[::50] = np.nan
    z = rng.uniform(0.5, 3.0, M)
    z[::77] = np.inf
    D = np.full((H, W), np.inf)
    cx = np.floor(uv[:, 0] + 0.5)
    cy = np.floor(uv[:, 1] + 0.5)
    ok = np.isfinite(cx) & (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
    D[cy[ok][::2].astype(int), cx[ok][::2].astype(int)] = z[ok][::2]  # some points at the drawn depth
    D[rng.random((H, W)) < 0.1] = 1.0
    got = {}
    for k in (True, False):
        monkeypatch.setattr(S, "_KERNELS", k)
        got[k] = [S._landing_pixels(uv, z, D, a, r) for a, r in ((0.0, 1e-6), (0.01, 0.0), (0.0, 0.0))]
    for a, b in zip(got[True], got[False]):
        np.testing.assert_array_equal(a, b)
    assert got[False][0].sum() > 100


@pytest.mark.parametrize("seed", [3, 4])
def test_trim_edges_kernel_equals_numpy(seed, monkeypatch):
    rng = np.random.default_rng(seed)
    H, W, M = 50, 70, 3000
    uv = np.c_[rng.uniform(-2, 72, M), rng.uniform(-2, 52, M)]
    z = rng.choice([1.0, 1.02, 2.5, 4.0], M) + rng.uniform(0, 0.005, M)
    z[::97] = np.nan
    index = np.full((H, W), -1, np.int64)
    pix = rng.integers(0, H * W, 2 * H * W // 3)
    index.reshape(-1)[pix] = rng.integers(0, M, len(pix))
    index[0, :] = rng.integers(0, M, W)  # drawn border rows: neighbours outside the image
    got = {}
    for k in (True, False):
        monkeypatch.setattr(S, "_KERNELS", k)
        got[k] = [S.trim_edges(index, uv, z, tol) for tol in (0.05, 0.5, 0.0)]
    for a, b in zip(got[True], got[False]):
        np.testing.assert_array_equal(a, b)
    assert (got[False][0] != index).sum() > 50


def test_project_cull_only_keeps_the_selected_points():
    rng = np.random.default_rng(5)
    xyz = np.c_[rng.uniform(-4, 4, 5000), rng.uniform(-3, 3, 5000), rng.uniform(-1, 6, 5000)]
    Km = np.array([[80.3, 0.7, 41.2], [0, 79.1, 29.8], [0, 0, 1]])
    only = rng.random(5000) < 0.6
    keep, uv, z = K.project_cull(xyz, Km, np.eye(4), (60, 80), 17)
    k2, uv2, z2 = K.project_cull(xyz, Km, np.eye(4), (60, 80), 17, only)
    sel = only[keep]
    assert 0.5 < sel.mean() < 0.7 and len(keep) > 1000
    np.testing.assert_array_equal(k2, keep[sel])
    np.testing.assert_array_equal(uv2, uv[sel])
    np.testing.assert_array_equal(z2, z[sel])
    with pytest.raises(ValueError, match="only has"):
        K.project_cull(xyz, Km, np.eye(4), (60, 80), 17, only[:10])


def test_render_points_only_is_the_subset_render(monkeypatch):
    """``only=`` renders the selected points as the subset alone renders (its index bits, its
    colours and ids), with and without the kernels, for a pinhole and an orthographic camera."""
    from viz.camera import OrthoCamera

    rng = np.random.default_rng(6)
    n = 20_000
    xyz = np.c_[rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 5, n)].astype(np.float32)
    ids = rng.integers(-1, 12, n).astype(np.int32)
    cols = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    cams = Cameras(np.array([[[70.0, 0, 40], [0, 70, 30], [0, 0, 1]]]), np.eye(4)[None], np.array([[60, 80]]))
    ortho = OrthoCamera(np.eye(4), 15.0, 40.0, 30.0, (60, 80))
    # a subset whose size needs fewer index bits than the whole cloud (14 vs 15): the picture
    # must be the subset's own
    only = xyz[:, 2] > 2.8
    assert int(np.count_nonzero(only) - 1).bit_length() < int(n - 1).bit_length()
    for k in (True, False):
        monkeypatch.setattr(S, "_KERNELS", k)
        for cam in (cams, ortho):
            for kw in (dict(voxel_size=0.03), dict(voxel_size=0.03, mode="shaded", splat_scale=1.5), dict(point_size=3)):
                a = S.render_points(xyz, cam, 0, colors=cols, ids=ids, only=only, **kw)
                b = S.render_points(xyz[only], cam, 0, colors=cols[only], ids=ids[only], **kw)
                assert (a.ids != 0).mean() > 0.3
                for x, y in zip(a, b):
                    np.testing.assert_array_equal(x, y)
        # every point selected: the whole cloud's render
        a = S.render_points(xyz, cams, 0, colors=cols, ids=ids, only=np.ones(n, bool), voxel_size=0.03)
        b = S.render_points(xyz, cams, 0, colors=cols, ids=ids, voxel_size=0.03)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


def test_render_points_only_uses_the_subsets_index_bits(monkeypatch):
    """Pairs of points on one pixel whose depths differ by 1.5 depth quanta of the subset's
    z-buffer keys (14 index bits, 48 depth bits) but by 0.75 of the whole cloud's (15 / 47): the
    nearer (later) point of every pair wins only with the subset's bits, which ``only=`` uses."""
    H, W, f = 60, 80, 70.0
    cams = Cameras(np.array([[[f, 0, 40], [0, f, 30], [0, 0, 1]]]), np.eye(4)[None], np.array([[H, W]]))
    zmin, zmax = 1.0, 5.0
    delta = 1.5 * (zmax - zmin) / (2.0**48 - 1)
    px = np.array([(u, v) for u in range(4, 76, 4) for v in range(4, 56, 4)], float)[:300]
    pairs = []
    for (u, v), z in zip(px, np.random.default_rng(7).uniform(2.0, 4.0, len(px))):
        for zz in (z, z - delta):
            pairs.append([(u - 40) * zz / f, (v - 30) * zz / f, zz])
    ends = [[(1 - 40) * zmin / f, (58 - 30) * zmin / f, zmin], [(1 - 40) * zmax / f, (58 - 30) * zmax / f, zmax]]
    out = np.tile([[50.0, 50.0, 1.0]], (9000 - len(pairs) - 2, 1))  # in the subset, out of view
    rest = np.tile([[0.0, 0.0, 3.0]], (11_000, 1))  # not in the subset: would hide every pair
    xyz = np.concatenate([pairs, ends, out, rest])
    only = np.arange(len(xyz)) < 9000
    ids = np.r_[np.tile([1, 2], len(px)), np.full(len(xyz) - 2 * len(px), 3)].astype(np.int32)
    for k in (True, False):
        monkeypatch.setattr(S, "_KERNELS", k)
        ref = S.render_points(xyz[only], cams, 0, ids=ids[only], point_size=1, fill_holes=False)
        assert (ref.ids == 2).sum() == len(px) and (ref.ids == 1).sum() == 0
        got = S.render_points(xyz, cams, 0, ids=ids, point_size=1, fill_holes=False, only=only)
        for x, y in zip(got, ref):
            np.testing.assert_array_equal(x, y)


def _index_image(rng, H=60, W=80, M=4000):
    """A splat-like index image: patches of near and far points, empty pixels, pinholes."""
    z = np.where(rng.random(M) < 0.5, rng.uniform(1.0, 1.05, M), rng.uniform(2.0, 2.1, M))
    z[::211] = np.nan
    index = np.full((H, W), -1, np.int64)
    for _ in range(40):
        y, x = rng.integers(0, H), rng.integers(0, W)
        h, w = rng.integers(2, 15, 2)
        index[y : y + h, x : x + w] = rng.integers(0, M, (min(h, H - y), min(w, W - x)))
    index[rng.random((H, W)) < 0.08] = -1  # pinholes
    far = rng.random((H, W)) < 0.05
    index[far] = np.flatnonzero(z > 1.5)[rng.integers(0, 100, far.sum())]  # far points through near ones
    return index, z


@pytest.mark.parametrize("seed", [8, 9, 10])
def test_hole_kernels_equal_numpy(seed, monkeypatch):
    """fill_pinholes (with tol), close_holes and _enclosed: the kernels give the numpy bits."""
    rng = np.random.default_rng(seed)
    index, z = _index_image(rng)
    got = {}
    for k in (True, False):
        monkeypatch.setattr(S, "_KERNELS", k)
        hit = index >= 0
        D = np.where(hit, z[np.maximum(index, 0)], np.inf).astype(np.float32)
        got[k] = ([S.fill_pinholes(index, z, mn, tol) for mn, tol in ((6, 0.1), (3, 0.1), (6, 0.0), (1, 5.0))]
                  + [S.close_holes(index, z, tol, a) for tol, a in ((0.1, 25), (0.1, 4), (0.5, 100))]
                  + [S._enclosed(~hit, D, 0.1, 30), S._enclosed(~hit | (D > 1.5), D, 0.1, 200)])
    for i, (a, b) in enumerate(zip(got[True], got[False])):
        assert a.dtype == b.dtype, i
        np.testing.assert_array_equal(a, b, err_msg=str(i))
    # the cases change pixels (so the comparison means something)
    assert (got[False][0] != index).sum() > 20 and (got[False][4] != index).sum() > 20 and got[False][7].sum() > 5
    # an image nothing changes comes back as is
    monkeypatch.setattr(S, "_KERNELS", True)
    full = np.zeros((10, 10), np.int64)
    assert S.fill_pinholes(full, np.ones(1), 6, 0.1) is full
