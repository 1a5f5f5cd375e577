"""The compiled fusion kernels (numba) give the same bits as the numpy reference, and fusion
works without numba."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mapping import kernels
from mapping.config import FuseConfig, LiftConfig
from mapping.fuse import fuse

needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba not installed (samv3d[fast])")
REPO = Path(__file__).resolve().parents[2]


def _same_maps(a, b):
    for name in ("xyz", "rgb", "instance", "score", "offsets"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for k in a.point_attrs:
        np.testing.assert_array_equal(a.point_attrs[k], b.point_attrs[k], err_msg=k)
    assert [o.id for o in a.objects] == [o.id for o in b.objects]
    for oa, ob in zip(a.objects, b.objects):
        assert oa.frames == ob.frames and oa.score == ob.score and oa.meta == ob.meta
    fa = {k: v for k, v in a.meta["fuse"].items() if not k.startswith("time")}
    fb = {k: v for k, v in b.meta["fuse"].items() if not k.startswith("time")}
    assert fa == fb


@needs_numba
@pytest.mark.parametrize("consistent", [True, False])
def test_numba_fusion_is_bit_identical_to_numpy(synth_small, consistent):
    from samv3d.scene import Tracks

    sc = synth_small.scene
    tracks = Tracks.from_label_maps(sc.labels, consistent=consistent)
    cfg = FuseConfig(voxel_size=0.01)
    a = fuse(sc.geometry, tracks, sc.frames, LiftConfig(), cfg.replace(kernel="numpy"))
    b = fuse(sc.geometry, tracks, sc.frames, LiftConfig(), cfg.replace(kernel="numba"))
    assert a.n_objects >= 3
    _same_maps(a, b)


@needs_numba
def test_numba_fusion_is_bit_identical_to_numpy_with_imperfect_masks(synth_small):
    # eroded / dilated / dropped masks: near misses, dilated rims and the extension (mapping.missed)
    from samv3d.synth import degrade_masks

    sc = synth_small.scene
    cfg = FuseConfig(voxel_size=0.01)
    tr = degrade_masks(sc.labels, 3)
    a = fuse(sc.geometry, tr, sc.frames, LiftConfig(), cfg.replace(kernel="numpy"))
    b = fuse(sc.geometry, tr, sc.frames, LiftConfig(), cfg.replace(kernel="numba"))
    assert a.meta["fuse"]["grown"]["grown"] > 0 and a.meta["lift"]["mask_dilated_rim"] > 0
    _same_maps(a, b)


@needs_numba
def test_hash_ids_and_neighbours_match_sorted_lookup():
    rng = np.random.default_rng(0)
    from mapping.fuse import _OFFS26, pack_keys

    h = kernels.VoxelHash(capacity=16)  # grows several times
    seen: dict[int, int] = {}
    for _ in range(6):
        g = rng.integers(-40, 40, (500, 3))
        k = np.unique(pack_keys(g))
        ids = h.insert(k)
        for kk, i in zip(k.tolist(), ids.tolist()):
            assert seen.setdefault(kk, i) == i
    assert h.n == len(seen) and sorted(seen.values()) == list(range(len(seen)))
    keys = np.array(list(seen), np.int64)
    np.testing.assert_array_equal(h.lookup(keys), np.array(list(seen.values())))
    assert (h.lookup(pack_keys(np.array([[500, 500, 500]]))) == -1).all()
    from mapping.fuse import unpack_keys

    vkeys = np.empty(h.n, np.int64)
    vkeys[list(seen.values())] = list(seen)  # keys by id
    nb = kernels.VoxelBlocks(vkeys).neighbours(keys[:50])
    for r in range(50):
        for j, off in enumerate(_OFFS26):
            q = int(pack_keys(unpack_keys(keys[r : r + 1]) + off)[0])
            assert nb[r, j] == seen.get(q, -1)


@needs_numba
def test_reduce_matches_numpy():
    from mapping.fuse import _reduce

    rng = np.random.default_rng(1)
    k = rng.integers(0, 300, 2000)
    w = rng.normal(size=(9, 2000))
    ka, wa = _reduce(k, w, "numpy")
    kb, wb = _reduce(k, w, "numba")
    np.testing.assert_array_equal(ka, kb)
    np.testing.assert_array_equal(wa, wb)


def test_fusion_without_numba_takes_the_numpy_path():
    # numba made unimportable: "auto" falls back to numpy, "numba" names the extra, fusion runs
    code = """
import sys; sys.modules["numba"] = None
from samv3d.synth import make_scene
from samv3d.scene import Tracks
from mapping.config import FuseConfig, LiftConfig
from mapping.fuse import fuse, resolve_kernel
from mapping import kernels
assert not kernels.available() and resolve_kernel("auto") == "numpy"
try:
    resolve_kernel("numba")
    raise SystemExit("no error")
except ImportError as e:
    assert "samv3d[fast]" in str(e)
