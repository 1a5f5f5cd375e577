"""Scoring several methods on one scene and the comparison table files."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from samv3d.eval import evaluate_point_sets, score_methods, write_comparison
from samv3d.scene import Tracks


def test_score_methods_and_table(tmp_path):
    gt = [np.array([[1, 1, 2, 2]], np.int32), np.array([[1, 0, 2, 2]], np.int32)]
    perfect = [m.copy() for m in gt]
    half = [np.where(m == 1, 5, 0).astype(np.int32) for m in gt]  # object 2 missed
    scores = score_methods(
        {"oracle": perfect, "half": Tracks.from_label_maps(half)},
        gt,
        timings={"oracle": {"segment": 1.5, "lift": 0.5}},
        metrics_3d={"half": {"ap": 0.25, "ap50": 0.5, "ap25": 0.75, "mean_iou": 0.4}},
    )
    assert list(scores["methods"]) == ["oracle", "half"]
    assert scores["methods"]["oracle"]["metrics_2d"]["t_miou"] == 1.0
    assert scores["methods"]["half"]["metrics_2d"]["t_miou"] == 0.5
    paths = write_comparison(scores, tmp_path, title="toy")
    md = paths["md"].read_text()
    assert "| oracle | 100.0 | 100.0 | 100.0 | 100.0 |" in md
    assert "| half | 50.0 | 50.0 | 100.0 | 50.0 |" in md
    assert "segment [s]" in md and "| oracle | 0.50 | 1.50 |" in md
    with open(paths["csv"]) as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]["method"] == "oracle" and float(rows[0]["seconds"]) == 2.0
    assert float(rows[1]["ap50"]) == 0.5 and rows[1]["seconds"] == ""
    js = json.loads(paths["json"].read_text())
    assert js["rows"][1]["r50"] == 0.5
    assert "per_object_metrics" not in js["methods"]["half"]["metrics_2d"]


def test_tracks_at_another_size_equal_label_maps():
    rng = np.random.default_rng(3)
    gt = [rng.integers(0, 4, (6, 8)).astype(np.int32) for _ in range(2)]
    big = [np.kron(rng.integers(0, 5, (6, 8)), np.ones((3, 3), np.int64)).astype(np.int32) for _ in range(2)]
    from samv3d.eval import score_tracks

    a = score_tracks(big, gt)
    b = score_tracks(Tracks.from_label_maps(big), gt)
    assert a["precision_recall"] == b["precision_recall"] and a["t_miou"] == b["t_miou"]


def test_point_sets_by_nearest_neighbour():
    # GT: two clusters of 10 points on a line; the prediction is the same geometry shifted by
    # 1 mm with cluster ids 7 / 9, plus far-away points that land on no GT point
    gt_pts = np.stack([np.r_[np.arange(10), 100 + np.arange(10)] * 0.01, np.zeros(20), np.zeros(20)], 1)
    gt_ids = np.array([1] * 10 + [2] * 10)
    pr_pts = np.concatenate([gt_pts + [0.001, 0, 0], [[5.0, 5.0, 5.0]]])
    pr_ids = np.array([7] * 10 + [9] * 10 + [11])
    r = evaluate_point_sets(pr_pts, pr_ids, gt_pts, gt_ids, {7: 0.9, 9: 0.8, 11: 0.1},
                            max_distance=0.004, min_region_size=5)
    assert r["ap"] == pytest.approx(1.0) and r["mean_iou"] == 1.0 and r["num_pred"] == 2
