"""3D instance metrics: class-agnostic AP / AP50 / AP25 the ScanNet way, and per-object 3D IoU.

AP follows ScanNet's ``BenchmarkScripts/3d_evaluation/evaluate_semantic_instance.py`` with a
single class ("object"):

- **IoU over points**: ``|P & G| / (|P| + |G| - |P & G|)``; a prediction matches a GT when
  IoU is strictly greater than the threshold.
- **Thresholds**: ScanNet's ``np.arange(0.5, 0.95, 0.05)`` = 0.50, 0.55, ..., 0.90 (nine values:
  ``arange`` excludes 0.95 although the benchmark is described as "0.5:0.95") plus 0.25.
  ``ap`` is the mean over the nine, ``ap50`` / ``ap25`` the values at 0.5 / 0.25.
- **Greedy matching per threshold**, GTs in ascending id order, each trying its overlapping
  predictions in prediction order, skipping predictions already used. A second prediction
  matching an already matched GT is a false positive carrying the lower of the two scores
  (the GT keeps the higher). GTs left unmatched are "hard" false negatives.
- **Unmatched predictions** are false positives unless the fraction of their points lying on
  void (unlabelled GT, id <= 0) or on GT instances below the minimum size exceeds the
  threshold (then ignored).
- **Minimum region size** (ScanNet: 100 points): GT instances with fewer points are not
  evaluated (but predictions on them are ignored, not penalised); predictions with fewer
  points are dropped before evaluation. ``min_region_size`` sets it (use a small value for
  small synthetic clouds).
- **AP**: predictions ranked by score; precision / recall at every distinct score, an
  artificial end point (precision 1, recall 0), integrated with ScanNet's central step widths.
  AP = 0 when there are GTs but no predictions, NaN when there is no GT.

Per-object 3D IoU: one-to-one Hungarian matching on the GT x prediction IoU matrix (all
predictions, no size filter; zero-IoU pairs dropped), like the 2D protocol; ``mean_iou``
averages over GT objects with unmatched ones counted as 0. ``best_iou`` is each GT's
maximum IoU over all predictions.

Inputs are per-point instance ids on the **same points** as the GT (id <= 0 = none), or a list
of (possibly overlapping) prediction masks over those points. For a prediction on another
point set (e.g. an instance map's points vs a labelled GT cloud or mesh vertices) use
:func:`transfer_labels_nearest` first: every GT point takes the id of its nearest predicted
point within ``max_distance`` (a KD-tree nearest-neighbour transfer; predicted points far from
any GT point are thereby not counted).

Conventions: points are (N, 3) float in the same world frame and units (metres).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "SCANNET_OVERLAPS",
    "MIN_REGION_SIZE",
    "evaluate_instances_3d",
    "collect_matches_3d",
    "average_precision_3d",
    "transfer_labels_nearest",
    "evaluate_point_sets",
]

#: ScanNet's overlaps: ``np.append(np.arange(0.5, 0.95, 0.05), 0.25)``
SCANNET_OVERLAPS: tuple[float, ...] = tuple(float(x) for x in np.append(np.arange(0.5, 0.95, 0.05), 0.25))
#: ScanNet's minimum region size in points
MIN_REGION_SIZE = 100


def _key(t: float) -> str:
    return f"{t:.2f}"


def _as_pred_masks(pred, n: int, scores) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Normalise predictions to (list of point-index arrays, ids, scores)."""
    if isinstance(pred, np.ndarray) and pred.ndim == 1 and np.issubdtype(pred.dtype, np.integer):
        if len(pred) != n:
            raise ValueError(f"predicted ids have {len(pred)} points but the GT has {n}")
        ids = np.unique(pred)
        ids = ids[ids > 0]
        order = np.argsort(pred, kind="stable")
        sp = pred[order]
        starts = np.searchsorted(sp, ids, "left")
        ends = np.searchsorted(sp, ids, "right")
        masks = [order[s:e] for s, e in zip(starts, ends)]
        if scores is None:
            sc = np.ones(len(ids))
        elif isinstance(scores, Mapping):
            missing = [int(i) for i in ids if int(i) not in scores]
            if missing:
                raise ValueError(f"scores has no entry for predicted ids {missing[:10]}")
            sc = np.array([float(scores[int(i)]) for i in ids])
        else:
            sc = np.asarray(scores, np.float64).reshape(-1)
            if len(sc) != len(ids):
                raise ValueError(f"{len(sc)} scores for {len(ids)} predicted instances (ids > 0, ascending)")
        return masks, ids.astype(np.int64), sc
    masks = []
    for j, m in enumerate(pred):
        a = np.asarray(m)
        if a.dtype == np.bool_:
            if a.shape != (n,):
                raise ValueError(f"prediction mask {j} has shape {a.shape}, expected ({n},)")
            a = np.flatnonzero(a)
        else:
            a = np.unique(a.astype(np.int64))
            if len(a) and (a[0] < 0 or a[-1] >= n):
                raise ValueError(f"prediction {j} has point indices outside [0, {n})")
        masks.append(a)
    sc = np.ones(len(masks)) if scores is None else np.asarray(scores, np.float64).reshape(-1)
    if len(sc) != len(masks):
        raise ValueError(f"{len(sc)} scores for {len(masks)} prediction masks")
    return masks, np.arange(1, len(masks) + 1, dtype=np.int64), sc


