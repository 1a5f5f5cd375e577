"""Filter chain (spec §3.6): stability score, order of filters, boxes; grids and crops (§3.2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from samv3d.segment.filters import (
    binarize,
    filter_chain,
    masks_to_boxes,
    predicted_iou_keep,
    stability_score,
    top_proposals,
)
from samv3d.segment.grid import (
    build_all_layer_point_grids,
    build_point_grid,
    generate_crop_boxes,
    is_box_near_crop_edge,
    point_grid_pixels,
    uncrop_masks,
)

# A 3x4 logit map; with threshold 0 and offset 1:
#   L > 1  : 2.5, 1.5, 3.0          -> 3 pixels  (1.0 itself is not > 1)
#   L > -1 : those + 1.0, 0.5, -0.5, 0.0 -> 7 pixels (-1.0 itself is not > -1)
LOGITS = np.array(
    [
        [2.5, 1.0, -1.0, -3.0],
        [1.5, 0.5, -0.5, -2.0],
        [3.0, 0.0, -1.5, -4.0],
    ],
    np.float32,
)


def test_stability_score_hand_computed():
    s = stability_score(LOGITS[None])
    assert s.dtype == np.float32 and s.shape == (1,)
    assert s[0] == np.float32(3 / 7)
    # torch gives the same
    t = stability_score(torch.from_numpy(LOGITS[None]))
    assert t.dtype == torch.float32 and t.item() == pytest.approx(3 / 7)
    # offset 2 at threshold 0.5: > 2.5 -> {3.0} = 1; > -1.5 -> 2.5,1,-1,1.5,.5,-.5,3,0 = 8
    assert stability_score(LOGITS, mask_threshold=0.5, offset=2.0) == np.float32(1 / 8)
    # all below -> 0/0 = NaN
    assert np.isnan(stability_score(np.full((1, 2, 2), -5.0))[0])
    # binarise is strict: 0.0 is background
    assert binarize(LOGITS).sum() == 5


def test_filter_chain_order_and_operators():
    # five masks, iou preds around the 0.40 cut (strict) and stability around 0.2 (inclusive)
    L = np.full((5, 4, 5), -5.0, np.float32)
    L[0, 0, 0] = 5.0                   # stab 1/1 = 1
    L[1, :, :] = 0.5; L[1, 0, 0] = 2   # stab 1/20 = 0.05 -> dropped by stability
    L[2, 0, :] = 3.0; L[2, 1:, :] = 0.5  # stab 5/20 = 0.25 -> kept
    L[3, 0, 0] = 5.0                   # iou exactly 0.40 -> dropped (strict)
    L[4, :, :] = -0.5                  # stab 0/20 = 0 -> dropped; mask would be empty
    q = np.array([0.9, 0.9, 0.41, 0.40, 0.9], np.float32)
    r = filter_chain(L, q)
    assert r.keep.tolist() == [0, 2]
    assert r.stability.tolist() == [1.0, 0.25]
    assert r.iou_preds.tolist() == [np.float32(0.9), np.float32(0.41)]
    assert r.masks.shape == (2, 4, 5) and r.masks[1].sum() == 20  # 0.5 > 0: binarised in
    assert r.boxes.tolist() == [[0, 0, 0, 0], [0, 0, 4, 3]]       # single pixel at (0, 0)
    # thresholds <= 0 skip a filter
    r2 = filter_chain(L, q, pred_iou_thresh=0.0, stability_thresh=0.0)
    assert r2.keep.tolist() == [0, 1, 2, 3, 4]
    assert r2.boxes[4].tolist() == [0, 0, 0, 0]  # empty mask -> zero box
    # torch in, torch out, same selection
    rt = filter_chain(torch.from_numpy(L), torch.from_numpy(q))
    assert rt.keep.tolist() == [0, 2] and isinstance(rt.masks, torch.Tensor)
    assert rt.boxes.tolist() == [[0, 0, 0, 0], [0, 0, 4, 3]]
    assert predicted_iou_keep(np.array([np.nan]), 0.0).tolist() == [True]


def test_masks_to_boxes_inclusive_and_panoramic():
    m = np.zeros((3, 4, 12), bool)
    m[0, 1:3, 2:5] = True
    m[1, 0, 1] = True
    m[1, 3, 10] = True           # pixels in "view" 0 and "view" 2 of 4-wide views
    b = masks_to_boxes(m)
    assert b.tolist() == [[2, 1, 4, 2], [1, 0, 10, 3], [0, 0, 0, 0]]
    assert masks_to_boxes(torch.from_numpy(m)).tolist() == b.tolist()
    assert masks_to_boxes(m[0]).tolist() == [2, 1, 4, 2]


def test_top_proposals_sort_key_and_truncation():
    q = [0.9, 0.95, 0.9, 0.9, 0.9]
    s = [0.96, 0.96, 0.97, 0.96, 0.96]
    a = [10, 5, 1, 20, 10]
    # 1 (q .95) > 2 (s .97) > 3 (area 20) > 0, 4 (full tie: input order)
    assert top_proposals(q, s, a, limit=None).tolist() == [1, 2, 3, 0, 4]
    assert top_proposals(q, s, a, limit=3).tolist() == [1, 2, 3]


def test_point_grid_like_sam():
    g = build_point_grid(4)
    assert g.shape == (16, 2)
    assert g[:4].tolist() == [[0.125, 0.125], [0.375, 0.125], [0.625, 0.125], [0.875, 0.125]]  # x inner
    assert g[4].tolist() == [0.125, 0.375]
    px = point_grid_pixels(32, (1024, 1024))
    assert px.shape == (1024, 2) and px[0].tolist() == [16, 16] and px[33].tolist() == [48, 48]
    assert [len(x) for x in build_all_layer_point_grids(32, 2, 2)] == [1024, 256, 64]


def test_crop_boxes_and_uncrop():
    boxes, layers = generate_crop_boxes((100, 200), 1, 512 / 1500)
    # layer 1: 2 crops per side, overlap int(0.3413 * 100 * 1) = 34,
    # w = ceil((34 + 200) / 2) = 117, h = ceil((34 + 100) / 2) = 67, starts 0 and 83 / 0 and 33
    assert boxes == [[0, 0, 200, 100], [0, 0, 117, 67], [0, 33, 117, 100], [83, 0, 200, 67], [83, 33, 200, 100]]
    assert layers == [0, 1, 1, 1, 1]
    crop = np.ones((2, 67, 117), bool)
    full = uncrop_masks(crop, boxes[4], (100, 200))
    assert full.shape == (2, 100, 200) and full[:, 33:, 83:].all() and full.sum() == 2 * 67 * 117
    # a box touching the crop's left edge (x = 83, not an image edge) is near the crop edge;
    # one touching only the crop's right edge (= the image's right edge) is not
    near = is_box_near_crop_edge(np.array([[0, 10, 50, 40], [60, 30, 116, 40]]), boxes[4], [0, 0, 200, 100])
    assert near.tolist() == [True, False]
    tb = torch.tensor([[0, 10, 50, 40], [60, 30, 116, 40]])
    assert is_box_near_crop_edge(tb, boxes[4], [0, 0, 200, 100]).tolist() == [True, False]
