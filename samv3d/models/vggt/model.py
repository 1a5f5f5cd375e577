"""The VGGT model (aggregator + camera, depth, point and track heads) and its checkpoint loader.

``VGGT()`` with no arguments is VGGT-1B: its ``state_dict`` layout equals the official
``facebook/VGGT-1B`` ``model.pt`` (1797 tensors incl. the track head), which
:func:`load_vggt` loads strictly.

Memory and speed (VGGT-1B, 518 x 392 input, fp32 weights = 5.0 GB):

- ``autocast_dtype=torch.bfloat16`` (CUDA only) runs the aggregator in bf16, the heads in fp32
  on fp32 copies of the tokens, as upstream's demo;
- only consumed aggregator layers are kept (``keep_layers``; default: the DPT heads' layers plus
  the last one, 5 of 24): ~43 MB per frame in fp32 (~22 MB bf16) instead of ~205 MB;
- the DPT heads run ``frames_chunk_size`` frames at a time (~0.25 GB per frame in a chunk);
- global attention is over all ``S * 1041`` tokens through SDPA (flash / memory-efficient
  kernels on GPU), so attention memory grows linearly, not quadratically, with frames.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor, nn

from samv3d.models.vggt.aggregator import Aggregator
from samv3d.models.vggt.camera_head import CameraHead
from samv3d.models.vggt.dpt_head import DPTHead
from samv3d.models.vggt.track_head import TrackHead

__all__ = ["VGGT", "load_vggt"]


class VGGT(nn.Module):
    """Visual Geometry Grounded Transformer.

    Parameters
    ----------
    img_size, patch_size, embed_dim, depth, num_heads, mlp_ratio, num_register_tokens
        Aggregator sizes (VGGT-1B: 518, 14, 1024, 24, 16, 4.0, 4).
    patch_embed_kwargs : dict, optional
        DINO patch-embed overrides (``depth``, ``num_heads``, ``mlp_ratio``, ``init_values``...);
        default is ``vit_large`` (24 blocks, 16 heads).
    aggregator_kwargs : dict, optional
        Other :class:`Aggregator` options (``qk_norm``, ``rope_freq``, ``init_values``, ``aa_order``...).
    camera_kwargs : dict, optional
        :class:`CameraHead` options (``trunk_depth``, ``num_heads``...; ``dim_in`` is 2*embed_dim).
    dpt_features, dpt_out_channels, intermediate_layer_idx
        DPT head sizes (256, [256, 512, 1024, 1024], [4, 11, 17, 23]).
    enable_camera, enable_point, enable_depth, enable_track : bool
    track_kwargs : dict, optional
        :class:`TrackHead` options (``features``, ``hidden_size``...).
    keep_layers : sequence of int, optional
        Aggregator layers kept in memory; default: those the heads consume plus the last.
    """

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        patch_embed_kwargs: dict | None = None,
        aggregator_kwargs: dict | None = None,
        camera_kwargs: dict | None = None,
        dpt_features: int = 256,
        dpt_out_channels: Sequence[int] = (256, 512, 1024, 1024),
        intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23),
        enable_camera: bool = True,
        enable_point: bool = True,
        enable_depth: bool = True,
        enable_track: bool = True,
        track_kwargs: dict | None = None,
        keep_layers: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        self.aggregator = Aggregator(
            img_size=img_size, patch_size=patch_size, embed_dim=embed_dim, depth=depth, num_heads=num_heads,
            mlp_ratio=mlp_ratio, num_register_tokens=num_register_tokens, patch_embed="dino",
            patch_embed_kwargs=patch_embed_kwargs, **(aggregator_kwargs or {}),
        )
        dim = 2 * embed_dim
        self.camera_head = CameraHead(dim_in=dim, **(camera_kwargs or {})) if enable_camera else None
        dpt = dict(dim_in=dim, patch_size=patch_size, features=dpt_features, out_channels=dpt_out_channels,
                   intermediate_layer_idx=intermediate_layer_idx, conf_activation="expp1")
        self.point_head = DPTHead(output_dim=4, activation="inv_log", **dpt) if enable_point else None
        self.depth_head = DPTHead(output_dim=2, activation="exp", **dpt) if enable_depth else None
        tk = dict(dim_in=dim, patch_size=patch_size, intermediate_layer_idx=intermediate_layer_idx, out_channels=dpt_out_channels)
        tk.update(track_kwargs or {})
        self.track_head = TrackHead(**tk) if enable_track else None
        self.keep_layers = None if keep_layers is None else [int(i) for i in keep_layers]

    @classmethod
    def from_parts(cls, aggregator: Aggregator, camera_head=None, point_head=None, depth_head=None, track_head=None) -> "VGGT":
        """Assemble a VGGT from already-built modules (used for configs given per module)."""
        self = cls.__new__(cls)
        nn.Module.__init__(self)
        self.aggregator = aggregator
        self.camera_head = camera_head
        self.point_head = point_head
        self.depth_head = depth_head
        self.track_head = track_head
        self.keep_layers = None
        return self

    def consumed_layers(self) -> list[int]:
        """Aggregator layers the enabled heads read (plus the last layer)."""
        depth = self.aggregator.depth
        used = {depth - 1}
        for head in (self.point_head, self.depth_head):
            if head is not None:
                used.update(i % depth for i in head.intermediate_layer_idx)
        if self.track_head is not None:
            used.update(i % depth for i in self.track_head.feature_extractor.intermediate_layer_idx)
        return sorted(used)

    def forward(
        self,
        images: Tensor,
        query_points: Tensor | None = None,
        *,
        autocast_dtype: torch.dtype | None = None,
        frames_chunk_size: int | None = 8,
        keep_layers: Sequence[int] | str | None = None,
        camera_iterations: int = 4,
    ) -> dict[str, Tensor | list]:
        """Run VGGT.

        Parameters
        ----------
        images : (S, 3, H, W) or (B, S, 3, H, W) float RGB in [0, 1]; H, W multiples of 14.
        query_points : (N, 2) or (B, N, 2) pixel (x, y) in frame 0, optional (track head).
        autocast_dtype : torch.bfloat16 / torch.float16 to run the aggregator under CUDA autocast
            (ignored on CPU); heads always run in fp32.
        frames_chunk_size : frames per DPT chunk (None: all at once).
        keep_layers : aggregator layers to keep; None -> ``self.keep_layers`` or the consumed
            layers; ``"all"`` keeps all.

        Returns
        -------
        dict with ``pose_enc (B, S, 9)``, ``pose_enc_list``, ``depth (B, S, H, W, 1)``,
        ``depth_conf (B, S, H, W)``, ``world_points (B, S, H, W, 3)``, ``world_points_conf``,
        ``aggregated_tokens_list`` (in the autocast dtype when autocast is on), ``patch_start_idx``,
        ``images`` (batched input) and, with
        query points, ``track (B, S, N, 2)``, ``vis``, ``conf``.
        """
        if images.ndim == 4:
            images = images[None]
        if query_points is not None and query_points.ndim == 2:
            query_points = query_points[None]
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (S, 3, H, W) or (B, S, 3, H, W), got {tuple(images.shape)}")
        if keep_layers == "all":
            keep = None
        elif keep_layers is not None:
            keep = list(keep_layers)
        else:
            keep = self.keep_layers if self.keep_layers is not None else self.consumed_layers()
        use_amp = autocast_dtype is not None and images.device.type == "cuda" and autocast_dtype != torch.float32
        with torch.autocast("cuda", dtype=autocast_dtype or torch.bfloat16, enabled=use_amp):
            tokens, psi = self.aggregator(images, keep_layers=keep)
        # under autocast the kept layers stay in bf16/fp16 (half the memory); each head reads them
        # in fp32 (the DPT heads convert per frame chunk, the camera head only the camera tokens)
        out: dict = {"aggregated_tokens_list": tokens, "patch_start_idx": psi}
        with torch.autocast("cuda", enabled=False):
            if self.camera_head is not None:
                lst = self.camera_head(tokens, num_iterations=camera_iterations)
                out["pose_enc"] = lst[-1]
                out["pose_enc_list"] = lst
            if self.depth_head is not None:
                out["depth"], out["depth_conf"] = self.depth_head(tokens, images, psi, frames_chunk_size=frames_chunk_size)
            if self.point_head is not None:
                out["world_points"], out["world_points_conf"] = self.point_head(tokens, images, psi, frames_chunk_size=frames_chunk_size)
            if self.track_head is not None and query_points is not None:
                tr, vis, conf = self.track_head(tokens, images, psi, query_points, frames_chunk_size=frames_chunk_size)
                out["track"], out["vis"], out["conf"] = tr[-1], vis, conf
        if not self.training:
            out["images"] = images
        return out


def load_vggt(
    path: str | Path | None = None,
    *,
    device: str | torch.device = "cpu",
    enable_track: bool = True,
    aggregator_dtype: torch.dtype | None = None,
    **kwargs,
) -> VGGT:
    """Build VGGT-1B (or a configured VGGT) and load an official checkpoint strictly.

    Parameters
    ----------
    path : checkpoint file (``model.pt`` or ``.safetensors``); ``None`` looks for VGGT-1B via
        :func:`samv3d.weights.find_weights` (``$SAMV3D_HOME``, ``~/.cache/samv3d``).
    device : where the model ends up (built on the meta device first, so no 5 GB random init).
    enable_track : set False to drop the track head (its keys in the file are then ignored).
    aggregator_dtype : e.g. ``torch.bfloat16`` to store the aggregator's parameters (909 M of the
        1.26 B) in half precision: 1.8 GB instead of 3.6 GB on the GPU. Its buffers (ImageNet
        mean/std) and all heads stay fp32; inputs are normalised in fp32 and then cast.
    kwargs : :class:`VGGT` constructor overrides.

    Raises
    ------
    MissingWeightsError when the file is absent; ``samv3d.weights.CheckpointMismatchError``
    listing missing / unexpected / mis-shaped keys when the layout differs.
    """
    from samv3d.weights import find_weights, load_state_dict_file, strict_load

    p = find_weights("vggt_1b", explicit_path=path)
    sd = load_state_dict_file(p)
    with torch.device("meta"):
        model = VGGT(enable_track=enable_track, **kwargs)
    if not enable_track:
        sd = {k: v for k, v in sd.items() if not k.startswith(("track_head.", "module.track_head."))}
    strict_load(model, sd, what=f"VGGT checkpoint {p}", assign=True)
    # non-persistent buffers were created on meta: rebuild them before moving
    from samv3d.models.vggt.aggregator import IMAGENET_MEAN, IMAGENET_STD

    model.aggregator._resnet_mean = torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1)
    model.aggregator._resnet_std = torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1)
    model = model.to(device)
    if aggregator_dtype is not None:
        for prm in model.aggregator.parameters():
            prm.data = prm.data.to(aggregator_dtype)
    return model.eval()
