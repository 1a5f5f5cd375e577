"""Lifting + fusion throughput (megapixels per second) and peak memory.

Cases (each runs in its own subprocess so peak RSS is per case):

(a) ``9x518``: a synthetic scene, 9 views at 518x518 (VGGT's resolution), ground-truth masks.
(b) ``300x640``: 300 frames at 640x480 streamed through ``mapping.fuse``. To avoid rendering
    300 views, 12 rendered views (a ring around a table, floor visible up to ~10 m) are replayed
    25 times each with the camera jittered by 5 mm, like a hand-held video hovering around the
    table (this measures throughput and memory, not quality). Depth, confidence, RGB and labels
    are written by a separate process and memory-mapped, so the frames are not held in memory.
    Lifting keeps depth <= 3 m (Open3D's reconstruction default ``depth_max``), voxel 1 cm.

Throughput counts input pixels (frames x H x W) over the wall time of ``fuse`` (lifting,
voxel hashing, voting, association/merge/split and building the InstanceMap); the CPU time
(``time.process_time``, all threads) and the load average are printed next to it, since the
machine may be shared. Lazily imported modules (scipy.sparse) are imported before timing.

Usage: ``python benchmarks/bench_mapping.py [9x518] [300x640] [--frames N]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _rss_mb() -> float:
    """Peak resident set size (includes resident pages of memory-mapped input files)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class AnonPeak:
    """Samples ``RssAnon`` (process memory excluding file-backed pages) every 20 ms."""

    def __init__(self) -> None:
        import threading

        self.peak = 0.0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _now(self) -> float:
        try:
            for line in open("/proc/self/status"):
                if line.startswith("RssAnon:"):
                    return float(line.split()[1]) / 1024.0
        except OSError:
            pass
        return 0.0

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._now())
            self._stop.wait(0.02)

    def stop(self) -> float:
        self._stop.set()
        self._t.join()
        return max(self.peak, self._now())


def _warm_imports() -> None:
    """Import what fusion imports lazily (scipy.sparse for connected components, cv2): a one-time
    process cost (~0.5 s), not lifting + fusion throughput."""
    import cv2  # noqa: F401
    import scipy.sparse.csgraph  # noqa: F401


def case_9x518() -> dict:
    from mapping.config import FuseConfig, LiftConfig
    from mapping.fuse import fuse

    _warm_imports()
    from samv3d.synth import make_scene

    s = make_scene(views=9, objects=6, seed=0, size=(518, 518), shadows=False)
    sc = s.scene
    tracks = sc.label_tracks()
    rss0 = _rss_mb()
    anon = AnonPeak()
    t, c = time.perf_counter(), time.process_time()
    m = fuse(sc.geometry, tracks, sc.frames, LiftConfig(), FuseConfig(voxel_size=0.005))
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    peak_anon = anon.stop()
    px = 9 * 518 * 518
    return {"case": "9 frames 518x518", "seconds": dt, "cpu_s": cpu, "load": os.getloadavg()[0], "mpx_per_s": px / dt / 1e6, "voxels": m.n_points,
            "objects": m.n_objects, "peak_rss_mb": _rss_mb(), "rss_before_fuse_mb": rss0, "peak_anon_mb": peak_anon}


def prepare_300x640(tmp: Path, n_frames: int = 300) -> None:
    """Write the streamed case's inputs (depth, confidence, RGB, labels, cameras) to ``tmp``."""
    from samv3d.synth import make_scene

    base = make_scene(views=12, objects=8, seed=1, size=(480, 640), shadows=False)
    g0 = base.scene.geometry
    H, W = g0.size
    depth = np.lib.format.open_memmap(tmp / "depth.npy", "w+", np.float32, (n_frames, H, W))
    conf = np.lib.format.open_memmap(tmp / "conf.npy", "w+", np.float32, (n_frames, H, W))
    imgs = np.lib.format.open_memmap(tmp / "rgb.npy", "w+", np.uint8, (n_frames, H, W, 3))
    labels = np.lib.format.open_memmap(tmp / "labels.npy", "w+", np.int32, (n_frames, H, W))
    cfw = np.zeros((n_frames, 4, 4))
    rng = np.random.default_rng(0)
    for i in range(n_frames):
        b = i % 12
        depth[i] = g0.depth[b]
        conf[i] = 1.0 + 4.0 * rng.random((H, W), dtype=np.float32)
        imgs[i] = base.scene.frames.images[b]
        labels[i] = base.scene.labels[b]
        T = g0.cameras.cam_from_world[b].copy()
        T[:3, 3] += rng.normal(scale=0.005, size=3)  # a hand-held camera hovering around the table
        cfw[i] = T
    for a in (depth, conf, imgs, labels):
        a.flush()
    np.save(tmp / "cam_from_world.npy", cfw)
    np.save(tmp / "K.npy", np.repeat(g0.cameras.K[:1], n_frames, 0))


