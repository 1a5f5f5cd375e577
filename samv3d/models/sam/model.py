"""The SAM model (image encoder + prompt encoder + mask decoder), builders and checkpoint loading.

``build_sam("vit_b" | "vit_l" | "vit_h")`` builds the released architectures (state-dict layout
identical to the official checkpoints ``sam_vit_{b_01ec64,l_0b3195,h_4b8939}.pth``);
``build_sam_from_config`` builds any size from a config in the official layout
(``{"image_encoder": {"cls": ..., "kwargs": {...}}, "prompt_encoder": ..., "mask_decoder": ...,
"sam": {"pixel_mean": ..., "pixel_std": ...}}``, as stored in the golden cases);
``load_sam(path, variant)`` loads a checkpoint strictly with ``weights_only=True``.
"""

from __future__ import annotations

import os
import re
from typing import Any, Mapping, Sequence

import torch
from torch import nn

from .common import resolve_activation
from .image_encoder import ImageEncoderViT
from .mask_decoder import MaskDecoder
from .prompt_encoder import PromptEncoder
from .transforms import PIXEL_MEAN, PIXEL_STD, postprocess_masks, preprocess
from .two_way_transformer import TwoWayTransformer

__all__ = [
    "Sam",
    "SAM_VARIANTS",
    "SAM_CHECKPOINTS",
    "sam_config",
    "build_sam",
    "build_sam_from_config",
    "load_sam",
]


