"""SAM-V prompted mode: time per scene (encode N frames: SAM encoder + one VGGT pass + fusion)
and per prompt group (batched decode + per-view upsampling to the frames), and peak memory.

    python benchmarks/bench_samv.py                       # tiny random SAM-V on CPU
    python benchmarks/bench_samv.py --frames 8 --groups 32 --size 256
    python benchmarks/bench_samv.py --real --device cuda  # released weights (samv3d weights)

The tiny config (``build_tiny_samv``: SAM input ``--size``, patch 16, VGGT at the matching
``size / 16 * 14``) measures the code paths, not ViT-H / VGGT-1B speed. Peak memory: CUDA
``max_memory_allocated``; on CPU the process's peak RSS (``ru_maxrss``). Prints figures; not a test.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from samv3d.scene import Frames  # noqa: E402
from samv3d.segment.prompted import SamVPredictor  # noqa: E402


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _peak_mb(dev: torch.device) -> float:
    if dev.type == "cuda":
        return torch.cuda.max_memory_allocated(dev) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=4, help="N frames per scene")
    ap.add_argument("--groups", type=int, default=16, help="P prompt groups")
    ap.add_argument("--points", type=int, default=5, help="points per group (pole_plus_diverse uses 5)")
    ap.add_argument("--size", type=int, default=128, help="tiny SAM input size (multiple of 16)")
    ap.add_argument("--frame-hw", type=int, nargs=2, default=(120, 160), metavar=("H", "W"), help="native frame size")
    ap.add_argument("--decode-batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", choices=("fp32", "fp16", "bf16"), default="fp32")
    ap.add_argument("--real", action="store_true", help="released SAM-V weights via samv3d.weights")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    if a.real:
        from samv3d.models.samv import load_samv

        model = load_samv(device=dev)
        desc = "SAM-V (SAM ViT-H + VGGT-1B + stage 2)"
    else:
        from samv3d.models.samv import build_tiny_samv

        model = build_tiny_samv(seed=0, sam_size=a.size).to(dev)
        desc = f"tiny random SAM-V (SAM input {a.size}, grid {a.size // 16})"
    amp = {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}[a.precision]
    pred = SamVPredictor(model, autocast_dtype=amp, geometry=False, decode_batch=a.decode_batch)
    H, W = a.frame_hw
    rng = np.random.default_rng(0)
    frames = Frames([rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(a.frames)])
    groups = []
    for _ in range(a.groups):
        f = int(rng.integers(0, a.frames))
        groups.append([(float(rng.uniform(0, W - 1)), float(rng.uniform(0, H - 1)), f, 1) for _ in range(a.points)])

    print(f"{desc} on {dev} ({a.precision}); N={a.frames} frames {W}x{H}, P={a.groups} groups x {a.points} points, "
          f"decode batch {a.decode_batch}, torch threads {torch.get_num_threads()}")
    pred.set_frames(frames)  # warm-up
    pred.predict_batch(groups[: a.decode_batch])
    enc_t, dec_t = [], []
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    for _ in range(a.repeats):
        _sync(dev)
        t0 = time.perf_counter()
        pred.set_frames(frames)
        _sync(dev)
        t1 = time.perf_counter()
        tracks = pred.predict_batch(groups)
        _sync(dev)
        t2 = time.perf_counter()
        enc_t.append(t1 - t0)
        dec_t.append(t2 - t1)
    enc, dec = float(np.median(enc_t)), float(np.median(dec_t))
    print(f"  encode (per scene):           {enc * 1e3:9.1f} ms  ({enc / a.frames * 1e3:.1f} ms/frame)")
    print(f"  decode + masks (per group):   {dec / a.groups * 1e3:9.2f} ms  ({dec * 1e3:.1f} ms for {a.groups})")
    print(f"  scene total (encode + P):     {(enc + dec) * 1e3:9.1f} ms")
    print(f"  peak memory:                  {_peak_mb(dev):9.1f} MB ({'CUDA allocated' if dev.type == 'cuda' else 'process RSS'})")
    print(f"  mean predicted IoU {float(tracks.scores.mean()):.3f}; masks stored {len(list(tracks.items()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
