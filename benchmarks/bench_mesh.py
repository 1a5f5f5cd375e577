"""Mesh export timing: a 9-frame 640x480 synthetic scene, ground-truth masks, fused map, then
``mapping.mesh.export_meshes`` (TSDF scene mesh + labels + per-object surface/closed meshes + GLB).

    python benchmarks/bench_mesh.py [--views 9] [--size 640x480] [--voxel 0.01]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=9)
    ap.add_argument("--objects", type=int, default=6)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--voxel", type=float, default=0.01)
    a = ap.parse_args()
    W, H = (int(x) for x in a.size.split("x"))
    from mapping.config import FuseConfig
    from mapping.fuse import fuse
    from mapping.mesh import MeshConfig, export_meshes
    from samv3d.scene import Tracks
    from samv3d.synth import make_scene

    s = make_scene(views=a.views, objects=a.objects, seed=0, size=(H, W))
    imap = fuse(s.scene.geometry, Tracks.from_label_maps(s.labels), s.scene.frames, fuse_config=FuseConfig(voxel_size=a.voxel))
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        meta = export_meshes(imap, s.scene.geometry, s.scene.frames, Path(d) / "scene.map", MeshConfig())
        dt = time.perf_counter() - t0
    methods = sorted({r["closed_method"] for r in meta["objects"].values()})
    print(f"mesh export: {a.views} frames {W}x{H}, voxel {a.voxel} m: {dt:.2f} s wall "
          f"({meta['n_vertices']} vertices, {meta['n_faces']} faces, {len(meta['objects'])} objects, closed: {methods})")


if __name__ == "__main__":
    main()
