"""The weight-free 3D segmenter on hand-made point clouds."""

from __future__ import annotations

import numpy as np
import pytest

from samv3d.baselines.region_growing import (
    RegionGrowingConfig,
    RegionGrowingSegmenter,
    encode_scene,
    grow,
    voxelize,
)

H = 0.02  # sample spacing (m)


def _face(origin, u, v, nu, nv, normal):
    """Cell-centre grid on a rectangle origin + a*u + b*v; returns points and view points."""
    a = (np.arange(nu) + 0.5) * H
    b = (np.arange(nv) + 0.5) * H
    A, B = np.meshgrid(a, b, indexing="ij")
    p = np.asarray(origin, float) + A.reshape(-1, 1) * np.asarray(u, float) + B.reshape(-1, 1) * np.asarray(v, float)
    return p, p + 0.5 * np.asarray(normal, float)  # a camera 0.5 m out along the outward normal


def _box(lo, size, bottom=True):
    """Surface samples of an axis-aligned box (5 or 6 faces), with outward view points."""
    lo = np.asarray(lo, float)
    n = [int(round(s / H)) for s in size]
    sx, sy, sz = size
    ex, ey, ez = np.eye(3)
    faces = [
        (lo + [0, 0, sz], ex, ey, n[0], n[1], ez),       # top
        (lo, ey, ez, n[1], n[2], -ex),                   # -x
        (lo + [sx, 0, 0], ey, ez, n[1], n[2], ex),       # +x
        (lo, ex, ez, n[0], n[2], -ey),                   # -y
        (lo + [0, sy, 0], ex, ez, n[0], n[2], ey),       # +y
    ]
    if bottom:
        faces.append((lo, ex, ey, n[0], n[1], -ez))
    pts, vps = zip(*(_face(*f) for f in faces))
    return np.concatenate(pts), np.concatenate(vps)


def _scene(parts):
    xyz = np.concatenate([p for p, _, _ in parts])
    vps = np.concatenate([v for _, v, _ in parts])
    rgb = np.concatenate([np.tile(np.asarray(c, np.uint8), (len(p), 1)) for p, _, c in parts])
    label = np.concatenate([np.full(len(p), i) for i, (p, _, _) in enumerate(parts)])
    return xyz, rgb, vps, label


def _two_boxes_and_far_marker(color_b=(200, 40, 40)):
    a = _box([0.0, 0.0, 0.0], (0.24, 0.24, 0.24))
    b = _box([0.54, 0.0, 0.0], (0.24, 0.24, 0.24))  # a 0.30 m gap
    far = _box([2.8, 1.0, 0.0], (0.06, 0.06, 0.06))  # stretches the scene: diag ~ 3 m
    return _scene([(*a, (200, 40, 40)), (*b, color_b), (*far, (40, 40, 200))])