def collect_matches_3d(
    pred,
    gt_ids: np.ndarray,
    scores=None,
    *,
    min_region_size: int = MIN_REGION_SIZE,
    overlaps: Sequence[float] = SCANNET_OVERLAPS,
    ignore_void: bool = True,
) -> dict:
    """Per-threshold ScanNet matching of one scene (input of :func:`average_precision_3d`).

    Returns ``{"overlaps", "per_threshold": [{"y_true", "y_score", "hard_fn", "has_gt",
    "has_pred"}], "iou": (G, P) matrix, "gt_ids", "gt_sizes", "pred_ids", "pred_sizes",
    "pred_scores"}``.
    """
    gt = np.asarray(gt_ids)
    if gt.ndim != 1 or not np.issubdtype(gt.dtype, np.integer):
        raise ValueError(f"gt_ids must be a (N,) integer array, got shape {gt.shape} dtype {gt.dtype}")
    n = len(gt)
    masks, pids, pscores = _as_pred_masks(pred, n, scores)
    g_ids = np.unique(gt)
    g_ids = g_ids[g_ids > 0].astype(np.int64)
    G = len(g_ids)
    gt_c = np.zeros(n, np.intp)
    if G:
        gt_c = np.where(gt > 0, np.searchsorted(g_ids, gt) + 1, 0).astype(np.intp)
    g_size = np.bincount(gt_c, minlength=G + 1)[1:]
    P = len(masks)
    p_size = np.array([len(m) for m in masks], np.int64)
    inter = np.zeros((G, P), np.int64)
    void = np.zeros(P, np.int64)
    for j, m in enumerate(masks):
        bc = np.bincount(gt_c[m], minlength=G + 1)
        inter[:, j] = bc[1:]
        void[j] = bc[0] if ignore_void else 0
    union = g_size[:, None] + p_size[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)

    valid_p = np.flatnonzero(p_size >= min_region_size)
    valid_g = np.flatnonzero(g_size >= min_region_size)
    small_g = g_size < min_region_size
    per_thr = []
    for th in overlaps:
        visited = np.zeros(P, bool)
        cur_true = [1.0] * len(valid_g)
        cur_score = [-math.inf] * len(valid_g)
        cur_match = [False] * len(valid_g)
        hard_fn = 0
        for gi, g in enumerate(valid_g):
            found = False
            for p in valid_p[inter[g, valid_p] > 0]:
                if visited[p]:
                    continue
                if iou[g, p] > th:
                    conf = float(pscores[p])
                    if cur_match[gi]:
                        hi, lo = max(cur_score[gi], conf), min(cur_score[gi], conf)
                        cur_score[gi] = hi
                        cur_true.append(0.0)
                        cur_score.append(lo)
                        cur_match.append(True)
                    else:
                        found = True
                        cur_match[gi] = True
                        cur_score[gi] = conf
                        visited[p] = True
            if not found:
                hard_fn += 1
        keep = np.asarray(cur_match, bool)
        y_true = list(np.asarray(cur_true)[keep]) if len(keep) else []
        y_score = list(np.asarray(cur_score)[keep]) if len(keep) else []
        for p in valid_p:
            if np.any(iou[:, p] > th):
                continue
            ignored = void[p] + int(inter[small_g, p].sum())
            if ignored / p_size[p] <= th:
                y_true.append(0.0)
                y_score.append(float(pscores[p]))
        per_thr.append(
            {
                "y_true": np.asarray(y_true, np.float64),
                "y_score": np.asarray(y_score, np.float64),
                "hard_fn": hard_fn,
                "has_gt": len(valid_g) > 0,
                "has_pred": len(valid_p) > 0,
            }
        )
    return {
        "overlaps": [float(t) for t in overlaps],
        "per_threshold": per_thr,
        "iou": iou,
        "gt_ids": g_ids,
        "gt_sizes": g_size,
        "pred_ids": pids,
        "pred_sizes": p_size,
        "pred_scores": pscores,
    }


