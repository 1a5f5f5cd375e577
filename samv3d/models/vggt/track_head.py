"""VGGT's point-track head: a DPT feature extractor (no position embedding, half resolution) and a
CoTracker/VGGSfM-style iterative tracker (correlation pyramid + space/time transformer with
virtual tracks).

It exists so that the official ``model.pt`` (which contains ``track_head.*``) loads strictly and
so that query points can be tracked; samv3d's mapping does not need it. Its forward follows the
upstream structure; no golden case covers it (the tiny golden model has no track head), so only
its layout (against ``vggt_1b.json``) and its shapes are tested.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from samv3d.models.vggt.dpt_head import DPTHead
from samv3d.models.vggt.layers import Mlp

__all__ = ["TrackHead", "TrackerPredictor"]


# ------------------------------------------------------------------------------------------
# small helpers
# ------------------------------------------------------------------------------------------


def _bilinear_sample(inp: Tensor, coords: Tensor, padding_mode: str = "border") -> Tensor:
    """grid_sample with pixel coordinates (x, y), align_corners=True. inp (B, C, H, W), coords (B, h, w, 2)."""
    H, W = inp.shape[-2:]
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], device=coords.device, dtype=inp.dtype)
    grid = coords.to(inp.dtype) * scale - 1
    return F.grid_sample(inp, grid, align_corners=True, padding_mode=padding_mode)


def _sample_features(fmap: Tensor, xy: Tensor) -> Tensor:
    """fmap (B, C, H, W), xy (B, N, 2) pixels -> (B, N, C)."""
    out = _bilinear_sample(fmap, xy[:, :, None])  # B, C, N, 1
    return out[..., 0].permute(0, 2, 1)


def _flow_embedding(xy: Tensor, C: int) -> Tensor:
    """(B, N, 2) -> (B, N, 2C) interleaved sin/cos of x then y, frequencies ``k * 1000 / C``."""
    div = torch.arange(0, C, 2, device=xy.device, dtype=torch.float32) * (1000.0 / C)
    out = []
    for i in range(2):
        a = xy[..., i : i + 1].float() * div
        pe = torch.stack([a.sin(), a.cos()], dim=-1).reshape(*a.shape[:-1], C)
        out.append(pe)
    return torch.cat(out, dim=-1)


def _grid_sincos(dim: int, h: int, w: int, device) -> Tensor:
    """(1, dim, h, w) 2-D sin/cos embedding (base 10000; first half from x, second from y)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")

    def one(d: int, pos: Tensor) -> Tensor:
        omega = torch.arange(d // 2, dtype=torch.float64) / (d / 2.0)
        omega = 1.0 / 10000**omega
        ang = pos.reshape(-1).double()[:, None] * omega[None]
        return torch.cat([ang.sin(), ang.cos()], dim=1).float()

    emb = torch.cat([one(dim // 2, xs), one(dim // 2, ys)], dim=1)
    return emb.reshape(h, w, dim).permute(2, 0, 1)[None].to(device)


# ------------------------------------------------------------------------------------------
# transformer blocks (nn.MultiheadAttention: checkpoint keys in_proj_weight / out_proj)
# ------------------------------------------------------------------------------------------


class AttnBlock(nn.Module):
    def __init__(self, hidden: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden)
        self.norm2 = nn.LayerNorm(hidden)
        self.attn = nn.MultiheadAttention(hidden, num_heads, batch_first=True)
        self.mlp = Mlp(hidden, int(hidden * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = self.norm1(x)
        x = x + self.attn(x, x, x, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class CrossAttnBlock(nn.Module):
    def __init__(self, hidden: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden)
        self.norm_context = nn.LayerNorm(hidden)
        self.norm2 = nn.LayerNorm(hidden)
        self.cross_attn = nn.MultiheadAttention(hidden, num_heads, batch_first=True)
        self.mlp = Mlp(hidden, int(hidden * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = self.norm1(x)
        c = self.norm_context(context)
        x = x + self.cross_attn(x, c, c, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class UpdateFormer(nn.Module):
    """Alternating time attention (per track) and space attention through virtual tracks."""

    def __init__(self, depth: int = 6, input_dim: int = 388, hidden_size: int = 384, num_heads: int = 8,
                 output_dim: int = 130, mlp_ratio: float = 4.0, num_virtual_tracks: int = 64) -> None:
        super().__init__()
        self.num_virtual_tracks = num_virtual_tracks
        self.virual_tracks = nn.Parameter(torch.zeros(1, num_virtual_tracks, 1, hidden_size))  # (sic) checkpoint name
        self.input_norm = nn.LayerNorm(input_dim)
        self.input_transform = nn.Linear(input_dim, hidden_size)
        self.output_norm = nn.LayerNorm(hidden_size)
        self.flow_head = nn.Linear(hidden_size, output_dim)
        self.time_blocks = nn.ModuleList(AttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth))
        self.space_virtual_blocks = nn.ModuleList(AttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth))
        self.space_point2virtual_blocks = nn.ModuleList(CrossAttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth))
        self.space_virtual2point_blocks = nn.ModuleList(CrossAttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth))

    def forward(self, x: Tensor) -> Tensor:
        """x (B, N, T, input_dim) -> (B, N, T, output_dim)."""
        tokens = self.input_transform(self.input_norm(x))
        init = tokens
        B, _, T, Cc = tokens.shape
        tokens = torch.cat([tokens, self.virual_tracks.repeat(B, 1, T, 1)], dim=1)
        N = tokens.shape[1]
        V = self.num_virtual_tracks
        every = len(self.time_blocks) // len(self.space_virtual_blocks)
        j = 0
        for i, blk in enumerate(self.time_blocks):
            tokens = blk(tokens.reshape(B * N, T, Cc)).reshape(B, N, T, Cc)
            if i % every == 0:
                sp = tokens.permute(0, 2, 1, 3).reshape(B * T, N, Cc)
                pts, virt = sp[:, : N - V], sp[:, N - V :]
                virt = self.space_virtual2point_blocks[j](virt, pts)
                virt = self.space_virtual_blocks[j](virt)
                pts = self.space_point2virtual_blocks[j](pts, virt)
                tokens = torch.cat([pts, virt], dim=1).reshape(B, T, N, Cc).permute(0, 2, 1, 3)
                j += 1
        tokens = tokens[:, : N - V] + init
        return self.flow_head(self.output_norm(tokens))


class TrackerPredictor(nn.Module):
    """Iterative tracker over (B, S, C, H, W) feature maps."""

    def __init__(self, latent_dim: int = 128, stride: int = 2, corr_levels: int = 7, corr_radius: int = 4,
                 hidden_size: int = 384, depth: int = 6, max_scale: int = 518, predict_conf: bool = True) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        self.stride = stride
        self.corr_levels = corr_levels
        self.corr_radius = corr_radius
        self.max_scale = max_scale
        self.predict_conf = predict_conf
        self.transformer_dim = 3 * latent_dim + 4
        self.query_ref_token = nn.Parameter(torch.zeros(1, 2, self.transformer_dim))
        self.corr_mlp = Mlp(corr_levels * (2 * corr_radius + 1) ** 2, hidden_size, latent_dim)
        self.updateformer = UpdateFormer(depth, self.transformer_dim, hidden_size, 8, latent_dim + 2)
        self.fmap_norm = nn.LayerNorm(latent_dim)
        self.ffeat_norm = nn.GroupNorm(1, latent_dim)
        self.ffeat_updater = nn.Sequential(nn.Linear(latent_dim, latent_dim), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(latent_dim, 1))
        if predict_conf:
            self.conf_predictor = nn.Sequential(nn.Linear(latent_dim, 1))

    def _corr(self, pyramid: list[Tensor], feats: Tensor, coords: Tensor) -> Tensor:
        B, S, N, C = feats.shape
        r = self.corr_radius
        d = torch.linspace(-r, r, 2 * r + 1, device=coords.device, dtype=coords.dtype)
        delta = torch.stack(torch.meshgrid(d, d, indexing="ij"), dim=-1).view(1, 2 * r + 1, 2 * r + 1, 2)
        out = []
        for lvl, fm in enumerate(pyramid):
            _, _, _, H, W = fm.shape
            corr = torch.matmul(feats, fm.reshape(B, S, C, H * W)) / math.sqrt(C)
            corr = corr.reshape(B * S * N, 1, H, W)
            c = coords.reshape(B * S * N, 1, 1, 2) / (2**lvl) + delta
            out.append(_bilinear_sample(corr, c, padding_mode="zeros").reshape(B, S, N, -1))
        return torch.cat(out, dim=-1)

    def forward(self, query_points: Tensor, fmaps: Tensor, iters: int = 4):
        """query_points (B, N, 2) pixels (x, y) of frame 0 at image scale; fmaps (B, S, C, h, w).

        Returns (list of (B, S, N, 2) tracks per iteration, vis (B, S, N), conf (B, S, N) or None),
        scores after a sigmoid.
        """
        B, N, _ = query_points.shape
        _, S, C, h, w = fmaps.shape
        fmaps = self.fmap_norm(fmaps.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        q = query_points / float(self.stride)
        coords = q.reshape(B, 1, N, 2).repeat(1, S, 1, 1)
        track_feats = _sample_features(fmaps[:, 0], coords[:, 0]).unsqueeze(1).repeat(1, S, 1, 1)
        first = coords[:, 0].clone()
        pyramid = [fmaps]
        for _ in range(self.corr_levels - 1):
            p = pyramid[-1]
            p = F.avg_pool2d(p.reshape(B * S, C, *p.shape[-2:]), 2, 2)
            pyramid.append(p.reshape(B, S, C, *p.shape[-2:]))
        pos = _grid_sincos(self.transformer_dim, h, w, fmaps.device)
        qref = torch.cat([self.query_ref_token[:, 0:1], self.query_ref_token[:, 1:2].expand(-1, S - 1, -1)], dim=1)
        preds = []
        for _ in range(iters):
            coords = coords.detach()
            corr = self.corr_mlp(self._corr(pyramid, track_feats, coords).permute(0, 2, 1, 3).reshape(B * N, S, -1))
            flows = (coords - coords[:, 0:1]).permute(0, 2, 1, 3).reshape(B * N, S, 2)
            femb = torch.cat([_flow_embedding(flows, self.latent_dim // 2), flows / self.max_scale, flows / self.max_scale], dim=-1)
            tf = track_feats.permute(0, 2, 1, 3).reshape(B * N, S, self.latent_dim)
            x = torch.cat([femb, corr, tf], dim=2)
            x = x + _sample_features(pos.expand(B, -1, -1, -1), coords[:, 0]).reshape(B * N, 1, -1)
            x = x + qref.to(x.dtype)
            delta = self.updateformer(x.reshape(B, N, S, -1)).reshape(B * N, S, -1)
            dfeat = delta[:, :, 2:].reshape(B * N * S, self.latent_dim)
            tf = self.ffeat_updater(self.ffeat_norm(dfeat)) + tf.reshape(B * N * S, self.latent_dim)
            track_feats = tf.reshape(B, N, S, self.latent_dim).permute(0, 2, 1, 3)
            coords = coords + delta[:, :, :2].reshape(B, N, S, 2).permute(0, 2, 1, 3)
            coords[:, 0] = first
            preds.append(coords * self.stride)
        flat = track_feats.reshape(B * S * N, self.latent_dim)
        vis = torch.sigmoid(self.vis_predictor(flat).reshape(B, S, N))
        conf = torch.sigmoid(self.conf_predictor(flat).reshape(B, S, N)) if self.predict_conf else None
        return preds, vis, conf


class TrackHead(nn.Module):
    """``feature_extractor`` (DPT, feature_only, down_ratio 2, no pos-embed) + ``tracker``."""

    def __init__(self, dim_in: int = 2048, patch_size: int = 14, features: int = 128, iters: int = 4,
                 intermediate_layer_idx=(4, 11, 17, 23), out_channels=(256, 512, 1024, 1024), stride: int = 2,
                 corr_levels: int = 7, corr_radius: int = 4, hidden_size: int = 384) -> None:
        super().__init__()
        self.iters = iters
        self.feature_extractor = DPTHead(dim_in, patch_size, features=features, out_channels=out_channels,
                                         intermediate_layer_idx=intermediate_layer_idx, pos_embed=False,
                                         feature_only=True, down_ratio=2)
        self.tracker = TrackerPredictor(features, stride, corr_levels, corr_radius, hidden_size)

    def forward(self, aggregated_tokens_list, images: Tensor, patch_start_idx: int, query_points: Tensor,
                iters: int | None = None, frames_chunk_size: int | None = 8):
        fmaps = self.feature_extractor(aggregated_tokens_list, images, patch_start_idx, frames_chunk_size=frames_chunk_size)
        return self.tracker(query_points, fmaps, iters=self.iters if iters is None else iters)
