"""VGGT's camera head: iterative refinement of the ``absT_quaR_FoV`` pose encoding from the
camera token of the aggregator's last layer.

Per iteration (4 by default): embed the current raw (not activated, detached) running sum of
pose deltas (iteration 0 embeds the learned ``empty_pose_tokens``); ``SiLU -> Linear(C, 3C)``
gives ``shift, scale, gate``; ``x' = gate * (LN(x) * (1 + scale) + shift) + x`` with a
non-affine LayerNorm (eps 1e-6); a 4-block trunk, ``trunk_norm`` and an MLP give the delta.
The activations (linear translation and quaternion, ReLU FoV) apply to the returned copies only.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from samv3d.models.vggt.layers import Block, Mlp

__all__ = ["CameraHead", "activate_pose"]


def _act(x: Tensor, kind: str) -> Tensor:
    if kind == "linear":
        return x
    if kind == "relu":
        return F.relu(x)
    if kind == "exp":
        return torch.exp(x)
    if kind == "inv_log":
        return torch.sign(x) * torch.expm1(x.abs())
    raise ValueError(f"unknown pose activation {kind!r}")


def activate_pose(enc: Tensor, trans_act: str = "linear", quat_act: str = "linear", fl_act: str = "relu") -> Tensor:
    """Apply the per-part activations to a raw ``(..., 9)`` pose encoding."""
    return torch.cat([_act(enc[..., :3], trans_act), _act(enc[..., 3:7], quat_act), _act(enc[..., 7:], fl_act)], dim=-1)


class CameraHead(nn.Module):
    """Pose-encoding head.

    Parameters
    ----------
    dim_in : int
        Channel width of the aggregator tokens (2 * embed_dim; 2048 for VGGT-1B).
    trunk_depth, num_heads, mlp_ratio, init_values
        Trunk blocks (4, 16, 4, 0.01 for VGGT-1B).
    trans_act, quat_act, fl_act
        Output activations (``linear``, ``linear``, ``relu``).
    """

    target_dim = 9

    def __init__(
        self,
        dim_in: int = 2048,
        trunk_depth: int = 4,
        pose_encoding_type: str = "absT_quaR_FoV",
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        init_values: float | None = 0.01,
        trans_act: str = "linear",
        quat_act: str = "linear",
        fl_act: str = "relu",
    ) -> None:
        super().__init__()
        if pose_encoding_type != "absT_quaR_FoV":
            raise ValueError(f"unsupported pose encoding {pose_encoding_type!r} (only absT_quaR_FoV)")
        self.acts = dict(trans_act=trans_act, quat_act=quat_act, fl_act=fl_act)
        self.trunk = nn.Sequential(
            *[Block(dim_in, num_heads, mlp_ratio, init_values=init_values, norm_eps=1e-5) for _ in range(trunk_depth)]
        )
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, self.target_dim))
        self.embed_pose = nn.Linear(self.target_dim, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, self.target_dim)

    def forward(self, aggregated_tokens_list: list[Tensor | None], num_iterations: int = 4) -> list[Tensor]:
        """Returns ``num_iterations`` activated pose encodings, each (B, S, 9)."""
        last = aggregated_tokens_list[-1]
        if last is None:
            raise ValueError("the camera head needs the aggregator's last layer")
        tokens = self.token_norm(last[:, :, 0].float())
        B, S, _ = tokens.shape
        raw = None
        out = []
        for _ in range(num_iterations):
            if raw is None:
                inp = self.embed_pose(self.empty_pose_tokens.expand(B, S, -1))
            else:
                inp = self.embed_pose(raw.detach())
            shift, scale, gate = self.poseLN_modulation(inp).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            x = self.trunk(x)
            delta = self.pose_branch(self.trunk_norm(x))
            raw = delta if raw is None else raw + delta
            out.append(activate_pose(raw, **self.acts))
        return out
