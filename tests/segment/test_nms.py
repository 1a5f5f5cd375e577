"""Box and mask NMS on hand-made inputs (spec §3.7)."""

from __future__ import annotations

import numpy as np
import pytest

from samv3d.segment.filters import masks_to_boxes
from samv3d.segment.nms import box_iou, box_nms, mask_crops, mask_nms, rank_order

# b3 and b0: inter 100, union 110 -> 0.909; b3 and b1: inter 90, union 120 -> 0.75 (exact);
# b0 and b1: inter 90, union 110 -> 0.818; b2 is disjoint.
BOXES = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30], [0, 0, 10, 11]], np.float32)
SCORES = np.array([0.9, 0.8, 0.7, 0.95])


def test_box_iou_values():
    iou = box_iou(BOXES, BOXES)
    assert iou[3, 0] == pytest.approx(100 / 110)
    assert iou[3, 1] == 0.75
    assert iou[0, 1] == pytest.approx(90 / 110)
    assert iou[2, 0] == 0.0


@pytest.mark.parametrize(
    "thr, expect",
    [
        (0.95, [3, 0, 1, 2]),  # nothing overlaps that much
        (0.85, [3, 1, 2]),     # b3 drops b0; b1 (0.75 with b3) survives, b0 cannot drop it (b0 is gone)
        (0.75, [3, 1, 2]),     # strict: IoU 0.75 is not > 0.75
        (0.7, [3, 2]),         # b3 drops b0 and b1
        (0.0, [3, 2]),         # any overlap suppresses; disjoint boxes have IoU 0
    ],
)
def test_box_nms_hand_made(thr, expect):
    keep = box_nms(BOXES, SCORES, thr)
    assert keep.dtype == np.int64
    assert keep.tolist() == expect


def test_box_nms_ties_degenerate_and_empty():
    # equal scores keep input order
    b = np.array([[0, 0, 4, 4], [0, 0, 4, 4], [10, 10, 12, 12]], np.float32)
    assert box_nms(b, [0.5, 0.5, 0.5], 0.5).tolist() == [0, 2]
    assert box_nms(b, [0.5, 0.6, 0.5], 0.5).tolist() == [1, 2]
    # single-row boxes (inclusive coordinates y0 == y1) have zero area: 0/0 IoU never suppresses
    d = np.array([[0, 5, 10, 5], [0, 5, 10, 5], [0, 0, 10, 10]], np.float32)
    assert box_nms(d, [0.9, 0.8, 0.7], 0.1).tolist() == [0, 1, 2]
    assert box_nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []
    with pytest.raises(ValueError, match="shape"):
        box_nms(np.zeros((3, 3)), np.zeros(3), 0.5)
    with pytest.raises(ValueError, match="scores"):
        box_nms(BOXES, SCORES[:2], 0.5)
    assert rank_order([0.1, np.nan, 0.3, 0.3]).tolist() == [2, 3, 0, 1]


def _rect(h, w, y0, y1, x0, x1):
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_mask_nms_hand_made():
    H = W = 8
    m = np.stack(
        [
            _rect(H, W, 0, 4, 0, 4),   # 0: 16 px
            _rect(H, W, 0, 4, 0, 5),   # 1: 20 px; IoU(0, 1) = 16/20 = 0.8
            _rect(H, W, 4, 8, 4, 8),   # 2: disjoint from all
            _rect(H, W, 0, 4, 1, 5),   # 3: IoU(1, 3) = 0.8, IoU(0, 3) = 12/20 = 0.6
            np.zeros((H, W), bool),    # 4: empty (IoU 0 with everything)
        ]
    )
    s = np.array([0.5, 0.9, 0.7, 0.8, 1.0])
    # rank 4, 1, 3, 2, 0: the empty mask is kept and suppresses nothing; 1 drops 3 and 0
    assert mask_nms(m, s, 0.7).tolist() == [4, 1, 2]
    # strict: 0.8 is not > 0.8 (compared in float32 like upstream) -> only nothing dropped
    assert mask_nms(m, s, 0.8).tolist() == [4, 1, 3, 2, 0]
    # 0.6 < t: IoU(0, 3) = 0.6 matters once 1 is gone
    s2 = np.array([0.5, 0.1, 0.7, 0.8, 1.0])  # rank 4, 3, 2, 0, 1
    assert mask_nms(m, s2, 0.55).tolist() == [4, 3, 2]  # 3 drops 0 (0.6) and 1 (0.8)
    assert mask_nms(m, s2, 0.65).tolist() == [4, 3, 2, 0]  # 3 drops 1 only
    # crops in, same answer
    assert mask_nms(mask_crops(m), s, 0.7).tolist() == [4, 1, 2]


def test_mask_nms_matches_dense_pairwise_reference():
    rng = np.random.default_rng(0)
    H, W, M = 16, 48, 30
    base = [_rect(H, W, *sorted(rng.integers(0, H, 2) + [0, 1]), *sorted(rng.integers(0, W, 2) + [0, 1])) for _ in range(8)]
    masks = []
    for k in range(M):
        m = base[k % 8].copy()
        m &= rng.random((H, W)) < 0.97  # near-duplicates of 8 shapes
        masks.append(m)
    masks = np.stack(masks)
    scores = rng.random(M)
    flat = masks.reshape(M, -1).astype(np.float32)
    inter = flat @ flat.T
    area = flat.sum(1)
    union = area[:, None] + area[None] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0).astype(np.float32)
    for thr in (0.3, 0.6, 0.9):
        keep, dead = [], np.zeros(M, bool)
        for i in np.argsort(-scores, kind="stable"):
            if dead[i]:
                continue
            keep.append(int(i))
            dead |= iou[i] > np.float32(thr)
        assert mask_nms(masks, scores, thr).tolist() == keep


def test_panoramic_box_vs_mask_nms():
    # 4 views of 4x4 side by side: mask A sits in views 0 and 3 only, mask B fills views 0..3.
    # Their panoramic boxes coincide (box IoU 1) although the masks barely overlap.
    H, W, N = 4, 4, 4
    a = np.zeros((H, N * W), bool)
    a[0:2, 0:2] = True          # view 0
    a[2:4, 14:16] = True        # view 3
    b = np.zeros((H, N * W), bool)
    b[:, :] = True
    masks = np.stack([a, b])
    boxes = masks_to_boxes(masks)
    assert boxes.tolist() == [[0, 0, 15, 3], [0, 0, 15, 3]]
    scores = np.array([0.9, 0.8])
    assert box_nms(boxes, scores, 0.95).tolist() == [0]       # the paper's box NMS drops B
    assert mask_nms(masks, scores, 0.95).tolist() == [0, 1]   # mask NMS keeps both (IoU 8/64)
