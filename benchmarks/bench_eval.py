"""Speed of the 2D protocol scorer (issue bar: 9 frames of 1024x1024, 60 GT and 100 predicted
tracks in < 1 s on 2 cores) and of the 3D AP.

    python benchmarks/bench_eval.py [--frames 9] [--size 1024] [--gt 60] [--pred 100] [--repeat 3]

Prints the wall time of ``samv3d.eval.score_tracks`` for ``Tracks`` predictions (overlapping
masks, the benchmark's representation) and for exclusive label-map predictions, and of
``samv3d.eval.evaluate_instances_3d`` on a 200k-point cloud.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from samv3d.eval import evaluate_instances_3d, score_tracks
from samv3d.scene import Tracks


def make_scene(n_frames: int, size: int, n_gt: int, n_pred: int, seed: int = 0):
    """GT: n_gt rectangles per frame (shifted per frame); predictions: jittered copies of GT
    objects (some merged / missing) plus spurious blobs, as overlapping Tracks."""
    rng = np.random.default_rng(seed)
    H = W = size
    boxes = []
    for _ in range(n_gt):
        h, w = rng.integers(size // 20, size // 4, 2)
        boxes.append((int(rng.integers(0, H - h)), int(rng.integers(0, W - w)), int(h), int(w)))
    gt = []
    for f in range(n_frames):
        m = np.zeros((H, W), np.int32)
        dy, dx = rng.integers(-size // 30, size // 30, 2)
        for i, (y, x, h, w) in enumerate(boxes):  # later boxes occlude earlier ones
            if rng.random() < 0.15:
                continue  # not visible in this frame
            y0, x0 = int(np.clip(y + dy, 0, H - 1)), int(np.clip(x + dx, 0, W - 1))
            m[y0 : y0 + h, x0 : x0 + w] = i + 1
        gt.append(m)
    tr = Tracks(np.tile([H, W], (n_frames, 1)))
    for k in range(n_pred):
        tid = tr.add_object(k + 1, float(rng.random()))
        if k < n_gt:
            src = k
        else:
            src = None
        for f in range(n_frames):
            if src is not None:
                mask = gt[f] == src + 1
                if not mask.any() or rng.random() < 0.1:
                    continue
                ys, xs = np.nonzero(mask)
                y0, x0 = ys.min(), xs.min()
                crop = mask[y0 : ys.max() + 1, x0 : xs.max() + 1].copy()
                sh = int(rng.integers(-8, 9))
                crop = np.roll(crop, sh, axis=1)
                tr.set_crop(tid, f, int(y0), int(x0), crop)
            elif rng.random() < 0.5:
                h, w = rng.integers(10, size // 5, 2)
                y0, x0 = int(rng.integers(0, H - h)), int(rng.integers(0, W - w))
                tr.set_crop(tid, f, y0, x0, rng.random((h, w)) < 0.8)
    return gt, tr


def timeit(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=9)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--gt", type=int, default=60)
    ap.add_argument("--pred", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    print(f"building a synthetic scene: {a.frames} frames {a.size}x{a.size}, {a.gt} GT, {a.pred} predicted tracks ...")
    gt, tr = make_scene(a.frames, a.size, a.gt, a.pred)
    maps = tr.label_maps()
    res = score_tracks(tr, gt)
    print(f"  GT objects {res['num_gt']}, predictions {res['num_pred']}, matched {res['num_matches']}, "
          f"stored masks {len(list(tr.items()))}")
    print(f"  T-mIoU {res['t_miou']:.4f}  O-IoU {res['o_iou']:.4f}  P@0.5 {res['precision']['0.5']:.4f}  R@0.5 {res['recall']['0.5']:.4f}")
    t_tr = timeit(lambda: score_tracks(tr, gt), a.repeat)
    t_lm = timeit(lambda: score_tracks(maps, gt), a.repeat)
    t_rs = timeit(lambda: score_tracks(tr, [m[::2, ::2] for m in gt]), a.repeat)
    print(f"score_tracks, Tracks predictions (overlapping masks): {t_tr:.3f} s  (bar < 1 s)")
    print(f"score_tracks, label-map predictions (exclusive):      {t_lm:.3f} s")
    print(f"score_tracks, Tracks at 2x the GT size (crop resize): {t_rs:.3f} s")

    rng = np.random.default_rng(0)
    n = 200_000
    gt_ids = rng.integers(0, 80, n)
    pred_ids = np.where(rng.random(n) < 0.9, gt_ids, rng.integers(0, 120, n))
    pred_ids = (pred_ids * 7919) % 1000  # relabel
    scores = {int(i): float(rng.random()) for i in np.unique(pred_ids)}
    t3 = timeit(lambda: evaluate_instances_3d(pred_ids, gt_ids, scores), a.repeat)
    r3 = evaluate_instances_3d(pred_ids, gt_ids, scores)
    print(f"evaluate_instances_3d, {n} points, {len(np.unique(gt_ids)) - 1} GT / {len(scores) - 1} predicted instances: "
          f"{t3:.3f} s  (AP {r3['ap']:.3f}, AP50 {r3['ap50']:.3f}, AP25 {r3['ap25']:.3f})")


if __name__ == "__main__":
    main()
