"""Tests of the data model (samv3d.scene): cameras, poses, geometry, tracks, and the projection
round trip on synthetic scenes (unproject in one view, project into another, labels agree)."""

from __future__ import annotations

import numpy as np
import pytest

from samv3d.scene import Cameras, Frames, Geometry, Scene, Tracks, invert_pose, orthonormalize_pose
from samv3d.synth import look_at


def _rand_pose(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3] = q
    T[:3, 3] = rng.normal(size=3)
    return T


def _cams(n=2, H=48, W=64, skew=0.0, seed=0) -> Cameras:
    rng = np.random.default_rng(seed)
    K = np.array([[70.0, skew, 31.0], [0.0, 65.0, 22.5], [0.0, 0.0, 1.0]])
    return Cameras(np.stack([K] * n), np.stack([_rand_pose(rng) for _ in range(n)]), (H, W))


# --------------------------------------------------------------------------------------------
# projection round trip on synthetic scenes (issue 2: labels agree on >= 99%)
# --------------------------------------------------------------------------------------------


def _cross_view_agreement(synth, cams=None, rel_tol=0.01):
    """Unproject each view's depth, project into every other view, keep mutually visible pixels
    (z-test against that view's depth), and return (agreement, n_pixels) over all pairs."""
    cams = synth.cameras if cams is None else cams
    depth = synth.scene.geometry.depth
    labels = synth.scene.labels
    N, H, W = depth.shape
    agree = total = 0
    for i in range(N):
        P = cams.unproject_depth(depth[i], i).reshape(-1, 3)
        li = labels[i].reshape(-1)
        ok = np.isfinite(P[:, 0])
        P, li = P[ok], li[ok]
        for j in range(N):
            if j == i:
                continue
            uv, z = cams.project(P, j)
            u = np.rint(uv[:, 0]).astype(np.int64)
            v = np.rint(uv[:, 1]).astype(np.int64)
            inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            dj = depth[j][v[inside], u[inside]]
            vis = np.abs(dj - z[inside]) < rel_tol * z[inside]
            lj = labels[j][v[inside], u[inside]][vis]
            agree += int(np.sum(lj == li[inside][vis]))
            total += int(vis.sum())
    return agree / max(total, 1), total


@pytest.mark.parametrize("which", ["synth_small", "synth_hard"])
def test_projection_round_trip_labels_agree(which, request):
    synth = request.getfixturevalue(which)
    frac, n = _cross_view_agreement(synth)
    assert n > 20000  # plenty of mutually visible pixels
    assert frac >= 0.99, f"{which}: labels agree on {frac:.4f} of {n} mutually visible pixels"
    # objects only (the table/floor dominate): the per-object agreement is high as well
    obj = _object_agreement(synth)
    assert obj >= 0.97, obj


def _object_agreement(synth):
    depth, labels, cams = synth.scene.geometry.depth, synth.scene.labels, synth.cameras
    N, H, W = depth.shape
    agree = total = 0
    for i in range(N):
        sel = labels[i] > 0
        v0, u0 = np.nonzero(sel)
        P = cams.unproject(np.stack([u0, v0], 1).astype(float), depth[i][sel], i)
        for j in range(N):
            if j == i:
                continue
            uv, z = cams.project(P, j)
            u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
            ins = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            vis = np.abs(depth[j][v[ins], u[ins]] - z[ins]) < 0.01 * z[ins]
            agree += np.sum(labels[j][v[ins], u[ins]][vis] == labels[i][sel][ins][vis])
            total += vis.sum()
    return agree / total


def _free_space_violations(synth, cams, rel_tol=0.01):
    """Fraction of lifted pixels that land clearly *in front of* everything another view saw
    around that spot (z < (1 - rel_tol) * min of its 3x3 depth): impossible with exact cameras."""
    from scipy.ndimage import minimum_filter

    depth = synth.scene.geometry.depth
    N, H, W = depth.shape
    viol = total = 0
    for i in range(N):
        P = cams.unproject_depth(depth[i], i).reshape(-1, 3)
        P = P[np.isfinite(P[:, 0])]
        for j in range(N):
            if j == i:
                continue
            dmin = minimum_filter(np.where(depth[j] > 0, depth[j], np.inf), size=3)
            uv, z = cams.project(P, j)
            u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
            ins = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            viol += int(np.sum(z[ins] < (1 - rel_tol) * dmin[v[ins], u[ins]]))
            total += int(ins.sum())
    return viol / total


