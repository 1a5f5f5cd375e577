"""VGGT's ``absT_quaR_FoV`` pose encoding <-> OpenCV extrinsics and pinhole intrinsics.

Encoding (9 values): ``[tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]``; the quaternion is scalar
last (XYZW) and need not be unit (the rotation divides by ``|q|^2``); ``fov_h`` is vertical
(uses H). Extrinsics are camera-from-world ``[R | t]`` (3x4).

Conventions: OpenCV camera axes (x right, y down, z forward); ``fy = (H/2) / tan(fov_h/2)``,
``fx = (W/2) / tan(fov_w/2)``, principal point ``(W/2, H/2)`` exactly as VGGT (its unprojection
uses integer pixel centres u = 0..W-1 with that principal point), no skew.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "quat_to_mat",
    "mat_to_quat",
    "pose_encoding_to_extri_intri",
    "extri_intri_to_pose_encoding",
    "closed_form_inverse_se3",
    "unproject_depth_map_to_point_map",
]


def quat_to_mat(q: Tensor) -> Tensor:
    """(..., 4) XYZW quaternions (any norm > 0) -> (..., 3, 3) rotation matrices.

    Conventions: scalar-last (x, y, z, w) as VGGT and scipy; ``R`` acts on column vectors
    (``x' = R x``).
    """
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have shape (..., 4), got {tuple(q.shape)}")
    i, j, k, r = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1)
    m = torch.stack(
        [
            1 - s * (j * j + k * k), s * (i * j - k * r), s * (i * k + j * r),
            s * (i * j + k * r), 1 - s * (i * i + k * k), s * (j * k - i * r),
            s * (i * k - j * r), s * (j * k + i * r), 1 - s * (i * i + j * j),
        ],
        dim=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def mat_to_quat(R: Tensor) -> Tensor:
    """(..., 3, 3) rotations -> (..., 4) unit XYZW quaternions with non-negative w.

    Uses the best-conditioned of the four standard candidates (largest diagonal term).

    Conventions: scalar-last (x, y, z, w) as VGGT and scipy, sign fixed by ``w >= 0``.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must have shape (..., 3, 3), got {tuple(R.shape)}")
    m = R.reshape(R.shape[:-2] + (9,)).unbind(-1)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    q_abs = torch.sqrt(
        torch.clamp(
            torch.stack(
                [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
            ),
            min=0.0,
        )
    )
    # rows: candidate quaternions (r, i, j, k) scaled by 2*q_abs[c]
    cand = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )
    cand = cand / (2.0 * q_abs[..., None].clamp(min=0.1))
    best = F.one_hot(q_abs.argmax(dim=-1), num_classes=4).to(cand.dtype)
    rijk = (cand * best[..., None]).sum(-2)
    q = rijk[..., [1, 2, 3, 0]]
    return torch.where(q[..., 3:4] < 0, -q, q)


def pose_encoding_to_extri_intri(pose_encoding: Tensor, image_size_hw: tuple[int, int], build_intrinsics: bool = True):
    """(..., 9) encodings -> extrinsics (..., 3, 4) camera-from-world and intrinsics (..., 3, 3).

    Conventions: OpenCV camera-from-world; K in pixels of an ``image_size_hw = (H, W)`` image,
    principal point ``(W/2, H/2)``.
    """
    if pose_encoding.shape[-1] != 9:
        raise ValueError(f"pose_encoding must have shape (..., 9), got {tuple(pose_encoding.shape)}")
    T = pose_encoding[..., :3]
    R = quat_to_mat(pose_encoding[..., 3:7])
    extri = torch.cat([R, T[..., None]], dim=-1)
    if not build_intrinsics:
        return extri, None
    H, W = image_size_hw
    fov_h, fov_w = pose_encoding[..., 7], pose_encoding[..., 8]
    fy = (H / 2.0) / torch.tan(fov_h / 2.0)
    fx = (W / 2.0) / torch.tan(fov_w / 2.0)
    K = torch.zeros(pose_encoding.shape[:-1] + (3, 3), dtype=pose_encoding.dtype, device=pose_encoding.device)
    K[..., 0, 0] = fx
    K[..., 1, 1] = fy
    K[..., 0, 2] = W / 2.0
    K[..., 1, 2] = H / 2.0
    K[..., 2, 2] = 1.0
    return extri, K


def extri_intri_to_pose_encoding(extrinsics: Tensor, intrinsics: Tensor, image_size_hw: tuple[int, int]) -> Tensor:
    """Inverse of :func:`pose_encoding_to_extri_intri`: (..., 3|4, 4) and (..., 3, 3) -> (..., 9).

    Conventions: OpenCV camera-from-world; K in pixels of an ``(H, W)`` image (only fx, fy are
    used; the principal point is implied at the image centre).
    """
    if extrinsics.shape[-2:] not in ((3, 4), (4, 4)) or intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"need extrinsics (..., 3|4, 4) and intrinsics (..., 3, 3), got {tuple(extrinsics.shape)}, {tuple(intrinsics.shape)}")
    H, W = image_size_hw
    T = extrinsics[..., :3, 3]
    q = mat_to_quat(extrinsics[..., :3, :3])
    fov_h = 2 * torch.atan((H / 2.0) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((W / 2.0) / intrinsics[..., 0, 0])
    return torch.cat([T, q, fov_h[..., None], fov_w[..., None]], dim=-1)


def closed_form_inverse_se3(T: Tensor) -> Tensor:
    """(..., 3|4, 4) rigid transforms -> (..., 4, 4) inverses ``[R^T | -R^T t]``.

    Conventions: rigid ``[R | t]`` with orthonormal ``R`` (either direction: camera-from-world in,
    world-from-camera out, or the reverse).
    """
    if T.ndim < 2 or tuple(T.shape[-2:]) not in ((3, 4), (4, 4)):
        raise ValueError(f"T must have shape (..., 3|4, 4), got {tuple(T.shape)}")
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros(T.shape[:-2] + (4, 4), dtype=T.dtype, device=T.device)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return out


def unproject_depth_map_to_point_map(depth: Tensor, extrinsics: Tensor, intrinsics: Tensor) -> Tensor:
    """Lift depth maps to world points.

    Parameters
    ----------
    depth : (S, H, W) or (S, H, W, 1) z-depth
    extrinsics : (S, 3|4, 4) camera-from-world
    intrinsics : (S, 3, 3)

    Returns
    -------
    (S, H, W, 3) world points (computed in float64, returned in ``depth.dtype``).

    Conventions: integer pixel centres u = 0..W-1, v = 0..H-1 (no +0.5), as VGGT.
    """
    if depth.ndim == 4 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 3:
        raise ValueError(f"depth must be (S, H, W) or (S, H, W, 1), got {tuple(depth.shape)}")
    S, H, W = depth.shape
    if extrinsics.ndim != 3 or extrinsics.shape[0] != S or tuple(extrinsics.shape[-2:]) not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsics must have shape ({S}, 3|4, 4), got {tuple(extrinsics.shape)}")
    if tuple(intrinsics.shape) != (S, 3, 3):
        raise ValueError(f"intrinsics must have shape ({S}, 3, 3), got {tuple(intrinsics.shape)}")
    d = depth.double()
    K = intrinsics.double()
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64, device=d.device), torch.arange(W, dtype=torch.float64, device=d.device), indexing="ij")
    x = (u[None] - K[:, 0, 2, None, None]) * d / K[:, 0, 0, None, None]
    y = (v[None] - K[:, 1, 2, None, None]) * d / K[:, 1, 1, None, None]
    pc = torch.stack([x, y, d], dim=-1)
    c2w = closed_form_inverse_se3(extrinsics.double())
    pw = pc @ c2w[:, None, :3, :3].transpose(-1, -2) + c2w[:, None, None, :3, 3]
    return pw.to(depth.dtype)
