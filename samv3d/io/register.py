"""Registering depth into the colour image when colour and depth come from two cameras.

Raw Kinect / RealSense captures, 7-Scenes and ScanNet store depth in the depth (IR) camera's
image: a pixel of the depth map is not the same scene point as that pixel of the colour image.
:func:`register_depth` forward-warps a depth map into the colour camera with a z-buffer, so that
a mask drawn on the colour image (SAM-V, labels) is lifted through the depth that belongs to it.

Conventions (those of :mod:`samv3d.scene`): integer pixel coordinates are pixel centres; K in
pixels; ``color_from_depth`` is the rigid 4x4 OpenCV transform ``x_color = R x_depth + t`` between
the two cameras' frames (metres); depth is z along each camera's own optical axis, 0 = invalid.
"""

from __future__ import annotations

import math

import numpy as np

from samv3d.jit import HAVE_NUMBA, njit
from samv3d.scene import DepthSensor, check_shape

__all__ = ["register_depth", "register_depth_stack", "depth_edges", "edge_distance"]


def register_depth(
    depth: np.ndarray,
    K_depth: np.ndarray,
    K_color: np.ndarray,
    color_from_depth: np.ndarray,
    color_size: tuple[int, int],
    kernel: bool = True,
) -> np.ndarray:
    """Depth seen by the colour camera: a z-buffered forward warp of ``depth``.

    Parameters
    ----------
    depth : (Hd, Wd) float depth of the depth camera, metres (0 / non-finite = invalid)
    K_depth, K_color : (3, 3) intrinsics of the depth and colour cameras
    color_from_depth : (4, 4) rigid transform from depth-camera to colour-camera coordinates
    color_size : (H, W) of the colour image
    kernel : lift the valid pixels and splat with numba kernels where numba imports (the same
        bits as the numpy path, ``kernel=False``)

    Returns
    -------
    (H, W) float32 depth along the colour camera's optical axis; 0 where no depth pixel lands.

    Each depth pixel is lifted at its centre, moved into the colour camera and splatted over
    the ``f x f`` colour pixels its footprint covers (``f`` from the ratio of the two pixel
    footprints, at least 2 so that sub-pixel shifts leave no cracks); where several land on one
    colour pixel the nearest wins (z-buffer). Disoccluded regions (seen by the colour camera,
    hidden from the depth camera) stay 0, as they should.
    """
    d = np.asarray(depth, dtype=np.float64)
    check_shape("depth", d, (None, None))
    Kd = np.asarray(K_depth, dtype=np.float64)
    Kc = np.asarray(K_color, dtype=np.float64)
    T = np.asarray(color_from_depth, dtype=np.float64)
    check_shape("K_depth", Kd, (3, 3))
    check_shape("K_color", Kc, (3, 3))
    check_shape("color_from_depth", T, (4, 4))
    H, W = (int(s) for s in color_size)
    fast = HAVE_NUMBA and kernel
    if fast:
        z, xyz = _lift_valid(d, Kd)
    else:
        v, u = np.nonzero(np.isfinite(d) & (d > 0))
        z = d[v, u]
        # lift at pixel centres (skew allowed), into the colour camera, project
        y = (v - Kd[1, 2]) / Kd[1, 1]
        x = (u - Kd[0, 2] - Kd[0, 1] * y) / Kd[0, 0]
        xyz = np.stack([x * z, y * z, z], axis=1)
    P = xyz @ T[:3, :3].T + T[:3, 3]  # (numpy's matmul in both paths: the same bits)
    if fast:
        vc, uc, zc, ratio = _project_front(P, z, Kc, Kc[0, 0] / Kd[0, 0])
    else:
        zc = P[:, 2]
        front = zc > 1e-9
        P, zc = P[front], zc[front]
        uc = (Kc[0, 0] * P[:, 0] + Kc[0, 1] * P[:, 1]) / zc + Kc[0, 2]
        vc = Kc[1, 1] * P[:, 1] / zc + Kc[1, 2]
        ratio = Kc[0, 0] / Kd[0, 0] * z[front] / zc
    # footprint of one depth pixel in colour pixels (same depth: ratio of focal lengths, and
    # of depths for the shift along the axis); median over the points is enough
    s = float(np.median(ratio)) if len(zc) else 1.0
    f = max(2, int(math.ceil(s - 1e-6)))
    out = np.full(H * W, np.inf, dtype=np.float64)
    # splat offsets: a block of f x f around the landing point, spanning the footprint
    offs = (np.arange(f) - (f - 1) / 2.0) * (s / f)
    if fast:
        _splat_min(vc, uc, zc, offs, H, W, out)
    else:
        for oy in offs:
            vi = np.rint(vc + oy).astype(np.int64)
            okv = (vi >= 0) & (vi < H)
            for ox in offs:
                ui = np.rint(uc + ox).astype(np.int64)
                ok = okv & (ui >= 0) & (ui < W)
                np.minimum.at(out, vi[ok] * W + ui[ok], zc[ok])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(H, W).astype(np.float32)


