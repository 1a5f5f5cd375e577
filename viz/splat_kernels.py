"""Compiled kernels of the point splatter (numba, optional): projection with culling, and the
z-buffered splat itself.

Each kernel does the arithmetic of its numpy reference in :mod:`viz.splat` and
:func:`samv3d.camera.project` in the same order (float64, no fused multiply-adds, no
reassociation), so the two give the same bits (tested in ``tests/viz/test_viz_splat_kernels.py``).
The kernels are serial: results do not depend on the number of threads. ``available()`` says
whether numba imports; without it :mod:`viz.splat` takes the numpy path.

Conventions: as :mod:`viz.splat` (OpenCV camera-from-world, ``K`` in pixels, integer pixel
centres, depth = camera z).
"""

from __future__ import annotations

import numpy as np

from samv3d.jit import HAVE_NUMBA as _HAVE
from samv3d.jit import njit as _njit

__all__ = ["available", "project_cull", "splat_keys", "landing_pixels", "compose", "edge_takes", "see_through_fill",
           "outline_counts", "fill_from_labels"]


def available() -> bool:
    """True when numba imports."""
    return _HAVE


@_njit
def _project_cull(P, K, T, W, H, pad, only):
    M = P.shape[0]
    keep = np.empty(M, np.int64)
    uv = np.empty((M, 2), np.float64)
    zz = np.empty(M, np.float64)
    n = 0
    sub = len(only) > 0
    for i in range(M):
        if sub and not only[i]:
            continue
        X = np.float64(P[i, 0])
        Y = np.float64(P[i, 1])
        Z = np.float64(P[i, 2])
        zc = T[2, 0] * X + T[2, 1] * Y + T[2, 2] * Z + T[2, 3]
        if not (zc > 0.0 and np.isfinite(zc)):
            continue
        xc = T[0, 0] * X + T[0, 1] * Y + T[0, 2] * Z + T[0, 3]
        yc = T[1, 0] * X + T[1, 1] * Y + T[1, 2] * Z + T[1, 3]
        xn = xc / zc
        yn = yc / zc
        u = K[0, 0] * xn + K[0, 1] * yn + K[0, 2]
        v = K[1, 1] * yn + K[1, 2]
        if u > -pad and u < W + pad and v > -pad and v < H + pad:
            keep[n] = i
            uv[n, 0] = u
            uv[n, 1] = v
            zz[n] = zc
            n += 1
    return keep[:n], uv[:n], zz[:n]


def project_cull(xyz: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int], pad: float,
                 only: np.ndarray | None = None):
    """``(keep, uv, z)``: the indices (ascending) of the points in front of a pinhole camera
    (``0 < z``, finite) that project within ``pad`` pixels of the image (``-pad < u < W + pad``,
    likewise ``v``), with their pixel coordinates and depths, as
    :func:`samv3d.camera.project` computes them (same bits). ``only``: (M,) bool, the points
    to look at (None: all); the others are never kept."""
    H, W = (int(s) for s in size)
    P = np.asarray(xyz)
    if P.dtype not in (np.float32, np.float64):
        P = P.astype(np.float64)
    sel = np.zeros(0, np.bool_) if only is None else np.ascontiguousarray(only, dtype=np.bool_)
    if only is not None and len(sel) != len(P):
        raise ValueError(f"only has {len(sel)} entries for {len(P)} points")
    return _project_cull(np.ascontiguousarray(P), np.ascontiguousarray(K, dtype=np.float64),
                         np.ascontiguousarray(cam_from_world, dtype=np.float64), float(W), float(H), float(pad), sel)