sc = make_scene(views=2, objects=3, seed=0, size=(60, 80)).scene
m = fuse(sc.geometry, Tracks.from_label_maps(sc.labels), sc.frames, LiftConfig(), FuseConfig(voxel_size=0.02))
print(m.n_objects, m.n_points)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         env={**__import__("os").environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0, out.stderr
    n_obj, n_pts = map(int, out.stdout.split())
    assert n_obj >= 2 and n_pts > 100


def test_kernel_option_is_validated():
    with pytest.raises(ValueError, match="kernel"):
        FuseConfig(kernel="cuda")


def _random_batch(rng, M, K, frames, overlap):
    from mapping.lift import LiftedPoints

    # points in raster-like runs (neighbours share voxels), some covered by 0, 1 or 2 masks
    xyz = (np.cumsum(rng.normal(scale=0.004, size=(M, 3)), axis=0) + rng.normal(scale=0.02, size=(M, 3))).astype(np.float32)
    nm = rng.choice([0, 1, 2] if overlap else [0, 1], size=M, p=[0.3, 0.5, 0.2] if overlap else [0.4, 0.6])
    mt = np.concatenate([np.sort(rng.choice(K, n, replace=False)) for n in nm]).astype(np.int32)
    ptr = np.r_[0, np.cumsum(nm)].astype(np.int64)
    sc = rng.uniform(0.5, 1, K).astype(np.float32)
    prim = np.array([mt[a] if b > a else -1 for a, b in zip(ptr[:-1], ptr[1:])], np.int32)
    return LiftedPoints(
        xyz=xyz, rgb=rng.integers(0, 256, (M, 3)).astype(np.uint8), frame=np.sort(rng.integers(0, frames, M)).astype(np.int32),
        pixel=np.zeros((M, 2), np.int32), depth=np.ones(M, np.float32), conf=rng.uniform(0.1, 2, M).astype(np.float32),
        weight=rng.uniform(0.05, 1, M).astype(np.float32), labelled=rng.random(M) > 0.1, mask_ptr=ptr, mask_track=mt,
        mask_score=sc[mt], primary_track=prim, primary_score=np.where(prim >= 0, sc[np.maximum(prim, 0)], 0).astype(np.float32),
        track_ids=np.arange(1, K + 1, dtype=np.int64), sizes=np.array([[4, 4]] * frames), report={})


@needs_numba
@pytest.mark.parametrize("overlap,frames", [(False, 1), (True, 1), (False, 3), (True, 2)])
def test_reduce_batch_kernel_matches_numpy(overlap, frames):
    from mapping.fuse import reduce_batch

    pts = _random_batch(np.random.default_rng(frames + 2 * overlap), 5000, 6, frames, overlap)
    a = reduce_batch(pts, 0.01, True, 0.5, "numpy")
    b = reduce_batch(pts, 0.01, True, 0.5, "numba")
    assert len(a.voxel_keys) > 100 and a.pair_sums.shape[1] > len(a.voxel_keys)
    for f in ("voxel_keys", "masked", "voxel_sums", "pair_voxel", "pair_label", "pair_sums", "track_frame_counts"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.n_points == b.n_points and all((x == y).all() for x, y in zip(a.present, b.present))


def _same_votes(a, b):
    for f in ("voxel_keys", "masked", "voxel_sums", "pair_voxel", "pair_label", "pair_sums", "track_frame_counts"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.n_points == b.n_points and len(a.present) == len(b.present)
    assert all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(a.present, b.present))
    assert a.near == b.near


@needs_numba
@pytest.mark.parametrize("case", ["exact", "imperfect", "soft", "no_conf", "stride", "no_masks", "noisy"])
def test_frame_pass_matches_the_points_reduction(synth_small, case):
    # the compiled per-frame pass (depth pixels + track map -> pairs) against the reference:
    # the frame's lifted points reduced by reduce_batch on the numpy path
    from mapping.fuse import reduce_batch, reduce_frame
    from mapping.lift import lift_frames
    from samv3d.scene import Tracks
    from samv3d.synth import degrade_masks

    sc = synth_small.scene
    geo = sc.geometry
    tracks = Tracks.from_label_maps(sc.labels, consistent=True)
    lcfg = LiftConfig()
    use_conf, frames = True, sc.frames
    if case == "imperfect":
        tracks = degrade_masks(sc.labels, 3)
    elif case == "soft":
        lcfg = LiftConfig(boundary_soft_px=3.0)
    elif case == "no_conf":
        use_conf, frames = False, None
    elif case == "stride":
        lcfg = LiftConfig(pixel_stride=2, boundary_mode="drop", boundary_erosion_px=1)
    elif case == "no_masks":
        tracks = None
    elif case == "noisy":  # noisy depth with holes, a confidence map
        import dataclasses

        rng = np.random.default_rng(5)
        d = geo.depth * (1 + rng.normal(scale=0.003, size=geo.depth.shape))
        d[rng.random(d.shape) < 0.05] = 0
        geo = dataclasses.replace(geo, depth=d, confidence=rng.uniform(0.2, 1.5, d.shape).astype(np.float32))
    n_near = 0
    for px in lift_frames(geo, tracks, frames, lcfg, points=False):
        a = reduce_batch(px.points(), 0.01, use_conf, 0.5, "numpy")
        b = reduce_frame(px, 0.01, use_conf, 0.5, "numba")
        assert a.pair_sums.shape[1] > 100
        _same_votes(a, b)
        n_near += a.near is not None
    assert n_near > 0 if case == "imperfect" else True


@needs_numba
@pytest.mark.parametrize("seed", [0, 1])
def test_mask_fit_kernel_matches_numpy(synth_small, seed):
    # the silhouette step counts of exact and degraded (eroded / dilated / dropped) masks, with
    # invalid depth; the code map as uint16 and as float32 (many masks)
    import cv2

    from mapping.lift import _fit_counts
    from samv3d.synth import degrade_masks

    sc = synth_small.scene
    rng = np.random.default_rng(seed)
    tr = degrade_masks(sc.labels, 3 + seed)
    for f in range(len(sc.geometry)):
        code = tr.label_map(f).astype(np.uint16)
        d = sc.geometry.depth[f] * (1 + rng.normal(scale=0.01, size=code.shape)).astype(np.float32)
        valid = rng.random(code.shape) > 0.05
        for c in (code, code.astype(np.float32)):
            n = int(c.max())
            near = cv2.dilate(c, np.ones((7, 7), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
            dist = np.minimum(cv2.distanceTransform((c > 0).astype(np.uint8), cv2.DIST_C, 3), 4)
            a = kernels.fit_counts(c, near, dist, d, valid, 0.02, 3, n)
            b = _fit_counts(c.astype(np.int64), near.astype(np.int64), dist.astype(np.int64), d, valid, 0.02, 3, n)
            assert a[0].sum() + a[1].sum() + a[2].sum() > 50
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y)


def _random_rows(rng, n_vox=400, n_codes=7, n_sig=5):
    from mapping.fuse import BackgroundRows, InstanceRows

    # instance rows sorted by (voxel, code), weights with many ties (and zeros); background
    # rows sorted by (voxel, signature)
    ik = np.unique(rng.integers(0, n_vox, 1500) * 64 + rng.integers(1, n_codes + 1, 1500))
    iv, ic = ik // 64, ik % 64
    P = rng.normal(size=(9, len(ik)))
    P[0] = rng.integers(0, 5, len(ik)) * 0.25
    bk = np.unique(rng.integers(0, n_vox, 900) * 64 + rng.integers(0, n_sig + 1, 900))
    bg = BackgroundRows(bk // 64, bk % 64, rng.integers(0, 4, len(bk)) * 0.25 + rng.random(len(bk)) * (rng.random(len(bk)) < 0.3))
    member = rng.random((n_sig + 1, n_codes + 1)) < 0.6
    return InstanceRows(iv, ic, P), bg, member


@needs_numba
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_winners_kernel_matches_numpy(seed):
    from mapping.fuse import _winners

    inst, bg, member = _random_rows(np.random.default_rng(seed))
    a = _winners(inst, bg, member, 410, 0.4, "numpy")
    b = _winners(inst, bg, member, 410, 0.4, "numba")
    assert (a.label >= 0).sum() > 50 and (a.label < 0).sum() > 50
    for f in a._fields:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


@needs_numba
def test_plane_offsets_kernel_matches_numpy():
    from mapping.fuse import VoxelVotes, _plane_offsets

    rng = np.random.default_rng(5)
    pts = _random_batch(rng, 6000, 4, 1, False)
    pts.xyz[:, 2] *= 0.05  # near-planar patches (planes fit), plus noise off them
    acc = {k: VoxelVotes(0.004, kernel=k) for k in ("numpy", "numba")}
    for a in acc.values():
        a.add(pts)
    n = acc["numpy"].n
    assert n == acc["numba"].n and n > 500
    np.testing.assert_array_equal(acc["numpy"].vkey[:n], acc["numba"].vkey[:n])
    cen = acc["numpy"].centroids.copy()
    cen[rng.random(n) < 0.05] = np.nan
    lab = rng.choice([-1, 0, 1], n, p=[0.05, 0.9, 0.05])
    vox = rng.choice(n, 400, replace=False)
    query = cen[vox] + rng.normal(scale=0.002, size=(400, 3))
    d = [_plane_offsets(a, cen, lab, vox, lab[vox], query) for a in acc.values()]
    assert np.isfinite(d[0]).sum() > 50 and np.isnan(d[0]).sum() > 20
    np.testing.assert_array_equal(d[0], d[1])


@needs_numba
@pytest.mark.parametrize("flush", [300, 12000])
def test_pair_table_matches_the_sorted_table_over_consolidations(flush):
    # many frames with changing mask sets, consolidating every frame or every ~10 frames:
    # background-only voxels collapse (some later get instance votes; with the rarer flushes
    # they collect > 9 signatures, so the collapsed sums take numpy's pairwise order), the
    # table compacts; rows and sums stay bit-identical
    import copy

    from mapping.fuse import BG_FLAG, VoxelVotes, _split_rows, reduce_batch

    rng = np.random.default_rng(7)
    acc = {k: VoxelVotes(0.01, True, 0.5, kernel=k) for k in ("numpy", "numba")}
    for a in acc.values():
        a.flush_rows = flush
    acc["numba"].pairs = kernels.PairTable(capacity=16)  # grows (and rehashes) with rows in the chunk
    for f in range(40):
        pts = _random_batch(rng, 800, 5, 1, f % 3 == 0)
        pts.frame[:] = f
        pts.xyz[:] = pts.xyz[rng.permutation(len(pts))] * 0.5
        # the frame's mask set: some tracks absent; the first 300 points (a wall 1 m away, seen
        # by every frame) covered by no mask but in the last frame (background votes only)
        drop = ((f >> np.arange(5)) & 1).astype(bool)  # a new mask set per frame
        bgp = np.arange(len(pts)) < 300
        pts.xyz[bgp] = rng.uniform(0, 0.03, (300, 3)).astype(np.float32) + np.float32(1.0)
        ent = np.repeat(np.arange(len(pts)), np.diff(pts.mask_ptr))
        keep = ~drop[pts.mask_track] & ~(bgp[ent] & (f < 39))
        pts.mask_track, pts.mask_score = pts.mask_track[keep], pts.mask_score[keep]
        pts.mask_ptr = np.r_[0, np.cumsum(np.bincount(ent[keep], minlength=len(pts)))].astype(np.int64)
        # near misses (mapping.missed) on some unmasked points: their voxels are never collapsed
        i = np.arange(len(pts))
        pts.near_track = np.where((i >= 300) & (i < 380) & (np.diff(pts.mask_ptr) == 0), f % 5, -1).astype(np.int32)
        r = reduce_batch(pts, 0.01, True, 0.5, "numpy")
        # full float64 mantissas (sums of a few float32 values are exact in any order)
        r.pair_sums[:8] *= 1.0 + 1e-3 * rng.random(r.pair_sums[:8].shape)
        for a in acc.values():
            a.add_reduced(copy.deepcopy(r))
    a, b = acc["numpy"], acc["numba"]
    assert a.n == b.n and a.table_rows == b.table_rows
    va, vb = a.votes(), b.votes()
    for x, y in zip(va, vb):
        np.testing.assert_array_equal(x, y)
    code = va[1]
    assert (code == BG_FLAG | (BG_FLAG - 1)).sum() > 10  # collapsed rows
    assert len(np.unique(va[0])) < len(va[0])  # voxels with several rows
    for x, y in zip(_split_rows(a), _split_rows(b)):
        for f in x._fields:
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f), err_msg=f)


@needs_numba
@pytest.mark.parametrize("seed,noise,dtype", [(0, 0.0, np.float32), (1, 0.0, np.float32), (2, 0.004, np.float32),
                                              (3, 0.0, np.float64), (4, 0.004, np.float64)])
def test_silhouette_kernel_matches_numpy(seed, noise, dtype):
    # random blocky depth (steps), exclusive masks that bleed across the steps (several parts
    # each, some in front, some behind, equal-size ties), invalid pixels; noisy depth takes the
    # median-step path; float32 and float64 depth. The union-find kernel over the pixel runs
    # flags the same (pixel, mask) pairs as one cv2.connectedComponents per mask
    from mapping.lift import _behind_silhouette

    rng = np.random.default_rng(seed)
    H, W = 60, 80
    d = np.kron(rng.uniform(1.0, 3.0, (6, 8)), np.ones((10, 10))).astype(np.float32)
    d *= (1 + noise * rng.normal(size=d.shape)).astype(np.float32)
    d = d.astype(dtype) * (1 + 1e-9 * rng.normal(size=d.shape)) if dtype == np.float64 else d
    valid = rng.random((H, W)) > 0.03
    lab = np.kron(rng.integers(0, 5, (12, 16)), np.ones((5, 5), np.int64))
    lab[rng.random((H, W)) < 0.02] = 0
    mpix = np.flatnonzero(lab.reshape(-1) > 0)
    mk = (lab.reshape(-1)[mpix] * 3).astype(np.int32)  # sparse track indices
    a = _behind_silhouette(d, valid, mpix, mk, W, 0.05, kernel="numpy")
    b = _behind_silhouette(d, valid, mpix, mk, W, 0.05, kernel="numba")
    assert 20 < a.sum() < len(a) - 20
    np.testing.assert_array_equal(a, b)


@needs_numba
def test_silhouette_kernel_breaks_size_ties_as_opencv():
    # one mask, two parts of equal size split by a depth step: the first in raster order is the
    # main part (the far top half here, so the near bottom half is kept; and in the mirrored
    # frame the near top half is main and the far bottom half is flagged)
    from mapping.lift import _behind_silhouette

    H, W = 20, 10
    for top, flagged in ((2.0, 0), (1.0, 100)):
        d = np.where(np.arange(H)[:, None] < 10, top, 3.0 - top).astype(np.float32) * np.ones((1, W), np.float32)
        mpix = np.arange(H * W)
        mk = np.zeros(H * W, np.int32)
        a = _behind_silhouette(d, np.ones((H, W), bool), mpix, mk, W, 0.05, kernel="numpy")
        b = _behind_silhouette(d, np.ones((H, W), bool), mpix, mk, W, 0.05, kernel="numba")
        assert a.sum() >= flagged and (a.sum() == 0) == (flagged == 0)
        np.testing.assert_array_equal(a, b)


@needs_numba
@pytest.mark.parametrize("iterations", [1, 3])
def test_mode_filter_kernel_matches_numpy(iterations):
    from mapping.fuse import VoxelVotes, _mode_filter

    rng = np.random.default_rng(11)
    pts = _random_batch(rng, 6000, 4, 1, False)
    g = np.stack(np.meshgrid(np.arange(45), np.arange(45), np.arange(3), indexing="ij"), -1).reshape(-1, 3)[:6000]
    pts.xyz[:] = ((g + 0.5) * 0.004).astype(np.float32)  # a dense slab: 26-neighbourhoods observed
    acc = {k: VoxelVotes(0.004, kernel=k) for k in ("numpy", "numba")}
    for a in acc.values():
        a.add(pts)
    n = acc["numpy"].n
    # instance rows: every voxel votes for 1-3 of 4 codes; labels mostly one object (holes and
    # rims of others, unassigned voxels)
    ik = np.unique(rng.integers(0, n, 3 * n) * 8 + rng.integers(1, 5, 3 * n))
    iv, ic = ik // 8, ik % 8
    lab0 = rng.choice([-1, 1, 2, 3, 4], n, p=[0.2, 0.5, 0.1, 0.1, 0.1])
    row0 = np.where(lab0 >= 0, rng.integers(0, len(iv), n), -1)
    out = [_mode_filter(a, iv, ic, lab0.copy(), row0.copy(), iterations, 0.5) for a in acc.values()]
    assert out[0][2]["filled"] > 20
    for x, y in zip(out[0], out[1]):
        if isinstance(x, dict):
            assert x == y
        else:
            np.testing.assert_array_equal(x, y)


@needs_numba
@pytest.mark.parametrize("gap", [1, 2])
def test_split_components_kernel_matches_scipy(gap):
    # labels over a random voxel cloud: many parts per label, equal-size ties, parts touching
    # the grid's edges (the forward offsets must not wrap)
    from mapping.fuse import _split_components, pack_keys

    rng = np.random.default_rng(gap)
    g = np.unique(rng.integers(-30, 30, (6000, 3)), axis=0)
    vkey = pack_keys(g)
    lab = rng.choice([-1, 1, 2, 3, 7], len(g), p=[0.2, 0.2, 0.2, 0.2, 0.2])
    a = _split_components(vkey, lab, gap, "numpy")
    b = _split_components(vkey, lab, gap, "numba")
    assert a[1]["parts_dropped"] > 5
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]


@needs_numba
@pytest.mark.parametrize("gap", [1, 2, 3])
def test_split_nodes_kernel_matches_numpy(gap):
    # negative coordinates (floor division), a grid far from the origin, one labelled point
    from mapping.fuse import _split_nodes, pack_keys

    rng = np.random.default_rng(10 + gap)
    for g in (rng.integers(-40, 25, (3000, 3)), rng.integers(0, 9, (500, 3)) + [5000, -70000, 123], np.array([[-7, 3, 1]])):
        vkey = pack_keys(g)
        lab = rng.choice([-1, 1, 2, 900], len(g), p=[0.3, 0.3, 0.3, 0.1]) if len(g) > 1 else np.array([4])
        a, b = _split_nodes(vkey, lab, gap), kernels.split_nodes(vkey, lab, gap)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


@needs_numba
@pytest.mark.parametrize("seed", [0, 1])
def test_growth_kernels_match_numpy(seed):
    """mapping.missed's surface test and neighbour votes (grow_votes, grow_use): compiled == numpy (flat patches,
    curved ones, lines, NaN centroids, missing neighbours)."""
    from mapping.missed import _flat, _neighbour_votes

    rng = np.random.default_rng(seed)
    V, C = 5000, 3000
    cen = rng.normal(size=(V, 3)) * [0.01, 0.01, 0.0005]
    cen[rng.random(V) < 0.3, 2] += 0.003  # off the plane
    cen[rng.random(V) < 0.05] = np.nan
    line = rng.random(V) < 0.1
    cen[line, 1] = 0.0
    nb = rng.integers(-1, V, size=(C, 26))
    use = rng.random((C, 26)) < 0.6
    c = rng.integers(0, V, C)
    for tol in (0.0005, 0.002, 0.01):
        a = _flat(cen, c, nb, use, tol, 0.001, "numpy")
        b = _flat(cen, c, nb, use, tol, 0.001, "numba")
        np.testing.assert_array_equal(a, b)
    assert 0 < a.sum() < C
    lab = rng.integers(-1, 7, size=V)  # -1 unassigned, 0 none, objects 1..6
    nb[:50] = -1
    best, best_n, n_lab, nl = _neighbour_votes(nb, lab, "numpy")
    assert (best >= 1).any() and (best[:50] == -1).all()
    for x, y in zip((best, best_n, n_lab), _neighbour_votes(nb, lab, "numba")[:3]):
        np.testing.assert_array_equal(x, y)
    idx = np.flatnonzero(best >= 1)
    np.testing.assert_array_equal(kernels.grow_use(nb, lab, idx, best),
                                  (nl[idx] == best[idx, None]) | (nl[idx] == -1))


@needs_numba
def test_run_stats_match_numpy_axis0_reductions():
    """InstanceMap.from_points' per-object means / minima / maxima: compiled == numpy's bits."""
    rng = np.random.default_rng(3)
    for dtype in (np.float32, np.float64):
        x = (rng.normal(size=(20000, 3)) * [3.0, 0.1, 1e-3] + [1e3, -5.0, 0.0]).astype(dtype)
        off = np.r_[0, np.sort(rng.choice(np.arange(1, 20000), 40, replace=False)), 20000]
        s, lo, hi = kernels.run_stats(x, off)
        for i in range(len(off) - 1):
            P = x[off[i]:off[i + 1]].astype(np.float64)
            np.testing.assert_array_equal(s[i] / len(P), P.mean(axis=0))
            np.testing.assert_array_equal(lo[i], P.min(axis=0))
            np.testing.assert_array_equal(hi[i], P.max(axis=0))


@needs_numba
def test_owner_centroids_kernel_matches_numpy():
    from mapping.fuse import _owner_centroids

    rng = np.random.default_rng(4)
    V, R = 3000, 7000
    iv = np.sort(rng.integers(0, V, R))
    iP = np.abs(rng.normal(size=(9, R)))
    iP[7] = rng.integers(0, 4, R)
    vsum = np.abs(rng.normal(size=(7, V))) * 3
    vsum[6] = np.bincount(iv, weights=iP[7], minlength=V) + rng.integers(0, 3, V)
    win_row = np.where(rng.random(V) < 0.4, -1, rng.integers(0, R, V))
    a = _owner_centroids(iv, iP, win_row, vsum, "numpy")
    b = _owner_centroids(iv, iP, win_row, vsum, "numba")
    assert np.isnan(a[:, 0]).sum() > 100 and np.isfinite(a[:, 0]).sum() > 1000
    np.testing.assert_array_equal(a, b)


@needs_numba
@pytest.mark.parametrize("threads", ["1", "3"])
def test_labelling_pieces_on_threads_give_the_same_map(synth_small, monkeypatch, threads):
    """The labelling passes cut into voxel / query / matrix ranges on worker threads (tiny pieces
    here, so every range boundary is exercised) give the numpy reference's map."""
    from samv3d.synth import degrade_masks

    sc = synth_small.scene
    cfg = FuseConfig(voxel_size=0.01)
    tr = degrade_masks(sc.labels, 3)
    a = fuse(sc.geometry, tr, sc.frames, LiftConfig(), cfg.replace(kernel="numpy"))
    monkeypatch.setenv("SAMV3D_THREADS", threads)
    monkeypatch.setattr(kernels, "_POOL", [])
    monkeypatch.setattr(kernels, "MIN_PIECE", 37)
    b = fuse(sc.geometry, tr, sc.frames, LiftConfig(), cfg.replace(kernel="numba"))
    assert len(kernels.pieces(1000)) == int(threads)
    assert a.meta["fuse"]["grown"]["grown"] > 0
    _same_maps(a, b)
    for oa, ob in zip(a.objects, b.objects):
        np.testing.assert_array_equal(oa.obb.R, ob.obb.R)
        np.testing.assert_array_equal(oa.centroid, ob.centroid)


def test_eigen_solve_skips_are_certain():
    """The rows the compiled surface tests leave out of numpy's eigen solve (mapping.missed._thick,
    mapping.fuse._surely_not_planar) are rows where its eigenvalues would fail the test anyway:
    random covariances, and ones built on either side of the thresholds by 1e-12."""
    from mapping.fuse import _surely_not_planar
    from mapping.missed import _thick

    rng = np.random.default_rng(7)
    R = np.linalg.qr(rng.normal(size=(3000, 3, 3)))[0]
    tol = 0.003
    lam = np.sort(rng.random((3000, 3)) ** 3 * 1e-4, axis=1)
    k = np.arange(3000) % 4
    lam[k == 1, 0] = tol * tol * (1 + rng.choice([-1e-12, 1e-12, 0.0], (k == 1).sum()))
    lam[k == 2, 0] = lam[k == 2, 1] / 4 * (1 + rng.choice([-1e-12, 1e-12, 0.0], (k == 2).sum()))
    lam[k == 3, 1] = lam[k == 3, 0] * rng.choice([1.0, 1 + 1e-12, 1.5], (k == 3).sum())  # (near-)equal pairs
    lam = np.sort(lam, axis=1)
    cov = np.einsum("cij,cj,ckj->cik", R, lam, R)
    cov = np.concatenate([cov, np.zeros((5, 3, 3)), np.tile(np.eye(3) * 1e-6, (5, 1, 1))])
    w = np.linalg.eigh(cov)[0]
    thick = _thick(cov, tol)
    assert (w[thick, 0] > tol * tol).all() and 0.05 < thick.mean() < 0.9
    flat = _surely_not_planar(cov)
    assert (w[flat, 0] > 0.25 * w[flat, 1]).all() and 0.05 < flat.mean() < 0.9


@needs_numba
@pytest.mark.parametrize("overlap", [False, True])
def test_mask_pixels_kernel_matches_numpy(overlap):
    # random rectangular crops of random bits (touching the frame's edges), exclusive or not:
    # the same (pixel, track) pairs in the same order as lift._mask_pixels, and the track map
    # of _FrameData.track_map where no pixel has two masks
    from mapping.lift import _mask_pixels

    rng = np.random.default_rng(3 + overlap)
    H, W = 40, 56
    owner = rng.integers(0, 6, (H, W))
    masks = []
    for k in range(6):
        y0, x0 = int(rng.integers(0, H - 5)), int(rng.integers(0, W - 5))
        h, w = int(rng.integers(1, H - y0 + 1)), int(rng.integers(1, W - x0 + 1))
        crop = rng.random((h, w)) < 0.6
        if not overlap:
            crop &= owner[y0 : y0 + h, x0 : x0 + w] == k
        masks.append((3 * k, y0, x0, crop))
    if overlap:  # (a mask over another one's pixels)
        masks.append((20,) + masks[0][1:])
    masks.insert(2, (25, 1, 1, np.zeros((3, 4), bool)))  # a crop with no pixel: not a track of the frame
    mpix, mk = _mask_pixels(masks, (H, W), H, W)
    a, b, trk, exclusive, tracks = kernels.mask_pixels(masks, H, W)
    np.testing.assert_array_equal(a, mpix)
    np.testing.assert_array_equal(b, mk)
    assert a.dtype == mpix.dtype and b.dtype == mk.dtype
    want = np.flatnonzero(np.bincount(mk))  # (_FrameData.mask_tracks without the kernel)
    assert tracks.dtype == want.dtype and tracks.tolist() == want.tolist() and 25 not in want
    ref = np.full(H * W, -1, np.int32)
    ref[mpix] = mk
    assert exclusive == (np.count_nonzero(ref >= 0) == len(mpix)) == (not overlap)
    if exclusive:
        np.testing.assert_array_equal(trk, ref)
    assert kernels.mask_pixels([], H, W)[3] and len(kernels.mask_pixels([], H, W)[0]) == 0


@needs_numba
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_closer_neighbour_kernel_matches_numpy(dtype):
    from mapping.lift import _closer_neighbour

    rng = np.random.default_rng(7)
    d = np.kron(rng.uniform(0.5, 3, (8, 10)), np.ones((6, 6))) * (1 + 0.02 * rng.normal(size=(48, 60)))
    d = d.astype(dtype)
    d[rng.random(d.shape) < 0.05] = np.nan
    valid = np.isfinite(d) & (rng.random(d.shape) > 0.05)
    for jump in (0.05, 0.01):
        a = kernels.closer_neighbour(d, valid, jump)
        b = _closer_neighbour(d, valid, jump)
        assert 50 < b.sum() < b.size - 50
        np.testing.assert_array_equal(a, b)


@needs_numba
def test_frame_pass_regrows_its_hash_with_the_same_votes(synth_small):
    # a frame pass whose hash fills half up starts over on a bigger one (its scratch sums are
    # zeroed key by key as keys are made): the same votes as with a hash big enough at once
    import threading

    from mapping.fuse import reduce_frame
    from mapping.lift import lift_frames
    from samv3d.scene import Tracks

    sc = synth_small.scene
    px = next(lift_frames(sc.geometry, Tracks.from_label_maps(sc.labels, consistent=True), sc.frames, LiftConfig(),
                          points=False))
    out = {}

    def run(name, pairs):
        kernels._FRAME.pairs = pairs  # (per thread: a fresh scratch)
        out[name] = (reduce_frame(px, 0.01, True, 0.5, "numba"), len(kernels._FRAME.ht))

    for name, pairs in (("small", 1), ("big", 10**5)):
        t = threading.Thread(target=run, args=(name, pairs))
        t.start()
        t.join()
    assert 128 < out["small"][1] < out["big"][1]  # (from 128 slots: regrown)
    _same_votes(out["small"][0], out["big"][0])


@needs_numba
@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_near_and_dilated_rim_kernels_match_numpy(dtype):
    # lift._near_masks / _dilated_rim's maps against their numpy expressions, with the code map
    # as uint16 and as float32 (many masks)
    from mapping.lift import _fit_maps

    rng = np.random.default_rng(9)
    code = np.kron(rng.integers(0, 7, (10, 12)), np.ones((5, 5), np.int64)).astype(dtype)
    near, dist = _fit_maps(code, 3)
    eroded = rng.random(7) < 0.5
    eroded[0] = False
    uk = np.sort(rng.choice(40, 6, replace=False)).astype(np.int64)
    ni = near.astype(np.int64)
    ref = np.where((code == 0) & (ni > 0) & eroded[ni], uk[np.maximum(ni - 1, 0)], -1).astype(np.int32)
    a = kernels.near_tracks(code, near, eroded, uk)
    assert a.dtype == np.int32 and (ref >= 0).sum() > 20
    np.testing.assert_array_equal(a, ref)
    dil = rng.integers(0, 4, 7)
    ref = (code > 0) & (dist <= dil[code.astype(np.int64)])
    b = kernels.dilated_rim(code, dist, dil)
    assert 20 < ref.sum() < ref.size - 20
    np.testing.assert_array_equal(b, ref)


@needs_numba
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_growth_compiled_matches_numpy(seed):
    """mapping.missed.extend_unopposed with numba kernels (the neighbours' majority and surface
    use in one pass) == its numpy path: labels, grown voxels and report."""
    from mapping.missed import extend_unopposed

    rng = np.random.default_rng(seed)
    n = 24  # a 24^3 grid with a tilted plane of voxels, partly labelled
    g = np.stack(np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 3)
    g = g[g[:, 2] == np.rint(0.3 * g[:, 0] + 0.2 * g[:, 1] + 3)]  # a tilted plane's voxels
    V = len(g)
    index = {tuple(x): i for i, x in enumerate(g.tolist())}
    offs = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)]
    NB = np.array([[index.get((x + a, y + b, z + c), -1) for a, b, c in offs] for x, y, z in g.tolist()], np.int64)
    cen = np.stack([g[:, 0], g[:, 1], 0.3 * g[:, 0] + 0.2 * g[:, 1] + 3], 1) * 0.01  # on the plane
    cen[rng.random(V) < 0.2, 2] += 0.006  # some off it
    cen[rng.random(V) < 0.03] = np.nan
    lab = np.where(rng.random(V) < 0.5, rng.integers(1, 4, V), -1)
    lab[(g[:, 0] < 8) & (rng.random(V) < 0.9)] = 1
    opposed = (lab > 0) | (rng.random(V) < 0.1)
    bgw = rng.random(V) * (rng.random(V) < 0.1)
    out = [extend_unopposed(lab, lambda v: NB[v], cen, opposed, lambda v, c: bgw[v] * (c == 2), 0.01, 4, k)
           for k in ("numpy", "numba")]
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    assert out[0][2] == out[1][2] and out[0][2]["grown"] > 20


