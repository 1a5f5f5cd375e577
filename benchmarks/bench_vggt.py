"""Time samv3d's VGGT: aggregator and heads for N frames, with peak memory.

    python benchmarks/bench_vggt.py                      # GPU: VGGT-1B, 336x518, 1/10/50 frames
    python benchmarks/bench_vggt.py --frames 10 50 --dtype bf16 --weights bf16
    python benchmarks/bench_vggt.py --small              # CPU-sized config

Random weights (no checkpoint needed; timing does not depend on values). Upstream's published
H100 figures (README, 336x518, flash attention): 10 frames 0.14 s, 50 frames 1.04 s.
Prints one line per frame count: aggregator time, heads time (camera + depth + points), peak
memory (CUDA allocator peak; on CPU the process's peak RSS). Not a test.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from samv3d.models.vggt import VGGT  # noqa: E402


def build(small: bool, device: torch.device, weights_dtype: torch.dtype) -> VGGT:
    kw = dict(enable_track=False)
    if small:
        kw.update(img_size=56, embed_dim=64, depth=4, num_heads=4, patch_embed_kwargs=dict(depth=2, num_heads=4),
                  camera_kwargs=dict(trunk_depth=2, num_heads=4), dpt_features=32, dpt_out_channels=(16, 32, 64, 64),
                  intermediate_layer_idx=(0, 1, 2, 3))
    with torch.device("meta"):
        m = VGGT(**kw)
    m = m.to_empty(device=device)
    g = torch.Generator(device="cpu").manual_seed(0)
    with torch.no_grad():
        for n, p in m.named_parameters():
            if "norm" in n and p.ndim == 1 and n.endswith("weight"):
                p.fill_(1.0)
            elif n.endswith("gamma"):
                p.fill_(0.1)
            else:
                p.copy_((torch.randn(p.shape, generator=g) * 0.02).to(device))
        m.aggregator._resnet_mean = torch.tensor([0.485, 0.456, 0.406], device=device).view(1, 1, 3, 1, 1)
        m.aggregator._resnet_std = torch.tensor([0.229, 0.224, 0.225], device=device).view(1, 1, 3, 1, 1)
    if weights_dtype != torch.float32:
        m.aggregator.to(weights_dtype)
    return m.eval()


def peak_gib(device) -> float:
    """Peak CUDA memory allocated, or the process's peak RSS on CPU (GiB)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated() / 2**30
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device, repeats):
    times = []
    out = None
    for _ in range(repeats):
        sync(device)
        t = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, nargs="+", default=None)
    ap.add_argument("--size", default=None, help="HxW (default 336x518 on GPU, 56x70 small)")
    ap.add_argument("--dtype", choices=("fp32", "bf16", "fp16"), default=None, help="aggregator compute dtype (default bf16 on GPU)")
    ap.add_argument("--weights", choices=("fp32", "bf16", "fp16"), default="fp32", help="aggregator weight dtype")
    ap.add_argument("--small", action="store_true", help="small config (default on CPU)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-heads", action="store_true")
    a = ap.parse_args()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    small = a.small or device.type == "cpu"
    frames = a.frames or ([2, 4] if small else [1, 10, 50])
    H, W = (int(v) for v in (a.size or ("56x70" if small else "336x518")).split("x"))
    dts = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
    dtype = dts[a.dtype or ("bf16" if device.type == "cuda" else "fp32")]
    wdtype = dts[a.weights]
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    m = build(small, device, wdtype)
    nparams = sum(p.numel() for p in m.parameters())
    dev_name = torch.cuda.get_device_name() if device.type == "cuda" else "CPU"
    print(f"device {dev_name}; {'small' if small else 'VGGT-1B'} ({nparams / 1e6:.0f} M params); input {H}x{W}; "
          f"aggregator {a.dtype or str(dtype).split('.')[-1]} (weights {a.weights}); heads fp32; torch {torch.__version__}")
    keep = m.consumed_layers()
    for S in frames:
        x = torch.rand(1, S, 3, H, W, device=device)
        if device.type == "cuda":
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        amp = device.type == "cuda" and dtype != torch.float32

        def agg():
            with torch.no_grad(), torch.autocast("cuda", dtype=dtype, enabled=amp):
                xi = x.to(wdtype) if wdtype != torch.float32 and not amp else x
                return m.aggregator(xi, keep_layers=keep)

        agg()  # warm-up
        t_agg, (tokens, psi) = timed(agg, device, a.repeats)
        mem_agg = peak_gib(device)
        line = f"frames {S:4d}: aggregator {t_agg:8.3f} s ({t_agg / S * 1000:7.1f} ms/frame), peak {mem_agg:6.2f} GiB"
        if not a.no_heads:
            tokens = [None if t is None else t.float() for t in tokens]

            def heads():
                with torch.no_grad():
                    m.camera_head(tokens)
                    m.depth_head(tokens, x, psi)
                    return m.point_head(tokens, x, psi)

            heads()
            t_heads, _ = timed(heads, device, max(1, a.repeats // 2))
            mem = peak_gib(device)
            line += f"; heads {t_heads:7.3f} s; total {t_agg + t_heads:7.3f} s, peak {mem:6.2f} GiB"
        print(line, flush=True)
        del tokens
    return 0


if __name__ == "__main__":
    sys.exit(main())
