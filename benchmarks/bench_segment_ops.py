"""Speed of the every-object building blocks and the weight-free 3D segmenter.

    python benchmarks/bench_segment_ops.py [--views 6] [--masks 381] [--points 400000] [--prompts 20]

Prints wall times of: ``pole_plus_diverse`` (K = 5) on 64 proposals of a 1024^2 frame (the
per-frame load of the paper run), box and mask NMS on ``--masks`` panoramic low-res masks
(256 x 256 N, the size of a 6-frame ScanNet++ scene's prompt set), and the region-growing
segmenter's scene encoding and per-prompt growth on a synthetic room of ``--points`` points.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from samv3d.baselines.region_growing import encode_scene, grow
from samv3d.segment.filters import masks_to_boxes
from samv3d.segment.nms import box_nms, mask_nms
from samv3d.segment.prompts import pole_plus_diverse


def proposals(rng, n=64, size=1024):
    """n random blob masks (union of 1-3 rectangles) of one frame."""
    out = []
    for _ in range(n):
        m = np.zeros((size, size), bool)
        for _ in range(rng.integers(1, 4)):
            h, w = rng.integers(16, size // 2, 2)
            y, x = rng.integers(0, size - h), rng.integers(0, size - w)
            m[y : y + h, x : x + w] = True
        out.append(m)
    return out


def panoramic_masks(rng, n_masks, views):
    H, W = 256, 256 * views
    base = []
    for _ in range(max(1, n_masks // 4)):  # near-duplicate groups, as the decoder produces
        m = np.zeros((H, W), bool)
        for v in rng.choice(views, size=rng.integers(1, views + 1), replace=False):
            h, w = rng.integers(10, 120, 2)
            y, x = rng.integers(0, H - h), rng.integers(0, 256 - w)
            m[y : y + h, 256 * v + x : 256 * v + x + w] = True
        base.append(m)
    masks = np.stack([base[i % len(base)] & (rng.random((H, W)) < 0.98) for i in range(n_masks)])
    return masks, rng.random(n_masks)


def room(rng, n_points):
    n_floor = n_points // 2
    pts = [np.c_[rng.random(n_floor) * 4, rng.random(n_floor) * 4, np.zeros(n_floor)]]
    cols = [np.tile([120, 120, 120], (n_floor, 1))]
    n_obj = 30
    m = (n_points - n_floor) // n_obj
    for _ in range(n_obj):
        lo = np.r_[rng.random(2) * 3.5, 0.0]
        s = 0.2 + rng.random(3) * 0.3
        u = rng.random((m, 3)) * s
        ax = rng.integers(0, 3, m)
        u[np.arange(m), ax] = rng.integers(0, 2, m) * s[ax]  # on the box surface
        pts.append(lo + u)
        cols.append(np.tile(rng.integers(0, 255, 3), (m, 1)))
    return np.concatenate(pts), np.concatenate(cols).astype(np.uint8), n_floor, m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--masks", type=int, default=381)
    ap.add_argument("--points", type=int, default=400_000)
    ap.add_argument("--prompts", type=int, default=20)
    args = ap.parse_args()
    rng = np.random.default_rng(0)

    props = proposals(rng)
    t = time.perf_counter()
    for m in props:
        pole_plus_diverse(m, 5)
    print(f"pole_plus_diverse K=5: {len(props)} proposals of 1024^2 in {time.perf_counter() - t:.3f} s")

    masks, scores = panoramic_masks(rng, args.masks, args.views)
    boxes = masks_to_boxes(masks)
    t = time.perf_counter()
    kb = box_nms(boxes, scores, 0.95)
    tb = time.perf_counter() - t
    t = time.perf_counter()
    km = mask_nms(masks, scores, 0.95)
    tm = time.perf_counter() - t
    print(f"box NMS 0.95: {args.masks} -> {len(kb)} in {tb * 1e3:.1f} ms; "
          f"mask NMS 0.95: {args.masks} -> {len(km)} in {tm * 1e3:.1f} ms (256 x {256 * args.views})")

    xyz, rgb, n_floor, per_obj = room(rng, args.points)
    t = time.perf_counter()
    g = encode_scene(xyz, rgb)
    te = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(args.prompts):
        s = n_floor + (i % 30) * per_obj
        grow(g, xyz[s : s + 5])
    tg = (time.perf_counter() - t) / args.prompts
    print(f"region growing: encode {len(xyz)} points ({g.n_voxels} voxels, {g.adjacency.nnz // 2} edges) "
          f"in {te:.2f} s; {tg * 1e3:.0f} ms per prompt group")


if __name__ == "__main__":
    main()
