"""Golden-case runner for SAM: rebuild the official call sequence of ``sam_tiny`` from the case's
own ``config``, ``state_dict`` and ``inputs`` and return outputs in the golden layout.

``run(case)`` -> nested dict with the same keys as ``case["outputs"]``;
``compare(ours, golden)`` -> ``{dotted key: max abs error}``; ``manifest(variant)`` -> the
state-dict layout of a full-size model built on the meta device.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import torch

from .model import build_sam, build_sam_from_config

__all__ = ["run", "compare", "manifest", "flatten"]


def _load_case(case: Mapping[str, Any] | str | os.PathLike) -> Mapping[str, Any]:
    if isinstance(case, Mapping):
        return case
    return torch.load(case, map_location="cpu", weights_only=True)


@torch.no_grad()
def run(case: Mapping[str, Any] | str | os.PathLike) -> dict[str, Any]:
    """Run the ``sam_tiny`` call sequence (see ``case["calls"]``) and return its outputs."""
    case = _load_case(case)
    sam = build_sam_from_config(case["config"])
    sam.load_state_dict(case["state_dict"], strict=True)
    sam.eval()
    inputs = case["inputs"]
    raw = inputs["raw_image"]
    original_size = tuple(int(v) for v in inputs["original_size"])
    out: dict[str, Any] = {}

    # Image encoder with the intermediates the golden stores (channels-last).
    enc = sam.image_encoder
    captured: dict[str, Any] = {"blocks": []}
    hooks = [enc.patch_embed.register_forward_hook(lambda m, a, o: captured.__setitem__("patch", o))]
    for blk in enc.blocks:
        hooks.append(blk.register_forward_hook(lambda m, a, o: captured["blocks"].append(o)))
    try:
        x = sam.preprocess(raw[None])
        image_embeddings = enc(x)
    finally:
        for h in hooks:
            h.remove()
    out["preprocessed_image"] = x
    out["image_encoder"] = {
        "patch_embed_out": captured["patch"],
        "block_outputs": list(captured["blocks"]),
    }
    out["image_embeddings"] = image_embeddings
    dense_pe = sam.prompt_encoder.get_dense_pe()
    out["dense_pe"] = dense_pe

    prompts_out: dict[str, Any] = {}
    for name, p in inputs["prompts"].items():
        points = None
        if p.get("point_coords") is not None:
            points = (p["point_coords"], p["point_labels"])
        sparse, dense = sam.prompt_encoder(points=points, boxes=p.get("boxes"), masks=p.get("mask_inputs"))
        res: dict[str, Any] = {"sparse_embeddings": sparse, "dense_embeddings": dense}
        for tag, multi in (("multimask", True), ("single", False)):
            low, iou = sam.mask_decoder(
                image_embeddings=image_embeddings,
                image_pe=dense_pe,
                sparse_prompt_embeddings=sparse,
                dense_prompt_embeddings=dense,
                multimask_output=multi,
            )
            res[f"low_res_masks_{tag}"] = low
            res[f"iou_predictions_{tag}"] = iou
            res[f"masks_postprocessed_{tag}"] = sam.postprocess_masks(low, raw.shape[-2:], original_size)
        prompts_out[name] = res
    out["prompts"] = prompts_out

    pts = inputs["prompts"]["points"]
    fwd = sam(
        [{
            "image": raw,
            "original_size": original_size,
            "point_coords": pts["point_coords"],
            "point_labels": pts["point_labels"],
        }],
        multimask_output=True,
    )[0]
    out["sam_forward_points_multimask"] = fwd
    return out


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts/lists -> ``{"a.b[0].c": leaf}``."""
    flat: dict[str, Any] = {}
    if isinstance(tree, Mapping):
        for k, v in tree.items():
            flat.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            flat.update(flatten(v, f"{prefix}[{i}]"))
    else:
        flat[prefix] = tree
    return flat


def compare(ours: Mapping[str, Any], golden: Mapping[str, Any]) -> dict[str, float]:
    """Max abs error per golden tensor key (bool masks: fraction of differing pixels).

    Raises ``KeyError`` naming golden keys that ``ours`` lacks and ``ValueError`` on shape
    mismatches.
    """
    fo, fg = flatten(ours), flatten(golden)
    missing = [k for k, v in fg.items() if torch.is_tensor(v) and k not in fo]
    if missing:
        raise KeyError(f"outputs missing golden keys: {missing}")
    errs: dict[str, float] = {}
    for k, g in fg.items():
        if not torch.is_tensor(g):
            continue
        o = fo[k]
        if tuple(o.shape) != tuple(g.shape):
            raise ValueError(f"{k}: shape {tuple(o.shape)} vs golden {tuple(g.shape)}")
        if g.dtype == torch.bool:
            errs[k] = float((o != g).float().mean())
        else:
            errs[k] = float((o.detach().double() - g.double()).abs().max()) if g.numel() else 0.0
    return errs


def manifest(variant: str) -> dict[str, Any]:
    """State-dict layout of the full-size ``variant`` (``vit_b`` or ``sam_vit_b``, ...), built on
    the meta device."""
    if variant.startswith("sam_"):
        variant = variant[len("sam_"):]
    with torch.device("meta"):
        sam = build_sam(variant)
    sd = sam.state_dict()
    return {
        "dtype": "float32",
        "num_tensors": len(sd),
        "num_elements": int(sum(t.numel() for t in sd.values())),
        "non_persistent_buffers_not_in_state_dict": ["pixel_mean [3,1,1]", "pixel_std [3,1,1]"],
        "persistent_buffers_in_state_dict": ["prompt_encoder.pe_layer.positional_encoding_gaussian_matrix"],
        "keys": {k: list(t.shape) for k, t in sd.items()},
    }
