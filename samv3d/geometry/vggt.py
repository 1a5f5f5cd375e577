"""Geometry from VGGT: ``Frames`` -> ``Geometry`` (depth, confidence, cameras at each frame's own
resolution) plus the aggregator tokens, so SAM-V can reuse the same VGGT pass.

Input modes (``mode``) and how pixels map back
----------------------------------------------
Every mode puts each frame's content into an axis-aligned box ``(x0, y0, x1, y1)`` (pixel
*edges*, in the network image) with a per-axis stretch; nothing else. A pixel centre ``(u, v)``
of the original ``H x W`` frame sits at network position

    x = x0 + (u + 0.5) * (x1 - x0) / W - 0.5,    y = y0 + (v + 0.5) * (y1 - y0) / H - 0.5

(integer pixel centres on both sides, i.e. :meth:`samv3d.scene.Cameras.rescaled` semantics).
Depth and confidence are bilinearly resampled at those positions; the intrinsics follow the same
affine map: ``f' = f * W / (x1 - x0)``, ``c' = (c - x0 + 0.5) * W / (x1 - x0) - 0.5``. Depth is a z
value, unchanged by image scaling.

- ``"crop"`` (upstream ``load_and_preprocess_images`` default): width -> ``image_size`` (518),
  height -> ``round(H * 518 / W / 14) * 14`` (PIL bicubic); portrait frames taller than 518 are
  centre-cropped, so their top/bottom rows get no depth (0 = invalid).
- ``"pad"`` (upstream ``mode="pad"``): the longest side -> 518, the other rounded to a multiple
  of 14, centred on a white 518 x 518 square.
- ``"square"`` (SAM-V ``preprocess_vggt_images`` on native frames): centre zero-pad to a square,
  bicubic (align_corners=False, no antialias) to ``image_size`` (896), clamp to [0, 1].
- ``"squash"`` (SAM-V's own front end): bilinear squash to ``squash_size`` (1024) square, then as
  ``"square"`` (no padding needed): the frame is stretched anisotropically to 896 x 896, which is
  what SAM-V's checkpoint was trained on.

Frames of different sizes are padded (centred, white) to a common network size in crop/pad mode.
VGGT's scale is arbitrary: ``Geometry.metric`` is False unless a scale is applied
(:func:`metric_scale_from_depth` from sensor depth, or a user scale).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from samv3d.scene import Cameras, Frames, Geometry, check_shape

__all__ = ["VGGTGeometry", "VGGTTokens", "preprocess_frames", "metric_scale_from_depth", "rescale_geometry", "MODES"]

MODES = ("crop", "pad", "square", "squash")


@dataclass
class VGGTTokens:
    """What one VGGT pass leaves for reuse (SAM-V features).

    Attributes
    ----------
    layers : list of (1, S, P, 2C) tensors or None (layers not kept); bf16/fp16 when the
        aggregator ran under autocast
    patch_start_idx : int (5)
    images : (S, 3, h, w) float tensor, the network input in [0, 1]
    boxes : (S, 4) float64 content boxes ``(x0, y0, x1, y1)`` in network pixels (edges)
    grid : (gh, gw) patch grid of the network input
    """

    layers: list
    patch_start_idx: int
    images: torch.Tensor
    boxes: np.ndarray
    grid: tuple[int, int]

    @property
    def last(self) -> torch.Tensor:
        """The last aggregator layer (1, S, P, 2C)."""
        return self.layers[-1]


def _round14(x: float) -> int:
    return max(14, int(round(x / 14.0)) * 14)


def preprocess_frames(frames: Frames, mode: str = "crop", image_size: int | None = None, squash_size: int = 1024) -> tuple[torch.Tensor, np.ndarray]:
    """Network input ``(S, 3, h, w)`` float32 in [0, 1] and content boxes ``(S, 4)``.

    See the module docstring for the modes. ``image_size`` defaults to 518 (crop, pad) or 896
    (square, squash) and must be a multiple of 14.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    size = image_size or (518 if mode in ("crop", "pad") else 896)
    if size % 14:
        raise ValueError(f"image_size must be a multiple of 14, got {size}")
    ims, boxes = [], []
    for im in frames.images:
        H, W = im.shape[:2]
        if mode in ("crop", "pad"):
            from PIL import Image

            if mode == "crop" or W >= H:
                nw, nh = size, _round14(H * size / W)
            else:
                nh, nw = size, _round14(W * size / H)
            arr = np.asarray(Image.fromarray(im).resize((nw, nh), Image.Resampling.BICUBIC))
            t = torch.from_numpy(arr.copy()).permute(2, 0, 1).float() / 255.0
            box = [0.0, 0.0, float(nw), float(nh)]
            if mode == "crop" and nh > size:
                top = (nh - size) // 2
                t = t[:, top : top + size]
                box[1], box[3] = -float(top), float(nh - top)
            if mode == "pad":
                ph, pw = size - t.shape[1], size - t.shape[2]
                top, left = ph // 2, pw // 2
                t = F.pad(t, (left, pw - left, top, ph - top), value=1.0)
                box = [box[0] + left, box[1] + top, box[2] + left, box[3] + top]
        else:
            t = torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).float()
            if mode == "squash":
                t = F.interpolate(t[None], size=(squash_size, squash_size), mode="bilinear", align_corners=False)[0]
                H = W = squash_size
            t = t / 255.0  # uint8 frames (SAM-V divides only when max > 1: same for real images)
            S = max(H, W)
            left, top = (S - W) // 2, (S - H) // 2
            t = F.pad(t, (left, S - W - left, top, S - H - top), value=0.0)
            t = F.interpolate(t[None], size=(size, size), mode="bicubic", align_corners=False)[0].clamp(0, 1)
            s = size / S
            box = [left * s, top * s, (left + W) * s, (top + H) * s]
        ims.append(t)
        boxes.append(box)
    hmax = max(t.shape[1] for t in ims)
    wmax = max(t.shape[2] for t in ims)
    out = []
    for i, t in enumerate(ims):
        ph, pw = hmax - t.shape[1], wmax - t.shape[2]
        if ph or pw:  # mixed sizes: centre on white, as upstream
            top, left = ph // 2, pw // 2
            t = F.pad(t, (left, pw - left, top, ph - top), value=1.0)
            b = boxes[i]
            boxes[i] = [b[0] + left, b[1] + top, b[2] + left, b[3] + top]
        out.append(t)
    return torch.stack(out), np.asarray(boxes, dtype=np.float64)


