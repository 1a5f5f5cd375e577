"""mapping.fuse on hand-made voxel cases: votes, thresholds, ties, weights, split, merge, streaming."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.config import FuseConfig
from mapping.fuse import VoxelVotes, fuse_points, pack_keys, unpack_keys
from mapping.lift import LiftedPoints

VS = 0.1


def batch(points, frame=0, track_ids=(1, 2, 3), scores=None):
    """LiftedPoints from ``[(xyz, [track indices], conf, rgb)]`` (labelled; [] = background)."""
    xyz = np.array([p[0] for p in points], np.float32).reshape(-1, 3)
    masks = [list(p[1]) for p in points]
    conf = np.array([p[2] if len(p) > 2 else 1.0 for p in points], np.float32)
    rgb = np.array([p[3] if len(p) > 3 else (10, 20, 30) for p in points], np.uint8).reshape(-1, 3)
    K = len(track_ids)
    sc = np.ones(K, np.float32) if scores is None else np.asarray(scores, np.float32)
    ptr = np.concatenate([[0], np.cumsum([len(m) for m in masks])]).astype(np.int64)
    mt = np.array([k for m in masks for k in m], np.int32)
    M = len(xyz)
    prim = np.array([max(m, key=lambda k: (sc[k], -k)) if m else -1 for m in masks], np.int32)
    return LiftedPoints(
        xyz=xyz, rgb=rgb, frame=np.full(M, frame, np.int32), pixel=np.zeros((M, 2), np.int32),
        depth=np.ones(M, np.float32), conf=conf, weight=np.ones(M, np.float32), labelled=np.ones(M, bool),
        mask_ptr=ptr, mask_track=mt, mask_score=sc[mt] if len(mt) else np.zeros(0, np.float32),
        primary_track=prim, primary_score=np.where(prim >= 0, sc[np.maximum(prim, 0)], 0).astype(np.float32),
        track_ids=np.asarray(track_ids, np.int64), sizes=np.array([[4, 4]] * 8), report={"points": M},
    )


def centre(i, j, k):
    return ((i + 0.5) * VS, (j + 0.5) * VS, (k + 0.5) * VS)


CFG = FuseConfig(voxel_size=VS, background_weight=1.0, merge_overlap=None, split_gap_voxels=0, min_object_voxels=1,
                 smooth_iterations=0)  # each mechanism on its own; the majority filter has its own test


def fused(batches, cfg=CFG, **kw):
    return fuse_points(batches, cfg, **kw)


def label_at(m, p):
    d = np.linalg.norm(m.xyz - np.asarray(p, np.float32), axis=1)
    return int(m.instance[np.argmin(d)])


def test_pack_keys_round_trip_and_range():
    g = np.array([[0, 0, 0], [-5, 7, -(1 << 20)], [(1 << 20) - 1, 3, 2]])
    np.testing.assert_array_equal(unpack_keys(pack_keys(g)), g)
    with pytest.raises(ValueError, match="voxel size"):
        pack_keys(np.array([[1 << 20, 0, 0]]))


def test_vote_share_threshold():
    # voxel A: 3 votes for track 0, 1 background; voxel B: 1 vote track 0, 3 background
    pts = [(centre(0, 0, 0), [0])] * 3 + [(centre(0, 0, 0), [])] + [(centre(5, 0, 0), [0])] + [(centre(5, 0, 0), [])] * 3
    m = fused([batch(pts)])
    assert m.n_points == 2
    assert label_at(m, centre(0, 0, 0)) == 1 and label_at(m, centre(5, 0, 0)) == -1
    assert m.score[m.instance == 1][0] == pytest.approx(0.75)
    assert m.score[m.instance == -1][0] == pytest.approx(0.75)  # background share
    m2 = fused([batch(pts)], CFG.replace(vote_threshold=0.8))
    assert (m2.instance == -1).all() and m2.n_objects == 0
    # with a weaker background vote the minority voxel flips
    m3 = fused([batch(pts)], CFG.replace(background_weight=0.2))
    assert label_at(m3, centre(5, 0, 0)) == 1  # 1 / (1 + 0.6) = 0.625


def test_ties_are_unassigned():
    pts = [(centre(0, 0, 0), [0])] * 2 + [(centre(0, 0, 0), [1])] * 2  # object vs object
    pts += [(centre(3, 0, 0), [2])] * 2 + [(centre(3, 0, 0), [])] * 2  # object vs background
    m = fused([batch(pts)], CFG.replace(vote_threshold=0.0))
    assert (m.instance == -1).all()
    # breaking the tie by one vote assigns it
    m = fused([batch(pts + [(centre(0, 0, 0), [1])])], CFG.replace(vote_threshold=0.0))
    assert label_at(m, centre(0, 0, 0)) == 2


def test_confidence_and_score_weight_votes():
    pts = [(centre(0, 0, 0), [0], 5.0)] + [(centre(0, 0, 0), [1], 1.0)] * 3
    assert label_at(fused([batch(pts)]), centre(0, 0, 0)) == 1  # 5 vs 3
    assert label_at(fused([batch(pts)], CFG.replace(use_confidence=False)), centre(0, 0, 0)) == 2  # 1 vs 3
    pts = [(centre(0, 0, 0), [0])] * 2 + [(centre(0, 0, 0), [1])] * 3
    assert label_at(fused([batch(pts, scores=[1.0, 0.5, 1.0])]), centre(0, 0, 0)) == 1  # 2 vs 1.5


def test_overlapping_masks_vote_for_each():
    # each point is in both masks 0 and 1 (scores 1 and 0.5) -> 0 wins with share 2/3
    pts = [(centre(0, 0, 0), [0, 1])] * 3
    m = fused([batch(pts, scores=[1.0, 0.5, 1.0])])
    assert label_at(m, centre(0, 0, 0)) == 1
    assert m.score[0] == pytest.approx(2 / 3)
    assert m.point_attrs["n_obs"][0] == 3  # points counted once, not once per mask


def test_centroid_colour_and_unassigned_kept():
    pts = [((0.01, 0.02, 0.03), [0], 1.0, (0, 0, 0)), ((0.03, 0.04, 0.05), [0], 1.0, (100, 50, 20)),
           ((0.55, 0.55, 0.55), [], 1.0, (255, 255, 255))]
    m = fused([batch(pts)])
    o = m.object(1)
    np.testing.assert_allclose(o.points[0], [0.02, 0.03, 0.04], atol=1e-7)
    np.testing.assert_array_equal(o.colors[0], [50, 25, 10])
    assert m.n_unassigned == 1 and m.instance[-1] == -1
    np.testing.assert_array_equal(m.rgb[-1], [255, 255, 255])
    assert m.meta["fuse"]["masked_points"] == 2
    assert m.meta["fuse"]["unassigned_masked_fraction"] == 0.0


def test_disconnected_parts_split_keeps_largest():
    big = [(centre(i, 0, 0), [0]) for i in range(6)]            # 6 connected voxels
    small = [(centre(20 + i, 0, 0), [0]) for i in range(2)]     # 2 voxels far away
    gap1 = [(centre(8, 0, 0), [0])]                              # one voxel gap from the big part
    cfg = CFG.replace(split_gap_voxels=1)
    m = fused([batch(big + small + gap1)], cfg)
    assert m.object(1).n_points == 6
    assert m.meta["fuse"]["split"]["parts_dropped"] == 2
    assert m.meta["fuse"]["split"]["voxels_dropped"] == 3
    assert m.object(1).meta == {"dropped_parts": 2, "dropped_voxels": 3}
    assert m.n_unassigned == 3
    # a coarser connectivity grid bridges the one-voxel gap (voxels 0..5 and 8 -> cells 0..2, 4)
    m2 = fused([batch(big + small + gap1)], CFG.replace(split_gap_voxels=2))
    assert m2.object(1).n_points == 6  # cells 0..2 and 4 are not adjacent
    m3 = fused([batch(big + small + gap1)], CFG.replace(split_gap_voxels=3))
    assert m3.object(1).n_points == 7 and m3.meta["fuse"]["split"]["parts_dropped"] == 1
    # diagonal neighbours are connected (26-neighbourhood)
    diag = [(centre(i, i, i), [1]) for i in range(4)]
    m4 = fused([batch(diag)], cfg)
    assert m4.object(2).n_points == 4


def test_min_object_voxels_dissolves():
    pts = [(centre(i, 0, 0), [0]) for i in range(5)] + [(centre(0, 5, 0), [1]), (centre(1, 5, 0), [1])]
    m = fused([batch(pts)], CFG.replace(min_object_voxels=3))
    assert m.ids.tolist() == [1] and m.meta["fuse"]["dissolved_small"] == 1 and m.n_unassigned == 2


def test_merge_by_overlap():
    # tracks 0 and 1 cover the same 10 voxels in different frames (a duplicate id); track 2 adjacent
    a = [batch([(centre(i, 0, 0), [0]) for i in range(10)], frame=0)]
    b = [batch([(centre(i, 0, 0), [1]) for i in range(8)], frame=1)]
    c = [batch([(centre(i, 1, 0), [2]) for i in range(10)], frame=2)]
    cfg = CFG.replace(merge_overlap=0.8, support_share=0.3)
    m = fused(a + b + c, cfg)
    assert m.ids.tolist() == [1, 3]
    o = m.object(1)
    assert o.n_points == 10 and o.meta["merged_ids"] == [1, 2] and o.source_id == 1
    assert o.frames == {0: 10, 1: 8}
    assert m.meta["fuse"]["merged"] == 1
    # without merging the duplicate ids tie on voxels 0..7 (unassigned); 8, 9 stay with id 1
    m2 = fused(a + b + c, CFG)
    assert m2.ids.tolist() == [1, 3] and m2.object(1).n_points == 2


def test_streaming_equals_one_batch():
    rng = np.random.default_rng(0)
    pts = [(tuple(rng.uniform(0, 1, 3)), [int(k)] if k < 3 else [], float(rng.uniform(1, 3)))
           for k in rng.integers(0, 4, 400)]
    one = fused([batch(pts)], CFG.replace(split_gap_voxels=2))
    many = fused([batch(pts[i : i + 37]) for i in range(0, 400, 37)], CFG.replace(split_gap_voxels=2))
    order1 = np.lexsort(one.xyz.T)
    order2 = np.lexsort(many.xyz.T)
    np.testing.assert_allclose(one.xyz[order1], many.xyz[order2], atol=1e-6)
    np.testing.assert_array_equal(one.instance[order1], many.instance[order2])
    np.testing.assert_allclose(one.score[order1], many.score[order2], rtol=1e-5)


def test_accumulator_consolidates_and_bounds_memory():
    acc = VoxelVotes(VS)
    b = batch([(centre(i % 7, 0, 0), [i % 3]) for i in range(50)])
    for _ in range(20):
        acc.add(b)
    vid, code, W = acc.votes()
    assert acc.n == 7 and len(vid) == len(np.unique(vid * (1 << 24) + code))
    assert W[0].sum() == pytest.approx(20 * 50) and W[7].sum() == 1000 and W[8].sum() == 20 * 7 * 3 - 20 * 0
    assert acc.count[: acc.n].sum() == 1000


def test_per_view_tracks_are_associated():
    # 3 frames, each with its own per-view track ids covering overlapping parts of 2 objects
    fr = []
    for f in range(3):
        obj1 = [(centre(i, 0, 0), [2 * f]) for i in range(f, f + 8)]
        obj2 = [(centre(i, 6, 0), [2 * f + 1]) for i in range(f, f + 8)]
        fr.append(batch(obj1 + obj2, frame=f, track_ids=tuple(range(1, 7))))
    m = fuse_points(fr, CFG.replace(associate_voxel_factor=1, associate_overlap=0.5), consistent=False)
    assert m.n_objects == 2
    assert m.meta["fuse"]["association"]["groups"] == 2
    assert sorted(o.n_points for o in m.objects) == [10, 10]
    assert all(o.source_id is None and o.meta["n_masks"] == 3 for o in m.objects)
    assert all(sorted(o.frames) == [0, 1, 2] for o in m.objects)


def test_background_counts_only_where_the_object_was_segmented():
    x = centre(0, 0, 0)
    f0 = batch([(x, [0])], frame=0)
    f1 = batch([(x, [])] * 3 + [(centre(9, 9, 9), [1])], frame=1)  # object 0 not segmented in frame 1
    m = fused([f0, f1])
    assert label_at(m, x) == 1 and m.score[m.instance == 1][0] == 1.0
    m = fused([f0, f1], CFG.replace(presence_aware_background=False))
    assert label_at(m, x) == -1
    f2 = batch([(x, [])] * 3 + [(centre(9, 9, 0), [0])], frame=2)  # segmented in frame 2, not here
    m = fused([f0, f1, f2])
    assert label_at(m, x) == -1 and m.meta["fuse"]["frame_mask_sets"] == 2  # {0}, {1}


def test_majority_filter_fills_holes_with_voted_labels_only():
    # a 5x5x1 slab of object 0; the centre voxel's own votes lost to background (1 vs 2) and the
    # voxel next to it has no vote for object 0 at all (only background)
    slab = [(centre(i, j, 0), [0]) for i in range(5) for j in range(5) if (i, j) not in ((2, 2), (2, 3))]
    hole = [(centre(2, 2, 0), [0])] + [(centre(2, 2, 0), [])] * 2
    bare = [(centre(2, 3, 0), [])]
    pts = slab + hole + bare
    off = fused([batch(pts)])
    assert label_at(off, centre(2, 2, 0)) == -1 and label_at(off, centre(2, 3, 0)) == -1
    on = fused([batch(pts)], CFG.replace(smooth_iterations=1))
    assert label_at(on, centre(2, 2, 0)) == 1  # 7 of 8 observed neighbours hold object 0, it has votes
    assert label_at(on, centre(2, 3, 0)) == -1  # never a label that no view saw there
    assert on.meta["fuse"]["smoothed"]["filled"] == 1
    # the filled voxel takes the object's own points (its background points stay unassigned)
    assert on.object(1).n_points == off.object(1).n_points + 1
    # an edge voxel with fewer than 6 observed neighbours is left alone
    edge = [(centre(i, 0, 0), [0]) for i in range(1, 4)] + [(centre(0, 0, 0), [0]), (centre(0, 0, 0), [])] * 1
    e = fused([batch(edge + [(centre(0, 0, 0), [])])], CFG.replace(smooth_iterations=1))
    assert label_at(e, centre(0, 0, 0)) == -1


def test_per_frame_batches_match_one_two_frame_batch():
    # the one reducer on per-frame batches and on the same points as one two-frame batch (each
    # frame's background votes keep their own mask set): the same vote table and voxel sums (to
    # the rounding of summing in a different order)
    rng = np.random.default_rng(5)
    frames = []
    for f in range(2):
        pts = [(tuple(rng.uniform(0, 0.6, 3)), [int(k)] if k < 3 else [], float(rng.uniform(1, 3)),
                tuple(int(c) for c in rng.integers(0, 256, 3))) for k in rng.integers(0, 4, 300)]
        frames.append(batch(pts, frame=f))
    fast, slow = VoxelVotes(VS, True, 0.5), VoxelVotes(VS, True, 0.5)
    for b in frames:
        fast.add(b)
    slow.add(LiftedPoints.concatenate(frames))
    vf, cf, Wf = fast.votes()
    vs_, cs, Ws = slow.votes()
    kf = np.lexsort((cf, fast.vkey[vf]))
    ks = np.lexsort((cs, slow.vkey[vs_]))
    np.testing.assert_array_equal(fast.vkey[vf][kf], slow.vkey[vs_][ks])
    np.testing.assert_array_equal(cf[kf], cs[ks])
    np.testing.assert_allclose(Wf[:8, kf], Ws[:8, ks], rtol=1e-6, atol=1e-6)
    assert Wf[8].max() == 2  # row 8 counts batches (frames fed one by one here)
    of, os_ = np.argsort(fast.vkey[: fast.n]), np.argsort(slow.vkey[: slow.n])
    np.testing.assert_allclose(fast.centroids[of], slow.centroids[os_], rtol=1e-6)
    np.testing.assert_array_equal(fast.count[: fast.n][of], slow.count[: slow.n][os_])
    np.testing.assert_array_equal(fast.masked[: fast.n][of], slow.masked[: slow.n][os_])
    np.testing.assert_allclose(fast.sum_conf[: fast.n][of], slow.sum_conf[: slow.n][os_], rtol=1e-6)


def test_one_view_minority_off_the_owning_surface_keeps_its_points():
    # a 5x5-voxel table patch (16 background points per voxel on the plane z = 0.02) seen in one
    # frame; in the centre voxel 3 points of object 1 lie 0.5 voxel above the plane (an object's
    # lowest points resting on the table) and 3 points of object 2 lie on the plane (a mask
    # leaking onto the table). Both are one-view minorities (share 3 / 19 ~ 0.16).
    g = (np.arange(4) + 0.5) / 4 * VS
    pts = []
    for i in range(5):
        for j in range(5):
            pts += [((i * VS + x, j * VS + y, 0.02), []) for x in g for y in g]
    c = 2.5 * VS
    pts += [((c - 0.02 + 0.02 * t, c, 0.07), [0]) for t in range(3)]
    pts += [((c, c - 0.02 + 0.02 * t, 0.02), [1]) for t in range(3)]
    m = fused([batch(pts)])
    assert m.ids.tolist() == [1]
    o = m.object(1)
    assert o.n_points == 1 and o.points[0] == pytest.approx([c, c, 0.07], abs=1e-6)
    assert m.meta["fuse"]["offset_parts"] == 1
    # the voxel keeps its table point as well, at the centroid of the 16 + 3 other points
    near = np.linalg.norm(m.xyz[:, :2] - [c, c], axis=1) < 0.5 * VS
    assert sorted(m.instance[near].tolist()) == [-1, 1]
    assert m.xyz[near & (m.instance == -1)][0, 2] == pytest.approx(0.02, abs=1e-6)
    # disabled, or with the object on the plane, neither minority keeps a point
    assert fused([batch(pts)], CFG.replace(part_offset_voxels=None)).n_objects == 0
    low = [((p[0], p[1], 0.02), k) if k == [0] else (p, k) for p, k in pts]
    assert fused([batch(low)]).n_objects == 0
    # 0.5 voxel above the plane passes a 0.3-voxel gap, not a 0.6-voxel one
    assert fused([batch(pts)], CFG.replace(part_offset_voxels=0.6)).n_objects == 0


@pytest.mark.parametrize("kw, msg", [
    (dict(part_offset_voxels=0.0), "part_offset_voxels"), (dict(part_offset_voxels=-1.0), "part_offset_voxels"),
    (dict(part_offset_voxels=float("nan")), "part_offset_voxels"), (dict(part_offset_share=0.0), "part_offset_share"),
    (dict(part_offset_share=1.5), "part_offset_share"), (dict(vote_threshold=1.5), "vote_threshold"),
])
def test_fuse_config_rejects_bad_values(kw, msg):
    with pytest.raises(ValueError, match=msg):
        FuseConfig(**kw)
    assert FuseConfig(part_offset_voxels=None).part_offset_voxels is None


def test_unique_inverse_is_numpys():
    from mapping.fuse import _unique_inverse

    rng = np.random.default_rng(5)
    for n in (0, 1, 2, 7, 1000, 50_000):
        for hi in (3, 1 << 20, 1 << 44, 1 << 62):  # the last: key and index do not fit, np.unique's path
            k = rng.integers(0, hi, n, dtype=np.int64)
            u, inv = np.unique(k, return_inverse=True)
            u2, inv2 = _unique_inverse(k)
            assert u2.dtype == u.dtype and inv2.dtype == inv.dtype and inv2.shape == inv.shape
            np.testing.assert_array_equal(u2, u)
            np.testing.assert_array_equal(inv2, inv)
