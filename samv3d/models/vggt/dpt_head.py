"""DPT dense-prediction head of VGGT (depth, world points, and the track head's feature map).

Pipeline per frame: for each of 4 aggregator layers take the patch tokens, apply the shared
``norm`` (LayerNorm eps 1e-5), reshape to the patch grid, 1x1 ``projects[i]``, add the UV sin/cos
position embedding, resize (ConvTranspose x4, x2, identity, stride-2 conv); fuse coarse to fine
with RefineNet blocks (``scratch``); upsample to the image size (bilinear, align_corners=True);
add the position embedding again; ``output_conv2`` and the activations.

Traps kept on purpose (checkpoint behaviour): the residual unit's ReLU is in place in upstream,
so its skip connection adds ``relu(x)``, not ``x``; the sin/cos table is computed in float64 and
cast to float32; the UV grid is normalised by the image diagonal with aspect ``W / H`` of the
image.

Memory: the head runs ``frames_chunk_size`` frames at a time (default 8). For VGGT-1B at
518 x 392 (28 x 37 patches) one frame's largest activations are the fused 256-channel map at 8x
the patch grid (224 x 296: 68 MB fp32), ``output_conv1``'s 128 channels there (34 MB), their
upsample to 392 x 518 (104 MB) and the 32-channel ``output_conv2`` map (26 MB): about 0.25 GB per
frame in a chunk (fp32), independent of the number of frames in the sequence.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DPTHead", "uv_position_embedding", "activate_head"]

_INT_MAX = 1610612736


def _interp(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear, align_corners=True, split along the batch when the output exceeds INT_MAX elements."""
    n = size[0] * size[1] * x.shape[0] * x.shape[1]
    if n > _INT_MAX:
        parts = torch.chunk(x, n // _INT_MAX + 1, dim=0)
        return torch.cat([F.interpolate(p, size=size, mode="bilinear", align_corners=True) for p in parts], dim=0)
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


def _sincos(dim: int, pos: Tensor, omega_0: float = 100.0) -> Tensor:
    omega = torch.arange(dim // 2, dtype=torch.float64, device=pos.device) / (dim / 2.0)
    omega = 1.0 / omega_0**omega
    ang = pos.reshape(-1).to(torch.float64)[:, None] * omega[None]
    return torch.cat([ang.sin(), ang.cos()], dim=1).float()


def uv_position_embedding(h: int, w: int, channels: int, aspect: float, device=None, dtype=torch.float32) -> Tensor:
    """(channels, h, w) sin/cos embedding of a UV grid spanning the image diagonal (unscaled).

    ``u`` runs over ``w`` columns in ``±span_x (w-1)/w``, ``v`` over rows in ``±span_y (h-1)/h``
    with ``span = (aspect, 1) / sqrt(aspect^2 + 1)``; channels = [sincos(u), sincos(v)].
    """
    diag = (aspect**2 + 1.0) ** 0.5
    sx, sy = aspect / diag, 1.0 / diag
    xs = torch.linspace(-sx * (w - 1) / w, sx * (w - 1) / w, steps=w, dtype=torch.float32, device=device)
    ys = torch.linspace(-sy * (h - 1) / h, sy * (h - 1) / h, steps=h, dtype=torch.float32, device=device)
    uu, vv = torch.meshgrid(xs, ys, indexing="xy")  # (h, w)
    emb = torch.cat([_sincos(channels // 2, uu), _sincos(channels // 2, vv)], dim=-1)
    return emb.view(h, w, channels).permute(2, 0, 1).to(dtype)


def activate_head(out: Tensor, activation: str, conf_activation: str) -> tuple[Tensor, Tensor]:
    """(N, C, H, W) raw head output -> (values (N, H, W, C-1), confidence (N, H, W))."""
    fmap = out.permute(0, 2, 3, 1)
    xyz, conf = fmap[..., :-1], fmap[..., -1]
    if activation == "exp":
        pts = torch.exp(xyz)
    elif activation == "inv_log":
        pts = torch.sign(xyz) * torch.expm1(xyz.abs())
    elif activation == "linear":
        pts = xyz
    elif activation == "relu":
        pts = F.relu(xyz)
    elif activation == "sigmoid":
        pts = torch.sigmoid(xyz)
    elif activation == "norm_exp":
        d = xyz.norm(dim=-1, keepdim=True).clamp(min=1e-8)
        pts = xyz / d * torch.expm1(d)
    else:
        raise ValueError(f"unknown activation {activation!r}")
    if conf_activation == "expp1":
        c = 1 + conf.exp()
    elif conf_activation == "expp0":
        c = conf.exp()
    elif conf_activation == "sigmoid":
        c = torch.sigmoid(conf)
    else:
        raise ValueError(f"unknown conf_activation {conf_activation!r}")
    return pts, c


class ResidualConvUnit(nn.Module):
    """``relu(x) + conv2(relu(conv1(relu(x))))`` (upstream's in-place ReLU makes the skip relu(x))."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return self.conv2(F.relu(self.conv1(x))) + x


class FeatureFusionBlock(nn.Module):
    """RefineNet fusion: ``out_conv(up(rcu2(x0 + rcu1(x1))))`` (bilinear, align_corners=True)."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.has_residual = has_residual
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor | None = None, size: Sequence[int] | None = None) -> Tensor:
        if self.has_residual:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        size = (x.shape[-2] * 2, x.shape[-1] * 2) if size is None else tuple(int(s) for s in size)
        return self.out_conv(_interp(x, size))


class _Scratch(nn.Module):
    pass


class DPTHead(nn.Module):
    """DPT head.

    Parameters
    ----------
    dim_in : int
        Token width (2 * embed_dim).
    patch_size : int
    output_dim : int
        Channels of ``output_conv2`` (values + 1 confidence): 2 for depth, 4 for points.
    activation, conf_activation : str
        ``exp`` (depth) / ``inv_log`` (points); ``expp1`` confidence.
    features, out_channels, intermediate_layer_idx
        VGGT-1B: 256, [256, 512, 1024, 1024], [4, 11, 17, 23].
    pos_embed : bool
        Add the UV position embedding (True for depth/points, False for tracking features).
    feature_only : bool
        Return the feature map after the final upsample (track head); no ``output_conv2``.
    down_ratio : int
        The final upsample goes to ``(h * patch / down_ratio, w * patch / down_ratio)``.
    """

    def __init__(
        self,
        dim_in: int,
        patch_size: int = 14,
        output_dim: int = 4,
        activation: str = "inv_log",
        conf_activation: str = "expp1",
        features: int = 256,
        out_channels: Sequence[int] = (256, 512, 1024, 1024),
        intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23),
        pos_embed: bool = True,
        feature_only: bool = False,
        down_ratio: int = 1,
    ) -> None:
        super().__init__()
        oc = list(out_channels)
        if len(oc) != 4 or len(intermediate_layer_idx) != 4:
            raise ValueError("DPTHead needs exactly 4 out_channels and 4 intermediate layers")
        self.patch_size = patch_size
        self.activation = activation
        self.conf_activation = conf_activation
        self.pos_embed = pos_embed
        self.feature_only = feature_only
        self.down_ratio = down_ratio
        self.intermediate_layer_idx = [int(i) for i in intermediate_layer_idx]
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, c, 1) for c in oc)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        s = _Scratch()
        s.layer1_rn = nn.Conv2d(oc[0], features, 3, padding=1, bias=False)
        s.layer2_rn = nn.Conv2d(oc[1], features, 3, padding=1, bias=False)
        s.layer3_rn = nn.Conv2d(oc[2], features, 3, padding=1, bias=False)
        s.layer4_rn = nn.Conv2d(oc[3], features, 3, padding=1, bias=False)
        s.refinenet1 = FeatureFusionBlock(features)
        s.refinenet2 = FeatureFusionBlock(features)
        s.refinenet3 = FeatureFusionBlock(features)
        s.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        if feature_only:
            s.output_conv1 = nn.Conv2d(features, features, 3, padding=1)
        else:
            s.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
            s.output_conv2 = nn.Sequential(
                nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, output_dim, 1)
            )
        self.scratch = s

    def _add_pos(self, x: Tensor, W: int, H: int) -> Tensor:
        pe = uv_position_embedding(x.shape[-2], x.shape[-1], x.shape[1], W / H, device=x.device, dtype=x.dtype)
        return x + 0.1 * pe[None]

    def scratch_forward(self, feats: list[Tensor]) -> Tensor:
        s = self.scratch
        l1, l2, l3, l4 = s.layer1_rn(feats[0]), s.layer2_rn(feats[1]), s.layer3_rn(feats[2]), s.layer4_rn(feats[3])
        out = s.refinenet4(l4, size=l3.shape[2:])
        out = s.refinenet3(out, l3, size=l2.shape[2:])
        out = s.refinenet2(out, l2, size=l1.shape[2:])
        out = s.refinenet1(out, l1)
        return s.output_conv1(out)

    def _forward_frames(self, layers: list[Tensor | None], H: int, W: int, patch_start_idx: int, f0: int, f1: int):
        ph, pw = H // self.patch_size, W // self.patch_size
        feats = []
        for i, li in enumerate(self.intermediate_layer_idx):
            t = layers[li]
            if t is None:
                raise ValueError(f"DPT head needs aggregator layer {li}, which was not kept")
            B = t.shape[0]
            x = t[:, f0:f1, patch_start_idx:].float()
            S = x.shape[1]
            x = self.norm(x.reshape(B * S, -1, x.shape[-1]))
            x = x.permute(0, 2, 1).reshape(B * S, x.shape[-1], ph, pw)
            x = self.projects[i](x)
            if self.pos_embed:
                x = self._add_pos(x, W, H)
            feats.append(self.resize_layers[i](x))
        out = self.scratch_forward(feats)
        out = _interp(out, (int(ph * self.patch_size / self.down_ratio), int(pw * self.patch_size / self.down_ratio)))
        if self.pos_embed:
            out = self._add_pos(out, W, H)
        if self.feature_only:
            return out.reshape(B, S, *out.shape[1:])
        out = self.scratch.output_conv2(out)
        pts, conf = activate_head(out, self.activation, self.conf_activation)
        return pts.reshape(B, S, *pts.shape[1:]), conf.reshape(B, S, *conf.shape[1:])

    def forward(
        self,
        aggregated_tokens_list: list[Tensor | None],
        images: Tensor | None = None,
        patch_start_idx: int = 5,
        frames_chunk_size: int | None = 8,
        image_size: tuple[int, int] | None = None,
    ):
        """Run the head on frames in chunks of ``frames_chunk_size`` (None: all at once).

        ``images`` (B, S, 3, H, W) is only used for its size; ``image_size=(H, W)`` may be given
        instead. Returns ``(values (B, S, H, W, C-1), conf (B, S, H, W))``, or features
        (B, S, features, H', W') when ``feature_only``.
        """
        if image_size is None:
            if images is None:
                raise ValueError("DPTHead needs images or image_size")
            H, W = int(images.shape[-2]), int(images.shape[-1])
        else:
            H, W = (int(v) for v in image_size)
        ref = next(t for t in aggregated_tokens_list if t is not None)
        S = ref.shape[1]
        step = S if not frames_chunk_size or frames_chunk_size >= S else int(frames_chunk_size)
        parts = [self._forward_frames(aggregated_tokens_list, H, W, patch_start_idx, a, min(a + step, S)) for a in range(0, S, step)]
        if self.feature_only:
            return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        if len(parts) == 1:
            return parts[0]
        return torch.cat([p[0] for p in parts], dim=1), torch.cat([p[1] for p in parts], dim=1)
