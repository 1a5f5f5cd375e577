"""Compiled kernels of the consistency checks (``mapping.consistency``), numba through
``samv3d.jit.njit`` (plain Python, the same arithmetic, without numba).

- :func:`lift_frame`: a frame's depth lifted to world points, bit for bit what
  ``Cameras.unproject_depth`` gives (the same float64 operations in the same order:
  ``((R[i, 0] xn + R[i, 1] yn) + R[i, 2]) z + t[i]``), in one pass instead of numpy's dozen;
- :func:`crop_voxel_keys`: the sorted unique packed voxel keys of a mask crop's lifted pixels
  (``np.unique(_pack(np.floor(p / voxel)))`` of the finite ones);
- :func:`mask_overlap`: a mask crop against a frame's projection labels: its pixel count, the
  pixels its own object's projection covers, per other object the pixels its projection covers,
  and the mask's finite lifted points in raster order, in one pass over the crop.

Each result depends on its inputs alone; nothing here is threaded.
"""

from __future__ import annotations

import numpy as np

from samv3d.camera import RayTables
from samv3d.jit import HAVE_NUMBA, njit

__all__ = ["lift_frame", "crop_voxel_keys", "mask_overlap"]

_OFF = 1 << 20
_LIM = 1 << 21


@njit
def _lift(depth, xn, yn, R, t, out):
    H, W = depth.shape
    nan = np.nan
    for v in range(H):
        for u in range(W):
            d = np.float64(depth[v, u])
            if not (np.isfinite(d) and d > 0):
                out[v, u, 0] = nan
                out[v, u, 1] = nan
                out[v, u, 2] = nan
                continue
            for i in range(3):
                ray = R[i, 0] * xn[u] + R[i, 1] * yn[v]
                ray = ray + R[i, 2]
                out[v, u, i] = ray * d + t[i]
    return out


_TABLES = RayTables()


def lift_frame(cameras, depth: np.ndarray, frame: int) -> np.ndarray:
    """(H, W, 3) float64 world points of ``depth`` (H, W) seen from ``frame`` (NaN where the
    depth is 0 or not finite); equals ``cameras.unproject_depth(depth, frame)`` bit for bit."""
    K = cameras.K[frame]
    H, W = (int(x) for x in cameras.sizes[frame])
    d = np.asarray(depth)
    r = _TABLES.rays(K, H, W) if HAVE_NUMBA and d.shape == (H, W) and d.dtype in (np.float32, np.float64) else None
    if r is None:  # skewed intrinsics, an odd depth array, or no numba: the reference
        return cameras.unproject_depth(depth, frame)
    wfc = cameras.world_from_cam[frame]
    R = np.ascontiguousarray(wfc[:3, :3], dtype=np.float64)
    t = np.ascontiguousarray(wfc[:3, 3], dtype=np.float64)
    return _lift(np.ascontiguousarray(d), r[0], r[1], R, t, np.empty((H, W, 3), np.float64))


@njit
def _crop_keys(pw, y0, x0, crop, voxel):
    h, w = crop.shape
    keys = np.empty(h * w, np.int64)
    n = 0
    bad = False
    for v in range(h):
        for u in range(w):
            if not crop[v, u]:
                continue
            px = pw[y0 + v, x0 + u, 0]
            if not np.isfinite(px):
                continue
            gx = np.int64(np.floor(px / voxel)) + _OFF
            gy = np.int64(np.floor(pw[y0 + v, x0 + u, 1] / voxel)) + _OFF
            gz = np.int64(np.floor(pw[y0 + v, x0 + u, 2] / voxel)) + _OFF
            if gx < 0 or gx >= _LIM or gy < 0 or gy >= _LIM or gz < 0 or gz >= _LIM:
                bad = True
            keys[n] = (gx << 42) | (gy << 21) | gz
            n += 1
    k = np.sort(keys[:n])
    m = 0
    for i in range(n):
        if i == 0 or k[i] != k[i - 1]:
            k[m] = k[i]
            m += 1
    return k[:m].copy(), bad


def crop_voxel_keys(pw: np.ndarray, y0: int, x0: int, crop: np.ndarray, voxel: float) -> np.ndarray:
    """Sorted unique packed voxel keys (21 bits per axis, offset 2**20) of the finite world
    points ``pw[y0:y0 + h, x0:x0 + w][crop]``; ``ValueError`` when one lies outside the 2**21
    voxels per axis the keys can hold."""
    if not HAVE_NUMBA:  # the numpy reference
        h, w = crop.shape
        pts = pw[y0 : y0 + h, x0 : x0 + w][crop]
        g = np.floor(pts[np.isfinite(pts[:, 0])] / voxel).astype(np.int64) + _OFF
        if len(g) and (g.min() < 0 or g.max() >= _LIM):
            raise ValueError("consistency: points span more than 2^21 voxels per axis; use a larger voxel size")
        return np.unique((g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2])
    keys, bad = _crop_keys(pw, int(y0), int(x0), np.ascontiguousarray(crop, dtype=np.bool_), float(voxel))
    if bad:
        raise ValueError("consistency: points span more than 2^21 voxels per axis; use a larger voxel size")
    return keys


@njit
def _overlap(pw, proj, y0, x0, crop, oid, n_lab):
    h, w = crop.shape
    cnt = np.zeros(n_lab, np.int64)
    pts = np.empty((h * w, 3), np.float64)
    m = 0
    inter = 0
    k = 0
    for v in range(h):
        for u in range(w):
            if not crop[v, u]:
                continue
            y = y0 + v
            x = x0 + u
            m += 1
            lab = proj[y, x]
            if lab == oid:
                inter += 1
            elif lab > 0:
                cnt[lab] += 1
            px = pw[y, x, 0]
            if np.isfinite(px):
                pts[k, 0] = px
                pts[k, 1] = pw[y, x, 1]
                pts[k, 2] = pw[y, x, 2]
                k += 1
    return m, inter, cnt, pts[:k].copy()


def mask_overlap(pw: np.ndarray, proj: np.ndarray, y0: int, x0: int, crop: np.ndarray, oid: int, n_lab: int):
    """``(mask_px, inter, others, points)`` of the mask ``crop`` placed at ``(y0, x0)`` in a frame
    whose projection labels are ``proj`` (H, W) (values in ``[0, n_lab)``) and lifted points
    ``pw`` (H, W, 3): its pixel count, its pixels labelled ``oid``, ``others`` (n_lab,) int64
    the count of its pixels per other label > 0, and its pixels' points whose x is finite, in
    raster order (what ``np.nonzero`` of the crop indexes)."""
    if not HAVE_NUMBA:  # the numpy reference
        h, w = crop.shape
        vv, uu = np.nonzero(crop)
        lab = proj[vv + y0, uu + x0]
        others = lab[(lab > 0) & (lab != oid)]
        pts = pw[vv + y0, uu + x0]
        return (len(vv), int((lab == oid).sum()), np.bincount(others, minlength=n_lab).astype(np.int64),
                pts[np.isfinite(pts[:, 0])])
    m, inter, cnt, pts = _overlap(pw, np.ascontiguousarray(proj), int(y0), int(x0), np.ascontiguousarray(crop, dtype=np.bool_),
                                  int(oid), int(n_lab))
    return int(m), int(inter), cnt, pts
