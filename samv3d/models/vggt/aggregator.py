"""VGGT's aggregator: DINO patch tokens plus camera/register tokens, refined by alternating
frame-wise and global (all frames) self-attention.

Per frame the token sequence is ``[camera, registers (4), patches (row-major)]``; patches start
at ``patch_start_idx = 1 + num_register_tokens``. Frame 0 of every sequence is the reference
view: it gets ``camera_token[:, 0]`` / ``register_token[:, 0]``, all other frames index 1.
Each output layer ``i`` is ``cat([frame-block output, global-block output], -1)``, i.e.
``(B, S, P, 2 * embed_dim)``.

Memory: one stored layer is ``S * P * 2C`` values; VGGT-1B at 518 x 392 (1036 patches + 5)
stores 8.5 MB per frame and layer in fp32 (4.3 MB in bf16). Keeping only the consumed layers
(``keep_layers``; the DPT heads' 4 plus the last) instead of all 24 cuts that from ~205 MB to
~43 MB per frame (fp32).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from samv3d.models.vggt.dino import DinoPatchEmbed, PatchEmbed
from samv3d.models.vggt.layers import Block
from samv3d.models.vggt.rope import RopeTables, RotaryEmbedding2D, patch_positions

__all__ = ["Aggregator", "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _per_frame_tokens(token: Tensor, B: int, S: int) -> Tensor:
    """(1, 2, X, C) -> (B*S, X, C): index 0 for the first frame of each sequence, 1 for the rest."""
    first = token[:, 0:1].expand(B, 1, *token.shape[2:])
    rest = token[:, 1:2].expand(B, S - 1, *token.shape[2:])
    return torch.cat([first, rest], dim=1).reshape(B * S, *token.shape[2:])


class Aggregator(nn.Module):
    """Alternating-attention aggregator.

    Parameters
    ----------
    img_size, patch_size, embed_dim, depth, num_heads, mlp_ratio, num_register_tokens
        VGGT-1B: 518, 14, 1024, 24, 16, 4.0, 4.
    qkv_bias, proj_bias, ffn_bias, qk_norm, rope_freq, init_values
        Block options (qk-norm on, RoPE base 100, LayerScale 0.01 for VGGT-1B).
    aa_order, aa_block_size
        Attention types per step (``["frame", "global"]``) and blocks per type per step.
    patch_embed : "dino" | "conv"
        ``"dino"`` builds :class:`DinoPatchEmbed` from ``patch_embed_kwargs`` (defaults: the
        ``vit_large`` shape with this aggregator's ``embed_dim`` and ``img_size``).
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
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        qk_norm: bool = True,
        rope_freq: float = 100,
        init_values: float | None = 0.01,
        aa_order: Sequence[str] = ("frame", "global"),
        aa_block_size: int = 1,
        patch_embed: str = "dino",
        patch_embed_kwargs: dict | None = None,
    ) -> None:
        super().__init__()
        if depth % aa_block_size != 0:
            raise ValueError(f"depth {depth} must be divisible by aa_block_size {aa_block_size}")
        for t in aa_order:
            if t not in ("frame", "global"):
                raise ValueError(f"unknown attention type {t!r} in aa_order")
        if patch_embed == "dino":
            kw = dict(img_size=img_size, patch_size=patch_size, embed_dim=embed_dim, depth=24, num_heads=16,
                      mlp_ratio=4.0, num_register_tokens=4, init_values=1.0)
            kw.update(patch_embed_kwargs or {})
            if kw["embed_dim"] != embed_dim or kw["patch_size"] != patch_size:
                raise ValueError("the DINO patch embed must share embed_dim and patch_size with the aggregator")
            self.patch_embed = DinoPatchEmbed(**kw)
        elif patch_embed == "conv":
            self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        else:
            raise ValueError(f"patch_embed must be 'dino' or 'conv', got {patch_embed!r}")
        self.rope = RotaryEmbedding2D(rope_freq) if rope_freq and rope_freq > 0 else None

        def make() -> nn.ModuleList:
            return nn.ModuleList(
                Block(embed_dim, num_heads, mlp_ratio, qkv_bias=qkv_bias, proj_bias=proj_bias, ffn_bias=ffn_bias,
                      qk_norm=qk_norm, init_values=init_values, norm_eps=1e-5, rope=self.rope)
                for _ in range(depth)
            )

        self.frame_blocks = make()
        self.global_blocks = make()
        self.depth = depth
        self.aa_order = list(aa_order)
        self.aa_block_size = aa_block_size
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, embed_dim))
        self.register_token = nn.Parameter(torch.zeros(1, 2, num_register_tokens, embed_dim))
        self.patch_start_idx = 1 + num_register_tokens
        self.register_buffer("_resnet_mean", torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1), persistent=False)

    def embed_patches(self, images: Tensor) -> Tensor:
        """(B, S, 3, H, W) in [0, 1] -> patch tokens (B*S, h*w, C) (ImageNet-normalised first)."""
        B, S, C, H, W = images.shape
        x = (images.float() - self._resnet_mean.float()) / self._resnet_std.float()
        x = x.to(self.camera_token.dtype)  # bf16/fp16 weights (load_vggt(dtype=...)) take same-dtype input
        out = self.patch_embed(x.reshape(B * S, C, H, W))
        return out["x_norm_patchtokens"] if isinstance(out, dict) else out

    def forward(self, images: Tensor, keep_layers: Sequence[int] | None = None) -> tuple[list[Tensor | None], int]:
        """Run the aggregator.

        Parameters
        ----------
        images : (B, S, 3, H, W) float in [0, 1]; H, W multiples of ``patch_size``.
        keep_layers : layer indices to return (others are ``None`` in the list); ``None`` keeps
            all ``depth`` layers.

        Returns
        -------
        (layers, patch_start_idx): ``layers[i]`` is (B, S, P, 2C) or ``None``.
        """
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, S, 3, H, W), got {tuple(images.shape)}")
        B, S, _, H, W = images.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} must be a multiple of the patch size {p}")
        keep = set(range(self.depth)) if keep_layers is None else {int(i) % self.depth for i in keep_layers}
        patches = self.embed_patches(images)
        cam = _per_frame_tokens(self.camera_token, B, S).to(patches.dtype)
        reg = _per_frame_tokens(self.register_token, B, S).to(patches.dtype)
        tokens = torch.cat([cam, reg, patches], dim=1)
        _, P, C = tokens.shape
        pos = pos_global = None
        if self.rope is not None:
            # positions are (row+1, col+1); tables gathered once and shared by all 2*depth blocks
            grid_pos = patch_positions(1, H // p, W // p, self.patch_start_idx, device=images.device)
            head_dim = C // self.frame_blocks[0].attn.num_heads
            one = self.rope.tables(grid_pos, head_dim, n_pos=max(H // p, W // p) + 1)
            pos = RopeTables(*(t.expand(B * S, -1, -1, -1) for t in (one.cos_y, one.sin_y, one.cos_x, one.sin_x)))
            pos_global = RopeTables(*(t.expand(B, S, -1, -1).reshape(B, 1, S * P, -1) for t in (one.cos_y, one.sin_y, one.cos_x, one.sin_x)))

        outputs: list[Tensor | None] = []
        fi = gi = 0
        for _ in range(self.depth // self.aa_block_size):
            inter: dict[str, list[Tensor]] = {"frame": [], "global": []}
            for kind in self.aa_order:
                if kind == "frame":
                    tokens = tokens.reshape(B * S, P, C)
                    for _ in range(self.aa_block_size):
                        tokens = self.frame_blocks[fi](tokens, pos=pos)
                        fi += 1
                        inter["frame"].append(tokens.reshape(B, S, P, C))
                else:
                    tokens = tokens.reshape(B, S * P, C)
                    for _ in range(self.aa_block_size):
                        tokens = self.global_blocks[gi](tokens, pos=pos_global)
                        gi += 1
                        inter["global"].append(tokens.reshape(B, S, P, C))
            for j in range(self.aa_block_size):
                idx = len(outputs)
                if idx in keep:
                    parts = [inter[k][j] for k in ("frame", "global") if inter[k]]
                    outputs.append(torch.cat(parts, dim=-1))
                else:
                    outputs.append(None)
        return outputs, self.patch_start_idx
