"""The geometric segmenter's compiled kernels give the numpy reference's bits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from samv3d.segment import geometric as G
from samv3d.segment import kernels as K
from samv3d.segment.voxel_graph import VoxelGraph

pytestmark = pytest.mark.skipif(not K.HAVE_NUMBA, reason="numba not installed: only the numpy path runs")


@pytest.fixture(scope="module")
def noisy_scene():
    """A synthetic room with Kinect-like depth noise (ragged boundaries, scattered voxels)."""
    from samv3d.synth import make_scene

    s = make_scene(views=4, objects=4, seed=5, size=(96, 128)).scene
    rng = np.random.default_rng(1)
    d = s.geometry.depth
    noisy = np.where(d > 0, d + rng.normal(size=d.shape).astype(np.float32) * 0.003 * d * d, d)
    noisy[:, ::7, ::11] = 0.0  # holes
    return dataclasses.replace(s.geometry, depth=noisy.astype(np.float32)), s.frames.images


def _same(a, b, name=""):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name


@pytest.mark.parametrize("M, size, threads", [(20000, 0.02, "1"), (120000, 0.005, "3")])
def test_voxel_graph_kernel_matches_numpy(monkeypatch, M, size, threads):
    # (120 k points in 5 mm voxels: over 2^15 voxels, so the neighbour walks run in pieces on
    # three threads)
    monkeypatch.setenv("SAMV3D_THREADS", threads)
    rng = np.random.default_rng(0)
    xyz = np.concatenate([rng.uniform(0, 0.3, (M // 2, 3)), rng.normal(0.5, 0.05, (M // 2, 3))])
    lab = rng.uniform(0, 100, (M, 3)).astype(np.float32)
    sigma = rng.uniform(1e-3, 5e-3, M)
    view = rng.normal(size=(M, 3))
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    a = VoxelGraph.build(xyz, lab, sigma, view, size, kernel=False)
    b = VoxelGraph.build(xyz, lab, sigma, view, size, kernel=True)
    assert len(a.edges) > 0 and (M < 100000 or len(a.keys) > 1 << 15)
    for f in dataclasses.fields(VoxelGraph):
        _same(getattr(a, f.name), getattr(b, f.name), f.name)


def test_half_neighbours_wants_sorted_keys():
    with pytest.raises(ValueError):
        K.half_neighbours(np.array([5, 3], np.int64), np.array([[0, 0, 1]]))


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_frame_masks_kernel_matches_numpy(noisy_scene, stride):
    geometry, images = noisy_scene
    cfg = G.GeometricConfig(stride=stride)
    graph, noise, s, lo, vs = G._voxel_graph(geometry, cfg, images, None)
    seg, segments, up = G._structure(graph, geometry, cfg, True, vs)
    obj = G._objects(graph, seg, segments, up, cfg, True, vs, {})
    ids = G._assign_ids(obj, seg, segments, cfg)
    a = G._frame_masks(geometry, graph, ids, noise, s, lo, vs, False, kernel=False)
    b = G._frame_masks(geometry, graph, ids, noise, s, lo, vs, False, kernel=True)
    assert list(a._crops) == list(b._crops) and len(a._crops) > 0
    for key, ca in a._crops.items():
        cb = b._crops[key]
        assert (ca.y0, ca.x0) == (cb.y0, cb.x0), key
        _same(ca.mask, cb.mask, key)



@pytest.mark.parametrize("kernel", [True, False])
def test_frame_masks_same_whatever_the_threads(noisy_scene, monkeypatch, kernel):
    # the frames' label maps are made on worker threads: the crops (their order included) are
    # those of one thread
    geometry, images = noisy_scene
    cfg = G.GeometricConfig(stride=2)
    graph, noise, s, lo, vs = G._voxel_graph(geometry, cfg, images, None)
    seg, segments, up = G._structure(graph, geometry, cfg, True, vs)
    obj = G._objects(graph, seg, segments, up, cfg, True, vs, {})
    ids = G._assign_ids(obj, seg, segments, cfg)
    out = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("SAMV3D_THREADS", threads)
        out[threads] = G._frame_masks(geometry, graph, ids, noise, s, lo, vs, False, kernel=kernel)
    a, b = out["1"], out["3"]
    assert list(a._crops) == list(b._crops) and len({f for _, f in a._crops}) == len(geometry)
    for key, ca in a._crops.items():
        cb = b._crops[key]
        assert (ca.y0, ca.x0) == (cb.y0, cb.x0), key
        _same(ca.mask, cb.mask, key)

def test_grid_components_match_scipy(monkeypatch):
    from samv3d.segment import voxel_graph as VG

    rng = np.random.default_rng(2)
    for M, span in ((1, 3), (50, 6), (3000, 30), (3000, 12)):
        ijk = rng.integers(0, span, (M, 3))  # duplicates included (coarse-grid patches have them)
        n_k, lab_k = VG.voxel_components(ijk)
        monkeypatch.setattr(K, "HAVE_NUMBA", False)
        n_n, lab_n = VG.voxel_components(ijk)
        monkeypatch.setattr(K, "HAVE_NUMBA", True)
        assert n_k == n_n
        _same(lab_k, lab_n)


def test_tag_components_match_scipy():
    from samv3d.segment.structure import _components

    rng = np.random.default_rng(3)
    xyz = rng.uniform(0, 0.4, (6000, 3))
    g = VoxelGraph.build(xyz, np.zeros((6000, 3), np.float32), np.full(6000, 1e-3), np.tile([0.0, 0, 1], (6000, 1)), 0.02)
    for p in (0.05, 0.3, 0.7, 1.0):
        tag = np.where(rng.random(len(g)) < p, rng.integers(0, 3, len(g)), -1)
        lab = K.tag_components(g.edges, tag)
        for t in range(3):  # each tag's components as scipy finds them on its own
            sel = tag == t
            ref = _components(len(g), g.edges, sel)
            mine = np.where(sel, lab, -1)
            assert ((mine >= 0) == (ref >= 0)).all()
            # the same partition, in the same order of first voxel
            _, a = np.unique(mine[sel], return_inverse=True)
            _same(a.reshape(-1), ref[sel])


def test_plane_scores_match_numpy():
    rng = np.random.default_rng(4)
    P, N = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    n_h = rng.normal(size=(40, 3))
    d_h = rng.normal(size=40) * 0.1
    thr = rng.uniform(0.01, 0.5, 500)
    cnt = rng.integers(1, 9, 500)
    D, A = P @ n_h.T, N @ n_h.T
    dist = np.abs(D + d_h)
    inl = (dist < thr[:, None]) & ((dist < 0.5 * thr[:, None]) | (np.abs(A) > 0.9))
    ref = (inl * cnt[:, None]).sum(0)
    assert ref.min() < ref.max()
    _same(K.plane_scores(D, A, d_h, thr, 0.5, 0.9, cnt), ref)


def test_local_support_kernel_matches_numpy(monkeypatch):
    from samv3d.segment.structure import local_support

    rng = np.random.default_rng(5)
    M = 40000
    xy = rng.uniform(0, 1.5, (M, 2))
    z = 0.01 * np.sin(3 * xy[:, 0]) + rng.normal(size=M) * 0.002
    z[:3000] += rng.uniform(0.02, 0.1, 3000)  # things on it
    xyz = np.c_[xy, z]
    g = VoxelGraph.build(xyz, np.zeros((M, 3), np.float32), np.full(M, 1e-3), np.tile([0.0, 0, 1], (M, 1)), 0.02)
    seg = np.where(np.abs(g.mean[:, 2]) < 0.015, 0, -1)
    segment = {"normal": [0.0, 0.0, 1.0], "offset": 0.0}
    a = local_support(g, seg, 0, segment)
    monkeypatch.setattr(K, "HAVE_NUMBA", False)
    b = local_support(g, seg, 0, segment)
    assert np.isfinite(a[0]).sum() > 100 and np.isnan(a[0]).any()
    for x, y in zip(a, b):
        _same(x, y)


def test_free_edge_terms_match_numpy():
    from samv3d.segment.objects import edge_features

    rng = np.random.default_rng(6)
    M = 30000
    xyz = rng.uniform(0, 0.5, (M, 3))
    lab = rng.uniform(0, 100, (M, 3)).astype(np.float32)
    view = rng.normal(size=(M, 3))
    g = VoxelGraph.build(xyz, lab, np.full(M, 1e-3), view, 0.02)
    free = rng.random(len(g)) < 0.8
    e, conv, dcol, ndot = K.free_edge_terms(g, free, 0.5)
    e_ref = g.edges[free[g.edges[:, 0]] & free[g.edges[:, 1]]]
    c_ref, d_ref = edge_features(g, e_ref, 0.5)
    _same(e, e_ref)
    _same(conv, c_ref)
    _same(dcol, d_ref)
    _same(ndot, np.einsum("ij,ij->i", g.normal[e_ref[:, 0]], g.normal[e_ref[:, 1]]))


def test_stable_argsort_matches_numpy():
    rng = np.random.default_rng(7)
    w = np.round(rng.uniform(-2, 2, 50000), 3)  # many ties
    w[:50] = 0.0
    w[50:100] = -0.0
    w[100:110] = np.nan
    w[110:120] = np.inf
    w[120:130] = -np.inf
    _same(K.stable_argsort(w), np.argsort(w, kind="stable"))
    v = rng.uniform(0, 2, 100000) ** 2  # the FH weights' range
    _same(K.stable_argsort(v), np.argsort(v, kind="stable"))
    _same(K.stable_argsort(np.zeros(0)), np.argsort(np.zeros(0), kind="stable"))


def test_atom_pairs_match_numpy():
    rng = np.random.default_rng(8)
    na, m = 300, 20000
    A, B = rng.integers(0, na, m), rng.integers(0, na, m)
    B[:5000] = A[:5000]  # inner edges
    conv = rng.normal(size=m)
    concave = conv < -0.2
    pair, ne, ncc, sconv, n_in, s_in, s2_in = K.atom_pairs(A, B, conv, concave, na)
    cross = A != B
    lo, hi = np.minimum(A[cross], B[cross]), np.maximum(A[cross], B[cross])
    pair_r, pinv = np.unique(lo * na + hi, return_inverse=True)
    _same(pair, pair_r)
    _same(ne, np.bincount(pinv, minlength=len(pair_r)))
    _same(ncc, np.bincount(pinv, weights=concave[cross], minlength=len(pair_r)))
    _same(sconv, np.bincount(pinv, weights=conv[cross], minlength=len(pair_r)))
    _same(n_in, np.bincount(A[~cross], minlength=na))
    _same(s_in, np.bincount(A[~cross], weights=conv[~cross], minlength=na))
    _same(s2_in, np.bincount(A[~cross], weights=conv[~cross] ** 2, minlength=na))


def test_ray_probe_labels_a_pixel_moved_off_its_voxel_by_noise():
    """A fronto-parallel plane of voxels at 1.005 m (one voxel thick, 1 cm voxels, id 7). Depth
    moved 1.2 cm farther (into the empty voxel behind it) still finds the plane half a voxel at a
    time along the ray (within one voxel: noise 0), with 3 sigma of 3 cm too; 5 cm farther is
    beyond both reaches and stays unlabelled."""
    H, W, f = 24, 32, 40.0
    xn = (np.arange(W) - (W - 1) / 2) / f
    yn = (np.arange(H) - (H - 1) / 2) / f
    wfc = np.eye(4)
    lo = np.array([-1.0, -1.0, 0.0])
    vs = 0.01
    z0 = 1.005
    P = np.stack(np.broadcast_arrays(xn[None, :] * z0, yn[:, None] * z0, np.full((H, W), z0)), -1).reshape(-1, 3)
    fi = np.unique(np.floor((P - lo) / vs).astype(np.int64), axis=0)
    keys = np.sort(((fi[:, 0] + K._OFF) << 42) | ((fi[:, 1] + K._OFF) << 21) | (fi[:, 2] + K._OFF))
    h = K.voxel_hash(keys)
    vid = np.full(len(keys), 7, np.int64)

    def labels(dz, noise):
        depth = np.full((H, W), z0 + dz, np.float32)
        return K.frame_labels(depth, xn, yn, wfc, lo, vs, h, vid, 1, noise, 8)[0][2:-2, 2:-2]  # rays that stay over the plane

    assert (labels(0.0, 0.0) == 7).all()
    assert (labels(0.012, 0.0) == 7).all()
    assert (labels(0.012, 0.01) == 7).all()  # 3 sigma = 3 cm at 1 m: six half-voxel steps
    assert (labels(0.05, 0.0) == 0).all() and (labels(0.05, 0.01) == 0).all()
    assert K.ray_steps(np.array([1.0, 1.0, 3.0]), np.array(0.0), vs).tolist() == [2, 2, 2]
    assert K.ray_steps(np.array([1.0, 2.0]), 3 * 0.0015, vs).tolist() == [2, 4]