def _sample_back(maps: torch.Tensor, box: np.ndarray, H: int, W: int, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """maps (C, h, w) on the network grid -> (C, H, W) at original pixel centres + inside mask."""
    h, w = maps.shape[-2:]
    x0, y0, x1, y1 = box
    u = torch.arange(W, dtype=torch.float64)
    v = torch.arange(H, dtype=torch.float64)
    x = x0 + (u + 0.5) * (x1 - x0) / W - 0.5
    y = y0 + (v + 0.5) * (y1 - y0) / H - 0.5
    inside = ((y >= -0.5) & (y <= h - 0.5))[:, None] & ((x >= -0.5) & (x <= w - 0.5))[None, :]
    gx = ((x + 0.5) / w * 2 - 1).float()
    gy = ((y + 0.5) / h * 2 - 1).float()
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)[None].to(maps.device)
    out = F.grid_sample(maps[None].float(), grid, mode=mode, padding_mode="border", align_corners=False)[0]
    return out, inside.to(maps.device)


def metric_scale_from_depth(pred_depth: np.ndarray, pred_conf: np.ndarray | None, sensor_depth: np.ndarray, conf_quantile: float = 0.5, min_pixels: int = 50) -> float:
    """Scale s so that ``s * pred_depth`` matches ``sensor_depth``: the median of the per-pixel ratio
    ``sensor / pred`` over pixels valid in both whose confidence is at least the ``conf_quantile``
    quantile of those pixels' confidences.

    Parameters
    ----------
    pred_depth, sensor_depth : (N, H, W) z-depth (0 / non-finite invalid)
    pred_conf : (N, H, W) or None

    Conventions: depth is z along the optical axis; the sensor depth is in metres.
    """
    pred = np.asarray(pred_depth, dtype=np.float64)
    sens = np.asarray(sensor_depth, dtype=np.float64)
    check_shape("sensor_depth", sens, pred.shape)
    ok = np.isfinite(pred) & (pred > 0) & np.isfinite(sens) & (sens > 0)
    if pred_conf is not None:
        conf = np.asarray(pred_conf, dtype=np.float64)
        check_shape("pred_conf", conf, pred.shape)
        if ok.any():
            ok &= conf >= np.quantile(conf[ok], conf_quantile)
    n = int(ok.sum())
    if n < min_pixels:
        raise ValueError(f"metric rescale needs at least {min_pixels} pixels with both predicted and sensor depth, got {n}")
    return float(np.median(sens[ok] / pred[ok]))


