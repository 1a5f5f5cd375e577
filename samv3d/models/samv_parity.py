"""Golden-case runner for SAM-V (registered in :mod:`samv3d.models.parity`).

``run(case)`` rebuilds the ``samv_tiny`` call sequence (``case["calls"]``) from the case's own
``config``, ``state_dict`` and ``inputs`` with samv3d's :class:`~samv3d.models.samv.SamV` and
returns the outputs in the golden layout (``groups.groupK.*``, ``shared.*``,
``everything_mode.*``). ``run(case, slim=PATH)`` loads the case's base weights (``sam.*``,
``vggt.*``), then the slim checkpoint through :func:`~samv3d.models.samv.load_slim_checkpoint`.
``manifest("samv_trainable" | "samv_full_model")`` gives full-size layouts built on the meta
device.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import torch

from samv3d.models.samv import (
    TRAINABLE_PREFIXES,
    SamV,
    build_samv,
    build_samv_from_config,
    load_slim_checkpoint,
    trainable_state_dict,
)

__all__ = ["run", "build_case_model", "manifest"]


def build_case_model(case: Mapping[str, Any], slim: str | os.PathLike | None = None) -> SamV:
    """The case's model with its weights: the full ``state_dict`` strictly, or with ``slim`` only
    the frozen base keys from the case and the trainable ones from the slim file."""
    from samv3d.weights import strict_load

    model = build_samv_from_config(case["config"])
    sd = case["state_dict"]
    if slim is None:
        strict_load(model, sd, what=f"golden case {case.get('case')} state_dict")
    else:
        base = {k: v for k, v in sd.items() if not k.startswith(TRAINABLE_PREFIXES)}
        # the trainable modules start from fresh random values, then come from the slim file
        missing, unexpected = model.load_state_dict(base, strict=False)
        if unexpected or any(not k.startswith(TRAINABLE_PREFIXES) for k in missing):
            raise ValueError(f"case base weights do not fit: unexpected {unexpected[:5]}, missing {missing[:5]}")
        load_slim_checkpoint(model, slim)
    return model.eval()


@torch.no_grad()
def run(case: Mapping[str, Any] | str | os.PathLike, slim: str | os.PathLike | None = None) -> dict[str, Any]:
    """Outputs of the ``samv_tiny`` call sequence, keyed as ``case["outputs"]``."""
    if not isinstance(case, Mapping):
        case = torch.load(case, map_location="cpu", weights_only=True)
    model = build_case_model(case, slim)
    inputs = case["inputs"]
    sam_pre = inputs["sam_pre"]
    N = sam_pre.shape[1]
    enc = model.encode(sam_pre, keep_intermediates=True)
    out: dict[str, Any] = {"shared": {k: enc.extras[k] for k in
                                      ("vggt_input", "sam_input", "sam_feats_bn", "vggt_feats_bn", "cam_tokens_bn", "fused_bn")}}
    groups: dict[str, Any] = {}
    for i, g in enumerate(inputs["prompt_groups"]):
        coords = g["point_coords"][None]
        labels = g["point_labels"][None]
        frames = g["point_frame_indices"][None]
        res: dict[str, Any] = {}
        for tag, multi in (("multimask", True), ("single", False)):
            r = model.decode(enc, coords, labels, frames, multi, fuse="all", details=True)
            res[f"low_res_logits_{tag}"] = r["low_res_logits"]
            res[f"iou_predictions_{tag}"] = r["iou_predictions"]
            res[f"masks_{tag}"] = model.visualize_masks(r["low_res_logits"], sam_pre.shape[-2:], N)
        _, dense = model.sam.prompt_encoder(points=(coords, labels), boxes=None, masks=None)
        res.update(
            sparse_e=r["sparse_e"], dense_e=dense, fused_prompts=r["fused_prompts"],
            fuse_kv_sequence=r["kv"], fuse_cell_xy=r["cells"], fuse_attn_weights=r["attn"],
            concat_embed_bn=enc.image_embed, dense_pe_cat=enc.dense_pe, dense_e_cat=enc.dense_embed,
        )
        groups[f"group{i}"] = res
    out["groups"] = groups
    em = (case.get("outputs") or {}).get("everything_mode")
    if em is not None:
        ei = em["inputs"]
        r = model.decode(enc, ei["points"], ei["point_labels"], ei["frame_indices"], False, fuse="valid", details=True)
        out["everything_mode"] = {
            "inputs": dict(ei),
            "sparse_e": r["sparse_e"],
            "fused_prompts": r["fused_prompts"],
            "low_res_logits_single": r["low_res_logits"],
            "iou_predictions_single": r["iou_predictions"],
        }
    return out


def manifest(name: str = "samv_trainable") -> dict:
    """Full-size layout (meta device): ``samv_trainable`` (the slim checkpoint's 142 tensors,
    sorted, as the golden manifest) or ``samv_full_model`` (``SamVGGT.state_dict()`` order)."""
    if name not in ("samv_trainable", "samv_full_model"):
        raise ValueError(f"unknown SAM-V manifest {name!r}")
    with torch.device("meta"):
        model = build_samv("vit_h", enable_track=True)
    if name == "samv_trainable":
        sd = trainable_state_dict(model)
        keys = {k: list(sd[k].shape) for k in sorted(sd)}
        extra = {"released_checkpoint_format": "sam-v-slim-v1", "trainable_prefixes": list(TRAINABLE_PREFIXES)}
    else:
        sd = model.state_dict()
        keys = {k: list(v.shape) for k, v in sd.items()}
        extra = {}
    return {
        "dtype": "float32",
        "num_tensors": len(keys),
        "num_elements": int(sum(torch.Size(s).numel() for s in keys.values())),
        "built_with": f"samv3d.models.samv.build_samv('vit_h') on the meta device ({name})",
        **extra,
        "keys": keys,
    }