def case_300x640(tmp: Path) -> dict:
    from mapping.config import FuseConfig, LiftConfig
    from mapping.fuse import fuse
    from samv3d.scene import Cameras, Frames, Geometry, Tracks

    _warm_imports()

    depth = np.load(tmp / "depth.npy", mmap_mode="r")
    conf = np.load(tmp / "conf.npy", mmap_mode="r")
    imgs = np.load(tmp / "rgb.npy", mmap_mode="r")
    labels = np.load(tmp / "labels.npy", mmap_mode="r")
    n_frames, H, W = depth.shape
    cams = Cameras(np.load(tmp / "K.npy"), np.load(tmp / "cam_from_world.npy"), np.tile([H, W], (n_frames, 1)))
    geo = Geometry(depth, cams, confidence=conf, source="bench")
    frames = Frames([imgs[i] for i in range(n_frames)])
    tracks = Tracks.from_label_maps([labels[i] for i in range(n_frames)])
    rss0 = _rss_mb()
    anon = AnonPeak()
    t, c = time.perf_counter(), time.process_time()
    m = fuse(geo, tracks, frames, LiftConfig(depth_max=3.0), FuseConfig(voxel_size=0.01))
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    peak_anon = anon.stop()
    px = n_frames * H * W
    return {"case": f"{n_frames} frames 640x480 streamed", "seconds": dt, "cpu_s": cpu, "load": os.getloadavg()[0], "mpx_per_s": px / dt / 1e6,
            "voxels": m.n_points, "objects": m.n_objects, "peak_rss_mb": _rss_mb(), "rss_before_fuse_mb": rss0,
            "input_bytes_mb": (depth.nbytes + conf.nbytes + imgs.nbytes + labels.nbytes) / 2**20,
            "peak_anon_mb": peak_anon}


def px_cpu(d: dict) -> float:
    return d["mpx_per_s"] * d["seconds"] / max(d["cpu_s"], 1e-9)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("cases", nargs="*", default=["9x518", "300x640"])
    ap.add_argument("--frames", type=int, default=300, help="frames for the streamed case")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--prepare", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.prepare:
        prepare_300x640(Path(a.prepare), a.frames)
        return
    if a.child is not None:
        res = case_9x518() if a.cases[0] == "9x518" else case_300x640(Path(a.child))
        print(json.dumps(res))
        return
    print(f"cpu cores visible: {os.cpu_count()}, load average: {os.getloadavg()[0]:.2f}")
    for c in a.cases:
        with tempfile.TemporaryDirectory(prefix="bench_mapping_") as tmp:
            if c == "300x640":  # inputs are written by a separate process (its memory is not counted)
                subprocess.run([sys.executable, __file__, c, "--prepare", tmp, "--frames", str(a.frames)],
                               check=True, cwd=REPO)
            r = subprocess.run([sys.executable, __file__, c, "--child", tmp, "--frames", str(a.frames)],
                               capture_output=True, text=True, cwd=REPO)
        if r.returncode != 0:
            print(f"{c}: FAILED\n{r.stderr[-2000:]}")
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        extra = f", input arrays {d['input_bytes_mb']:.0f} MB (memory-mapped)" if "input_bytes_mb" in d else ""
        print(f"{d['case']}: {d['seconds']:.2f} s wall, {d['cpu_s']:.2f} s CPU, load {d['load']:.2f}, "
              f"{d['mpx_per_s']:.1f} Mpx/s (wall), {px_cpu(d):.1f} Mpx/CPU-s, {d['voxels']} voxels, "
              f"{d['objects']} objects, peak RSS {d['peak_rss_mb']:.0f} MB (before fuse {d['rss_before_fuse_mb']:.0f} MB; "
              f"peak anonymous memory {d['peak_anon_mb']:.0f} MB){extra}")


if __name__ == "__main__":
    main()