class Sam(nn.Module):
    """SAM: ``image_encoder``, ``prompt_encoder``, ``mask_decoder`` (official key names) plus
    non-persistent ``pixel_mean`` / ``pixel_std`` buffers."""

    mask_threshold: float = 0.0
    image_format: str = "RGB"

    def __init__(
        self,
        image_encoder: ImageEncoderViT,
        prompt_encoder: PromptEncoder,
        mask_decoder: MaskDecoder,
        pixel_mean: Sequence[float] = PIXEL_MEAN,
        pixel_std: Sequence[float] = PIXEL_STD,
    ) -> None:
        super().__init__()
        self.image_encoder = image_encoder
        self.prompt_encoder = prompt_encoder
        self.mask_decoder = mask_decoder
        self.register_buffer("pixel_mean", torch.tensor(pixel_mean, dtype=torch.float32).view(-1, 1, 1), False)
        self.register_buffer("pixel_std", torch.tensor(pixel_std, dtype=torch.float32).view(-1, 1, 1), False)

    @property
    def device(self) -> torch.device:
        return self.pixel_mean.device

    @property
    def img_size(self) -> int:
        return self.image_encoder.img_size

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise RGB 0-255 ``(..., 3, h, w)`` and zero-pad bottom/right to the input square."""
        return preprocess(x, self.img_size, self.pixel_mean, self.pixel_std)

    def postprocess_masks(
        self, masks: torch.Tensor, input_size: Sequence[int], original_size: Sequence[int]
    ) -> torch.Tensor:
        """Low-res logits -> logits at ``original_size`` (see ``transforms.postprocess_masks``)."""
        return postprocess_masks(masks, input_size, original_size, self.img_size)

    @torch.no_grad()
    def forward(
        self, batched_input: list[dict[str, Any]], multimask_output: bool
    ) -> list[dict[str, torch.Tensor]]:
        """End-to-end prediction with the official input/output dictionaries.

        Each record: ``image`` (3, h, w) RGB 0-255 already resized (longest side = img_size),
        ``original_size`` (H, W), optional ``point_coords`` (B, N, 2) / ``point_labels`` (B, N),
        ``boxes`` (B, 4), ``mask_inputs`` (B, 1, 4g, 4g), all in the resized frame.
        Returns per record ``masks`` (B, C, H, W) bool, ``iou_predictions`` (B, C) and
        ``low_res_logits`` (B, C, 4g, 4g).
        """
        images = torch.stack([self.preprocess(r["image"]) for r in batched_input], dim=0)
        embeddings = self.image_encoder(images)
        dense_pe = self.prompt_encoder.get_dense_pe()
        outputs = []
        for record, emb in zip(batched_input, embeddings):
            points = None
            if "point_coords" in record and record["point_coords"] is not None:
                points = (record["point_coords"], record["point_labels"])
            sparse, dense = self.prompt_encoder(
                points=points, boxes=record.get("boxes"), masks=record.get("mask_inputs")
            )
            low_res, iou = self.mask_decoder(
                image_embeddings=emb[None],
                image_pe=dense_pe,
                sparse_prompt_embeddings=sparse,
                dense_prompt_embeddings=dense,
                multimask_output=multimask_output,
            )
            masks = self.postprocess_masks(low_res, record["image"].shape[-2:], record["original_size"])
            outputs.append(
                {
                    "masks": masks > self.mask_threshold,
                    "iou_predictions": iou,
                    "low_res_logits": low_res,
                }
            )
        return outputs


# ---------------------------------------------------------------------------------------------
# configs and builders
# ---------------------------------------------------------------------------------------------

SAM_VARIANTS: dict[str, dict[str, Any]] = {
    "vit_b": {"embed_dim": 768, "depth": 12, "num_heads": 12, "global_attn_indexes": [2, 5, 8, 11]},
    "vit_l": {"embed_dim": 1024, "depth": 24, "num_heads": 16, "global_attn_indexes": [5, 11, 17, 23]},
    "vit_h": {"embed_dim": 1280, "depth": 32, "num_heads": 16, "global_attn_indexes": [7, 15, 23, 31]},
}

#: Released checkpoints: variant -> name in the ``samv3d.weights`` registry.
SAM_CHECKPOINTS: dict[str, str] = {v: f"sam_{v}" for v in SAM_VARIANTS}


def _check_variant(variant: str) -> str:
    v = "vit_h" if variant == "default" else variant
    if v not in SAM_VARIANTS:
        raise ValueError(f"unknown SAM variant {variant!r}; choose one of {sorted(SAM_VARIANTS)}")
    return v


def sam_config(variant: str, image_size: int = 1024, prompt_embed_dim: int = 256,
               patch_size: int = 16) -> dict[str, Any]:
    """The official construction of a released SAM, in the golden-case config layout."""
    v = SAM_VARIANTS[_check_variant(variant)]
    grid = image_size // patch_size
    return {
        "image_encoder": {"cls": "ImageEncoderViT", "kwargs": {
            "img_size": image_size, "patch_size": patch_size, "in_chans": 3,
            "embed_dim": v["embed_dim"], "depth": v["depth"], "num_heads": v["num_heads"],
            "mlp_ratio": 4, "out_chans": prompt_embed_dim, "qkv_bias": True,
            "norm_layer": "torch.nn.LayerNorm(eps=1e-6)", "act_layer": "torch.nn.GELU",
            "use_abs_pos": True, "use_rel_pos": True, "rel_pos_zero_init": True,
            "window_size": 14, "global_attn_indexes": list(v["global_attn_indexes"]),
        }},
        "prompt_encoder": {"cls": "PromptEncoder", "kwargs": {
            "embed_dim": prompt_embed_dim, "image_embedding_size": [grid, grid],
            "input_image_size": [image_size, image_size], "mask_in_chans": 16,
            "activation": "torch.nn.GELU",
        }},
        "mask_decoder": {"cls": "MaskDecoder", "kwargs": {
            "transformer_dim": prompt_embed_dim,
            "transformer": {"cls": "TwoWayTransformer", "kwargs": {
                "depth": 2, "embedding_dim": prompt_embed_dim, "mlp_dim": 2048, "num_heads": 8,
                "activation": "torch.nn.ReLU", "attention_downsample_rate": 2,
            }},
            "num_multimask_outputs": 3, "activation": "torch.nn.GELU",
            "iou_head_depth": 3, "iou_head_hidden_dim": 256,
        }},
        "sam": {"cls": "Sam", "pixel_mean": list(PIXEL_MEAN), "pixel_std": list(PIXEL_STD)},
    }


def _norm_eps(norm_layer: Any) -> float:
    """Read the eps out of ``"torch.nn.LayerNorm(eps=1e-6)"`` (PyTorch default 1e-5)."""
    if norm_layer is None:
        return 1e-5
    if isinstance(norm_layer, (int, float)):
        return float(norm_layer)
    text = str(norm_layer)
    if "LayerNorm" not in text:
        raise ValueError(f"unsupported norm_layer {norm_layer!r} (SAM uses LayerNorm)")
    m = re.search(r"eps\s*=\s*([0-9.eE+-]+)", text)
    return float(m.group(1)) if m else 1e-5


def _kwargs(section: Mapping[str, Any], name: str) -> dict[str, Any]:
    if not isinstance(section, Mapping) or "kwargs" not in section:
        raise ValueError(f"config[{name!r}] must be a mapping with 'kwargs'")
    return dict(section["kwargs"])


def build_sam_from_config(config: Mapping[str, Any]) -> Sam:
    """Build a :class:`Sam` from a config in the official layout (see module docstring)."""
    enc = _kwargs(config["image_encoder"], "image_encoder")
    enc["norm_eps"] = _norm_eps(enc.pop("norm_layer", "torch.nn.LayerNorm(eps=1e-6)"))
    enc["act_layer"] = resolve_activation(enc.pop("act_layer", "gelu"))
    image_encoder = ImageEncoderViT(**enc)

    pe = _kwargs(config["prompt_encoder"], "prompt_encoder")
    pe["activation"] = resolve_activation(pe.pop("activation", "gelu"))
    prompt_encoder = PromptEncoder(**pe)

    dec = _kwargs(config["mask_decoder"], "mask_decoder")
    tr = _kwargs(dec.pop("transformer"), "mask_decoder.transformer")
    tr["activation"] = resolve_activation(tr.pop("activation", "relu"))
    dec["activation"] = resolve_activation(dec.pop("activation", "gelu"))
    mask_decoder = MaskDecoder(transformer=TwoWayTransformer(**tr), **dec)

    sam_cfg = config.get("sam", {}) or {}
    return Sam(
        image_encoder,
        prompt_encoder,
        mask_decoder,
        pixel_mean=sam_cfg.get("pixel_mean", PIXEL_MEAN),
        pixel_std=sam_cfg.get("pixel_std", PIXEL_STD),
    ).eval()


def build_sam(variant: str = "vit_h", **config_overrides: Any) -> Sam:
    """Build a released SAM architecture (random weights). ``variant``: vit_b, vit_l, vit_h.

    Use ``with torch.device("meta"): build_sam(...)`` to inspect the layout without memory.
    ``config_overrides`` go to :func:`sam_config` (``image_size``, ``prompt_embed_dim``).
    """
    return build_sam_from_config(sam_config(variant, **config_overrides))


# ---------------------------------------------------------------------------------------------
# checkpoints
# ---------------------------------------------------------------------------------------------

def load_sam(
    path: str | os.PathLike | None = None,
    variant: str = "vit_h",
    device: str | torch.device = "cpu",
    config: Mapping[str, Any] | None = None,
) -> Sam:
    """Build ``variant`` and load the official checkpoint strictly (``weights_only=True``).

    ``path``: the checkpoint file (or a folder holding it); ``None`` searches ``$SAMV3D_HOME``
    and ``~/.cache/samv3d`` for the released file name (``sam_vit_h_4b8939.pth`` etc., see
    ``samv3d.weights.CHECKPOINTS``). Raises ``MissingWeightsError`` (naming the file and where to
    download it) when absent, ``InputError`` for a file that is truncated or pickles anything
    but tensors, and ``CheckpointMismatchError`` (an ``InputError``) listing missing, unexpected
    and mis-shaped keys. ``config`` (official layout, see :func:`build_sam_from_config`) builds a
    custom size instead of ``variant``. Returns the model in ``eval()`` mode, float32, on
    ``device``.
    """
    from ... import weights

    variant = _check_variant(variant)
    ckpt = weights.find_weights(SAM_CHECKPOINTS[variant], path)
    state_dict = weights.load_state_dict_file(ckpt)
    with torch.device("meta"):
        sam = build_sam_from_config(config) if config is not None else build_sam(variant)
    what = f"{ckpt} (SAM {'custom config' if config is not None else variant})"
    weights.strict_load(sam, state_dict, what, assign=True)
    # Non-persistent buffers were built on meta: recreate them for real.
    sam_cfg = (config or {}).get("sam", {}) or {}
    mean = sam_cfg.get("pixel_mean", PIXEL_MEAN)
    std = sam_cfg.get("pixel_std", PIXEL_STD)
    sam.pixel_mean = torch.tensor(mean, dtype=torch.float32).view(-1, 1, 1)
    sam.pixel_std = torch.tensor(std, dtype=torch.float32).view(-1, 1, 1)
    left = [n for n, t in list(sam.named_parameters()) + list(sam.named_buffers()) if t.is_meta]
    if left:
        raise RuntimeError(f"tensors left unloaded after loading {ckpt}: {left[:10]}")
    return sam.to(device=device, dtype=torch.float32).eval()
