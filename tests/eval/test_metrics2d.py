"""The multi-view 2D protocol on hand-computed cases, against a literal dense restatement of the
benchmark scorer, and its aggregation over scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from samv3d.eval import THRESHOLD_KEYS, THRESHOLDS, aggregate, score_tracks
from samv3d.scene import Tracks

LOW = [k for k in THRESHOLD_KEYS if float(k) <= 0.6]
HIGH = [k for k in THRESHOLD_KEYS if float(k) >= 0.7]


def rows(*frames):
    """(1, W) label maps from lists."""
    return [np.array([f], dtype=np.int32) for f in frames]


def tracks_1xw(width, per_track):
    """Tracks over 1-row frames: per_track = [{frame: [pixel columns]}]."""
    n = 3
    tr = Tracks(np.tile([1, width], (n, 1)), np.arange(1, len(per_track) + 1))
    for k, frames in enumerate(per_track):
        for f, cols in frames.items():
            m = np.zeros((1, width), bool)
            m[0, cols] = True
            tr.set_mask(k, f, m)
    return tr


# The hand-computed scene (3 frames of 1 x 6 pixels, GT objects 1, 2, 3):
#   frame 0: 1 1 1 2 2 .     frame 1: 1 1 . . 3 3     frame 2: . . . 2 2 2
GT = rows([1, 1, 1, 2, 2, 0], [1, 1, 0, 0, 3, 3], [0, 0, 0, 2, 2, 2])
# predictions (overlapping masks):
#   A: f0 {0,1}, f1 empty (object 1 visible there), f2 {0} (object 1 absent there)
#   B: f0 {3,4,5}, f2 {3,4}
#   C: f0 {2,3,4,5} - competes for objects 1 and 2, ends unmatched
PRED = tracks_1xw(6, [{0: [0, 1], 2: [0]}, {0: [3, 4, 5], 2: [3, 4]}, {0: [2, 3, 4, 5]}])


def test_hand_computed_scene():
    r = score_tracks(PRED, GT)
    # O-IoU matrix (pooled over frames):
    #   obj1 (5 px) - A (3 px): inter 2, union 6 -> 1/3;  obj1 - C (4 px): inter 1, union 8 -> 1/8
    #   obj2 (5 px) - B (5 px): inter 4, union 6 -> 2/3;  obj2 - C: inter 2, union 7 -> 2/7
    #   obj3 (2 px): no overlap with anything
    # Hungarian: obj1-A + obj2-B (= 1) beats obj1-C + obj2-B (0.79) and obj1-A + obj2-C (0.62);
    # obj3 gets the remaining C at O-IoU 0 -> dropped, obj3 unmatched, C unmatched.
    assert r["matches"] == [(1, 0, pytest.approx(1 / 3)), (2, 1, pytest.approx(2 / 3))]
    assert r["num_matches"] == 2 and r["num_gt"] == 3 and r["num_pred"] == 3
    # obj1-A per frame: f0 IoU 2/3; f1 visible, no prediction -> 0 (FN); f2 prediction only -> FP
    # obj2-B per frame: f0 IoU 2/3, f1 neither, f2 IoU 2/3;  obj3 unmatched: FN in f1
    # T-mIoU = mean(mean(2/3, 0), mean(2/3, 2/3), 0) = (1/3 + 2/3 + 0) / 3
    assert r["t_miou"] == pytest.approx(1 / 3)
    per = {o["object_id"]: o for o in r["per_object_metrics"]}
    assert per[1]["t_miou"] == pytest.approx(1 / 3)
    assert per[2]["t_miou"] == pytest.approx(2 / 3)
    assert per[3]["t_miou"] == 0.0 and per[3]["matched_prediction_index"] is None
    assert per[1]["visible_frame_indices"] == [0, 1]
    # O-IoU = (1/3 + 2/3) / 3 GT objects
    assert r["o_iou"] == pytest.approx(1 / 3)
    # T-SR: only obj2 has a prediction in every visible frame; T-SR@0.5 likewise (2/3 >= 0.5)
    assert r["t_sr"] == pytest.approx(1 / 3)
    assert r["t_sr_at_half"] == pytest.approx(1 / 3)
    # t <= 0.6: TP = 3 (obj1 f0, obj2 f0, f2), FP = 1 (obj1 f2), FN = 2 (obj1 f1, obj3 f1);
    # C adds nothing.
    for k in LOW:
        c = r["precision_recall"][k]
        assert (c["tp"], c["fp"], c["fn"]) == (3, 1, 2), k
        assert r["precision"][k] == pytest.approx(3 / 4)
        assert r["recall"][k] == pytest.approx(3 / 5)
    # t >= 0.7: the three both-present frames (IoU 2/3) become FP + FN each
    for k in HIGH:
        c = r["precision_recall"][k]
        assert (c["tp"], c["fp"], c["fn"]) == (0, 4, 5), k
        assert r["precision"][k] == 0.0 and r["recall"][k] == 0.0


def test_label_map_predictions_equal_tracks():
    # exclusive predictions given as label maps score exactly like the same masks as Tracks
    pred_maps = rows([5, 5, 0, 9, 9, 9], [0, 0, 0, 0, 0, 0], [5, 0, 0, 9, 9, 0])
    tr = tracks_1xw(6, [{0: [0, 1], 2: [0]}, {0: [3, 4, 5], 2: [3, 4]}])
    a, b = score_tracks(pred_maps, GT), score_tracks(tr, GT)
    # huge ids take the compacting path instead of the raw-id joint bincount
    big = [np.where(m > 0, m + 10**7, m).astype(np.int64) for m in pred_maps]
    big_gt = [np.where(g > 0, g + 5 * 10**6, 0) for g in GT]
    c = score_tracks(big, big_gt)
    d = score_tracks(tr, big_gt)
    for key in ("t_miou", "o_iou", "t_sr", "precision_recall", "per_match_pooled_ious"):
        assert a[key] == b[key] == c[key] == d[key], key
    assert a["num_pred"] == 2 and c["object_ids"] == [5 * 10**6 + 1, 5 * 10**6 + 2, 5 * 10**6 + 3]


def test_threshold_ties_are_true_positives():
    # one object, one frame, 10 GT pixels; prediction covers 3 of them (+0 outside): IoU = 3/10
    gt = [np.array([[1] * 10], np.int32)]
    pred = [np.array([[7] * 3 + [0] * 7], np.int32)]
    r = score_tracks(pred, gt)
    assert r["per_object_metrics"][0]["frame_metrics"][0]["iou"] == 0.3
    # IoU >= t counts (0.3 >= 0.3 exactly, as in the benchmark's float64 arithmetic)
    assert [r["precision_recall"][k]["tp"] for k in THRESHOLD_KEYS] == [1, 1, 1, 0, 0, 0, 0, 0, 0]
    # IoU exactly 0.5 at t = 0.5
    pred = [np.array([[7] * 5 + [0] * 5], np.int32)]
    r = score_tracks(pred, gt)
    assert r["precision_recall"]["0.5"]["tp"] == 1 and r["precision_recall"]["0.6"]["tp"] == 0
    assert r["t_sr_at_half"] == 1.0


def test_hungarian_ties_take_the_global_optimum():
    # obj1 = {0, 1}, obj2 = {3, 4}; X = {0, 2}, Y = {1, 3}.
    # X-obj1: inter 1, union 3 -> 1/3;  Y-obj1: 1/3 (a tie);  Y-obj2: 1/3;  X-obj2: 0.
    # A greedy pass could give Y to obj1; the optimum is obj1-X + obj2-Y = 2/3.
    gt = rows([1, 1, 0, 2, 2, 0], [0] * 6, [0] * 6)
    tr = tracks_1xw(6, [{0: [0, 2]}, {0: [1, 3]}])
    r = score_tracks(tr, gt)
    assert [(g, p) for g, p, _ in r["matches"]] == [(1, 0), (2, 1)]
    assert r["o_iou"] == pytest.approx(1 / 3)
    # exact tie: two identical predictions for one object: one matched, the other free
    gt = rows([1, 1, 0, 0, 0, 0], [0] * 6, [0] * 6)
    tr = tracks_1xw(6, [{0: [0, 1, 2]}, {0: [0, 1, 2]}])
    r = score_tracks(tr, gt)
    assert r["num_matches"] == 1
    assert r["o_iou"] == pytest.approx(2 / 3) and r["t_miou"] == pytest.approx(2 / 3)
    assert r["precision_recall"]["0.5"] == {"precision": 1.0, "recall": 1.0, "tp": 1, "fp": 0, "fn": 0}


def test_no_predictions_and_no_gt():
    empty = Tracks(np.tile([1, 6], (3, 1)))
    r = score_tracks(empty, GT)
    assert r["num_matches"] == 0 and r["t_miou"] == 0.0 and r["o_iou"] == 0.0
    # every visible frame of every object is a FN: obj1 2, obj2 2, obj3 1
    assert r["precision_recall"]["0.1"] == {"precision": 0.0, "recall": 0.0, "tp": 0, "fp": 0, "fn": 5}
    r = score_tracks(PRED, rows([0] * 6, [0] * 6, [0] * 6))
    assert r["skipped"] and math.isnan(r["t_miou"]) and r["num_gt"] == 0
    agg = aggregate([r, score_tracks(PRED, GT)])
    assert agg["num_scenes"] == 2 and agg["num_gt"] == 3
    assert agg["t_miou"] == pytest.approx(1 / 3)


def test_ignore_ids_are_background():
    r = score_tracks(PRED, GT, ignore_ids=[3])
    assert r["object_ids"] == [1, 2]
    assert r["t_miou"] == pytest.approx(0.5)  # (1/3 + 2/3) / 2
    assert r["precision_recall"]["0.5"]["fn"] == 1  # obj3's FN is gone
    # the same with label-map predictions (raw-id joint bincount path)
    maps = rows([5, 5, 0, 9, 9, 9], [0] * 6, [5, 0, 0, 9, 9, 0])
    r2 = score_tracks(maps, GT, ignore_ids=[3])
    assert r2["object_ids"] == [1, 2] and r2["t_miou"] == r["t_miou"]
    assert r2["precision_recall"] == r["precision_recall"]


def test_two_scenes_pool_counts_not_ratios():
    a = score_tracks(PRED, GT)  # t=0.5: TP 3, FP 1, FN 2 (P 3/4, R 3/5); objects 1/3, 2/3, 0
    b = score_tracks([np.array([[0, 4, 4]], np.int32)], [np.array([[0, 8, 8]], np.int32)])  # perfect
    assert b["precision"]["0.5"] == 1.0 and b["t_miou"] == 1.0
    agg = aggregate([a, b])
    # pooled: TP 4, FP 1, FN 2 -> P 4/5, R 4/6 (averaging ratios would give 0.875 and 0.8)
    assert agg["precision"]["0.5"] == pytest.approx(4 / 5)
    assert agg["recall"]["0.5"] == pytest.approx(2 / 3)
    assert (a["precision"]["0.5"] + b["precision"]["0.5"]) / 2 == pytest.approx(0.875)
    pr = agg["mean_precision_recall_by_threshold"]["0.5"]
    assert (pr["total_tp"], pr["total_fp"], pr["total_fn"]) == (4, 1, 2)
    # T-mIoU micro over the 4 objects: (1/3 + 2/3 + 0 + 1) / 4 = 0.5 (scene mean would be 2/3)
    assert agg["t_miou"] == pytest.approx(0.5)
    # O-IoU: (1/3 + 2/3 + 1) / 4 GT objects
    assert agg["o_iou"] == pytest.approx(0.5)
    assert agg["num_gt"] == 4 and agg["total_matched_objects"] == 3


# --------------------------------------------------------------------------------------------
# against a literal dense restatement of the benchmark's evaluate_scene
# --------------------------------------------------------------------------------------------


def dense_reference(pred_masks: np.ndarray, gt_maps: np.ndarray):
    ids = sorted(int(i) for i in np.unique(gt_maps) if i > 0)
    gtm = np.stack([gt_maps == i for i in ids])
    N = gt_maps.shape[0]

    def iou(a, b):
        u = np.logical_or(a, b).sum()
        return 1.0 if u == 0 else float(np.logical_and(a, b).sum() / u)

    matches = []
    if len(pred_masks):
        M = np.array([[iou(pred_masks[p], gtm[g]) for p in range(len(pred_masks))] for g in range(len(ids))])
        r, c = linear_sum_assignment(-M)
        matches = [(g, p, M[g, p]) for g, p in zip(r, c) if M[g, p] > 0]
    by = {g: p for g, p, _ in matches}
    counts = {t: [0, 0, 0] for t in THRESHOLDS}
    t_miou = []
    for g in range(len(ids)):
        vis = []
        for i in range(N):
            ge = gtm[g, i].any()
            if g not in by:
                if ge:
                    for t in THRESHOLDS:
                        counts[t][2] += 1
                continue
            pm = pred_masks[by[g], i]
            pe = pm.any()
            fi = iou(pm, gtm[g, i]) if (ge or pe) else 1.0
            for t in THRESHOLDS:
                if ge and pe:
                    if fi >= t:
                        counts[t][0] += 1
                    else:
                        counts[t][1] += 1
                        counts[t][2] += 1
                elif ge:
                    counts[t][2] += 1
                elif pe:
                    counts[t][1] += 1
            if ge:
                vis.append(fi)
        t_miou.append(float(np.mean(vis)) if (g in by and vis) else 0.0)
    return {
        "t_miou": float(np.mean(t_miou)),
        "o_iou": sum(m[2] for m in matches) / len(ids),
        "counts": {str(t): tuple(c) for t, c in counts.items()},
        "matches": [(ids[g], p, v) for g, p, v in matches],
    }


@pytest.mark.parametrize("seed", range(6))
def test_matches_dense_reference(seed):
    rng = np.random.default_rng(seed)
    N, H, W = 3, 9, 11
    gt = rng.integers(0, 6, (N, H, W)).astype(np.int32)
    gt[rng.random((N, H, W)) < 0.3] = 0
    P = 7
    base = np.stack([gt == (k % 5) + 1 for k in range(P)])
    noise = rng.random((P, N, H, W)) < 0.15
    pm = base ^ noise
    pm[rng.random((P, N)) < 0.2] = False  # some empty frames
    tr = Tracks.from_masks(pm)
    ref = dense_reference(pm, gt)
    # exclusive label-map predictions (with negative ids, = none) against the same reference
    lm = rng.integers(-1, 6, (N, H, W)).astype(np.int32)
    present = [i for i in range(1, 6) if (lm == i).any()]
    ref_lm = dense_reference(np.stack([lm == i for i in present]), gt)
    for got, want in ((score_tracks(tr, list(gt)), ref), (score_tracks(list(lm), list(gt)), ref_lm)):
        assert got["matches"] == want["matches"]
        assert got["t_miou"] == want["t_miou"]  # bit-identical, as the benchmark's arithmetic
        assert got["o_iou"] == want["o_iou"]
        for k, (tp, fp, fn) in want["counts"].items():
            c = got["precision_recall"][k]
            assert (c["tp"], c["fp"], c["fn"]) == (tp, fp, fn)


def test_prediction_size_mismatch_and_frame_count():
    gt = [np.zeros((4, 6), np.int32)]
    gt[0][:2, :3] = 1
    # prediction at twice the GT size: nearest-resized to it (pixel-centre aligned)
    pred = [np.kron(gt[0], np.ones((2, 2), np.int32))]
    r = score_tracks(pred, gt)
    assert r["t_miou"] == 1.0 and r["target_size"] == [4, 6]
    with pytest.raises(ValueError, match="frames"):
        score_tracks(pred * 2, gt)
