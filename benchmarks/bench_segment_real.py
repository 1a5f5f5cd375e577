"""Geometric segmenter on real RGB-D captures, scored against hand-checked annotations.

    PYTHONPATH=$PWD python benchmarks/bench_segment_real.py CAPTURE ANNOT [--stride S --max-frames N]
        [--set key=value ...] [--save labels.npz]

CAPTURE is a scene folder samv3d reads (e.g. 7-Scenes kitchen with ``--stride 33 --max-frames
30``, TUM fr1/rpy slow30); ANNOT a folder with ``objects.json`` and ``labels/<frame>.png`` (uint16:
0 background, k object k, 65535 no depth: ignored), as under /work/data/annot/. Prints the
segmenter's wall and CPU time, per annotated object the pooled multi-view pixel IoU with its best
predicted *object* (structure ids never count), and the share recovered at IoU >= 0.5.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# as samv3d's command line runs (samv3d/cli/__init__.py): one OpenBLAS thread for the skinny
# (N, 3) products, whose worker threads burn CPU for nothing; set before numpy loads, an explicit
# OPENBLAS_NUM_THREADS wins
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    from PIL import Image

    from samv3d.io import load_scene
    from samv3d.segment.geometric import GeometricConfig, segment_geometric
    from seg_score import iou_table

    ap = argparse.ArgumentParser()
    ap.add_argument("capture")
    ap.add_argument("annot")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], help="GeometricConfig key=value (Python literal)")
    ap.add_argument("--save", default=None)
    a = ap.parse_args()
    import ast

    extra = {k: ast.literal_eval(v) for k, v in (s.split("=", 1) for s in a.set)}
    scene = load_scene(a.capture, stride=a.stride, max_frames=a.max_frames)
    ann = json.loads((Path(a.annot) / "objects.json").read_text())
    names = {int(o["id"]): o["name"] for o in ann["objects"]}
    gt = [np.asarray(Image.open(Path(a.annot) / "labels" / f"{n}.png")).astype(np.int64) for n in scene.frames.names]
    t, c = time.perf_counter(), time.process_time()
    tr = segment_geometric(scene.geometry, GeometricConfig(**extra), images=scene.frames.images)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    kinds = tr.meta["kinds"]
    obj = np.array([int(k) for k, v in kinds.items() if v["kind"] == "object"])
    pred = [np.where(np.isin(p, obj), p, 0) for p in tr.label_maps()]
    valid = [g != 65535 for g in gt]
    gi, pi, iou = iou_table([np.where(v, g, 0) for g, v in zip(gt, valid)], [np.where(v, p, 0) for p, v in zip(pred, valid)])
    print(f"{a.capture}: {len(scene.frames)} frames {scene.geometry.size}, segmenter wall {wall:.1f} s, cpu {cpu:.1f} s "
          f"({tr.meta['seconds']}), {len(obj)} objects, {len(tr.meta['structure'])} structure "
          f"({', '.join(sorted({s['role'] for s in tr.meta['structure']}))}), capped: {tr.meta['capped']}")
    rec = 0
    for k, g in enumerate(gi):
        j = int(np.argmax(iou[k])) if iou.shape[1] else -1
        b = float(iou[k, j]) if j >= 0 else 0.0
        rec += b >= 0.5
        print(f"  {g:3d} {names.get(int(g), '?'):32s} IoU {b:.3f}  (pred {int(pi[j]) if j >= 0 else '-'})")
    print(f"recovered at IoU >= 0.5: {rec}/{len(gi)} = {rec / max(len(gi), 1):.0%}")
    if a.save:
        np.savez_compressed(a.save, labels=np.stack(tr.label_maps()), ids=np.array([int(k) for k in kinds]),
                            kind=np.array([v["kind"] == "structure" for v in kinds.values()]))


if __name__ == "__main__":
    main()
