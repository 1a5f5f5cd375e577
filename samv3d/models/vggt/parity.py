"""Golden-case runner for VGGT (registered in :mod:`samv3d.models.parity`).

:func:`build_from_config` turns a golden case's ``config`` (upstream class names + kwargs) into
samv3d modules; :func:`run` builds, loads the case's ``state_dict`` strictly, runs its
``inputs`` and returns a dict with the case's output keys; :func:`manifest` gives the
full-size layout (built on the meta device).
"""

from __future__ import annotations

from typing import Any, Mapping

import torch

from samv3d.models.vggt.aggregator import Aggregator
from samv3d.models.vggt.camera_head import CameraHead
from samv3d.models.vggt.dpt_head import DPTHead
from samv3d.models.vggt.model import VGGT
from samv3d.models.vggt.pose_encoding import pose_encoding_to_extri_intri, unproject_depth_map_to_point_map

__all__ = ["build_from_config", "run", "manifest"]

_AGG_KEYS = ("img_size", "patch_size", "embed_dim", "depth", "num_heads", "mlp_ratio", "num_register_tokens",
             "qkv_bias", "proj_bias", "ffn_bias", "aa_order", "aa_block_size", "qk_norm", "rope_freq", "init_values")
_DINO_KEYS = ("img_size", "patch_size", "in_chans", "embed_dim", "depth", "num_heads", "mlp_ratio", "qkv_bias",
              "ffn_bias", "proj_bias", "num_register_tokens", "init_values", "interpolate_antialias",
              "interpolate_offset", "qk_norm")
_CAM_KEYS = ("dim_in", "trunk_depth", "pose_encoding_type", "num_heads", "mlp_ratio", "init_values",
             "trans_act", "quat_act", "fl_act")
_DPT_KEYS = ("dim_in", "patch_size", "output_dim", "activation", "conf_activation", "features", "out_channels",
             "intermediate_layer_idx", "pos_embed", "feature_only", "down_ratio")


def _pick(kwargs: Mapping[str, Any], keys: tuple[str, ...], what: str) -> dict:
    unsupported = {"drop_path_rate": 0.0, "drop_path_uniform": False, "block_chunks": 0, "ffn_layer": "mlp"}
    for k, ok in unsupported.items():
        if k in kwargs and kwargs[k] != ok:
            raise ValueError(f"{what}: {k}={kwargs[k]!r} is not supported (only {ok!r})")
    return {k: kwargs[k] for k in keys if k in kwargs}


def build_from_config(config: Mapping[str, Any]) -> VGGT:
    """samv3d VGGT from a golden ``config`` (``aggregator``, ``patch_embed``, heads)."""
    agg_cfg = config["aggregator"]["kwargs"]
    pe = config.get("patch_embed")
    agg_kw = _pick(agg_cfg, _AGG_KEYS, "aggregator")
    if pe is not None:
        agg = Aggregator(patch_embed="dino", patch_embed_kwargs=_pick(pe["kwargs"], _DINO_KEYS, "patch_embed"), **agg_kw)
    else:
        # no separate patch-embed config: the aggregator's own choice ("conv" or a DINO default)
        agg = Aggregator(patch_embed="conv" if agg_cfg.get("patch_embed") == "conv" else "dino", **agg_kw)

    def head(name, cls, keys):
        c = config.get(name)
        return None if c is None else cls(**_pick(c["kwargs"], keys, name))

    model = VGGT.from_parts(
        agg,
        camera_head=head("camera_head", CameraHead, _CAM_KEYS),
        point_head=head("point_head", DPTHead, _DPT_KEYS),
        depth_head=head("depth_head", DPTHead, _DPT_KEYS),
        track_head=None,
    )
    if config.get("track_head") is not None:
        raise ValueError("golden configs with a track head are not supported by this runner")
    return model


def run(case: Mapping[str, Any]) -> dict:
    """Run a ``vggt_tiny``-style case; returns outputs keyed like ``case['outputs']``."""
    from samv3d.weights import strict_load

    model = build_from_config(case["config"])
    strict_load(model, case["state_dict"], what=f"golden case {case.get('case')} state_dict")
    model.eval()
    images = case["inputs"]["images"]
    captured: dict[str, torch.Tensor] = {}
    hooks = []
    for name in ("depth_head", "point_head"):
        h = getattr(model, name)
        if h is None:
            continue
        hooks.append(h.scratch.output_conv1.register_forward_hook(lambda m, i, o, n=name: captured.__setitem__(f"{n}.scratch_forward_out", o.detach().clone())))
        hooks.append(h.scratch.output_conv2.register_forward_hook(lambda m, i, o, n=name: captured.__setitem__(f"{n}.output_conv2_out(pre_activation)", o.detach().clone())))
    with torch.no_grad():
        preds = model(images, keep_layers="all")
        imgs = preds["images"]
        B, S, _, H, W = imgs.shape
        x = (imgs - model.aggregator._resnet_mean) / model.aggregator._resnet_std
        pe = model.aggregator.patch_embed
        pe_out = pe(x.reshape(B * S, 3, H, W))
    for h in hooks:
        h.remove()
    out: dict[str, Any] = {}
    if isinstance(pe_out, dict):  # DINO patch embed (a "conv" one returns plain tokens)
        with torch.no_grad():
            pos = pe.interpolate_pos_encoding(pe_out["x_norm_patchtokens"].shape[1], H, W, torch.float32)
        out.update({
            "aggregator.patch_embed.x_norm_patchtokens": pe_out["x_norm_patchtokens"],
            "aggregator.patch_embed.x_norm_clstoken(unused_by_vggt)": pe_out["x_norm_clstoken"],
            "aggregator.patch_embed.x_norm_regtokens(unused_by_vggt)": pe_out["x_norm_regtokens"],
            "aggregator.patch_embed.interpolated_pos_embed": pos,
        })
    else:
        out["aggregator.patch_embed.out"] = pe_out
    out["patch_start_idx"] = int(preds["patch_start_idx"])
    out["aggregated_tokens_list"] = list(preds["aggregated_tokens_list"])
    for k in ("pose_enc", "pose_enc_list", "depth", "depth_conf", "world_points", "world_points_conf"):
        if k in preds:
            out[k] = preds[k]
    out.update(captured)
    if "pose_enc" in preds:
        extri, intri = pose_encoding_to_extri_intri(preds["pose_enc"], (H, W))
        out["extrinsic_from_pose_enc"] = extri
        out["intrinsic_from_pose_enc"] = intri
        if "depth" in preds:
            out["world_points_from_depth_unprojection"] = torch.stack(
                [unproject_depth_map_to_point_map(preds["depth"][b], extri[b], intri[b]) for b in range(B)]
            )
    wanted = case.get("outputs")
    if wanted is not None:
        out = {k: out[k] for k in wanted if k in out}
    return out


def manifest(name: str = "vggt_1b") -> dict:
    """Full-size state-dict layout (built on the meta device) in the golden ``*.json`` format."""
    if name not in ("vggt_1b", "vggt_1b_no_track"):
        raise ValueError(f"unknown VGGT manifest {name!r}")
    with torch.device("meta"):
        model = VGGT(enable_track=(name == "vggt_1b"))
    sd = model.state_dict()
    return {
        "dtype": "float32",
        "num_tensors": len(sd),
        "num_elements": int(sum(v.numel() for v in sd.values())),
        "built_with": f"samv3d.models.vggt.VGGT(enable_track={name == 'vggt_1b'}) on the meta device",
        "keys": {k: list(v.shape) for k, v in sd.items()},
    }