def _ap_from(y_true: np.ndarray, y_score: np.ndarray, hard_fn: int, has_gt: bool, has_pred: bool) -> float:
    if not has_gt:
        return math.nan
    if not has_pred:
        return 0.0
    if len(y_score) == 0:
        return 0.0
    order = np.argsort(y_score, kind="stable")
    ys = y_score[order]
    yt = y_true[order]
    cum = np.cumsum(yt)
    _, uniq = np.unique(ys, return_index=True)
    n_pr = len(uniq) + 1
    n_ex = len(ys)
    n_true = cum[-1]
    prec = np.zeros(n_pr)
    rec = np.zeros(n_pr)
    cum0 = np.append(cum, 0.0)  # cum0[-1] = 0 handles the first point
    for i, idx in enumerate(uniq):
        c = cum0[idx - 1]
        tp = n_true - c
        fp = n_ex - idx - tp
        fn = c + hard_fn
        prec[i] = tp / (tp + fp)
        rec[i] = tp / (tp + fn) if (tp + fn) > 0 else 0.0
    prec[-1] = 1.0
    rec[-1] = 0.0
    r = np.concatenate([[rec[0]], rec, [0.0]])
    steps = np.convolve(r, [-0.5, 0.0, 0.5], "valid")
    return float(np.dot(prec, steps))


def average_precision_3d(collected: Sequence[Mapping[str, Any]]) -> dict:
    """AP / AP50 / AP25 over one or more scenes' :func:`collect_matches_3d` results.

    Like ScanNet, the ranked lists of all scenes are concatenated (and hard false negatives
    summed) per threshold before the precision-recall curve is formed.
    """
    if not collected:
        raise ValueError("no scenes to evaluate")
    overlaps = collected[0]["overlaps"]
    by = {}
    for ti, th in enumerate(overlaps):
        yt = np.concatenate([c["per_threshold"][ti]["y_true"] for c in collected])
        ysc = np.concatenate([c["per_threshold"][ti]["y_score"] for c in collected])
        hfn = sum(c["per_threshold"][ti]["hard_fn"] for c in collected)
        hg = any(c["per_threshold"][ti]["has_gt"] for c in collected)
        hp = any(c["per_threshold"][ti]["has_pred"] for c in collected)
        by[_key(th)] = _ap_from(yt, ysc, hfn, hg, hp)
    main = [by[_key(t)] for t in overlaps if not math.isclose(t, 0.25)]
    main = [a for a in main if not math.isnan(a)]
    return {
        "ap": float(np.mean(main)) if main else math.nan,
        "ap50": by.get(_key(0.5), math.nan),
        "ap25": by.get(_key(0.25), math.nan),
        "ap_by_threshold": by,
    }


def evaluate_instances_3d(
    pred,
    gt_ids: np.ndarray,
    scores=None,
    *,
    min_region_size: int = MIN_REGION_SIZE,
    overlaps: Sequence[float] = SCANNET_OVERLAPS,
    ignore_void: bool = True,
) -> dict:
    """Class-agnostic 3D instance metrics of one scene (module docstring).

    Parameters
    ----------
    pred : (N,) int per-point predicted ids (<= 0 = none), or a sequence of (N,) bool masks /
        point-index arrays (may overlap)
    gt_ids : (N,) int per-point GT instance ids (<= 0 = unlabelled / void)
    scores : prediction confidences: a mapping id -> score or an array in ascending-id order
        (per-point input), an array in mask order (mask input); default all 1
    min_region_size : minimum instance size in points (ScanNet: 100)
    overlaps : IoU thresholds (ScanNet's by default)
    ignore_void : predictions lying mostly on unlabelled points are not false positives

    Returns
    -------
    dict: ``ap``, ``ap50``, ``ap25``, ``ap_by_threshold`` {"0.50": ...}, ``mean_iou``
    (Hungarian, unmatched GT = 0), ``num_gt``, ``num_pred`` (instances at or above the minimum
    size), ``per_object`` [{object_id, num_points, iou, matched_prediction_id, best_iou}].
    """
    col = collect_matches_3d(pred, gt_ids, scores, min_region_size=min_region_size, overlaps=overlaps, ignore_void=ignore_void)
    out = average_precision_3d([col])
    iou = col["iou"]
    G, P = iou.shape
    matched: dict[int, tuple[int, float]] = {}
    if G and P:
        from scipy.optimize import linear_sum_assignment

        rows, cols = linear_sum_assignment(-iou)
        matched = {int(g): (int(p), float(iou[g, p])) for g, p in zip(rows, cols) if iou[g, p] > 0}
    per_object = []
    for g in range(G):
        m = matched.get(g)
        per_object.append(
            {
                "object_id": int(col["gt_ids"][g]),
                "num_points": int(col["gt_sizes"][g]),
                "iou": 0.0 if m is None else m[1],
                "matched_prediction_id": None if m is None else int(col["pred_ids"][m[0]]),
                "best_iou": float(iou[g].max()) if P else 0.0,
            }
        )
    out.update(
        {
            "mean_iou": float(np.mean([o["iou"] for o in per_object])) if per_object else math.nan,
            "num_gt": int((col["gt_sizes"] >= min_region_size).sum()),
            "num_pred": int((col["pred_sizes"] >= min_region_size).sum()),
            "min_region_size": int(min_region_size),
            "per_object": per_object,
        }
    )
    return out