class VGGTGeometry:
    """VGGT geometry backend.

    Parameters
    ----------
    model : samv3d.models.vggt.VGGT (eval mode) with a camera and a depth head.
    mode : "crop" | "pad" | "square" | "squash" (see the module docstring).
    image_size : network size (518 for crop/pad, 896 for square/squash by default).
    device : torch device; default: the model's.
    autocast_dtype : aggregator autocast on CUDA (default bf16 if supported, else fp16; heads fp32).
    frames_chunk_size : frames per DPT chunk.
    keep_layers : aggregator layers kept (default: what the heads need + the last one).
    interp : "bilinear" or "nearest" resampling of depth/confidence back to the frames.
    points : None, "depth" (unprojected depth, consistent with the cameras) or "head"
        (VGGT's point head, resampled) for ``Geometry.points``.

    Memory: VGGT-1B needs 5 GB of fp32 weights plus per frame ~43 MB of kept tokens
    (518 x 392, fp32; half in bf16), ~0.25 GB per frame of a DPT chunk; frames are processed in one
    pass (VGGT's global attention sees all of them).
    """

    def __init__(
        self,
        model,
        mode: str = "crop",
        image_size: int | None = None,
        device: str | torch.device | None = None,
        autocast_dtype: torch.dtype | None | str = "auto",
        frames_chunk_size: int | None = 8,
        keep_layers: Sequence[int] | None = None,
        interp: str = "bilinear",
        points: str | None = None,
        squash_size: int = 1024,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if interp not in ("bilinear", "nearest"):
            raise ValueError(f"interp must be 'bilinear' or 'nearest', got {interp!r}")
        if points not in (None, "depth", "head"):
            raise ValueError(f"points must be None, 'depth' or 'head', got {points!r}")
        if getattr(model, "camera_head", None) is None or getattr(model, "depth_head", None) is None:
            raise ValueError("VGGTGeometry needs a VGGT with camera and depth heads")
        self.model = model.eval()
        self.mode = mode
        self.image_size = image_size
        self.squash_size = squash_size
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        if autocast_dtype == "auto":
            if self.device.type == "cuda":
                autocast_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            else:
                autocast_dtype = None
        self.autocast_dtype = autocast_dtype
        self.frames_chunk_size = frames_chunk_size
        self.keep_layers = keep_layers
        self.interp = interp
        self.points = points

    @classmethod
    def from_checkpoint(cls, path=None, device: str | torch.device | None = None, **kwargs) -> "VGGTGeometry":
        """Load VGGT-1B (explicit ``path``, else ``$SAMV3D_HOME`` / ``~/.cache/samv3d``; no track
        head) and wrap it. Raises ``MissingWeightsError`` saying where to get ``model.pt``."""
        from samv3d.models.vggt import load_vggt

        dev = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return cls(load_vggt(path, device=dev, enable_track=False), device=dev, **kwargs)

    @torch.no_grad()
    def run(self, frames: Frames, sensor_depth: np.ndarray | None = None, scale: float | None = None) -> tuple[Geometry, VGGTTokens]:
        """Predict geometry for ``frames``.

        Parameters
        ----------
        frames : Frames (any sizes)
        sensor_depth : (N, H, W) metric depth for a median-ratio rescale (frames must share one
            size), optional
        scale : user-given metric scale (multiplies depth, translations, points), optional

        Returns
        -------
        (Geometry at each frame's original resolution — uniform frames required to build one
        Geometry —, VGGTTokens of the pass).

        Conventions: OpenCV camera-from-world, first frame = VGGT's reference frame; K in pixels
        with integer pixel centres; depth z.
        """
        from samv3d.models.vggt.pose_encoding import pose_encoding_to_extri_intri

        if sensor_depth is not None and scale is not None:
            raise ValueError("give either sensor_depth or scale, not both")
        H, W = frames.require_uniform()
        images, boxes = preprocess_frames(frames, self.mode, self.image_size, self.squash_size)
        x = images.to(self.device)[None]
        out = self.model(x, autocast_dtype=self.autocast_dtype, frames_chunk_size=self.frames_chunk_size, keep_layers=self.keep_layers)
        h, w = x.shape[-2:]
        extri, K_net = pose_encoding_to_extri_intri(out["pose_enc"][0].float(), (h, w))
        depth_net = out["depth"][0, ..., 0]
        conf_net = out["depth_conf"][0]
        n = len(frames)
        depth = np.zeros((n, H, W), np.float32)
        conf = np.zeros((n, H, W), np.float32)
        pts = np.zeros((n, H, W, 3), np.float32) if self.points == "head" else None
        K = np.zeros((n, 3, 3))
        for i in range(n):
            maps = [depth_net[i][None], conf_net[i][None]]
            if pts is not None:
                maps.append(out["world_points"][0, i].permute(2, 0, 1))
            res, inside = _sample_back(torch.cat(maps, 0), boxes[i], H, W, self.interp)
            res = torch.where(inside[None], res, torch.zeros_like(res)).cpu().numpy()
            depth[i], conf[i] = res[0], res[1]
            if pts is not None:
                pts[i] = np.moveaxis(res[2:], 0, -1)
                pts[i][~inside.cpu().numpy()] = np.nan
            x0, y0, x1, y1 = boxes[i]
            sx, sy = W / (x1 - x0), H / (y1 - y0)
            k = K_net[i].double().cpu().numpy()
            K[i] = [[k[0, 0] * sx, 0.0, (k[0, 2] - x0 + 0.5) * sx - 0.5], [0.0, k[1, 1] * sy, (k[1, 2] - y0 + 0.5) * sy - 0.5], [0, 0, 1]]
        f = K[:, [0, 1], [0, 1]]
        if not np.all(np.isfinite(f) & (f > 0)):
            raise ValueError(
                f"VGGT predicted a degenerate field of view (focal lengths {f.tolist()}); "
                "are the right weights loaded?"
            )
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :4] = extri.double().cpu().numpy()
        cams = Cameras(K, T, np.tile([H, W], (n, 1)))
        geo = Geometry(depth, cams, confidence=conf, points=pts, metric=False, source="vggt")
        if sensor_depth is not None:
            scale = metric_scale_from_depth(depth, conf, sensor_depth)
        if scale is not None:
            geo = rescale_geometry(geo, float(scale))
        if self.points == "depth":
            geo.points = np.stack([geo.cameras.unproject_depth(geo.depth[i], i) for i in range(n)]).astype(np.float32)
        tokens = VGGTTokens(out["aggregated_tokens_list"], int(out["patch_start_idx"]), images, boxes, (h // 14, w // 14))
        return geo, tokens


def rescale_geometry(geo: Geometry, scale: float) -> Geometry:
    """Geometry with depth, camera translations and points multiplied by ``scale``; ``metric=True``.

    Conventions: ``cam_from_world`` translation scales with the scene; rotations and K do not.
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"metric scale must be a positive finite number, got {scale}")
    T = geo.cameras.cam_from_world.copy()
    T[:, :3, 3] *= scale
    cams = Cameras(geo.cameras.K.copy(), T, geo.cameras.sizes.copy())
    pts = None if geo.points is None else geo.points * np.float32(scale)
    return Geometry(geo.depth * np.float32(scale), cams, geo.confidence, pts, metric=True, source=geo.source)
