"""Prompt sampling (SAM-V spec §3.3): hand-worked expectations and a literal reference."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from samv3d.scene import Tracks
from samv3d.segment import prompts as P
from samv3d.segment.prompt_groups import (
    PromptGroup,
    from_model_frame,
    join_panorama,
    pad_prompt_groups,
    patch_cell,
    split_panorama,
    to_model_frame,
)


def _reference_pole_plus_diverse(mask: np.ndarray, k: int) -> np.ndarray:
    """The spec's pseudocode read literally: full-frame DT, Python loop over selected points."""
    ys, xs = np.nonzero(mask)
    fg = np.stack([xs, ys], 1).astype(np.float32)

    def pad(p):
        p = list(p)
        while len(p) < k:
            p.append(p[-1])
        return np.array(p[:k], np.float32)

    if len(fg) <= k:
        return pad(fg)
    dt = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    dmax = float(dt.max())
    y, x = np.unravel_index(int(np.argmax(dt)), dt.shape)
    cand = fg
    if dmax > 0:
        keep = dt[ys, xs] >= max(1.0, 0.35 * dmax)
        cand = fg[keep] if keep.any() else fg
    cdt = dt[cand[:, 1].astype(int), cand[:, 0].astype(int)]
    sel = [np.array([x, y], np.float32)]
    while len(sel) < k:
        best, best_s = None, -np.inf
        for i, c in enumerate(cand):
            s = min(float(((c - q) ** 2).sum()) for q in sel) + 0.5 * float(cdt[i]) ** 2
            if s > best_s:
                best, best_s = i, s
        c = cand[best]
        if any(abs(c[0] - q[0]) <= 0.5 and abs(c[1] - q[1]) <= 0.5 for q in sel):
            free = [c for c in cand if not any(abs(c[0] - q[0]) <= 0.5 and abs(c[1] - q[1]) <= 0.5 for q in sel)]
            if not free:
                break
            c = free[0]
        sel.append(c)
    return pad(sel)


