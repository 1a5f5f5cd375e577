"""Fusion with imperfect masks (issue 16, item 5): per-object 3D IoU on held-out synthetic scenes.

Scenes: ``samv3d.synth.make_scene(views=6, objects=6, seed=s, size=(H, W), touching=s % 2 == 1)``
for the seeds given (default 100-105: the tests use 0-5). Masks: the ground-truth label maps,
degraded per (object, view) by ``samv3d.synth.degrade_masks`` (10 % of the object-views
dropped, every other one dilated or eroded by 1-3 px, each mask independently: dilated masks
may overlap, as real masks do). The degradation depends on the seed and the labels only, so it is the same for
the old and the new fusion. Fusion: ``fuse`` with default ``LiftConfig`` / ``FuseConfig``
(voxel size derived from the depth, as ``samv3d map`` does). IoU: each ground-truth object
(``SynthScene.gt_points``, visible) against its best fused object, voxel sets at the map's
voxel size (``mapping.instance_map.voxel_iou``).

Usage: ``python benchmarks/bench_degraded_masks.py [--seeds 100 101 ...] [--sizes 320x240 480x360 640x480]
[--clean] [--voxel 0.01] [--lift JSON] [--fuse JSON]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def object_ious(synth, m) -> dict:
    from mapping.instance_map import voxel_iou

    vs = float(m.voxel_size)
    out = {}
    for gid in synth.object_ids:
        gt = synth.gt_points(gid, voxel_size=vs)
        out[gid] = max((voxel_iou(o.points, gt, vs) for o in m.objects), default=0.0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(100, 106)))
    ap.add_argument("--sizes", nargs="+", default=["320x240", "480x360", "640x480"])
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--clean", action="store_true", help="also fuse the ground-truth masks")
    ap.add_argument("--voxel", type=float, default=None, help="voxel size (default: derived from the depth)")
    ap.add_argument("--verbose", action="store_true", help="per-object IoUs")
    ap.add_argument("--lift", default="{}", help='LiftConfig overrides as JSON, e.g. \'{"mask_fit_px": 0}\'')
    ap.add_argument("--fuse", default="{}", help='FuseConfig overrides as JSON, e.g. \'{"grow_iterations": 0}\'')
    a = ap.parse_args(argv)

    from mapping.config import FuseConfig, LiftConfig
    from mapping.fuse import fuse
    from samv3d.synth import degrade_masks, make_scene

    print(f"load {os.getloadavg()[0]:.1f}; seeds {a.seeds}; {a.views} views; voxel {a.voxel or 'auto'}")
    rows = {}
    for size in a.sizes:
        W, H = (int(x) for x in size.split("x"))
        for s in a.seeds:
            t0 = time.perf_counter()
            syn = make_scene(views=a.views, objects=6, seed=s, size=(H, W), touching=s % 2 == 1)
            sc = syn.scene
            cases = [("degraded", degrade_masks(sc.labels, s))]
            if a.clean:
                cases.append(("clean", sc.label_tracks()))
            for name, tr in cases:
                m = fuse(sc.geometry, tr, sc.frames, LiftConfig.from_dict(json.loads(a.lift)),
                         FuseConfig.from_dict({"voxel_size": a.voxel, **json.loads(a.fuse)}))
                iou = object_ious(syn, m)
                rows.setdefault((size, name), []).append((s, iou))
                worst = min(iou, key=iou.get)
                extra = " ".join(f"{k}:{v:.3f}" for k, v in iou.items()) if a.verbose else ""
                print(f"{size:>8} seed {s:4d} {name:8s} worst {iou[worst]:.3f} (obj {worst}) "
                      f"mean {np.mean(list(iou.values())):.3f}  vs {m.voxel_size * 100:.2f} cm  "
                      f"{time.perf_counter() - t0:5.1f} s {extra}", flush=True)
    print("\n| size | masks | seeds | worst object | mean object | worst per seed |")
    print("|---|---|---|---|---|---|")
    for (size, name), rs in rows.items():
        v = np.concatenate([list(i.values()) for _, i in rs])
        per = " ".join(f"{min(i.values()):.3f}" for _, i in rs)
        print(f"| {size} | {name} | {rs[0][0]}-{rs[-1][0]} | {v.min():.3f} | {v.mean():.3f} | {per} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