def test_frame_pass_out_of_range_voxels_raise_as_numpy():
    # voxel coordinates beyond +-2^20 (a tiny voxel size): the compiled frame pass takes the
    # voxel range over the points then, and refuses the frame as the numpy reference does
    from mapping.fuse import reduce_batch, reduce_frame
    from mapping.lift import lift_frames
    from samv3d.synth import wall_scene

    g, tr = wall_scene()
    px = next(lift_frames(g, tr, None, LiftConfig(), points=False))
    _same_votes(reduce_batch(px.points(), 1e-3, True, 1.0, "numpy"), reduce_frame(px, 1e-3, True, 1.0, "numba"))
    for fn in (lambda: reduce_batch(px.points(), 5e-7, True, 1.0, "numpy"), lambda: reduce_frame(px, 5e-7, True, 1.0, "numba")):
        with pytest.raises(ValueError, match="exceed"):
            fn()


def _map_rows_case(rng, E=5000, V=1200):
    from mapping.fuse import MapPoints

    vox = rng.integers(0, V, E)
    sums = np.abs(rng.normal(size=(7, E))) * [[4.0], [4.0], [4.0], [300.0], [300.0], [300.0], [1.0]]
    sums[6] = rng.integers(0, 9, E)  # 0 points: divided by 1 (np.maximum)
    sums[3:6, :50] *= 40  # colours past 255 (clipped)
    sums[3, 50:60] = -3.0  # below 0 (clipped)
    sums[6, 60:80] = 2.0
    sums[4, 60:80] = 2 * np.arange(20) + 1.0  # exact halves: rounded to even
    inst = np.where(rng.random(E) < 0.3, -1, rng.integers(1, 30, E))
    pts = MapPoints(vox, inst - 1, sums, rng.random(E), rng.random(E), rng.random(E))
    order = np.r_[np.flatnonzero(inst > 0)[np.argsort(inst[inst > 0], kind="stable")], np.flatnonzero(inst < 0)]

    class Acc:  # the VoxelVotes fields _map_rows reads
        n = V
        sum_conf = (rng.random(V + 7) * 9).astype(np.float32)
        count = rng.integers(0, 6, V + 7).astype(np.int32)

    return order, pts, inst, Acc