def test_projection_round_trip_geometry_is_exact_and_test_is_sensitive(synth_small):
    """With the renderer's cameras no lifted pixel lands in another view's free space; a
    1-degree rotation error of one camera, or camera-to-world passed as camera-from-world,
    is caught."""
    cams = synth_small.cameras
    assert _free_space_violations(synth_small, cams) < 1e-5
    bad = cams.cam_from_world.copy()
    c, s = np.cos(np.radians(1.0)), np.sin(np.radians(1.0))
    Ry = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])
    bad[1] = Ry @ bad[1]
    assert _free_space_violations(synth_small, Cameras(cams.K, bad, cams.sizes)) > 3e-3
    wrong = Cameras(cams.K, cams.world_from_cam, cams.sizes)  # camera-to-world passed by mistake
    frac_wrong, n_wrong = _cross_view_agreement(synth_small, wrong)
    assert frac_wrong < 0.9 or n_wrong < 1000


def test_scene_label_tracks_match_labels(synth_small):
    tr = synth_small.scene.label_tracks()
    assert tr.consistent and list(tr.ids) == synth_small.object_ids
    for f, lab in enumerate(tr.label_maps()):
        np.testing.assert_array_equal(lab, synth_small.labels[f])


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


def test_project_known_point():
    K = np.array([[100.0, 0.0, 50.0], [0.0, 120.0, 40.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 1.0]  # world origin 1 m in front of the camera
    cams = Cameras(K, T, (80, 100))
    uv, z = cams.project(np.array([[0.1, -0.2, 1.0], [0.0, 0.0, 0.0]]), 0)
    np.testing.assert_allclose(z, [2.0, 1.0])
    np.testing.assert_allclose(uv, [[100 * 0.05 + 50, 120 * -0.1 + 40], [50.0, 40.0]])
    np.testing.assert_allclose(cams.centers, [[0.0, 0.0, -1.0]])


@pytest.mark.parametrize("skew", [0.0, 3.5])
def test_project_unproject_round_trip(skew):
    cams = _cams(3, skew=skew)
    rng = np.random.default_rng(1)
    for f in range(3):
        uv = rng.uniform([0, 0], [63, 47], size=(200, 2))
        d = rng.uniform(0.3, 5.0, size=200)
        P = cams.unproject(uv, d, f)
        uv2, z = cams.project(P, f)
        np.testing.assert_allclose(uv2, uv, atol=1e-9)
        np.testing.assert_allclose(z, d, atol=1e-12)


def test_unproject_depth_matches_unproject_and_marks_invalid():
    cams = _cams(2, skew=2.0)
    rng = np.random.default_rng(3)
    d = rng.uniform(0.5, 3.0, size=(48, 64))
    d[3, 5] = 0.0
    d[7, 9] = np.nan
    d[8, 1] = np.inf
    pm = cams.unproject_depth(d, 1)
    assert pm.shape == (48, 64, 3)
    assert np.isnan(pm[3, 5]).all() and np.isnan(pm[7, 9]).all() and np.isnan(pm[8, 1]).all()
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    ref = cams.unproject(np.stack([u, v], 1).astype(float), d[v, u], 1)
    np.testing.assert_allclose(pm[v, u], ref, atol=1e-10)
    with pytest.raises(ValueError, match="depth must have shape"):
        cams.unproject_depth(d[:10], 1)


def test_world_from_cam_is_inverse():
    cams = _cams(4)
    I = np.einsum("nij,njk->nik", cams.world_from_cam, cams.cam_from_world)
    np.testing.assert_allclose(I, np.broadcast_to(np.eye(4), I.shape), atol=1e-12)
    R, t = cams.cam_from_world[:, :3, :3], cams.cam_from_world[:, :3, 3]
    np.testing.assert_allclose(cams.centers, -np.einsum("nji,nj->ni", R, t), atol=1e-12)


def test_rescaled_maps_pixel_centres_and_corners():
    cams = _cams(2, H=48, W=64, skew=1.5)
    small = cams.rescaled((24, 16))  # (H, W): x scale 1/4, y scale 1/2
    assert small.sizes.tolist() == [[24, 16], [24, 16]]
    rng = np.random.default_rng(5)
    P = cams.unproject(rng.uniform(0, 40, size=(50, 2)), rng.uniform(1, 2, size=50), 0)
    uv, _ = cams.project(P, 0)
    uv_s, _ = small.project(P, 0)
    np.testing.assert_allclose(uv_s[:, 0], (uv[:, 0] + 0.5) * 0.25 - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv_s[:, 1], (uv[:, 1] + 0.5) * 0.5 - 0.5, atol=1e-9)
    # the image corners (-0.5, -0.5) and (W - 0.5, H - 0.5) stay the corners
    Pc = cams.unproject(np.array([[-0.5, -0.5], [63.5, 47.5]]), np.ones(2), 1)
    np.testing.assert_allclose(small.project(Pc, 1)[0], [[-0.5, -0.5], [15.5, 23.5]], atol=1e-9)
    back = small.rescaled((48, 64))
    np.testing.assert_allclose(back.K, cams.K, atol=1e-12)
    np.testing.assert_array_equal(back.cam_from_world, cams.cam_from_world)
    with pytest.raises(ValueError, match=r"size must have shape \(2,\)"):
        cams.rescaled((24, 16, 3))


def test_cameras_validation_and_json():
    K = np.eye(3)
    with pytest.raises(ValueError, match=r"Cameras.K must have shape \(2, 3, 3\)"):
        Cameras(np.stack([K, K])[:, :2], np.stack([np.eye(4)] * 2), (4, 4))
    with pytest.raises(ValueError, match="positive focal"):
        Cameras(np.diag([-1.0, 1.0, 1.0]), np.eye(4), (4, 4))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        Cameras(K, bad, (4, 4))
    with pytest.raises(ValueError, match="points_world"):
        _cams(1).project(np.zeros((5, 2)), 0)
    cams = _cams(3)
    back = Cameras.from_json(cams.to_json(["a", "b", "c"]))
    np.testing.assert_array_equal(back.K, cams.K)
    np.testing.assert_array_equal(back.cam_from_world, cams.cam_from_world)
    np.testing.assert_array_equal(back.sizes, cams.sizes)
    sub = cams.subset([2, 0])
    np.testing.assert_array_equal(sub.cam_from_world, cams.cam_from_world[[2, 0]])


def test_poses():
    rng = np.random.default_rng(7)
    T = _rand_pose(rng)
    np.testing.assert_allclose(invert_pose(T) @ T, np.eye(4), atol=1e-12)
    near = T.copy()
    near[:3, :3] += 1e-4 * rng.normal(size=(3, 3))
    snapped = orthonormalize_pose(near)
    R = snapped[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.abs(R - T[:3, :3]).max() < 1e-3
    np.testing.assert_array_equal(snapped[:3, 3], T[:3, 3])
    with pytest.raises(ValueError, match="not orthonormal"):
        orthonormalize_pose(np.diag([2.0, 1.0, 1.0, 1.0]), what="pose.txt")
    with pytest.raises(ValueError, match="reflection"):
        orthonormalize_pose(np.diag([-1.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="last row"):
        orthonormalize_pose(np.ones((4, 4)))
    # look_at gives rigid camera-from-world poses
    L = look_at([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(orthonormalize_pose(L, tol=1e-9), L, atol=1e-12)


def test_look_at_and_intrinsics_from_fov_share_one_implementation():
    import samv3d.scene as scene
    import samv3d.synth as synth
    import viz.camera as vcam

    assert synth.look_at is scene.look_at and vcam.intrinsics_from_fov is scene.intrinsics_from_fov
    assert synth.intrinsics_from_fov is scene.intrinsics_from_fov  # (H, W) everywhere
    K = scene.intrinsics_from_fov((120, 160), 90.0)  # (H, W)
    np.testing.assert_allclose(K, [[80.0, 0, 79.5], [0, 80.0, 59.5], [0, 0, 1]], atol=1e-12)
    T = scene.look_at([0.0, -2.0, 1.0], [0.0, 0.0, 0.0])
    uv, z = Cameras(K, T, (120, 160)).project(np.zeros((1, 3)), 0)
    np.testing.assert_allclose(uv, [[79.5, 59.5]], atol=1e-9)  # target at the principal point
    assert z[0] == pytest.approx(np.sqrt(5.0))
    with pytest.raises(ValueError, match="parallel"):
        scene.look_at([0, 0, 1], [0, 0, 0])
    np.testing.assert_allclose(vcam.look_at([0, 0, 1], [0, 0, 0])[:3, 2], [0, 0, -1])  # viz picks another up
    with pytest.raises(ValueError, match=r"eye must have shape \(3\)"):
        scene.look_at([0, 0], [0, 0, 0])


def test_geometry_and_frames_validation():
    cams = _cams(2, H=6, W=8)
    with pytest.raises(ValueError, match="sizes must all be"):
        Geometry(np.ones((2, 5, 8)), cams)
    with pytest.raises(ValueError, match="2 depth maps but 1 cameras"):
        Geometry(np.ones((2, 6, 8)), cams.subset([0]))
    with pytest.raises(ValueError, match="confidence"):
        Geometry(np.ones((2, 6, 8)), cams, confidence=np.ones((2, 6, 7)))
    d = np.ones((2, 6, 8), np.float32)
    d[0, 0, 0] = 0
    d[1, 2, 2] = np.nan
    g = Geometry(d, cams)
    assert g.valid().sum() == 2 * 48 - 2 and g.size == (6, 8)
    with pytest.raises(ValueError, match="uint8"):
        Frames([np.zeros((4, 4, 3), np.float32)])
    fr = Frames([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8)], ["a", "b"])
    with pytest.raises(ValueError, match="a is 4x4 but b is 5x4"):
        fr.require_uniform()
    with pytest.raises(ValueError, match="2 frames but 1 label maps"):
        Scene(fr, labels=[np.zeros((4, 4), np.int32)])


# --------------------------------------------------------------------------------------------
# Tracks
# --------------------------------------------------------------------------------------------


def _disk(H, W, cx, cy, r):
    v, u = np.mgrid[:H, :W]
    return (u - cx) ** 2 + (v - cy) ** 2 <= r * r


def test_tracks_store_tight_crops():
    tr = Tracks([(40, 60), (40, 60)], ids=[7], scores=[0.5])
    m = _disk(40, 60, 30, 20, 5)
    tr.set_mask(0, 1, m)
    y0, x0, crop = tr.crop(0, 1)
    assert (y0, x0, crop.shape) == (15, 25, (11, 11))
    np.testing.assert_array_equal(tr.mask(0, 1), m)
    assert tr.area(0, 1) == m.sum() and tr.areas().tolist() == [[0, int(m.sum())]]
    assert tr.frames_of(0) == [1] and tr.masks_in_frame(1) == [0] and tr.masks_in_frame(0) == []
    tr.set_mask(0, 0, np.zeros((40, 60), bool))  # empty masks are not stored
    assert not tr.has_mask(0, 0) and tr.crop(0, 0) is None
    tr.set_crop(0, 0, 2, 3, np.ones((4, 5), bool))
    assert tr.mask(0, 0)[2:6, 3:8].all() and tr.mask(0, 0).sum() == 20
    with pytest.raises(ValueError, match="does not fit"):
        tr.set_crop(0, 0, 38, 3, np.ones((4, 5), bool))


def test_tracks_label_map_overlap_by_score():
    H, W = 30, 40
    a, b = _disk(H, W, 15, 15, 8), _disk(H, W, 22, 15, 8)
    overlap = a & b
    assert overlap.sum() > 20
    for scores in ([0.9, 0.4], [0.2, 0.8]):
        tr = Tracks([(H, W)], ids=[3, 5], scores=scores)
        tr.set_mask(0, 0, a)
        tr.set_mask(1, 0, b)
        lab = tr.label_map(0)
        winner = 3 if scores[0] > scores[1] else 5
        assert lab.dtype == np.int32
        assert np.all(lab[overlap] == winner)
        assert np.all(lab[a & ~b] == 3) and np.all(lab[b & ~a] == 5) and np.all(lab[~(a | b)] == 0)
    tie = Tracks([(H, W)], ids=[3, 5], scores=[0.5, 0.5])
    tie.set_mask(1, 0, b)
    tie.set_mask(0, 0, a)
    assert np.all(tie.label_map(0)[overlap] == 3)  # ties go to the lower track index


def test_tracks_from_and_to_label_maps():
    rng = np.random.default_rng(0)
    maps = [rng.integers(0, 4, size=(12, 16)).astype(np.uint16) for _ in range(3)]
    maps[1][maps[1] == 2] = 0  # object 2 absent from frame 1
    tr = Tracks.from_label_maps(maps)
    assert tr.consistent and tr.ids.tolist() == [1, 2, 3]
    assert tr.frames_of(1) == [0, 2]
    for f, m in enumerate(tr.label_maps()):
        np.testing.assert_array_equal(m, maps[f])
    per_view = Tracks.from_label_maps(maps, consistent=False)
    assert not per_view.consistent
    assert per_view.n_objects == 3 + 2 + 3
    assert per_view.meta["source"][:4] == [(0, 1), (0, 2), (0, 3), (1, 1)]
    k = per_view.meta["source"].index((2, 3))
    np.testing.assert_array_equal(per_view.mask(k, 2), maps[2] == 3)
    with pytest.raises(ValueError, match="must be integer"):
        Tracks.from_label_maps([np.zeros((4, 4), np.float32)])
    with pytest.raises(ValueError, match="must be 2-D"):
        Tracks.from_label_maps([np.zeros((4, 4, 1), np.int32)])


def test_tracks_arrays_and_file_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    masks = rng.random((3, 2, 20, 24)) > 0.7
    masks[1, 0] = False
    tr = Tracks.from_masks(masks, ids=[4, 9, 11], scores=[0.3, 0.9, 0.6])
    assert len(list(tr.items())) == 5
    back = Tracks.from_arrays(tr.to_arrays())
    tr.save(tmp_path / "t.npz")
    loaded = Tracks.load(tmp_path / "t.npz")
    for other in (back, loaded):
        assert other.ids.tolist() == [4, 9, 11] and other.consistent
        np.testing.assert_allclose(other.scores, [0.3, 0.9, 0.6], rtol=1e-6)
        for k in range(3):
            for f in range(2):
                np.testing.assert_array_equal(other.mask(k, f), masks[k, f])
        assert not other.has_mask(1, 0)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a samv3d tracks file .not an .npz archive"):
        Tracks.load(tmp_path / "bad.npz")
    sub = tr.subset([2, 0])
    assert sub.ids.tolist() == [11, 4]
    np.testing.assert_array_equal(sub.mask(0, 1), masks[2, 1])


def test_tracks_validation():
    with pytest.raises(ValueError, match=r"frame_sizes must have shape \(N, 2\)"):
        Tracks([40, 60])
    with pytest.raises(ValueError, match="positive"):
        Tracks([(4, 4)], ids=[0])
    with pytest.raises(ValueError, match="unique"):
        Tracks([(4, 4)], ids=[2, 2])
    with pytest.raises(ValueError, match="2 ids but 1 scores"):
        Tracks([(4, 4)], ids=[1, 2], scores=[0.5])
    tr = Tracks([(4, 5)], ids=[1])
    with pytest.raises(ValueError, match=r"must have shape \(4, 5\)"):
        tr.set_mask(0, 0, np.zeros((5, 4), bool))
    with pytest.raises(ValueError, match="must be bool"):
        tr.set_mask(0, 0, np.zeros((4, 5), np.uint8))
    with pytest.raises(IndexError):
        tr.set_mask(1, 0, np.zeros((4, 5), bool))
    with pytest.raises(ValueError, match="must be a"):
        Tracks.from_masks(np.zeros((2, 4, 5), bool))
    with pytest.raises(KeyError):
        tr.index_of(8)