@_njit
def _extents(uv, z, side, scalar, footprint, H, W, near, max_splat):
    """Per point: (ok, x0, y0, wx, wy) as :func:`viz.splat.splat` computes them."""
    n = z.shape[0]
    ok = np.zeros(n, np.bool_)
    x0s = np.empty(n, np.int64)
    y0s = np.empty(n, np.int64)
    wxs = np.empty(n, np.int64)
    wys = np.empty(n, np.int64)
    for i in range(n):
        u = uv[i, 0]
        v = uv[i, 1]
        cx = np.floor(u + 0.5)
        cy = np.floor(v + 0.5)
        s = side[0] if scalar else side[i]
        if footprint:
            s = max_splat if s > max_splat else s  # np.minimum: NaN stays NaN
            x0 = np.ceil(u - 0.5 * s)
            y0 = np.ceil(v - 0.5 * s)
            x1 = np.floor(u + 0.5 * s)
            y1 = np.floor(v + 0.5 * s)
            if not (x1 >= x0):
                x0 = cx
                wx = 1.0
            else:
                wx = x1 - x0 + 1
            if not (y1 >= y0):
                y0 = cy
                wy = 1.0
            else:
                wy = y1 - y0 + 1
        else:
            kk = np.int64(s)
            kk = max_splat if kk > max_splat else kk
            x0 = cx - (kk // 2)
            y0 = cy - (kk // 2)
            wx = np.float64(kk)
            wy = np.float64(kk)
        zi = z[i]
        if not (zi > near and np.isfinite(zi) and np.isfinite(x0) and np.isfinite(y0) and np.isfinite(wx) and np.isfinite(wy)):
            continue
        if not (x0 + wx > 0 and x0 < W and y0 + wy > 0 and y0 < H):
            continue
        ok[i] = True
        x0s[i] = np.int64(x0)
        y0s[i] = np.int64(y0)
        wxs[i] = np.int64(wx)
        wys[i] = np.int64(wy)
    return ok, x0s, y0s, wxs, wys


@_njit
def _scatter(uv, z, ok, x0s, y0s, wxs, wys, H, W, ibits, footprint):
    n = z.shape[0]
    empty = np.iinfo(np.int64).max
    zmin = np.inf
    zmax = -np.inf
    r = 0
    cnt = 0
    for i in range(n):
        if ok[i]:
            cnt += 1
            zmin = min(zmin, z[i])
            zmax = max(zmax, z[i])
            r = max(r, wxs[i], wys[i])
    out = np.full((H, W), -1, np.int64)
    if cnt == 0:
        return out
    zbits = 62 - ibits
    scale = (2.0 ** zbits - 1) / (zmax - zmin) if zmax > zmin else 0.0
    Wp = W + 2 * r
    Hp = H + 2 * r
    buf = np.full(Wp * Hp, empty, np.int64)
    keys = np.empty(n, np.int64)
    base = np.empty(n, np.int64)
    for i in range(n):
        if ok[i]:
            keys[i] = (np.int64((z[i] - zmin) * scale) << ibits) | i
            x0 = min(max(x0s[i], -r), W)
            y0 = min(max(y0s[i], -r), H)
            base[i] = (y0 + r) * Wp + (x0 + r)
    if not footprint and r > 1:
        # fixed sizes: the nearest point per centre pixel hides the others (see splat)
        for i in range(n):
            if ok[i]:
                c = (np.int64(np.floor(uv[i, 1] + 0.5)) + r) * Wp + (np.int64(np.floor(uv[i, 0] + 0.5)) + r)
                if keys[i] < buf[c]:
                    buf[c] = keys[i]
        for i in range(n):
            if ok[i]:
                c = (np.int64(np.floor(uv[i, 1] + 0.5)) + r) * Wp + (np.int64(np.floor(uv[i, 0] + 0.5)) + r)
                if buf[c] != keys[i]:
                    ok[i] = False
        buf[:] = empty
    for i in range(n):
        if not ok[i]:
            continue
        k = keys[i]
        b = base[i]
        for dy in range(wys[i]):
            row = b + dy * Wp
            for dx in range(wxs[i]):
                if k < buf[row + dx]:
                    buf[row + dx] = k
    mask = (np.int64(1) << ibits) - 1
    for y in range(H):
        row = (y + r) * Wp + r
        for x in range(W):
            k = buf[row + x]
            if k != empty:
                out[y, x] = k & mask
    return out


def splat_keys(uv: np.ndarray, z: np.ndarray, size: tuple[int, int], side, footprint: bool, near: float, max_splat: int,
               ibits: int) -> np.ndarray:
    """The index image of :func:`viz.splat.splat` (same bits): ``side`` is the footprint (float)
    with ``footprint``, else ``k`` (int, checked >= 1 by the caller), a scalar or one per point."""
    H, W = (int(s) for s in size)
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    z = np.ascontiguousarray(z, dtype=np.float64)
    s = np.asarray(side, dtype=np.float64 if footprint else np.int64)
    scalar = s.ndim == 0 or s.size == 1
    s = np.ascontiguousarray(s.reshape(-1)[:1] if scalar else s.reshape(-1))
    ok, x0, y0, wx, wy = _extents(uv, z, s, scalar, footprint, H, W, float(near), int(max_splat))
    return _scatter(uv, z, ok, x0, y0, wx, wy, H, W, int(ibits), footprint)


@_njit
def _landing(uv, z, D, abs_tol, rel_tol, land):
    H, W = D.shape
    for i in range(len(z)):
        zi = z[i]
        cx = np.floor(uv[i, 0] + 0.5)
        cy = np.floor(uv[i, 1] + 0.5)
        if not (np.isfinite(zi) and cx >= 0 and cx < W and cy >= 0 and cy < H):
            continue
        y = np.int64(cy)
        x = np.int64(cx)
        if np.abs(zi - D[y, x]) <= abs_tol + rel_tol * np.abs(zi):
            land[y, x] = True
    return land


def landing_pixels(uv: np.ndarray, z: np.ndarray, D: np.ndarray, abs_tol: float, rel_tol: float) -> np.ndarray:
    """:func:`viz.splat._landing_pixels` in one pass over the points (same answers)."""
    D = np.ascontiguousarray(D, dtype=np.float64)
    land = np.zeros(D.shape, dtype=np.bool_)
    return _landing(np.ascontiguousarray(uv, dtype=np.float64), np.ascontiguousarray(z, dtype=np.float64), D,
                    float(abs_tol), float(rel_tol), land)


@_njit
def _compose(index, keep, colors, ids, z, bg, rgb, id_img, depth):
    H, W = index.shape
    for y in range(H):
        for x in range(W):
            i = index[y, x]
            if i < 0:
                rgb[y, x, 0] = bg[0]
                rgb[y, x, 1] = bg[1]
                rgb[y, x, 2] = bg[2]
                continue
            s = keep[i] if len(keep) else i
            rgb[y, x, 0] = colors[s, 0]
            rgb[y, x, 1] = colors[s, 1]
            rgb[y, x, 2] = colors[s, 2]
            id_img[y, x] = ids[s] if len(ids) else -1
            depth[y, x] = np.float32(z[i])


def compose(index: np.ndarray, keep, colors: np.ndarray, ids, z: np.ndarray, background) -> tuple:
    """The render's (rgb, ids, depth) images from a splat index image, as
    :func:`viz.splat.render_points` composes them (``keep``: the kept points' indices in the
    whole cloud, None = all; ``ids`` None: -1 where drawn; depth float32, 0 where empty)."""
    H, W = index.shape
    rgb = np.empty((H, W, 3), np.uint8)
    id_img = np.zeros((H, W), np.int32)
    depth = np.zeros((H, W), np.float32)
    kp = np.zeros(0, np.int64) if keep is None else np.ascontiguousarray(keep, dtype=np.int64)
    ii = np.zeros(0, np.int32) if ids is None else np.asarray(ids)
    _compose(np.ascontiguousarray(index, dtype=np.int64), kp, np.ascontiguousarray(colors), ii,
             np.ascontiguousarray(z), np.asarray(background, dtype=np.uint8), rgb, id_img, depth)
    return rgb, id_img, depth


@_njit
def _edge_takes(index, D, tol, edge, take):
    H, W = index.shape
    thr_add = np.float32(tol)
    for y in range(H):
        for x in range(W):
            if index[y, x] < 0:
                continue
            thr = D[y, x] + thr_add
            best = np.float32(np.inf)
            t = np.int64(-1)
            e = False
            for k in range(4):
                ey = -1 if k == 0 else (1 if k == 1 else 0)
                ex = 0 if k < 2 else (-1 if k == 2 else 1)
                y1 = y + ey
                x1 = x + ex
                inside1 = y1 >= 0 and y1 < H and x1 >= 0 and x1 < W
                nd = D[y1, x1] if inside1 else np.float32(np.inf)
                y2 = y + 2 * ey
                x2 = x + 2 * ex
                nd2 = D[y2, x2] if (y2 >= 0 and y2 < H and x2 >= 0 and x2 < W) else np.float32(np.inf)
                if nd > thr and nd2 > thr:
                    e = True
                    if nd < best:
                        best = nd
                        t = index[y1, x1] if inside1 else -1
            edge[y, x] = e
            take[y, x] = t
    return edge, take


def edge_takes(index: np.ndarray, D: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`viz.splat.trim_edges`' per-pixel test on the drawn pixels: ``edge`` (a 4-neighbour
    and the pixel beyond it lie farther than ``D + float32(tol)``, float32 as the numpy path) and
    ``take``, the nearest such neighbour's point (-1: outside the image or empty); both as the
    numpy path has them at drawn pixels (undrawn pixels: False / -1)."""
    H, W = index.shape
    edge = np.zeros((H, W), np.bool_)
    take = np.full((H, W), -1, np.int64)
    return _edge_takes(np.ascontiguousarray(index, dtype=np.int64), np.ascontiguousarray(D, dtype=np.float32), float(tol),
                       edge, take)


@_njit
def _see_through(index, zz, min_nb, tol, out):
    H, W = index.shape
    M = zz.shape[0]
    inf32 = np.float32(np.inf)
    # the drawn depths as float32 (inf: empty), padded by one pixel of inf
    D = np.full((H + 2, W + 2), inf32, np.float32)
    for y in range(H):
        for x in range(W):
            i = index[y, x]
            if i >= M:
                return -1
            if i >= 0:
                D[y + 1, x + 1] = np.float32(zz[i])
    n = 0
    for y in range(H):
        for x in range(W):
            thr = D[y + 1, x + 1] - tol
            c = (np.int64(D[y, x] < thr) + np.int64(D[y, x + 1] < thr) + np.int64(D[y, x + 2] < thr)
                 + np.int64(D[y + 1, x] < thr) + np.int64(D[y + 1, x + 2] < thr)
                 + np.int64(D[y + 2, x] < thr) + np.int64(D[y + 2, x + 1] < thr) + np.int64(D[y + 2, x + 2] < thr))
            if c < min_nb:
                continue
            # np.argmin over the 8 neighbours' float64 depths (inf: empty or outside), raster
            # order: the first minimum, or the first NaN
            best = np.int64(-1)
            bz = np.inf
            for k in range(8):
                yy = y + (k // 3 if k < 4 else (k + 1) // 3) - 1
                xx = x + (k % 3 if k < 4 else (k + 1) % 3) - 1
                j = index[yy, xx] if (yy >= 0 and yy < H and xx >= 0 and xx < W) else np.int64(-1)
                v = zz[j] if j >= 0 else np.inf
                if k == 0:
                    best = j
                    bz = v
                    if np.isnan(v):
                        break
                elif np.isnan(v):
                    best = j
                    break
                elif v < bz:
                    best = j
                    bz = v
            out[y, x] = best
            n += 1
    return n


def see_through_fill(index: np.ndarray, z: np.ndarray, min_neighbours: int, tol: float):
    """:func:`viz.splat.fill_pinholes` with ``tol`` in one pass: ``(out, changed)``, ``out`` the
    filled copy of ``index`` (``changed`` pixels taken), or ``(None, 0)`` when an index lies past
    ``z`` (the numpy path raises for it)."""
    idx = np.ascontiguousarray(index, dtype=np.int64)
    out = idx.copy()
    n = _see_through(idx, np.ascontiguousarray(z, dtype=np.float64), int(min_neighbours), np.float32(tol), out)
    return (None, 0) if n < 0 else (out, int(n))


@_njit
def _outline(lab, cand, D, tol, tot, near):
    H, W = lab.shape
    for y in range(H):
        for x in range(W):
            lp = lab[y, x]
            if lp <= 0:
                continue
            thr = D[y, x] - tol
            for k in range(4):
                yy = y + (-1 if k == 0 else (1 if k == 1 else 0))
                xx = x + (0 if k < 2 else (-1 if k == 2 else 1))
                if yy < 0 or yy >= H or xx < 0 or xx >= W or cand[yy, xx]:
                    continue
                tot[lp] += 1
                if D[yy, xx] < thr:
                    near[lp] += 1
    return tot, near


def outline_counts(lab: np.ndarray, cand: np.ndarray, D: np.ndarray, tol: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(tot, near)`` of :func:`viz.splat._enclosed`: per component of ``lab`` (int, 0 = none),
    its outline pairs (a pixel and a 4-neighbour off ``cand``) and those whose outside pixel is
    nearer (``D`` float32) by more than ``float32(tol)``."""
    tot = np.zeros(n, np.int64)
    near = np.zeros(n, np.int64)
    return _outline(np.ascontiguousarray(lab), np.ascontiguousarray(cand, dtype=np.bool_),
                    np.ascontiguousarray(D, dtype=np.float32), np.float32(tol), tot, near)


@_njit
def _fill_from(index, fill, nl, out):
    H, W = index.shape
    m = 0
    for y in range(H):
        for x in range(W):
            if nl[y, x] > m:
                m = nl[y, x]
    src = np.zeros(m + 1, np.int64)
    for y in range(H):
        for x in range(W):
            if not fill[y, x]:
                src[nl[y, x]] = index[y, x]
    for y in range(H):
        for x in range(W):
            if fill[y, x]:
                out[y, x] = src[nl[y, x]]
    return out


def fill_from_labels(index: np.ndarray, fill: np.ndarray, nl: np.ndarray) -> np.ndarray:
    """:func:`viz.splat.close_holes`' last step: a copy of ``index`` whose ``fill`` pixels take
    the point of the pixel off ``fill`` that shares their label in ``nl`` (the distance
    transform's nearest-zero-pixel labels)."""
    idx = np.ascontiguousarray(index, dtype=np.int64)
    return _fill_from(idx, np.ascontiguousarray(fill, dtype=np.bool_), np.ascontiguousarray(nl), idx.copy())
