"""Class-agnostic 3D AP (ScanNet's procedure) on a hand-computed case, and per-object 3D IoU."""

from __future__ import annotations

import math

import numpy as np
import pytest

from samv3d.eval import average_precision_3d, collect_matches_3d, evaluate_instances_3d, transfer_labels_nearest

# 30 points: GT instance 1 = points 0-9, instance 2 = points 10-19, 20-29 unlabelled (void)
GT = np.array([1] * 10 + [2] * 10 + [0] * 10)
P1 = list(range(10)) + [20, 21]  # IoU with g1 = 10/12
P2 = list(range(10, 15))  # IoU with g2 = 5/10 (not > 0.5)
P3 = list(range(22, 30))  # entirely on void
P4 = list(range(15, 20)) + [0, 1]  # g2: 5/12, g1: 2/15
MASKS = [P1, P2, P3, P4]
SCORES = [0.9, 0.8, 0.7, 0.95]


def test_hand_computed_ap():
    r = evaluate_instances_3d(MASKS, GT, SCORES, min_region_size=5)
    # IoU 0.5 (strict >): g1 <- P1; g2 unmatched (hard FN). Unmatched P2 (0.8), P4 (0.95) are FPs,
    # P3 lies on void (fraction 1 > 0.5): ignored. Ranked list (ascending score):
    # 0.8 F, 0.9 T, 0.95 F -> (P, R) at each score: (1/3, 1/2), (1/2, 1/2), (0, 0), end (1, 0).
    # ScanNet's step widths: recall [1/2, 1/2, 1/2, 0, 0, 0] -> [0, 1/4, 1/4, 0]; AP = 1/2 * 1/4
    assert r["ap_by_threshold"]["0.50"] == pytest.approx(1 / 8)
    assert r["ap50"] == pytest.approx(1 / 8)
    # 0.55 .. 0.80 behave like 0.5 (P1's 0.833 still matches); 0.85, 0.90: nothing matches -> 0
    for k in ("0.55", "0.60", "0.65", "0.70", "0.75", "0.80"):
        assert r["ap_by_threshold"][k] == pytest.approx(1 / 8), k
    assert r["ap_by_threshold"]["0.85"] == 0.0 and r["ap_by_threshold"]["0.90"] == 0.0
    # AP over ScanNet's nine thresholds 0.50..0.90
    assert r["ap"] == pytest.approx(7 / 72)
    # IoU 0.25: g1 <- P1 (0.9), g2 <- P2 (0.8); P4 (5/12) also matches g2: the GT keeps the higher
    # score 0.95 and a FP with the lower one (0.8) is added. List: 0.8 F, 0.9 T, 0.95 T, no FN.
    # (P, R): (2/3, 1), (1, 1), (1, 1/2), end (1, 0); widths [0, 1/4, 1/2, 1/4] -> AP25 = 1
    assert r["ap25"] == pytest.approx(1.0)
    # per-object IoU (Hungarian): g1-P1 10/12, g2-P2 1/2
    po = {o["object_id"]: o for o in r["per_object"]}
    assert po[1]["iou"] == pytest.approx(10 / 12) and po[1]["matched_prediction_id"] == 1
    assert po[2]["iou"] == pytest.approx(0.5) and po[2]["matched_prediction_id"] == 2
    assert po[2]["best_iou"] == pytest.approx(0.5)
    assert r["mean_iou"] == pytest.approx((10 / 12 + 0.5) / 2)
    assert r["num_gt"] == 2 and r["num_pred"] == 4


def test_void_predictions_count_without_ignore_and_min_size():
    r = evaluate_instances_3d(MASKS, GT, SCORES, min_region_size=5, ignore_void=False)
    # P3 (0.7) is now a FP too at 0.5: list 0.7 F, 0.8 F, 0.9 T, 0.95 F; hard FN 1
    # (P, R): (1/4, 1/2), (1/3, 1/2), (1/2, 1/2), (0, 0), end (1, 0)
    # recall conv [1/2, 1/2, 1/2, 1/2, 0, 0, 0] -> widths [0, 0, 1/4, 1/4, 0] -> AP = 1/2 * 1/4
    assert r["ap50"] == pytest.approx(1 / 8)
    # predictions below the minimum size are dropped: with min size 6, P2 (5 points) is gone
    r6 = evaluate_instances_3d(MASKS, GT, SCORES, min_region_size=6)
    assert r6["num_pred"] == 3
    # at 0.5: 0.9 T, 0.95 F; hard FN 1 -> (P, R): (1/2, 1/2), (0, 0), end (1, 0)
    # recall conv [1/2, 1/2, 0, 0, 0] -> widths [1/4, 1/4, 0] -> AP = 1/2 * 1/4 + 0 * 1/4 + 1 * 0
    assert r6["ap50"] == pytest.approx(1 / 8)
    # at 0.25 P4 (5/12) now matches g2 alone: 0.9 T, 0.95 T -> (P, R) (1, 1), (1, 1/2), end (1, 0)
    # recall conv [1, 1, 1/2, 0, 0] -> widths [1/4, 1/2, 1/4] -> AP 1
    assert r6["ap25"] == pytest.approx(1.0)
    # GT instances below the minimum size are not evaluated: NaN when none is left
    r100 = evaluate_instances_3d(MASKS, GT, SCORES)  # ScanNet's default of 100 points
    assert math.isnan(r100["ap"]) and r100["num_gt"] == 0


def test_perfect_prediction_per_point_ids():
    ids = np.where(GT > 0, GT * 10, 0)  # same instances, other ids
    r = evaluate_instances_3d(ids, GT, {10: 0.5, 20: 0.6}, min_region_size=5)
    assert r["ap"] == pytest.approx(1.0) and r["ap50"] == 1.0 and r["ap25"] == 1.0
    assert r["mean_iou"] == 1.0
    # per-point input equals the equivalent mask input
    a = evaluate_instances_3d(np.array([1] * 12 + [0] * 18), GT, {1: 1.0}, min_region_size=5)
    b = evaluate_instances_3d([list(range(12))], GT, [1.0], min_region_size=5)
    assert a["ap_by_threshold"] == b["ap_by_threshold"] and a["mean_iou"] == b["mean_iou"]
    with pytest.raises(ValueError, match="scores"):
        evaluate_instances_3d(ids, GT, {10: 0.5}, min_region_size=5)


def test_scenes_are_pooled_like_scannet():
    a = collect_matches_3d(MASKS, GT, SCORES, min_region_size=5)
    b = collect_matches_3d([list(range(10))], GT, [0.1], min_region_size=5)  # g1 TP, g2 FN
    both = average_precision_3d([a, b])
    # 0.5: list 0.1 T, 0.8 F, 0.9 T, 0.95 F; hard FN 2 (of 4 GTs)
    # (P, R): (2/4, 2/4), (1/3, 1/4), (1/2, 1/4), (0, 0), end (1, 0)
    # recall conv [1/2, 1/2, 1/4, 1/4, 0, 0, 0] -> widths [1/8, 1/8, 1/8, 1/8, 0]
    assert both["ap50"] == pytest.approx((1 / 2 + 1 / 3 + 1 / 2 + 0) / 8)


def test_transfer_labels_nearest():
    src = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0]], float)
    lab = np.array([3, 4, 7])
    dst = np.array([[0.1, 0, 0], [0.9, 0, 0], [3, 0, 0], [5.05, 0, 0]])
    out = transfer_labels_nearest(src, lab, dst, max_distance=0.2)
    assert out.tolist() == [3, 4, 0, 7]
