"""Time SAM (our port, random weights): image encoding, prompt decoding one-by-one vs batched.

    python benchmarks/bench_sam.py                       # tiny config on CPU (seconds)
    python benchmarks/bench_sam.py --variant vit_b       # ViT-B at 1024 (slow on CPU)
    python benchmarks/bench_sam.py --variant vit_h --device cuda --dtype bf16

Prints per-stage wall time (median of --repeats) and peak memory (CUDA allocator or CPU RSS).
Not a test.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch

from samv3d.models.sam import build_sam, build_sam_from_config


def tiny_config(img: int = 256) -> dict:
    g = img // 16
    return {
        "image_encoder": {"cls": "ImageEncoderViT", "kwargs": {
            "img_size": img, "patch_size": 16, "embed_dim": 192, "depth": 4, "num_heads": 4,
            "mlp_ratio": 4, "out_chans": 64, "use_rel_pos": True, "window_size": 7,
            "global_attn_indexes": [1, 3], "norm_layer": "torch.nn.LayerNorm(eps=1e-6)"}},
        "prompt_encoder": {"cls": "PromptEncoder", "kwargs": {
            "embed_dim": 64, "image_embedding_size": [g, g], "input_image_size": [img, img],
            "mask_in_chans": 16}},
        "mask_decoder": {"cls": "MaskDecoder", "kwargs": {
            "transformer_dim": 64, "iou_head_hidden_dim": 64,
            "transformer": {"cls": "TwoWayTransformer", "kwargs": {
                "depth": 2, "embedding_dim": 64, "mlp_dim": 256, "num_heads": 8}}}},
    }


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def timeit(fn, dev, repeats: int) -> float:
    fn()  # warm-up
    _sync(dev)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(dev)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", default="tiny", choices=["tiny", "vit_b", "vit_l", "vit_h"])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dtype", default="fp32", choices=["fp32", "bf16", "fp16"],
                    help="autocast dtype on CUDA (CPU always fp32)")
    ap.add_argument("--batch", type=int, default=1, help="images per encoder call")
    ap.add_argument("--prompts", type=int, default=16, help="prompt sets to decode")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    dev = torch.device(a.device)
    torch.manual_seed(0)
    with torch.device(dev):
        sam = build_sam_from_config(tiny_config()) if a.variant == "tiny" else build_sam(a.variant)
    sam.eval()
    S = sam.img_size
    images = torch.rand(a.batch, 3, S, S, device=dev) * 255
    amp = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[a.dtype] if dev.type == "cuda" else None
    ctx = (lambda: torch.autocast("cuda", dtype=amp)) if amp else torch.no_grad

    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    with torch.no_grad(), ctx():
        x = sam.preprocess(images)
        t_enc = timeit(lambda: sam.image_encoder(x), dev, a.repeats)
        emb = sam.image_encoder(x)[:1]
        pe = sam.prompt_encoder.get_dense_pe()
        gen = torch.Generator(device="cpu").manual_seed(1)
        sets = []
        for i in range(a.prompts):
            k = 1 + i % 4
            pts = (torch.rand(1, k, 2, generator=gen) * S).to(dev)
            lab = torch.ones(1, k, dtype=torch.int64, device=dev)
            sets.append(sam.prompt_encoder((pts, lab), None, None)[0])
        dense = sam.prompt_encoder(None, None, None)[1]

        def one_by_one():
            for s in sets:
                sam.mask_decoder(emb, pe, s, dense, multimask_output=True)

        t_single = timeit(one_by_one, dev, a.repeats)
        t_batched = timeit(
            lambda: sam.mask_decoder.forward_batched(emb, pe, sets, dense, multimask_output=True),
            dev, a.repeats,
        )
    peak = (f"{torch.cuda.max_memory_allocated() / 2**30:.2f} GiB (CUDA)" if dev.type == "cuda"
            else f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB RSS (CPU)")
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU x{torch.get_num_threads()} threads"
    print(f"SAM {a.variant} {S}x{S}, {name}, {a.dtype if amp else 'fp32'}")
    print(f"  image encoder      : {t_enc * 1e3 / a.batch:9.1f} ms / image (batch {a.batch})")
    print(f"  decoder one-by-one : {t_single * 1e3 / a.prompts:9.2f} ms / prompt set ({a.prompts} sets)")
    print(f"  decoder batched    : {t_batched * 1e3 / a.prompts:9.2f} ms / prompt set (one call)")
    print(f"  peak memory        : {peak}")


if __name__ == "__main__":
    main()
