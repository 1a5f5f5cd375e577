"""The DINOv2 (with registers) patch embedder VGGT uses as ``aggregator.patch_embed``.

Tokens: ``[cls, registers..., patches (row-major)]``; the position embedding covers cls and
patches only (registers get none). The stored embedding is a square ``M x M`` grid
(VGGT-1B: 37 x 37 for 518 px) and is resized to the input's ``(H/14, W/14)`` grid with
``F.interpolate(mode="bicubic", antialias=True)`` in float32 (PIL's a = -0.5 kernel, even when
upsampling) unless the input is square with exactly ``M*M`` patches. All LayerNorms use
eps 1e-6.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from samv3d.models.vggt.layers import Block

__all__ = ["PatchEmbed", "DinoPatchEmbed"]


class PatchEmbed(nn.Module):
    """Non-overlapping ``patch_size`` convolution, ``(B, 3, H, W) -> (B, H/p * W/p, C)``."""

    def __init__(self, patch_size: int = 14, in_chans: int = 3, embed_dim: int = 1024) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        _, _, H, W = x.shape
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {self.patch_size}")
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoPatchEmbed(nn.Module):
    """DINOv2 ViT with register tokens (``vit_large`` for VGGT-1B), returning normalised tokens.

    Parameters
    ----------
    img_size : int
        Size the stored position grid was made for (``img_size // patch_size`` per side).
    patch_size, embed_dim, depth, num_heads, mlp_ratio, num_register_tokens, init_values
        As in DINOv2. ``init_values`` is the LayerScale init (1.0 for VGGT).
    interpolate_antialias, interpolate_offset
        Position-embedding resizing; VGGT uses ``True`` and ``0.0`` (resize to an exact size).
    """

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        in_chans: int = 3,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        num_register_tokens: int = 4,
        init_values: float | None = 1.0,
        interpolate_antialias: bool = True,
        interpolate_offset: float = 0.0,
        qk_norm: bool = False,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.num_register_tokens = num_register_tokens
        self.interpolate_antialias = interpolate_antialias
        self.interpolate_offset = interpolate_offset
        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim)) if num_register_tokens else None
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # unused at inference, in the checkpoint
        self.patch_embed = PatchEmbed(patch_size, in_chans, embed_dim)
        self.blocks = nn.ModuleList(
            Block(
                embed_dim,
                num_heads,
                mlp_ratio,
                qkv_bias=qkv_bias,
                proj_bias=proj_bias,
                ffn_bias=ffn_bias,
                qk_norm=qk_norm,
                init_values=init_values,
                norm_eps=1e-6,
            )
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)

    def interpolate_pos_encoding(self, n_patches: int, H: int, W: int, dtype: torch.dtype) -> Tensor:
        """Position embedding ``(1, 1 + n_patches, C)`` for an ``H x W`` image (row 0 = cls)."""
        N = self.pos_embed.shape[1] - 1
        if n_patches == N and H == W:
            return self.pos_embed.to(dtype)
        pe = self.pos_embed.float()
        M = int(math.isqrt(N))
        if M * M != N:
            raise ValueError(f"stored position embedding has {N} patches, not a square grid")
        gh, gw = H // self.patch_size, W // self.patch_size
        grid = pe[:, 1:].reshape(1, M, M, -1).permute(0, 3, 1, 2)
        if self.interpolate_offset:
            sy = (gh + self.interpolate_offset) / M
            sx = (gw + self.interpolate_offset) / M
            grid = F.interpolate(grid, scale_factor=(sy, sx), mode="bicubic", antialias=self.interpolate_antialias)
        else:
            grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", antialias=self.interpolate_antialias)
        grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat([pe[:, :1], grid], dim=1).to(dtype)

    def prepare_tokens(self, x: Tensor) -> Tensor:
        B, _, H, W = x.shape
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(B, -1, -1).to(t.dtype), t], dim=1)
        t = t + self.interpolate_pos_encoding(t.shape[1] - 1, H, W, t.dtype)
        if self.register_tokens is not None:
            t = torch.cat([t[:, :1], self.register_tokens.expand(B, -1, -1).to(t.dtype), t[:, 1:]], dim=1)
        return t

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """``x``: (B, 3, H, W) normalised images. Returns ``x_norm_clstoken (B, C)``,
        ``x_norm_regtokens (B, R, C)``, ``x_norm_patchtokens (B, h*w, C)``."""
        t = self.prepare_tokens(x)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)
        r = self.num_register_tokens
        return {"x_norm_clstoken": t[:, 0], "x_norm_regtokens": t[:, 1 : r + 1], "x_norm_patchtokens": t[:, r + 1 :]}
