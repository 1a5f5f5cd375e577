"""Lifting + fusion on a real RGB-D capture, side by side with Open3D's TSDF of the same frames.

Reads any folder ``samv3d.load_scene`` reads (the tsdf-fusion / 7-Scenes layout, TUM RGB-D,
ScanNet, ...), takes every ``--stride``-th frame up to ``--max-frames`` (default: 30 frames,
stride 33, as ``samv3d map --stride 33 --max-frames 30``), segments it with the weight-free
geometric segmenter (the default ``samv3d map`` masks; not timed here), then times in one run,
alternating, ``--repeat`` times each:

- ``lift+fuse``: ``mapping.fuse.fuse`` with the default configs (the ``fuse`` stage of
  ``samv3d map``), with the fusion kernel chosen by ``--kernel`` (default: the one fusion picks);
- ``tsdf``: Open3D's ``VoxelBlockGrid`` TSDF integration of the same depth + colour frames at
  the same voxel size (block resolution 16, truncation 4 voxels, CPU, the depth range of the
  frames), integration only (no mesh extraction): the reference a user would compare against.

It prints the best time of each, Mpx/s (input depth pixels / wall time), the ratio to the
TSDF, the load average, the CPU time and the peak RSS. ``--map`` also times, in the same run,
the whole default ``samv3d map FOLDER --stride S --max-frames N -o TMP`` as a user runs it (a
fresh process: imports, loading, segmenting, fusion, consistency, renders, writing; numba
kernels loaded from their cache) with its per-stage seconds from ``meta.json``, next to
the TSDF of the same frames, and right after it ``benchmarks/tsdf_pipeline.py`` (the Open3D TSDF
pipeline a user would run instead: import, the same loader, integration, extraction, writing a
PLY) in a fresh process too, with one OpenBLAS thread as ``samv3d map`` sets it; it prints
``samv3d map`` / TSDF pipeline (both end to end) next to ``samv3d map`` / TSDF integration
(warm, best of ``--repeat``), and the map's own fuse stage (its one call in the fresh process,
``meta.json``) / TSDF integration. This process keeps freed memory for reuse as ``samv3d map``
does (``samv3d.allocator``), for both in-process timings. ``--profile FILE`` also writes a
cProfile of one ``fuse`` call (``python -m pstats FILE``), ``--top N`` prints its top functions.

Usage::

    python benchmarks/bench_real_capture.py /work/data/kitchen/data            # 30 frames
    python benchmarks/bench_real_capture.py TUM_FOLDER --stride 10 --max-frames 60 --profile p.prof

The masks are cached next to nothing: they are recomputed every run (a few seconds).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# one OpenBLAS thread, as `samv3d map` sets it (samv3d.cli), so that lift+fuse is timed as the
# map's fuse stage runs: OpenBLAS's default threads spin after each call (the labelling's eigh)
# on cores the fusion's worker threads need; set before numpy loads, an explicit value wins
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def tsdf_integrate(geometry, frames, voxel_size: float) -> tuple[float, int]:
    """Open3D VoxelBlockGrid TSDF integration of every frame; returns (seconds, active blocks)."""
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    valid = geometry.valid()
    depth_max = float(np.max(geometry.depth[valid])) * 1.01
    n, H, W = geometry.depth.shape
    # inputs prepared before timing (as a user would hold them): float32 metres, float32 colour
    deps, cols = [], []
    for i in range(n):
        d = np.where(valid[i], geometry.depth[i], 0).astype(np.float32)
        deps.append(o3d.t.geometry.Image(o3c.Tensor(d)))
        cols.append(o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frames.images[i], dtype=np.float32) / 255.0)))
    Ks = [o3c.Tensor(geometry.cameras.K[i], o3c.float64) for i in range(n)]
    Ts = [o3c.Tensor(geometry.cameras.cam_from_world[i], o3c.float64) for i in range(n)]
    vbg = o3d.t.geometry.VoxelBlockGrid(  # allocation (~1.3 GB) before the clock: a user does it once
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=float(voxel_size), block_resolution=16,
        block_count=16_000, device=dev)
    t = time.perf_counter()
    for i in range(n):
        coords = vbg.compute_unique_block_coordinates(deps[i], Ks[i], Ts[i], depth_scale=1.0, depth_max=depth_max,
                                                      trunc_voxel_multiplier=4.0)
        vbg.integrate(coords, deps[i], cols[i], Ks[i], Ts[i], depth_scale=1.0, depth_max=depth_max,
                      trunc_voxel_multiplier=4.0)
    dt = time.perf_counter() - t
    return dt, int(vbg.hashmap().size())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", nargs="?", default="/work/data/kitchen/data")
    ap.add_argument("--stride", type=int, default=33)
    ap.add_argument("--max-frames", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--kernel", default=None, help="fusion kernel: numpy, numba (default: fusion's choice)")
    ap.add_argument("--voxel-size", type=float, default=None, help="default: fusion's automatic size")
    ap.add_argument("--profile", default=None, help="write a cProfile of one fuse call here")
    ap.add_argument("--top", type=int, default=0, help="print the top N functions of the profile")
    ap.add_argument("--no-tsdf", action="store_true")
    ap.add_argument("--map", action="store_true", help="also time the whole default `samv3d map` (end to end)")
    a = ap.parse_args()
    e2e = _end_to_end(a) if a.map else None  # first, from a small process (peak RSS is inherited)
    from samv3d.allocator import keep_freed_memory

    # malloc as the `samv3d map` process has it (freed blocks reused), for both timings below
    print(f"freed memory kept for reuse (samv3d.allocator): {keep_freed_memory()}")

    import samv3d
    from mapping.config import FuseConfig, LiftConfig
    from mapping.fuse import auto_voxel_size, fuse, resolve_kernel
    from samv3d.segment.geometric import segment_geometric

    import cv2  # noqa: F401  (lazily imported by lifting: a one-time cost, not throughput)
    import scipy.sparse.csgraph  # noqa: F401

    scene = samv3d.load_scene(a.folder, stride=a.stride, max_frames=a.max_frames)
    geo = scene.geometry
    n, H, W = geo.depth.shape
    t = time.perf_counter()
    tracks = segment_geometric(geo)
    t_seg = time.perf_counter() - t
    vs = a.voxel_size or auto_voxel_size(geo)
    fcfg = FuseConfig(voxel_size=vs)
    if a.kernel:
        fcfg = fcfg.replace(kernel=a.kernel)
    px = n * H * W
    print(f"{a.folder}: {n} frames {W}x{H} ({px / 1e6:.1f} Mpx), {len(tracks.ids)} geometric masks "
          f"(segmenting took {t_seg:.1f} s, not timed below), voxel {vs * 100:.2f} cm")
    from samv3d.threads import n_threads

    print(f"cpu cores visible: {os.cpu_count()}, samv3d worker threads: {n_threads()} (SAMV3D_THREADS), "
          f"load average before: {os.getloadavg()}")
    fuse(geo, tracks, scene.frames, LiftConfig(), fcfg)  # warm-up (JIT compilation, caches)
    best_f, best_t, cpu_f, cpu_t = np.inf, np.inf, np.inf, np.inf
    m = None
    for _ in range(a.repeat):
        t, c = time.perf_counter(), time.process_time()
        m = fuse(geo, tracks, scene.frames, LiftConfig(), fcfg)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        if dt < best_f:
            best_f, cpu_f = dt, dc
        if not a.no_tsdf:
            c = time.process_time()
            dt = tsdf_integrate(geo, scene.frames, vs)[0]
            if dt < best_t:
                best_t, cpu_t = dt, time.process_time() - c
    fr = m.meta["fuse"]
    print(f"lift+fuse: best {best_f:.2f} s wall ({cpu_f:.2f} s CPU), {px / best_f / 1e6:.1f} Mpx/s, "
          f"{fr['voxels']} voxels, {m.n_points} map points, {m.n_objects} objects, kernel {resolve_kernel(fcfg.kernel)}")
    if not a.no_tsdf:
        print(f"Open3D VoxelBlockGrid TSDF integration: best {best_t:.2f} s wall ({cpu_t:.2f} s CPU, includes "
              f"preparing its input images), {px / best_t / 1e6:.1f} Mpx/s")
        print(f"ratio lift+fuse / TSDF = {best_f / best_t:.2f}  (TSDF / lift+fuse = {best_t / best_f:.2f}x)")
    import resource

    print(f"peak RSS of this process {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
          f"load average after: {os.getloadavg()}")
    if e2e is not None:
        print(e2e[1])
        print(e2e[3])
        ratios = []
        if np.isfinite(e2e[0]) and np.isfinite(e2e[2]):
            ratios.append(f"samv3d map / TSDF pipeline (both end to end, fresh processes) = {e2e[0] / e2e[2]:.2f}")
        if np.isfinite(best_t) and np.isfinite(e2e[0]):
            ratios.append(f"samv3d map / TSDF integration (warm, best of {a.repeat}) = {e2e[0] / best_t:.2f}")
            ratios.append(f"samv3d map's fuse stage (its one call, in the fresh process) / TSDF integration = "
                          f"{e2e[4] / best_t:.2f}")
        if ratios:
            print("ratio " + "; ".join(ratios))
    if a.profile or a.top:
        import cProfile
        import pstats

        pr = cProfile.Profile()
        pr.enable()
        fuse(geo, tracks, scene.frames, LiftConfig(), fcfg)
        pr.disable()
        if a.profile:
            pr.dump_stats(a.profile)
        if a.top:
            pstats.Stats(pr).sort_stats("cumulative").print_stats(a.top)


def _end_to_end(a) -> tuple[float, str, float, str, float]:
    """Wall seconds of a default ``samv3d map`` of the capture (a fresh process) and a line, then
    the same of ``benchmarks/tsdf_pipeline.py`` on the same frames (a fresh process, right after),
    then the seconds of the map's fuse stage (``meta.json``)."""
    import json
    import resource
    import subprocess
    import tempfile

    def child_cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return ru.ru_utime + ru.ru_stime

    frames = ["--stride", str(a.stride), "--max-frames", str(a.max_frames)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with tempfile.TemporaryDirectory(prefix="bench_map_") as tmp:
        cmd = [sys.executable, "-m", "samv3d", "map", a.folder, *frames, "-o", str(Path(tmp) / "scene.ply")]
        t, c = time.perf_counter(), child_cpu()
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp)
        dt, dc = time.perf_counter() - t, child_cpu() - c
        fuse_s = np.inf
        if r.returncode != 0:
            dt, line = np.inf, f"samv3d map failed ({r.returncode}):\n{r.stderr[-2000:]}"
        else:
            meta = json.loads((Path(tmp) / "scene.map" / "meta.json").read_text())
            st = meta.get("stages", {})
            fuse_s = st.get("fuse", {}).get("seconds", np.inf)
            stages = ", ".join(f"{k} {v['seconds']:.1f}" for k, v in st.items())
            peak = max((v.get("peak_rss_mb", 0) for v in st.values()), default=0)
            line = (f"samv3d map (end to end, fresh process, run first): {dt:.1f} s wall, {dc:.1f} s CPU, "
                    f"peak RSS {peak:.0f} MB; stages (s): {stages}; load average after it {os.getloadavg()}")
        cmd = [sys.executable, str(REPO / "benchmarks" / "tsdf_pipeline.py"), a.folder, *frames, "-o",
               str(Path(tmp) / "tsdf.ply")]
        t, c = time.perf_counter(), child_cpu()  # (tsdf_pipeline.py sets one OpenBLAS thread itself)
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp)
        dt2, dc2 = time.perf_counter() - t, child_cpu() - c
    if r.returncode != 0:
        return dt, line, np.inf, f"tsdf_pipeline.py failed ({r.returncode}):\n{r.stderr[-2000:]}", fuse_s
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    steps = ", ".join(f"{k} {v:.2f}" for k, v in rec["seconds"].items() if k != "total")
    line2 = (f"Open3D TSDF pipeline (benchmarks/tsdf_pipeline.py, end to end, fresh process, right after): {dt2:.1f} s "
             f"wall, {dc2:.1f} s CPU, peak RSS {rec['peak_rss_mb']} MB, {rec['points']} points; steps (s): {steps}; "
             f"load average after it {os.getloadavg()}")
    return dt, line, dt2, line2, fuse_s


if __name__ == "__main__":
    main()