def transfer_labels_nearest(
    src_points: np.ndarray,
    src_labels: np.ndarray,
    dst_points: np.ndarray,
    max_distance: float,
) -> np.ndarray:
    """Give every destination point the label of its nearest source point within ``max_distance``.

    Used to bring a predicted instance map's points onto the GT's points (or mesh vertices)
    before :func:`evaluate_instances_3d`. Points farther than ``max_distance`` get 0 (none).

    Parameters
    ----------
    src_points : (M, 3) float, src_labels : (M,) int, dst_points : (N, 3) float
    max_distance : float, same units as the points (metres); e.g. 1-2 voxel sizes

    Returns
    -------
    (N,) int64 labels.

    Conventions: both point sets in the same world frame and units.
    """
    from scipy.spatial import cKDTree

    src = np.asarray(src_points, np.float64)
    dst = np.asarray(dst_points, np.float64)
    lab = np.asarray(src_labels)
    if src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src_points must have shape (M, 3), got {src.shape}")
    if dst.ndim != 2 or dst.shape[1] != 3:
        raise ValueError(f"dst_points must have shape (N, 3), got {dst.shape}")
    if lab.shape != (len(src),):
        raise ValueError(f"src_labels must have shape ({len(src)},), got {lab.shape}")
    if not max_distance > 0:
        raise ValueError(f"max_distance must be > 0, got {max_distance}")
    out = np.zeros(len(dst), np.int64)
    if len(src) == 0 or len(dst) == 0:
        return out
    d, i = cKDTree(src).query(dst, k=1, distance_upper_bound=float(max_distance))
    ok = np.isfinite(d)
    out[ok] = lab[i[ok]]
    return out


def evaluate_point_sets(
    pred_points: np.ndarray,
    pred_ids: np.ndarray,
    gt_points: np.ndarray,
    gt_ids: np.ndarray,
    scores=None,
    *,
    max_distance: float,
    min_region_size: int = MIN_REGION_SIZE,
    overlaps: Sequence[float] = SCANNET_OVERLAPS,
    ignore_void: bool = True,
) -> dict:
    """:func:`evaluate_instances_3d` for a prediction on its own points (e.g. an instance map)
    against a labelled GT point cloud or mesh vertices: predicted ids are first transferred onto
    the GT points by :func:`transfer_labels_nearest` (within ``max_distance``), so IoU is
    counted over GT points. ``scores`` as in :func:`evaluate_instances_3d` (id -> score);
    predicted instances that land on no GT point are absent from the evaluation.

    Conventions: both point sets in the same world frame and units (metres).
    """
    lab = transfer_labels_nearest(pred_points, pred_ids, gt_points, max_distance)
    if isinstance(scores, Mapping):
        present = set(int(i) for i in np.unique(lab) if i > 0)
        scores = {i: s for i, s in scores.items() if int(i) in present}
    elif scores is not None:
        raise ValueError("evaluate_point_sets takes scores as a mapping id -> score")
    return evaluate_instances_3d(
        lab, np.asarray(gt_ids), scores, min_region_size=min_region_size, overlaps=overlaps, ignore_void=ignore_void
    )
