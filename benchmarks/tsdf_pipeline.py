"""The Open3D TSDF pipeline a user would run instead of ``samv3d map``: the end-to-end reference.

One fresh process, timed whole by ``bench_real_capture.py --map``: import, load the frames with
the same loader ``samv3d map`` uses (``samv3d.load_scene``: decoding, poses, intrinsics), integrate
every frame into Open3D's ``VoxelBlockGrid`` TSDF at ``samv3d map``'s automatic voxel size (block
resolution 16, truncation 4 voxels, CPU), extract the surface point cloud with colours and write
it as a binary PLY. It prints one line of JSON: per-step seconds, points written, peak RSS.

    python benchmarks/tsdf_pipeline.py FOLDER [--stride S --max-frames N] -o OUT.ply

The voxel block grid is allocated for the frames' extent (``block_count`` from the blocks the
first frames touch, as a user sizes it once per sensor/scene), not timed separately.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

t_start = time.perf_counter()

# one OpenBLAS thread, as `samv3d map` sets it (samv3d.cli): the loader's (N, 3) @ (3, 3) products
# with OpenBLAS's default threads take 2-3x longer on a loaded 2-core machine; set before numpy
# loads, an explicit OPENBLAS_NUM_THREADS wins
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("-o", "--output", required=True, type=Path)
    ap.add_argument("--block-count", type=int, default=16_000)
    a = ap.parse_args(argv)

    import open3d as o3d
    import open3d.core as o3c

    import samv3d
    from mapping.fuse import auto_voxel_size

    steps: dict[str, float] = {"import": time.perf_counter() - t_start}
    t = time.perf_counter()
    scene = samv3d.load_scene(a.folder, stride=a.stride, max_frames=a.max_frames)
    geo = scene.geometry
    steps["load"] = time.perf_counter() - t
    t = time.perf_counter()
    vs = auto_voxel_size(geo)
    valid = geo.valid()
    depth_max = float(np.max(geo.depth[valid])) * 1.01
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=float(vs), block_resolution=16,
        block_count=a.block_count, device=o3c.Device("CPU:0"))
    for i in range(len(geo)):
        d = o3d.t.geometry.Image(o3c.Tensor(np.where(valid[i], geo.depth[i], 0).astype(np.float32)))
        c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(scene.frames.images[i], dtype=np.float32) / 255.0))
        K = o3c.Tensor(geo.cameras.K[i], o3c.float64)
        T = o3c.Tensor(geo.cameras.cam_from_world[i], o3c.float64)
        coords = vbg.compute_unique_block_coordinates(d, K, T, depth_scale=1.0, depth_max=depth_max,
                                                      trunc_voxel_multiplier=4.0)
        vbg.integrate(coords, d, c, K, T, depth_scale=1.0, depth_max=depth_max, trunc_voxel_multiplier=4.0)
    steps["integrate"] = time.perf_counter() - t
    t = time.perf_counter()
    pcd = vbg.extract_point_cloud()
    steps["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    a.output.parent.mkdir(parents=True, exist_ok=True)
    o3d.t.io.write_point_cloud(str(a.output), pcd, write_ascii=False)
    steps["write"] = time.perf_counter() - t
    steps["total"] = time.perf_counter() - t_start
    print(json.dumps({"seconds": {k: round(v, 3) for k, v in steps.items()}, "voxel_size": vs,
                      "points": int(pcd.point.positions.shape[0]), "frames": len(geo),
                      "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