@njit
def _lift_valid(d, Kd):
    """The valid pixels' depths (row-major order) and camera-frame points, as the numpy path
    computes them: ``y = (v - cy) / fy``, ``x = (u - cx - s y) / fx``, ``(x z, y z, z)``."""
    H, W = d.shape
    n = 0
    for v in range(H):
        for u in range(W):
            if np.isfinite(d[v, u]) and d[v, u] > 0:
                n += 1
    z = np.empty(n, np.float64)
    xyz = np.empty((n, 3), np.float64)
    i = 0
    for v in range(H):
        y = (v - Kd[1, 2]) / Kd[1, 1]
        for u in range(W):
            dz = d[v, u]
            if np.isfinite(dz) and dz > 0:
                x = ((u - Kd[0, 2]) - Kd[0, 1] * y) / Kd[0, 0]
                z[i] = dz
                xyz[i, 0] = x * dz
                xyz[i, 1] = y * dz
                xyz[i, 2] = dz
                i += 1
    return z, xyz


@njit
def _project_front(P, z, Kc, fr):
    """The points in front of the colour camera (``z > 1e-9``), in order: their colour pixel
    ``(vc, uc)``, depth ``zc`` and footprint ratio ``fr * z / zc``, as the numpy path computes
    them."""
    n = 0
    for i in range(len(P)):
        if P[i, 2] > 1e-9:
            n += 1
    vc = np.empty(n, np.float64)
    uc = np.empty(n, np.float64)
    zc = np.empty(n, np.float64)
    ratio = np.empty(n, np.float64)
    j = 0
    for i in range(len(P)):
        c = P[i, 2]
        if c > 1e-9:
            uc[j] = (Kc[0, 0] * P[i, 0] + Kc[0, 1] * P[i, 1]) / c + Kc[0, 2]
            vc[j] = Kc[1, 1] * P[i, 1] / c + Kc[1, 2]
            zc[j] = c
            ratio[j] = fr * z[i] / c
            j += 1
    return vc, uc, zc, ratio


@njit
def _splat_min(vc, uc, zc, offs, H, W, out):
    """``out[v * W + u] = min(out, zc)`` over the ``len(offs)**2`` splat offsets of each point
    (pixel ``(rint(uc + ox), rint(vc + oy))`` when inside): the numpy path's ``np.minimum.at``
    (a minimum does not depend on the order)."""
    for i in range(len(zc)):
        for a in range(len(offs)):
            fv = np.rint(vc[i] + offs[a])
            if not (fv >= 0 and fv < H):
                continue
            vi = np.int64(fv)
            for b in range(len(offs)):
                fu = np.rint(uc[i] + offs[b])
                if not (fu >= 0 and fu < W):
                    continue
                k = vi * W + np.int64(fu)
                if zc[i] < out[k]:
                    out[k] = zc[i]


def register_depth_stack(depths, sensor: DepthSensor, K_color: np.ndarray, color_size: tuple[int, int]) -> np.ndarray:
    """:func:`register_depth` of each (Hd, Wd) map of ``depths`` -> (N, H, W) float32.

    ``K_color`` is (3, 3) shared or (N, 3, 3) per frame."""
    Kc = np.asarray(K_color, dtype=np.float64)
    n = len(depths)
    out = np.zeros((n, int(color_size[0]), int(color_size[1])), np.float32)
    for i in range(n):
        out[i] = register_depth(depths[i], sensor.K, Kc if Kc.ndim == 2 else Kc[i], sensor.color_from_depth, color_size)
    return out


def depth_edges(depth: np.ndarray, rel_step: float = 0.05) -> np.ndarray:
    """(H, W) bool: pixels on a depth discontinuity (a 4-neighbour whose depth differs by more
    than ``rel_step`` of the nearer one, or a valid pixel next to an invalid one is *not* an
    edge: holes are not object outlines). Only the nearer side of a step is marked, the side
    that belongs to the occluding object's outline."""
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    e = np.zeros(d.shape, bool)
    for axis in (0, 1):
        a = np.take(d, np.arange(d.shape[axis] - 1), axis=axis)
        b = np.take(d, np.arange(1, d.shape[axis]), axis=axis)
        va = np.take(valid, np.arange(d.shape[axis] - 1), axis=axis)
        vb = np.take(valid, np.arange(1, d.shape[axis]), axis=axis)
        with np.errstate(invalid="ignore"):
            step = va & vb & (np.abs(a - b) > rel_step * np.minimum(a, b))
        near_a = step & (a < b)
        near_b = step & (b < a)
        sl_a = [slice(None)] * 2
        sl_b = [slice(None)] * 2
        sl_a[axis] = slice(0, d.shape[axis] - 1)
        sl_b[axis] = slice(1, d.shape[axis])
        e[tuple(sl_a)] |= near_a
        e[tuple(sl_b)] |= near_b
    return e


def edge_distance(depth: np.ndarray, rgb: np.ndarray, max_px: float = 20.0, canny: tuple[int, int] = (50, 150)) -> tuple[float, int]:
    """Mean distance (pixels) from the depth edges of ``depth`` to the nearest colour edge of
    ``rgb`` (Canny), distances capped at ``max_px``; and the number of depth-edge pixels.

    A measure of how well depth is registered to colour: 0 when every depth outline lies on a
    colour outline."""
    import cv2

    grey = cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    ce = cv2.Canny(cv2.GaussianBlur(grey, (5, 5), 1.0), *canny) > 0
    if not ce.any():
        return float("nan"), 0
    dist = cv2.distanceTransform((~ce).astype(np.uint8), cv2.DIST_L2, 5)
    de = depth_edges(depth)
    n = int(de.sum())
    if n == 0:
        return float("nan"), 0
    return float(np.minimum(dist[de], max_px).mean()), n
