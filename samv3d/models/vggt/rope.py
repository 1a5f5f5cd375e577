"""2-D rotary position embedding (RoPE) as used by VGGT's frame and global attention.

Layout (checkpoint-defining, see golden README section 8.4):

- a token's position is ``(y, x)`` = ``(row + 1, col + 1)`` for patch tokens; the camera and
  register tokens sit at ``(0, 0)``; in global attention positions repeat per frame;
- the first half of ``head_dim`` rotates with ``y``, the second half with ``x``;
- inside each half the rotation pairs channel ``i`` with ``i + d/2`` ("rotate-half", not
  interleaved), with ``inv_freq[j] = base ** (-2 j / d)`` computed in float32.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["RotaryEmbedding2D", "patch_positions"]


def patch_positions(batch: int, grid_h: int, grid_w: int, n_special: int, device=None) -> Tensor:
    """Integer token positions ``(batch, n_special + grid_h * grid_w, 2)`` as ``(y, x)``.

    Patch ``(row, col)`` (row-major order) gets ``(row + 1, col + 1)``; the ``n_special``
    leading tokens (camera, registers) get ``(0, 0)``. With ``n_special == 0`` patches are at
    ``(row, col)`` (no shift), as upstream does.
    """
    ys = torch.arange(grid_h, device=device)
    xs = torch.arange(grid_w, device=device)
    grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).reshape(grid_h * grid_w, 2)
    if n_special > 0:
        grid = torch.cat([torch.zeros(n_special, 2, dtype=grid.dtype, device=device), grid + 1], dim=0)
    return grid[None].expand(batch, -1, -1)


class RotaryEmbedding2D(nn.Module):
    """Apply 2-D RoPE to ``(B, heads, N, head_dim)`` queries or keys.

    Parameters
    ----------
    base : float
        Frequency base (VGGT: 100).
    """

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = float(base)
        self._cache: dict = {}

    def _tables(self, half: int, n_pos: int, device, dtype) -> tuple[Tensor, Tensor]:
        key = (half, n_pos, str(device), dtype)
        hit = self._cache.get(key)
        if hit is None:
            inv_freq = 1.0 / (self.base ** (torch.arange(0, half, 2, device=device).float() / half))
            t = torch.arange(n_pos, device=device, dtype=torch.float32)
            ang = torch.outer(t, inv_freq).to(dtype)
            ang = torch.cat([ang, ang], dim=-1)
            hit = (ang.cos(), ang.sin())
            self._cache[key] = hit
        return hit

    @staticmethod
    def _rotate_half(x: Tensor) -> Tensor:
        a, b = x.chunk(2, dim=-1)
        return torch.cat([-b, a], dim=-1)

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        """x: (B, heads, N, D) with D % 4 == 0; pos: (B, N, 2) integer (y, x)."""
        if x.shape[-1] % 4 != 0:
            raise ValueError(f"RoPE-2D needs head_dim divisible by 4, got {x.shape[-1]}")
        if pos.ndim != 3 or pos.shape[-1] != 2 or pos.shape[1] != x.shape[2]:
            raise ValueError(f"pos must be (B, {x.shape[2]}, 2), got {tuple(pos.shape)}")
        half = x.shape[-1] // 2
        cos, sin = self._tables(half, int(pos.max()) + 1, x.device, x.dtype)
        out = []
        for i, part in enumerate(x.chunk(2, dim=-1)):
            p = pos[..., i]
            c = cos[p][:, None]
            s = sin[p][:, None]
            out.append(part * c + self._rotate_half(part) * s)
        return torch.cat(out, dim=-1)