def test_voxelize_world_anchored_keys():
    xyz = np.array([[0.05, 0.0, 0.0], [0.09, 0.01, 0.0], [0.11, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    keys, inv, counts = voxelize(xyz, 0.1)
    assert keys.tolist() == [[-1, 0, 0], [0, 0, 0], [1, 0, 0]]  # lexicographic
    assert inv.tolist() == [1, 1, 2, 0] and counts.tolist() == [1, 2, 1]


def test_seeds_in_one_box_grow_exactly_that_box():
    xyz, rgb, vps, label = _two_boxes_and_far_marker(color_b=(200, 40, 40))  # same colour
    g = encode_scene(xyz, rgb, vps)
    assert g.crop_radius == pytest.approx(0.175 * np.linalg.norm(xyz.max(0) - xyz.min(0)))
    assert g.n_voxels == len(xyz)  # voxels (~2.5 mm) are finer than the 2 cm sampling
    for obj in (0, 1):
        on = np.flatnonzero(label == obj)
        seeds = xyz[on[[0, 50, 300, 500, 800]]]
        out = grow(g, seeds)
        np.testing.assert_array_equal(out.point_mask, label == obj)
        assert out.stability == 1.0 and out.snap_distance == pytest.approx(0.0, abs=1e-12)
        assert np.all(out.voxel_masks[0] <= out.voxel_masks[1]) and np.all(out.voxel_masks[1] <= out.voxel_masks[2])


def test_colour_separates_a_poster_from_its_wall():
    # a flat 0.6 x 0.6 wall, with a red 0.2 x 0.2 poster in the middle (same plane)
    p, v = _face([0, 0, 0], [1, 0, 0], [0, 1, 0], 30, 30, [0, 0, 1])
    poster = (p[:, 0] > 0.2) & (p[:, 0] < 0.4) & (p[:, 1] > 0.2) & (p[:, 1] < 0.4)
    rgb = np.where(poster[:, None], [220, 30, 30], [230, 230, 230]).astype(np.uint8)
    far, fv = _box([4.0, 3.0, 0.0], (0.06, 0.06, 0.06))
    xyz = np.concatenate([p, far])
    g = encode_scene(xyz, np.concatenate([rgb, np.full((len(far), 3), 90, np.uint8)]), np.concatenate([v, fv]))
    seed = p[poster][:3]
    out = grow(g, seed)
    np.testing.assert_array_equal(out.point_mask[: len(p)], poster)
    assert not out.point_mask[len(p):].any()
    # a seed on the wall grows the wall without the poster
    wall = grow(g, p[~poster][:1])
    np.testing.assert_array_equal(wall.point_mask[: len(p)], ~poster)


def test_concave_crease_stops_a_box_on_a_floor():
    box_p, box_v = _box([0.3, 0.3, 0.0], (0.2, 0.2, 0.2), bottom=False)
    floor_p, floor_v = _face([0, 0, -H / 2], [1, 0, 0], [0, 1, 0], 40, 40, [0, 0, 1])
    keep = ~((floor_p[:, 0] > 0.3) & (floor_p[:, 0] < 0.5) & (floor_p[:, 1] > 0.3) & (floor_p[:, 1] < 0.5))
    floor_p, floor_v = floor_p[keep], floor_v[keep]
    far, fv = _box([3.0, 2.0, 0.0], (0.06, 0.06, 0.06))
    xyz, rgb, vps, label = _scene([(box_p, box_v, (150, 150, 150)), (floor_p, floor_v, (150, 150, 150)), (far, fv, (150, 150, 150))])
    g = encode_scene(xyz, rgb, vps)
    on_box = np.flatnonzero(label == 0)
    out = grow(g, xyz[on_box[[10, 200, 450]]])
    inter = np.sum(out.point_mask & (label == 0))
    union = np.sum(out.point_mask | (label == 0))
    assert inter / union >= 0.9          # colour and distance cannot separate them; the crease does
    assert np.sum(out.point_mask & (label == 1)) <= 0.02 * np.sum(label == 1)


def test_crop_radius_bounds_the_growth():
    # a 2.4 m bar with a far marker: the crop ball (0.175 * diag) holds only part of it
    p, v = _face([0, 0, 0], [1, 0, 0], [0, 1, 0], 120, 3, [0, 0, 1])
    far, fv = _box([0.0, 1.5, 0.0], (0.06, 0.06, 0.06))
    xyz = np.concatenate([p, far])
    g = encode_scene(xyz, np.full((len(xyz), 3), 128, np.uint8), np.concatenate([v, fv]))
    anchor = p[0]
    out = grow(g, anchor[None])
    d = np.linalg.norm(xyz - anchor, axis=1)
    assert out.point_mask.any()
    assert np.all(d[out.point_mask] <= g.crop_radius + 1e-9)
    # everything on the bar within the ball was reached
    np.testing.assert_array_equal(out.point_mask[: len(p)], d[: len(p)] <= g.crop_radius)
    # a prompt outside the ball snaps to its nearest in-ball voxel (it is not forced in)
    far_end = p[-1]
    two = grow(g, np.stack([anchor, far_end]))
    inball = d <= g.crop_radius
    expect = np.min(np.linalg.norm(xyz[inball] - far_end, axis=1))
    assert two.snap_distance == pytest.approx(expect)
    assert expect > 1.0
    np.testing.assert_array_equal(two.point_mask, out.point_mask)


def test_prompts_snap_and_labels_and_contract():
    xyz, rgb, vps, label = _two_boxes_and_far_marker()
    seg = RegionGrowingSegmenter(RegionGrowingConfig())
    state = seg.encode(xyz, rgb, vps)
    target = xyz[label == 0][5]
    out = seg.predict(state, (target + [0.0, 0.0, 0.004])[None])  # off-surface prompt snaps
    assert out.snap_distance == pytest.approx(0.004, abs=1e-9)
    np.testing.assert_array_equal(out.point_mask, label == 0)
    # negative and padding points do not seed
    none = seg.predict(state, target[None], labels=[0])
    assert not none.point_mask.any() and none.stability == 0.0
    # only the positive point seeds; the anchor is still the first point
    mixed = seg.predict(state, np.stack([target, xyz[label == 1][0]]), labels=[1, -1])
    np.testing.assert_array_equal(mixed.point_mask, label == 0)
    with pytest.raises(ValueError, match="rgb"):
        encode_scene(xyz, rgb[:5])
    with pytest.raises(ValueError, match="non-finite"):
        encode_scene(np.array([[0, 0, np.nan]]), np.zeros((1, 3), np.uint8))


def test_seed_chromaticity_gate_separates_similar_dark_colours():
    # dark grey wall, dark reddish poster: neighbouring RGB distance 0.073 < color_tol 0.15, so
    # pairwise growing alone floods the wall; their chromaticities differ by 0.12 > 0.1.
    p, v = _face([0, 0, 0], [1, 0, 0], [0, 1, 0], 30, 30, [0, 0, 1])
    poster = (p[:, 0] > 0.2) & (p[:, 0] < 0.4) & (p[:, 1] > 0.2) & (p[:, 1] < 0.4)
    rgb = np.where(poster[:, None], [0.26, 0.17, 0.17], [0.2, 0.2, 0.2]).astype(np.float32)
    far, fv = _box([4.0, 3.0, 0.0], (0.06, 0.06, 0.06))
    xyz = np.concatenate([p, far])
    rgb = np.concatenate([rgb, np.full((len(far), 3), 0.9, np.float32)])
    vps = np.concatenate([v, fv])
    seed = p[poster][:3]
    gated = grow(encode_scene(xyz, rgb, vps), seed)
    np.testing.assert_array_equal(gated.point_mask[: len(p)], poster)
    flood = grow(encode_scene(xyz, rgb, vps, RegionGrowingConfig(seed_chroma_tol=None)), seed)
    assert flood.point_mask[: len(p)].all()


def test_given_normals_are_used_and_oriented():
    xyz, rgb, vps, label = _two_boxes_and_far_marker()
    # outward normals of the sampled faces, flipped on purpose: orientation comes from the views
    out_n = vps - xyz
    g = encode_scene(xyz, rgb, vps, normals=-out_n)
    np.testing.assert_allclose(g.normals[g.point_voxel], out_n / np.linalg.norm(out_n, axis=1, keepdims=True), atol=1e-12)
    seeds = xyz[np.flatnonzero(label == 1)[[0, 100]]]
    np.testing.assert_array_equal(grow(g, seeds).point_mask, label == 1)
    with pytest.raises(ValueError, match="normals"):
        encode_scene(xyz, rgb, vps, normals=out_n[:3])
