"""mapping.lift: pixels -> world points, filters with exact counts, masks per point, inverse index."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import LiftConfig
from mapping.lift import FILTERS, lift, lift_frames
from samv3d.scene import Cameras, Frames, Geometry, Tracks, invert_pose

H, W = 24, 32


def _cams(n=2, seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[40.0, 0.0, 15.5], [0.0, 42.0, 11.5], [0.0, 0.0, 1.0]])
    T = []
    for i in range(n):
        a = rng.normal(size=3) * 0.2
        from scipy.spatial.transform import Rotation

        M = np.eye(4)
        M[:3, :3] = Rotation.from_rotvec(a).as_matrix()
        M[:3, 3] = rng.normal(size=3)
        T.append(M)
    return Cameras(np.repeat(K[None], n, 0), np.stack(T), np.tile([H, W], (n, 1)))


def _geometry(depth, conf=None, n=None):
    depth = np.asarray(depth, np.float32)
    return Geometry(depth, _cams(len(depth)), confidence=conf)


def test_round_trip_project_unproject():
    rng = np.random.default_rng(1)
    depth = rng.uniform(1.0, 3.0, size=(2, H, W)).astype(np.float32)
    g = _geometry(depth)
    img = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)
    pts = lift(g, None, Frames([img, img]), LiftConfig(flying_pixel_jump=0))
    assert len(pts) == 2 * H * W
    for f in range(2):
        sel = pts.frame == f
        uv, z = g.cameras.project(pts.xyz[sel].astype(np.float64), f)
        np.testing.assert_allclose(uv, pts.pixel[sel], atol=2e-3)
        np.testing.assert_allclose(z, depth[f][pts.pixel[sel, 1], pts.pixel[sel, 0]], rtol=1e-5)
        # same points as the data model's own unprojection
        ref = g.cameras.unproject_depth(depth[f], f)[pts.pixel[sel, 1], pts.pixel[sel, 0]]
        np.testing.assert_allclose(pts.xyz[sel], ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(pts.rgb[pts.frame == 0], img[pts.pixel[pts.frame == 0, 1], pts.pixel[pts.frame == 0, 0]])
    assert not pts.labelled.any() and pts.mask_ptr[-1] == 0


def test_filters_drop_exactly_what_they_say():
    depth = np.full((1, H, W), 2.0, np.float32)
    depth[0, 0, :5] = 0.0          # 5 invalid
    depth[0, 1, :3] = np.nan       # 3 invalid
    depth[0, 2, :4] = 10.0         # 4 beyond depth_max (also a depth edge: far side of row 3? no: row 3 is 2.0 < 10*0.95)
    conf = np.full((1, H, W), 5.0, np.float32)
    conf[0, 5, :6] = 1.0           # 6 below conf_min
    conf[0, 6:, :] = np.linspace(2.0, 4.0, (H - 6) * W).reshape(H - 6, W)
    g = _geometry(depth, conf)
    cfg = LiftConfig(depth_max=5.0, conf_min=1.5, flying_pixel_jump=0)
    pts = lift(g, None, config=cfg)
    r = pts.report
    assert r["invalid_depth"] == 8
    assert r["depth_range"] == 4
    assert r["confidence"] == 6
    assert r["confidence_percentile"] == 0 and r["flying_pixel"] == 0 and r["mask_boundary"] == 0
    assert r["points"] == H * W - 18 == len(pts)
    assert set(FILTERS) <= set(r)
    # percentile: drop the lowest 25 % of each frame's remaining confidences (strictly below)
    p = lift(g, None, config=cfg.replace(conf_drop_percentile=25.0)).report
    remaining = conf[0][np.isfinite(depth[0]) & (depth[0] > 0) & (depth[0] <= 5) & (conf[0] >= 1.5)]
    thr = np.percentile(remaining, 25.0)
    assert p["confidence_percentile"] == int((remaining < thr).sum()) > 0


def test_flying_pixels_far_side_of_depth_edge():
    depth = np.full((1, H, W), 3.0, np.float32)
    depth[0, :, :10] = 1.0  # near wall on the left: its edge column 9 is kept, far column 10 dropped
    g = _geometry(depth)
    pts = lift(g, None, config=LiftConfig(flying_pixel_jump=0.05))
    assert pts.report["flying_pixel"] == H
    dropped = np.ones((H, W), bool)
    dropped[pts.pixel[:, 1], pts.pixel[:, 0]] = False
    assert dropped[:, 10].all() and dropped.sum() == H
    # a small relative change is not an edge
    depth[0, :, :10] = 2.9
    assert lift(_geometry(depth), None, config=LiftConfig(flying_pixel_jump=0.05)).report["flying_pixel"] == 0


def _two_masks(n=1):
    a = np.zeros((H, W), bool)
    a[4:12, 4:14] = True
    b = np.zeros((H, W), bool)
    b[8:20, 10:24] = True  # overlaps a in [8:12, 10:14]
    masks = np.stack([np.stack([a] * n), np.stack([b] * n)])
    return Tracks.from_masks(masks, ids=[7, 3], scores=[0.9, 0.6]), a, b


def test_masks_per_point_overlap_and_primary():
    tr, a, b = _two_masks()
    g = _geometry(np.full((1, H, W), 2.0, np.float32))
    pts = lift(g, tr, config=LiftConfig(flying_pixel_jump=0))
    idx = pts.pixel_index(0)
    both = idx[a & b]
    assert len(both) == 16
    assert all(sorted(pts.masks_of(i).tolist()) == [0, 1] for i in both)
    assert set(pts.primary_id[both].tolist()) == {7}  # higher score wins
    np.testing.assert_allclose(pts.primary_score[both], 0.9)
    only_b = idx[b & ~a]
    assert set(pts.primary_id[only_b].tolist()) == {3}
    none = idx[~a & ~b]
    assert (pts.primary_track[none] == -1).all() and (pts.n_masks[none] == 0).all()
    assert pts.labelled.all()
    np.testing.assert_array_equal(np.bincount(pts.mask_track), [a.sum(), b.sum()])
    np.testing.assert_array_equal(np.unique(pts.mask_id), [3, 7])


def test_boundary_erosion_counts_and_modes():
    tr, a, b = _two_masks()
    g = _geometry(np.full((1, H, W), 2.0, np.float32))
    label = tr.label_map(0)
    # expected: pixels whose 3x3 neighbourhood (replicated border) has more than one label
    pad = np.pad(label, 1, mode="edge")
    win = np.stack([pad[dy : dy + H, dx : dx + W] for dy in range(3) for dx in range(3)])
    expect = win.max(0) != win.min(0)
    cfg = LiftConfig(flying_pixel_jump=0, boundary_erosion_px=1)
    pts = lift(g, tr, config=cfg)
    assert pts.report["mask_boundary"] == int(expect.sum())
    assert len(pts) == H * W  # abstain keeps the points
    idx = pts.pixel_index(0)
    assert not pts.labelled[idx[expect]].any() and pts.labelled[idx[~expect]].all()
    assert (pts.n_masks[idx[expect]] == 0).all()
    dropped = lift(g, tr, config=cfg.replace(boundary_mode="drop"))
    assert len(dropped) == H * W - int(expect.sum())


def test_masks_at_other_resolution_are_resized():
    tr, a, b = _two_masks()
    big = Tracks.from_masks(np.stack([np.repeat(np.repeat(tr.mask(k, 0), 2, 0), 2, 1)[None] for k in range(2)]),
                            ids=[7, 3], scores=[0.9, 0.6])
    g = _geometry(np.full((1, H, W), 2.0, np.float32))
    p1 = lift(g, tr, config=LiftConfig(flying_pixel_jump=0))
    p2 = lift(g, big, config=LiftConfig(flying_pixel_jump=0))
    np.testing.assert_array_equal(p1.primary_id, p2.primary_id)
    np.testing.assert_array_equal(p1.mask_ptr, p2.mask_ptr)


def test_inverse_index_and_streaming():
    rng = np.random.default_rng(3)
    depth = rng.uniform(1, 2, (3, H, W)).astype(np.float32)
    depth[1, 5, 7] = 0
    g = _geometry(depth)
    tr, _, _ = _two_masks(3)
    pts = lift(g, tr, config=LiftConfig(flying_pixel_jump=0))
    parts = list(lift_frames(g, tr, config=LiftConfig(flying_pixel_jump=0)))
    assert [len(p) for p in parts] == [H * W, H * W - 1, H * W]
    np.testing.assert_array_equal(np.concatenate([p.xyz for p in parts]), pts.xyz)
    assert pts.report["invalid_depth"] == 1
    for f in range(3):
        idx = pts.pixel_index(f)
        ok = idx >= 0
        assert ok.sum() == (pts.frame == f).sum()
        vv, uu = np.nonzero(ok)
        np.testing.assert_array_equal(pts.pixel[idx[ok]], np.stack([uu, vv], 1))
    assert pts.pixel_index(1)[5, 7] == -1
    q = pts.point_at([1, 2, 0, 0], [7, 3, 100, 3.2], [5, 4, 0, 2.9])
    assert q[0] == -1 and q[2] == -1
    assert pts.frame[q[1]] == 2 and tuple(pts.pixel[q[1]]) == (3, 4)
    assert tuple(pts.pixel[q[3]]) == (3, 3)
    sub = lift(g, tr, frame_indices=[2], config=LiftConfig(flying_pixel_jump=0))
    assert set(sub.frame.tolist()) == {2}


def test_bad_inputs():
    g = _geometry(np.full((2, H, W), 2.0, np.float32))
    tr, _, _ = _two_masks(1)
    with pytest.raises(ValueError, match="tracks cover 1 frames"):
        lift(g, tr)
    with pytest.raises(IndexError):
        lift(g, None, frame_indices=[5])
    with pytest.raises(ValueError, match="conf_drop_percentile"):
        LiftConfig(conf_drop_percentile=100)
    with pytest.raises(ValueError, match="unknown key"):
        LiftConfig.from_dict({"depth_maxx": 3})


def test_mask_bleeding_past_a_silhouette_abstains():
    depth = np.full((1, H, W), 3.0, np.float32)
    depth[0, :, :10] = 1.0  # near object in columns 0..9, background behind
    m = np.zeros((H, W), bool)
    m[4:12, 5:15] = True  # the mask bleeds 5 columns onto the background
    tr = Tracks.from_masks(m[None, None])
    g = _geometry(depth)
    pts = lift(g, tr, config=LiftConfig(flying_pixel_jump=0, mask_depth_edge_px=3, mask_silhouette_slope=0))
    assert pts.report["mask_depth_edge"] == 8 * 3  # columns 10..12 are within 3 px of the object
    idx = pts.pixel_index(0)
    assert not pts.labelled[idx[4:12, 10:13]].any()
    assert pts.labelled[idx[4:12, 13:15]].all() and pts.labelled[idx[4:12, 5:10]].all()
    assert len(pts) == H * W  # geometry kept
    off = lift(g, tr, config=LiftConfig(flying_pixel_jump=0, mask_depth_edge_px=0, mask_silhouette_slope=0))
    assert off.report["mask_depth_edge"] == 0 and off.labelled.all()


def test_mask_parts_behind_a_silhouette_abstain():
    depth = np.full((1, H, W), 3.0, np.float32)
    depth[0, :, :10] = 1.0  # near object in columns 0..9, background behind
    depth[0, :, 20:] = np.linspace(1.0, 2.0, W - 20)[None, :]  # a steep but continuous ramp
    m = np.zeros((H, W), bool)
    m[4:12, 2:16] = True  # object mask bleeding 6 columns onto the far background
    ramp = np.zeros((H, W), bool)
    ramp[14:20, 20:32] = True  # a mask on the ramp: one connected surface, nothing cut off
    tr = Tracks.from_masks(np.stack([m[None], ramp[None]]))
    g = _geometry(depth)
    pts = lift(g, tr, config=LiftConfig(flying_pixel_jump=0, mask_silhouette_jump=0.05))
    idx = pts.pixel_index(0)
    # columns 10..15 lie behind the object's silhouette: kept as geometry, no vote
    assert not pts.labelled[idx[4:12, 10:16]].any()
    assert pts.labelled[idx[4:12, 2:10]].all() and pts.labelled[idx[14:20, 20:32]].all()
    assert pts.report["mask_depth_edge"] == 8 * 6 and len(pts) == H * W
    # the same bleed onto a *nearer* surface (in front of the object) is kept
    depth2 = depth.copy()
    depth2[0, :, 10:20] = 0.5
    p2 = lift(_geometry(depth2), tr, config=LiftConfig(flying_pixel_jump=0, mask_silhouette_jump=0.05))
    assert p2.report["mask_depth_edge"] == 0 and p2.labelled.all()
    assert lift(g, tr, config=LiftConfig(flying_pixel_jump=0, mask_silhouette_slope=0)).report["mask_depth_edge"] == 0
    # the default threshold in pixel footprints (slope 6) finds the same bleed and keeps the ramp
    d = lift(g, tr, config=LiftConfig(flying_pixel_jump=0))
    assert not d.labelled[idx[4:12, 10:16]].any() and d.labelled[idx[14:20, 20:32]].all()
    assert d.report["mask_depth_edge"] == 8 * 6


def test_silhouette_cut_ignores_depth_noise():
    # a face-on object with an exact mask, depth with 1 % (relative) noise: at f = 550 the
    # default threshold is 6 / 550 = 1.1 %, which raw neighbour differences (std 1.4 %) cross
    # everywhere; steps are then taken from the median depth and nothing is cut
    from samv3d.scene import Cameras

    Hn, Wn, f = 120, 160, 550.0
    K = np.array([[f, 0, (Wn - 1) / 2], [0, f, (Hn - 1) / 2], [0, 0, 1.0]])
    cams = Cameras(K[None], np.eye(4)[None], np.array([[Hn, Wn]]))
    rng = np.random.default_rng(0)
    m = np.zeros((Hn, Wn), bool)
    m[30:90, 40:120] = True
    d = 2.0 * (1 + 0.01 * rng.standard_normal((Hn, Wn)))
    tr = Tracks.from_masks(m[None, None])
    p = lift(Geometry(d[None].astype(np.float32), cams), tr, config=LiftConfig(flying_pixel_jump=0))
    assert p.report["mask_depth_edge"] == 0 and p.labelled.all()
    # a real bleed past the silhouette onto a background 1 m behind is still found
    d2 = d.copy()
    d2[:, 100:] += 1.0
    p2 = lift(Geometry(d2[None].astype(np.float32), cams), tr, config=LiftConfig(flying_pixel_jump=0))
    idx = p2.pixel_index(0)
    assert not p2.labelled[idx[30:90, 101:120]].any() and p2.labelled[idx[30:90, 40:99]].all()


@pytest.mark.parametrize("r, eroded, dilation", [(0, False, 0), (-2, True, 0), (2, False, 2), (-1, True, 0), (3, False, 3)])
def test_mask_fit_finds_eroded_and_dilated_masks(r, eroded, dilation):
    # a 10x12 box 1 m away on a wall 2 m away (a depth step all round it), masked exactly,
    # eroded (r < 0) or dilated (r > 0) by |r| px
    from mapping.lift import _mask_fit

    d = np.full((H, W), 2.0, np.float32)
    d[6:16, 10:22] = 1.0
    m = np.zeros((H, W), np.uint16)
    m[6 - r: 16 + r, 10 - r: 22 + r] = 1
    er, dil = _mask_fit(m, d, np.ones((H, W), bool), 0.05, 3)
    assert bool(er[1]) == eroded and int(dil[1]) == dilation, (er, dil)


def test_eroded_mask_rim_is_a_near_miss_and_dilated_rim_casts_no_vote():
    d = np.full((2, H, W), 2.0, np.float32)
    d[:, 6:16, 10:22] = 1.0
    tr = Tracks(np.tile([H, W], (2, 1)), [1, 2])
    m = np.zeros((H, W), bool)
    m[8:14, 12:20] = True  # frame 0: object 1 eroded by 2 px
    tr.set_mask(0, 0, m)
    m = np.zeros((H, W), bool)
    m[5:17, 9:23] = True  # frame 1: object 2 dilated by 1 px
    tr.set_mask(1, 1, m)
    # (the silhouette cut off: it would take the dilated ring first, as a part behind the box)
    pts = lift(_geometry(d), tr, config=LiftConfig(flying_pixel_jump=0, mask_silhouette_slope=0))
    f0 = pts.frame == 0
    u, v = pts.pixel[:, 0], pts.pixel[:, 1]
    rim0 = f0 & (u >= 9) & (u < 23) & (v >= 5) & (v < 17) & ~((u >= 12) & (u < 20) & (v >= 8) & (v < 14))
    rim0 &= (u >= 12 - 3) & (u < 20 + 3) & (v >= 8 - 3) & (v < 14 + 3)
    assert (pts.near_track[rim0] == 0).all() and (pts.near_track[~rim0] == -1).all()
    # the dilated mask's 1-px ring (on the wall) is unlabelled; its object pixels vote
    f1 = pts.frame == 1
    ring = f1 & (u >= 9) & (u < 23) & (v >= 5) & (v < 17) & ~((u >= 10) & (u < 22) & (v >= 6) & (v < 16))
    assert not pts.labelled[ring].any() and pts.labelled[f1 & ~ring].all()
    assert pts.report["mask_dilated_rim"] == int(ring.sum())
    # off: no near misses, every pixel votes
    off = lift(_geometry(d), tr, config=LiftConfig(flying_pixel_jump=0, mask_silhouette_slope=0, mask_fit_px=0))
    assert off.near_track is None and off.labelled.all()
