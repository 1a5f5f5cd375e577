"""Evaluation: the paper's multi-view 2D protocol, ScanNet-style 3D AP, benchmark runner.

- :func:`score_tracks` scores one scene's predictions (``Tracks`` or per-frame label maps)
  against GT label maps with the SAM-V / IGGT protocol (T-mIoU, O-IoU, P/R at 0.1..0.9);
  :func:`aggregate` pools per-scene results into dataset metrics (:mod:`samv3d.eval.metrics2d`).
- :func:`evaluate_instances_3d`: class-agnostic AP / AP50 / AP25 and per-object 3D IoU
  (:mod:`samv3d.eval.metrics3d`).
- :func:`score_methods` / :func:`write_comparison`: several methods on the same scene, one
  table (markdown + CSV + JSON) for ``samv3d compare`` (:mod:`samv3d.eval.compare`).
- :mod:`samv3d.eval.benchmark`: ``samv3d eval-benchmark`` over the IGGT layout;
  :mod:`samv3d.eval.io`: reading predictions; :mod:`samv3d.eval.resize`: the 1024 protocol.
"""

from __future__ import annotations

from samv3d.eval.metrics2d import THRESHOLD_KEYS, THRESHOLDS, aggregate, compute_overlaps, format_table, score_tracks
from samv3d.eval.metrics3d import (
    average_precision_3d,
    collect_matches_3d,
    evaluate_instances_3d,
    evaluate_point_sets,
    transfer_labels_nearest,
)
from samv3d.eval.compare import score_methods, write_comparison

__all__ = [
    "THRESHOLDS",
    "THRESHOLD_KEYS",
    "score_tracks",
    "aggregate",
    "compute_overlaps",
    "format_table",
    "evaluate_instances_3d",
    "collect_matches_3d",
    "average_precision_3d",
    "transfer_labels_nearest",
    "evaluate_point_sets",
    "score_methods",
    "write_comparison",
]