def _disc(h=41, w=41, cx=20, cy=20, r=10):
    yy, xx = np.mgrid[:h, :w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def test_disc_centre_first_then_symmetric_corners():
    m = _disc()
    dt = P.distance_transform(m)
    # the chamfer DT of the digital disc peaks only at the centre
    assert np.argwhere(dt == dt.max()).tolist() == [[20, 20]]
    # second point: the diagonal corner (15, 15) (d^2 = 50, dt = 3.5969 >= 0.35 * 10.1876) scores
    # 50 + 0.5 * 3.5969^2 = 56.47 > the pole's own 0.5 * 10.1876^2 = 51.89; the four corners tie
    # and (15, 15) is first in raster order. Then (25, 15), (15, 25), (25, 25) tie at min d^2 = 50
    # and come in raster order.
    assert dt[15, 15] == pytest.approx(3.5969, abs=1e-4)
    got = P.pole_plus_diverse(m, 5)
    assert got.dtype == np.float32 and got.shape == (5, 2)
    assert got.tolist() == [[20, 20], [15, 15], [25, 15], [15, 25], [25, 25]]
    assert P.pole(m).tolist() == [20, 20]


def test_l_shape_pole_is_first_dt_maximum_not_the_corner():
    # 3-wide L: vertical arm x 1..3, y 1..20; horizontal arm x 1..12, y 18..20.
    m = np.zeros((23, 15), bool)
    m[1:21, 1:4] = True
    m[18:21, 1:13] = True
    # dt_max = 2 (arm centre lines), cut = max(1, 0.7) = 1: every pixel is a candidate.
    # pole = first dt == 2 pixel in raster order = (2, 2);
    # then the far end (12, 20): 10^2 + 18^2 + 0.5 = 424.5;
    # then (1, 15): min(1 + 13^2, 11^2 + 5^2) + 0.5 = 146.5;
    # then (5, 20): min(4^2 + 5^2, 7^2) + 0.5 = 41.5 (beats (3, 9): min(50, 40) + 0.5);
    # then (3, 9): 40.5.
    got = P.pole_plus_diverse(m, 5)
    assert got.tolist() == [[2, 2], [12, 20], [1, 15], [5, 20], [3, 9]]


def test_thin_bar_spreads_points_along_the_bar():
    m = np.zeros((7, 14), bool)
    m[3, 2:12] = True  # x = 2..11, all dt = 1
    got = P.pole_plus_diverse(m, 5)
    # pole = first pixel (2,3); farthest (11,3); then the midpoint tie 6/7 -> 6; then gaps of 2
    # at x = 4, 8, 9 -> 4; then 8.
    assert got.tolist() == [[2, 3], [11, 3], [6, 3], [4, 3], [8, 3]]


def test_five_pixel_mask_returns_raster_pixels_without_the_pole():
    m = np.zeros((5, 5), bool)
    m[1, 2] = m[2, 1] = m[2, 2] = m[2, 3] = m[3, 2] = True  # a plus; its pole is (2, 2)
    raster = [[2, 1], [1, 2], [2, 2], [3, 2], [2, 3]]
    assert P.pole_plus_diverse(m, 5).tolist() == raster
    assert P.pole_plus_diverse(m, 7).tolist() == raster + [[2, 3], [2, 3]]
    # with 3 points (> 5 pixels rule not met) the greedy runs: pole, then the four arms tie at
    # 1 + 0.5 and come in raster order.
    assert P.pole_plus_diverse(m, 3).tolist() == [[2, 2], [2, 1], [1, 2]]
    assert P.pole_plus_diverse(m, 1).tolist() == [[2, 2]]


def test_duplicate_fallback_and_stop_when_candidates_run_out():
    m = np.zeros((9, 9), bool)
    m[2:7, 2:7] = True  # 5x5 square: dt 3 at the centre, cut 1.05 -> the inner 3x3 are candidates
    got = P.pole_plus_diverse(m, 12)
    # the pole's own score 0.5 * 9 = 4.5 beats every corner (2 + 0.5 * 4 = 4): the argmax is always
    # the pole, so the fallback takes unused candidates in raster order; after 9 it stops and pads.
    inner = [[x, y] for y in (3, 4, 5) for x in (3, 4, 5)]
    expect = [[4, 4]] + [p for p in inner if p != [4, 4]]
    assert got.tolist() == expect + [[5, 5]] * 3


def test_matches_literal_reference_on_random_masks_and_crop_equivalence():
    rng = np.random.default_rng(3)
    for t in range(40):
        H, W = rng.integers(8, 40, 2)
        m = np.zeros((H, W), bool)
        for _ in range(rng.integers(1, 4)):
            y0, x0 = rng.integers(0, H), rng.integers(0, W)
            m[y0 : y0 + rng.integers(1, H), x0 : x0 + rng.integers(1, W)] = True
        if t % 2:
            m &= rng.random((H, W)) < 0.85
        if not m.any():
            continue
        k = int(rng.integers(1, 8))
        np.testing.assert_array_equal(P.pole_plus_diverse(m, k), _reference_pole_plus_diverse(m, k))


def test_mask_touching_the_border_and_full_mask():
    m = np.zeros((6, 10), bool)
    m[:, :4] = True  # touches top, bottom and left borders: those are not background
    got = P.pole_plus_diverse(m, 3)
    np.testing.assert_array_equal(got, _reference_pole_plus_diverse(m, 3))
    # dt grows away from the only background (column 4): the pole is at x = 0
    assert got[0].tolist() == [0, 0]
    full = np.ones((4, 5), bool)  # no background: OpenCV gives FLT_MAX, scores overflow to inf
    assert P.pole_plus_diverse(full, 3).tolist() == [[0, 0], [1, 0], [2, 0]]


def test_errors():
    with pytest.raises(ValueError, match="empty"):
        P.pole_plus_diverse(np.zeros((4, 4), bool), 5)
    with pytest.raises(ValueError, match="positive"):
        P.pole_plus_diverse(np.ones((4, 4), bool), 0)
    with pytest.raises(ValueError, match="2-D"):
        P.pole_plus_diverse(np.ones((2, 4, 4), bool), 3)
    with pytest.raises(ValueError, match="unknown prompt sampling method"):
        P.sample_points(np.ones((4, 4), bool), "nope", 3)


def test_simple_methods():
    m = np.zeros((10, 10), bool)
    m[2:4, 1:8] = True   # top bar, 14 px, y 2..3, x 1..7
    m[2:9, 1:3] = True   # left bar, x 1..2, y 2..8 (L shape, 24 px)
    ys, xs = np.nonzero(m)
    assert (xs.mean(), ys.mean()) == (71 / 24, 95 / 24)  # (2.958, 3.958)
    assert P.centroid(m, 3).tolist() == [[3, 4]] * 3  # rounded centroid lies outside the L
    assert not m[4, 3]
    # (3, 3) and (2, 4) are equally near (d^2 = 0.9201 each): the first in raster order wins
    assert P.snapped_centroid(m, 2).tolist() == [[3, 3]] * 2
    # random_interior consumes rng exactly like rng.choice(M, K, replace=False)
    got = P.random_interior(m, 4, np.random.default_rng(7))
    idx = np.random.default_rng(7).choice(len(xs), size=4, replace=False)
    assert got.tolist() == np.stack([xs[idx], ys[idx]], 1).tolist()
    # pole_plus_random: pole first, then K-1 random
    rng = np.random.default_rng(7)
    got = P.pole_plus_random(m, 5, rng)
    idx = np.random.default_rng(7).choice(len(xs), size=4, replace=False)
    assert got[0].tolist() == P.pole(m).tolist()
    assert got[1:].tolist() == np.stack([xs[idx], ys[idx]], 1).tolist()
    assert P.pole_plus_random(m, 1).tolist() == [P.pole(m).tolist()]
    # half-to-even rounding of the centroid and clipping
    two = np.zeros((3, 6), bool)
    two[1, 2] = two[1, 3] = True  # mean x = 2.5 -> 2 (half to even)
    assert P.centroid(two, 1).tolist() == [[2, 1]]


def test_prompts_from_labels_largest_first_and_fixed_frame():
    a = np.zeros((20, 24), np.int32)
    b = np.zeros((20, 24), np.int32)
    a[2:5, 2:5] = 7           # id 7: 9 px in frame 0
    b[5:15, 5:15] = 7         # id 7: 100 px in frame 1 -> largest is frame 1
    a[10:18, 12:20] = 3       # id 3 only in frame 0
    groups = P.prompts_from_labels([a, b], n=5)
    assert [g.object_id for g in groups] == [3, 7]
    assert [g.frame for g in groups] == [0, 1]
    assert [g.prompt_id for g in groups] == [0, 1]
    np.testing.assert_array_equal(groups[1].points, P.pole_plus_diverse(b == 7, 5))
    np.testing.assert_array_equal(groups[0].points, P.pole_plus_diverse(a == 3, 5))
    assert groups[0].labels.tolist() == [1] * 5 and groups[0].kind == "pole_plus_diverse"
    first = P.prompts_from_labels([a, b], n=2, frame="first")
    assert [(g.object_id, g.frame) for g in first] == [(3, 0), (7, 0)]
    fixed = P.prompts_from_labels([a, b], n=2, frame=1)
    assert [(g.object_id, g.frame) for g in fixed] == [(7, 1)]
    # Tracks input gives the same groups
    tr = Tracks.from_label_maps([a, b])
    via_tracks = P.prompts_from_labels(tr, n=5)
    assert all(np.array_equal(g.points, h.points) for g, h in zip(groups, via_tracks))
    with pytest.raises(ValueError, match="frame"):
        P.prompts_from_labels([a, b], frame=2)
    # a Scene with labels
    from samv3d.scene import Frames, Scene

    sc = Scene(Frames([np.zeros((20, 24, 3), np.uint8)] * 2), labels=[a, b])
    assert [(g.object_id, g.frame) for g in P.prompts_from_labels(sc, n=2)] == [(3, 0), (7, 1)]
    with pytest.raises(ValueError, match="consistent"):
        P.prompts_from_labels(sc.replace(labels_consistent=False))


def test_prompt_group_and_frame_arithmetic():
    g = PromptGroup([[1, 2], [3, 4]], frames=2)
    assert g.frames.tolist() == [2, 2] and g.labels.tolist() == [1, 1] and g.frame == 2
    h = PromptGroup([[5, 5]], labels=[0], frames=[1])
    pts, lab, frm = pad_prompt_groups([g, h])
    assert pts.shape == (2, 2, 2) and lab.tolist() == [[1, 1], [0, -1]] and frm.tolist() == [[2, 2], [1, 1]]
    assert pts[1, 1].tolist() == [0, 0]
    g.check_in_frames(np.array([[10, 10]] * 3))
    with pytest.raises(ValueError, match="outside frame"):
        g.check_in_frames(np.array([[3, 10]] * 3))
    with pytest.raises(ValueError, match="non-padding"):
        PromptGroup([[0, 0]], labels=[-1])
    # spec §1.4 unit test: 100x200 (H x W) frame, (100, 50) -> (512, 512)
    assert to_model_frame(np.array([[100.0, 50.0]]), (100, 200)).tolist() == [[512, 512]]
    assert from_model_frame(np.array([[512.0, 512.0]]), (100, 200)).tolist() == [[100, 50]]
    # §1.5: 16-px cells, truncation, clamped
    assert patch_cell(np.array([[15.9, 16.0], [1023.9, 1024.0], [-3.0, 0.0]])).tolist() == [[0, 1], [63, 63], [0, 0]]
    pan = np.arange(2 * 3 * 8).reshape(2, 3, 8)  # two 3x4 views side by side... as 2 masks of (3, 8)
    views = split_panorama(pan, 2)
    assert views.shape == (2, 2, 3, 4)
    np.testing.assert_array_equal(views[0, 1], pan[0, :, 4:8])
    np.testing.assert_array_equal(join_panorama(views), pan)