@needs_numba
def test_map_rows_kernel_matches_numpy():
    """fuse_points' map arrays in packed order (mapping.fuse._map_rows): compiled == numpy's bits."""
    from mapping.fuse import _map_rows

    order, pts, inst, Acc = _map_rows_case(np.random.default_rng(11))
    Acc.kernel = "numpy"
    a = _map_rows(order, pts, inst, Acc)
    Acc.kernel = "numba"
    b = _map_rows(order, pts, inst, Acc)
    assert (a[1] == 255).sum() > 50 and (a[1] == 0).sum() >= 10 and (a[4] == 0).sum() > 300
    half = np.isin(order, np.arange(60, 80))
    np.testing.assert_array_equal(np.sort(a[1][half, 1]), 2 * ((np.arange(20) + 1) // 2))  # 0.5 -> 0, 1.5 -> 2, ...
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and x.flags.c_contiguous and y.flags.c_contiguous
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a[2], inst[order])
    np.testing.assert_array_equal(a[6], pts.vox[order])


def test_from_points_packed_input_gives_the_sorted_map():
    """InstanceMap.from_points(packed=True) on points in the packed order is the map of the same
    points in any order; on points not in that order it sorts them as always."""
    from mapping.instance_map import InstanceMap

    rng = np.random.default_rng(12)
    M = 4000
    xyz = rng.normal(size=(M, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (M, 3)).astype(np.uint8)
    inst = np.where(rng.random(M) < 0.3, -1, rng.integers(1, 12, M))
    score = rng.random(M).astype(np.float32)
    attrs = {"n_obs": rng.integers(0, 9, M).astype(np.int32), "voxel": np.arange(M)}
    ref = InstanceMap.from_points(xyz, rgb, inst, score, 0.01, point_attrs=attrs)
    o = np.r_[np.flatnonzero(inst > 0)[np.argsort(inst[inst > 0], kind="stable")], np.flatnonzero(inst < 0)]
    packed = InstanceMap.from_points(xyz[o], rgb[o], inst[o], score[o], 0.01, point_attrs={k: v[o] for k, v in attrs.items()},
                                     packed=True)
    shuffled = InstanceMap.from_points(xyz, rgb, inst, score, 0.01, point_attrs=attrs, packed=True)  # not packed: sorted
    for m in (packed, shuffled):
        for name in ("xyz", "rgb", "instance", "score", "offsets"):
            np.testing.assert_array_equal(getattr(m, name), getattr(ref, name), err_msg=name)
        for k in attrs:
            np.testing.assert_array_equal(m.point_attrs[k], ref.point_attrs[k])
        assert [ob.id for ob in m.objects] == [ob.id for ob in ref.objects] == list(range(1, 12))
        for a, b in zip(m.objects, ref.objects):
            np.testing.assert_array_equal(a.obb.center, b.obb.center)
            np.testing.assert_array_equal(a.centroid, b.centroid)
    np.testing.assert_array_equal(ref.point_attrs["voxel"], o)  # the sort moved the points


def _walk_rows(t, n_vox, split):
    # PairTable's rows by the per-voxel list walk (kernels._pt_count / _pt_emit over all voxels)
    ni, nb = kernels._pt_count(t.key, t.head, t.nxt, 0, n_vox, split)
    iv, ic, iW = np.empty(ni, np.int64), np.empty(ni, np.int64), np.empty((9, ni))
    bv, bs, bw = np.empty(nb, np.int64), np.empty(nb, np.int64), np.empty(nb)
    kernels._pt_emit(t.key, t.T, t.head, t.nxt, 0, n_vox, split, 0, 0, iv, ic, iW, bv, bs, bw)
    return iv, ic, iW, bv, bs, bw


@needs_numba
@pytest.mark.parametrize("threads", ["1", "3"])
def test_table_rows_in_slot_order_match_the_list_walk(monkeypatch, threads):
    """PairTable.rows (kernels.table_rows: the slots in slot order, each voxel's run sorted by
    code) == the per-voxel list walk, split or not, with freed slots and runs out of code order,
    on 1 and 3 threads with tiny voxel ranges."""
    from mapping.fuse import BG_FLAG, _CODE_BITS, VoxelVotes, reduce_batch

    monkeypatch.setenv("SAMV3D_THREADS", threads)
    monkeypatch.setattr(kernels, "_POOL", [])
    monkeypatch.setattr(kernels, "MIN_PIECE", 37)
    rng = np.random.default_rng(8)
    acc = VoxelVotes(0.01, True, 0.5, kernel="numba")
    acc.flush_rows = 300
    for f in range(20):
        pts = _random_batch(rng, 600, 5, 1, f % 3 == 0)
        pts.frame[:] = f
        pts.xyz[:] = pts.xyz[rng.permutation(len(pts))] * 0.5
        drop = ((f >> np.arange(5)) & 1).astype(bool)
        ent = np.repeat(np.arange(len(pts)), np.diff(pts.mask_ptr))
        keep = ~drop[pts.mask_track]
        pts.mask_track, pts.mask_score = pts.mask_track[keep], pts.mask_score[keep]
        pts.mask_ptr = np.r_[0, np.cumsum(np.bincount(ent[keep], minlength=len(pts)))].astype(np.int64)
        acc.add_reduced(reduce_batch(pts, 0.01, True, 0.5, "numpy"))
    acc._consolidate(collapse=False)
    t = acc.pairs
    live = t.key[: t.n][t.key[: t.n] >= 0]
    assert (t.key[: t.n] < 0).any()  # freed slots (collapsed) left in the table
    runs = live[np.argsort(live >> _CODE_BITS, kind="stable")]  # each voxel's slots in slot order
    same_voxel = (runs[1:] >> _CODE_BITS) == (runs[:-1] >> _CODE_BITS)
    assert (same_voxel & (runs[1:] < runs[:-1])).sum() > 20  # runs out of code order: the sort is needed
    for split in (True, False):
        a = _walk_rows(t, acc.n, split)
        b = t.rows(acc.n, split)
        assert len(a[0]) > 1000 and (len(a[3]) > 500) == split
        for x, y in zip(a, b):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
        assert (np.diff((b[0] << _CODE_BITS) | b[1]) > 0).all()  # sorted by (voxel, code)
        if split:
            assert (b[1] < BG_FLAG).all() and (b[4] < BG_FLAG).all()


@needs_numba
@pytest.mark.parametrize("threads", ["1", "3"])
def test_voxel_blocks_neighbours_match_numpy(monkeypatch, threads):
    """kernels.VoxelBlocks (voxel ids in dense 4x4x4 blocks) answers the 26-neighbour queries as
    the sorted-key numpy path: blocks full and sparse, voxels at the grid's edges (no neighbour
    off the grid), block corners, queries of absent voxels (against the hash's ids of the 26
    offset keys); its block table regrows."""
    from mapping.fuse import _OFF, _OFFS26, VoxelVotes, _neighbour_ids, pack_keys, unpack_keys

    monkeypatch.setenv("SAMV3D_THREADS", threads)
    monkeypatch.setattr(kernels, "_POOL", [])
    monkeypatch.setattr(kernels, "MIN_PIECE", 37)
    rng = np.random.default_rng(9)
    g = np.concatenate([
        rng.integers(-12, 12, (4000, 3)),  # half the cells of a cube: blocks partly full
        np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3) + 100,  # full blocks
        np.array([[-_OFF, -_OFF, -_OFF], [_OFF - 1, _OFF - 1, _OFF - 1], [-_OFF, _OFF - 1, 0], [-_OFF + 1, -_OFF, 3]]),
        rng.integers(-_OFF, _OFF, (300, 3)),  # far apart: one voxel per block
    ])
    g = np.concatenate([g, g[-304:-300] + [[1, 1, 1], [-1, -1, -1], [1, -1, 0], [-1, 1, 1]]])  # beside the edges
    keys = np.unique(pack_keys(g))
    keys = keys[rng.permutation(len(keys))]  # ids not in key order
    acc = {k: VoxelVotes(0.01, kernel=k) for k in ("numpy", "numba")}
    for a in acc.values():
        for part in np.array_split(keys, 5):
            a._voxel_ids(np.sort(part))
    assert acc["numba"].n == acc["numpy"].n == len(keys)
    blocks = kernels.VoxelBlocks(acc["numba"].vkey[: acc["numba"].n])
    assert len(blocks.dense) > 64 and (blocks.dense >= 0).sum() == len(keys)
    assert len(blocks.tb) > max(64, 1 << (len(keys) // 8).bit_length())  # regrown (one voxel per far block)
    vox = np.r_[np.arange(len(keys)), rng.integers(0, len(keys), 500)]
    ref = _neighbour_ids(acc["numpy"], vox)
    got = blocks.neighbours(acc["numba"].vkey[vox])
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(_neighbour_ids(acc["numba"], vox), ref)  # fuse's look-up (the blocks)
    assert (ref >= 0).sum() > 30000 and ((ref >= 0).sum(1) == 26).sum() > 100 and ((ref >= 0).sum(1) == 0).sum() > 100
    # absent voxels' neighbours: keys of voxels not in the map
    q = pack_keys(np.array([[200, 200, 200], [99, 99, 99], [108, 103, 100]]))
    nbq = blocks.neighbours(q)
    assert (nbq[0] == -1).all() and (nbq[1] >= 0).sum() == 1 and (nbq[2] >= 0).sum() == 6  # x 107, y 102-104, z 100-101
    want = acc["numba"].hash.lookup(pack_keys((unpack_keys(q)[:, None, :] + _OFFS26[None]).reshape(-1, 3)))
    np.testing.assert_array_equal(nbq, want.reshape(len(q), 26))  # (the hash's ids of the 26 offset keys)


@needs_numba
@pytest.mark.parametrize("case", ["ids", "shared", "empty"])
def test_object_runs_kernel_matches_numpy(case):
    """_assign_ids' ids, packed order and per-object runs (mapping.fuse._object_runs): the
    counting sort == numpy's stable sort, with ids not in group order, two groups sharing an id,
    a group with id 0 (left to from_points to refuse), groups without points."""
    from mapping.fuse import MapPoints, _object_runs

    rng = np.random.default_rng(13)
    E, V, G = 6000, 900, 40
    grp = np.where(rng.random(E) < 0.35, -1, rng.integers(0, G, E)) if case != "empty" else np.full(E, -1)
    grp[grp == 7] = -1  # a group without points
    oid = rng.permutation(np.arange(100, 100 + G))  # ids in another order than the groups
    if case == "shared":
        oid[3], oid[0] = oid[5], 0
    pts = MapPoints(rng.integers(0, V, E), grp, np.abs(rng.normal(size=(7, E))) * 5, rng.random(E), rng.random(E),
                    rng.random(E) * 3)
    pts.sums[6] = rng.integers(1, 9, E)  # point counts
    final = np.flatnonzero(np.bincount(grp[grp >= 0], minlength=G))
    a = _object_runs(grp, oid, final, pts, V, "numpy")
    b = _object_runs(grp, oid, final, pts, V, "numba")
    for x, y in zip(a, b):
        assert x.dtype == y.dtype, (x.dtype, y.dtype)
        np.testing.assert_array_equal(x, y)
    instance, order, ids, off = a[:4]
    assert sorted(order.tolist()) == list(range(E))
    n_on = int((instance > 0).sum())
    assert off[-1] == n_on and (np.diff(instance[order[:n_on]]) >= 0).all()
    if case == "shared":
        assert ((instance == oid[5]) & (grp == 3)).any() and ((instance == oid[5]) & (grp == 5)).any()
        assert (instance[order[n_on:]] <= 0).any() and (instance[order[n_on:]] == 0).sum() == (grp == 0).sum()
    if case != "empty":
        assert len(ids) >= G - 3 and a[6].sum() == pts.sums[6, instance > 0].sum()
        with pytest.raises(ValueError, match="voxel ids must lie in"):  # (the kernel's writes are unchecked)
            _object_runs(grp, oid, final, pts, int(pts.vox.max()), "numba")


@needs_numba
def test_label_bookkeeping_kernels_match_numpy():
    """_label's winners of the filled voxels (fuse._winner_rows: shares down to 0, where the
    denominator takes 1e-12) and the growth's opposed voxels (fuse._opposed): compiled == numpy."""
    from mapping.fuse import BackgroundRows, InstanceRows, Winners, _opposed, _winner_rows

    rng = np.random.default_rng(14)
    V, R, B = 3000, 5000, 2500
    inst = InstanceRows(np.sort(rng.integers(0, V, R)), rng.integers(1, 9, R), np.abs(rng.normal(size=(9, R))))
    share = rng.random(R)
    share[:40] = 0.0
    share[40:60] = 1e-14
    row = np.where(rng.random(V) < 0.3, -1, rng.integers(0, R, V))
    row[:60] = np.arange(60)  # the tiny shares are winners somewhere
    out = []
    for k in ("numpy", "numba"):
        w = Winners(np.zeros(V, np.int64), rng.random(V), np.ones(V), np.full(V, 7.0), row, share)
        w = w._replace(score=np.full(V, -1.0))
        _winner_rows(w, inst, row, k)
        out.append(w)
    for f in ("score", "weight", "denominator"):
        np.testing.assert_array_equal(getattr(out[0], f), getattr(out[1], f), err_msg=f)
    np.testing.assert_array_equal(out[0].denominator[:40], inst.weight[:40] / 1e-12)
    assert (out[0].score[row < 0] == -1).all() and (out[0].denominator[row < 0] == 7.0).all()
    any_sig = 11
    bg = BackgroundRows(np.sort(rng.integers(0, 2 * V, B)), rng.integers(0, 12, B), rng.random(B) * (rng.random(B) < 0.8))
    a = _opposed(2 * V, inst, bg, any_sig, "numpy")
    b = _opposed(2 * V, inst, bg, any_sig, "numba")
    np.testing.assert_array_equal(a, b)
    only_bg = np.setdiff1d(bg.vox[(bg.sig == any_sig) & (bg.weight > 0)], inst.vox)
    assert len(only_bg) > 20 and a[only_bg].all() and a.sum() < 2 * V
