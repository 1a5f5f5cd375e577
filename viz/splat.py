"""The default renderer: a z-buffered point splatter in numpy.

Points are projected and each one covers a square of pixels (k x k for a fixed size, or its
voxel's projected square ``f * voxel / z`` at sub-pixel accuracy); the nearest point wins each
pixel. With voxel footprints, pinholes and small enclosed holes are closed (:func:`fill_pinholes`,
:func:`close_holes`) and the halo rim that footprints add at silhouettes is taken back
(:func:`trim_edges`), so silhouettes match the ground truth at any resolution. Flat mode is
unlit and unblended, so an instance render decodes back to ids
(:func:`viz.colors.ids_from_colors`); ``mode="shaded"`` adds Lambert shading from depth-image
normals and dark silhouette edges (:func:`shade`).

Conventions: OpenCV camera-from-world, ``K`` in pixels, integer pixel centres, sizes (H, W),
depth = z along the optical axis (0 in the depth image = nothing rendered).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from samv3d.scene import Cameras, check_shape
from viz.camera import OrthoCamera
from viz.colors import BACKGROUND, UNASSIGNED, id_colors
from viz import splat_kernels as _kernels
from viz.render_common import Render, camera_at, project_view

#: use the compiled kernels (:mod:`viz.splat_kernels`) where numba imports; False: the numpy
#: reference (the same bits)
_KERNELS = True

__all__ = [
    "splat",
    "fill_pinholes",
    "close_holes",
    "trim_edges",
    "shade",
    "render_points",
    "SEE_THROUGH_VOXELS",
    "EDGE_VOXELS",
    "MIN_FOOTPRINT_PX",
]

#: Depth margin, in voxels, beyond which a drawn pixel is a farther surface showing through a
#: pinhole of a nearer one (:func:`fill_pinholes` ``tol``). Measured on synthetic scenes: 1-4 are
#: within 0.01 IoU of each other; 2 is the middle.
SEE_THROUGH_VOXELS = 2.0
#: Smallest voxel footprint side, in pixels: neighbouring voxel centroids project up to ~1.5 px
#: apart, so smaller footprints leave gaps (the halo trimming takes the extra back at
#: silhouettes). Measured, min per-object IoU vs ground-truth labels at 160x120 (footprints
#: ~1.1 px): 0.82 with none, 0.88 with 1.6, 0.84 with 2.0; no change at 320x240 and 640x480.
MIN_FOOTPRINT_PX = 1.6
#: Depth jump, in voxels, that separates two surfaces for :func:`trim_edges` (2 and 4 measured
#: alike; 4 keeps steep same-object slopes out of the test).
EDGE_VOXELS = 4.0


def _splat_sizes(cam, z: np.ndarray, point_size: int | None, voxel_size: float | None, splat_scale: float):
    """(k, footprint) for :func:`splat`: a fixed ``point_size``, else the voxel's projected side."""
    if point_size is not None:
        k = int(point_size)
        if k < 1:
            raise ValueError(f"point_size must be >= 1 pixel, got {point_size}")
        return k, None
    if voxel_size is None or not voxel_size > 0:
        return 3, None
    if isinstance(cam, OrthoCamera):
        return None, max(float(splat_scale * cam.scale * voxel_size), MIN_FOOTPRINT_PX)
    f = 0.5 * (cam.K[0, 0, 0] + cam.K[0, 1, 1])
    with np.errstate(divide="ignore"):
        return None, np.maximum(splat_scale * f * voxel_size / np.maximum(z, 1e-9), MIN_FOOTPRINT_PX)


def splat(
    uv: np.ndarray,
    z: np.ndarray,
    size: tuple[int, int],
    k: int | np.ndarray | None = 1,
    footprint: np.ndarray | float | None = None,
    near: float = 1e-6,
    max_splat: int = 15,
    index_bits: int | None = None,
) -> np.ndarray:
    """Z-buffered square splats: the index of the nearest point covering each pixel.

    Parameters
    ----------
    uv : (M, 2) float pixel coordinates (x, y)
    z : (M,) float depth (smaller = nearer); points with ``z <= near`` or non-finite are skipped
    size : (H, W)
    k : int or (M,) int, splat side in pixels: a point landing in pixel (i, j) covers columns
        ``i - k//2 .. i - k//2 + k - 1`` (rows likewise). Used when ``footprint`` is None.
    footprint : float or (M,) float, splat side in pixels at sub-pixel accuracy: a point covers
        the pixels whose centres lie in ``[u - s/2, u + s/2] x [v - s/2, v + s/2]`` (at least its
        own pixel). With ``s = f * voxel / z`` this is the voxel's projected square, so a voxelised
        surface renders hole-free without growing its silhouette.
    max_splat : cap on the side in pixels.
    index_bits : bits of the point index in the z-buffer keys (default: those of ``M - 1``); the
        depth is quantised to ``62 - index_bits`` bits. A caller that splats an order-kept subset
        of a larger cloud passes the larger cloud's, and gets the larger cloud's picture (see
        :func:`render_points`).

    Returns
    -------
    (H, W) int64 point index per pixel, -1 where no point lands. The nearest point wins; ties in
    depth go to the lower point index.

    Conventions: integer pixel centres: a point at ``u`` lands in column ``floor(u + 0.5)``.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    check_shape("uv", uv, (None, 2))
    check_shape("z", z, (len(uv),))
    H, W = (int(s) for s in size)
    M = len(uv)
    out = np.full((H, W), -1, dtype=np.int64)
    if M == 0:
        return out
    ibits = max(1, int(M - 1).bit_length()) if index_bits is None else int(index_bits)
    if (1 << ibits) < M:
        raise ValueError(f"index_bits={ibits} cannot index {M} points")
    if _KERNELS and _kernels.available():
        if footprint is None:
            kk = np.asarray(k, dtype=np.int64)
            kb = np.broadcast_to(kk, (M,))
            if kb.min() < 1:
                raise ValueError("splat sizes k must be >= 1")
            side = kk if kk.ndim == 0 else np.ascontiguousarray(kb)
        else:
            fp = np.asarray(footprint, dtype=np.float64)
            side = fp if fp.ndim == 0 else np.ascontiguousarray(np.broadcast_to(fp, (M,)))
        return _kernels.splat_keys(uv, z, (H, W), side, footprint is not None, near, max_splat, ibits)
    return _splat_numpy(uv, z, H, W, k, footprint, near, max_splat, ibits)


def _splat_numpy(uv, z, H: int, W: int, k, footprint, near: float, max_splat: int, ibits: int) -> np.ndarray:
    """:func:`splat` in numpy (the reference of :func:`viz.splat_kernels.splat_keys`)."""
    M = len(uv)
    out = np.full((H, W), -1, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        cx = np.floor(uv[:, 0] + 0.5)
        cy = np.floor(uv[:, 1] + 0.5)
        if footprint is None:
            kk = np.broadcast_to(np.asarray(k, dtype=np.int64), (M,))
            if kk.min() < 1:
                raise ValueError("splat sizes k must be >= 1")
            kk = np.minimum(kk, max_splat)
            x0 = cx - kk // 2
            y0 = cy - kk // 2
            wx = wy = kk.astype(np.float64)
        else:
            s = np.minimum(np.broadcast_to(np.asarray(footprint, dtype=np.float64), (M,)), max_splat)
            x0 = np.ceil(uv[:, 0] - 0.5 * s)
            y0 = np.ceil(uv[:, 1] - 0.5 * s)
            x1 = np.floor(uv[:, 0] + 0.5 * s)
            y1 = np.floor(uv[:, 1] + 0.5 * s)
            tiny_x = ~(x1 >= x0)
            tiny_y = ~(y1 >= y0)
            x0 = np.where(tiny_x, cx, x0)
            y0 = np.where(tiny_y, cy, y0)
            wx = np.where(tiny_x, 1, x1 - x0 + 1)
            wy = np.where(tiny_y, 1, y1 - y0 + 1)
        ok = (z > near) & np.isfinite(z) & np.isfinite(x0) & np.isfinite(y0) & np.isfinite(wx) & np.isfinite(wy)
        ok &= (x0 + wx > 0) & (x0 < W) & (y0 + wy > 0) & (y0 < H)
    sel = np.flatnonzero(ok)
    if len(sel) == 0:
        return out
    # z-buffer keys: quantised depth in the high bits, point index in the low bits, so one
    # ``np.minimum.at`` per splat offset keeps the nearest point (ties: the lower index) and no
    # sort is needed
    zbits = 62 - ibits
    zs = z[sel]
    zmin, zmax = float(zs.min()), float(zs.max())
    scale = (2.0**zbits - 1) / (zmax - zmin) if zmax > zmin else 0.0  # all equal: ties by index
    zq = ((zs - zmin) * scale).astype(np.int64)
    key = (zq << ibits) | sel.astype(np.int64)
    empty = np.iinfo(np.int64).max
    x0 = x0[sel].astype(np.int64)
    y0 = y0[sel].astype(np.int64)
    wx = wx[sel].astype(np.int64)
    wy = wy[sel].astype(np.int64)
    # padded buffer: splats hanging over the border need no per-offset clipping
    r = int(max(wx.max(), wy.max()))
    Wp, Hp = W + 2 * r, H + 2 * r
    x0 = np.clip(x0, -r, W)  # splats wholly outside were dropped above
    y0 = np.clip(y0, -r, H)
    base = (y0 + r) * Wp + (x0 + r)
    buf = np.full(Wp * Hp, empty, dtype=np.int64)
    if footprint is None and r > 1:
        # all splats share their centre pixel's extent: the nearest point per centre pixel
        # hides the others completely (for equal k, or k shrinking with depth), so drop them
        centre = (cy[sel].astype(np.int64) + r) * Wp + (cx[sel].astype(np.int64) + r)
        np.minimum.at(buf, centre, key)
        keep = buf[centre] == key
        base, wx, wy, key = base[keep], wx[keep], wy[keep], key[keep]
        buf.fill(empty)
    # one pass per (splat width, height) group and offset
    group = wx * (r + 1) + wy
    groups = np.unique(group)
    for g in groups:
        if len(groups) == 1:
            p, kk = base, key
        else:
            m = group == g
            p, kk = base[m], key[m]
        gx, gy = int(g // (r + 1)), int(g % (r + 1))
        for dy in range(gy):
            for dx in range(gx):
                np.minimum.at(buf, p + (dy * Wp + dx), kk)
    buf = buf.reshape(Hp, Wp)[r : r + H, r : r + W]
    hit = buf != empty
    out[hit] = buf[hit] & ((1 << ibits) - 1)
    return out


def fill_pinholes(index: np.ndarray, z: np.ndarray, min_neighbours: int = 6, tol: float | None = None) -> np.ndarray:
    """Close one-pixel gaps in a splat index image.

    An empty pixel with at least ``min_neighbours`` of its 8 neighbours drawn takes the nearest
    (smallest ``z``) of those neighbours' points. Straight silhouette edges have at most 5 drawn
    neighbours outside them, so silhouettes do not grow.

    With ``tol`` (a depth), a *drawn* pixel is a gap too when at least ``min_neighbours`` of its
    neighbours are nearer than it by more than ``tol``: a farther surface seen through a pinhole
    of a nearer one (the nearer surface closes over it, as an empty pinhole would be closed).

    Parameters
    ----------
    index : (H, W) int64 point index per pixel, -1 = empty (from :func:`splat`)
    z : (M,) point depths
    min_neighbours : how many of the 8 neighbours must be drawn (nearer, with ``tol``)
    tol : depth margin for the see-through test; None = fill empty pixels only

    Returns
    -------
    (H, W) int64 index image (a new array when anything changed).
    """
    import cv2

    index = np.asarray(index)
    if index.ndim != 2:
        raise ValueError(f"index must have shape (H, W), got {index.shape}")
    H, W = index.shape
    empty = index < 0
    if empty.all():
        return index
    zz = np.asarray(z, dtype=np.float64)
    if tol is None:
        if not empty.any():
            return index
        drawn = (~empty).astype(np.uint8)
        # neighbours drawn, per pixel (3x3 box sum minus the centre)
        count = cv2.boxFilter(drawn, cv2.CV_16U, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT) - drawn
        vy, vx = np.nonzero(empty & (count >= min_neighbours))
    else:
        if _KERNELS and _kernels.available() and min_neighbours >= 1 and index.dtype == np.int64:
            out, changed = _kernels.see_through_fill(index, zz, min_neighbours, tol)
            if out is not None:
                return out if changed else index
        D = np.where(empty, np.inf, zz[np.maximum(index, 0)]).astype(np.float32)
        Dp = np.pad(D, 1, constant_values=np.inf)
        count = np.zeros((H, W), np.uint8)
        thr = D - np.float32(tol)  # inf - tol = inf: every drawn neighbour is nearer than an empty pixel
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                if not (dy == 1 and dx == 1):
                    count += Dp[dy : dy + H, dx : dx + W] < thr
        vy, vx = np.nonzero(count >= min_neighbours)
    if len(vy) == 0:
        return index
    pad = np.pad(index, 1, constant_values=-1)
    nb = np.stack([pad[vy + dy, vx + dx] for dy in (0, 1, 2) for dx in (0, 1, 2) if not (dy == 1 and dx == 1)], axis=1)
    nz = np.where(nb >= 0, zz[np.maximum(nb, 0)], np.inf)
    best = nb[np.arange(len(nb)), np.argmin(nz, axis=1)]
    out = index.copy()
    out[vy, vx] = best
    return out


def _landing_pixels(uv: np.ndarray, z: np.ndarray, D: np.ndarray, abs_tol: float = 0.0, rel_tol: float = 0.0) -> np.ndarray:
    """(H, W) bool: pixels that a point lands in (column ``floor(u + 0.5)``, row likewise) at the
    depth drawn there: ``|z - D| <= abs_tol + rel_tol * |z|`` (``D`` (H, W), inf = nothing drawn)."""
    if _KERNELS and _kernels.available():
        return _kernels.landing_pixels(uv, z, D, abs_tol, rel_tol)
    H, W = D.shape
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        cx, cy = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
        ok = np.isfinite(z) & (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
    pix = cy[ok].astype(np.int64) * W + cx[ok].astype(np.int64)
    zo = z[ok]
    land = np.zeros(H * W, dtype=bool)
    land[pix[np.abs(zo - D.reshape(-1)[pix]) <= abs_tol + rel_tol * np.abs(zo)]] = True
    return land.reshape(H, W)


def _enclosed(cand: np.ndarray, D: np.ndarray, tol: float, max_area: int) -> np.ndarray:
    """(H, W) bool: the 4-connected components of ``cand`` with at most ``max_area`` pixels, off the
    image border, whose outline pairs have the outside pixel nearer (``D``, inf = empty) by more
    than ``tol`` for at least 90 % of the pairs (see :func:`close_holes`)."""
    import cv2

    H, W = cand.shape
    if not cand.any():
        return np.zeros((H, W), dtype=bool)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(cand.astype(np.uint8), connectivity=4)
    x, y, w, h, area = (stats[:, i] for i in range(5))
    ok = (area <= max_area) & (x > 0) & (y > 0) & (x + w < W) & (y + h < H)
    ok[0] = False
    if not ok.any():
        return np.zeros((H, W), dtype=bool)
    if _KERNELS and _kernels.available():
        tot, near = _kernels.outline_counts(lab, cand, D, tol, n)
        ok &= (tot > 0) & (near >= 0.9 * np.maximum(tot, 1))
        return ok[lab]
    near = np.zeros(n, np.int64)
    tot = np.zeros(n, np.int64)
    for a, b in (((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                 ((slice(0, -1), slice(None)), (slice(1, None), slice(None)))):
        for p, q in ((a, b), (b, a)):
            lp = lab[p]
            cross = (lp > 0) & ~cand[q]
            c = lp[cross]
            tot += np.bincount(c, minlength=n)
            nr = D[q][cross] < D[p][cross] - np.float32(tol)
            near += np.bincount(c[nr], minlength=n)
    ok &= (tot > 0) & (near >= 0.9 * np.maximum(tot, 1))
    return ok[lab]


def close_holes(index: np.ndarray, z: np.ndarray, tol: float, max_area: int) -> np.ndarray:
    """Close holes of up to ``max_area`` pixels in a splat index image.

    A hole is a 4-connected region of pixels that are empty or show a surface more than ``tol``
    farther than some pixel within ``r = ceil(sqrt(max_area) / 2)`` of them (or of empty pixels
    only), does not touch the image border, and is enclosed by nearer surface: at least 90 % of
    the pixel pairs across its outline have the outside pixel nearer by more than ``tol`` (an
    empty pixel counts as infinitely far). Its pixels take the point of the nearest pixel
    outside it. Where splats of several pixels leave gaps between irregularly spaced voxel
    centroids (larger than the single pixels :func:`fill_pinholes` closes), the surface closes
    over them; the band of background around a silhouette is not enclosed (its outside is
    background too), nor is a real opening larger than ``max_area``.

    Parameters
    ----------
    index : (H, W) int64 point index per pixel, -1 = empty (from :func:`splat`)
    z : (M,) point depths
    tol : depth margin (e.g. a few voxels)
    max_area : largest hole, in pixels

    Returns
    -------
    (H, W) int64 index image (a new array when anything changed).

    Conventions: image (row, column) = (v, u); depths in the geometry's units.
    """
    import cv2

    index = np.asarray(index)
    if index.ndim != 2:
        raise ValueError(f"index must have shape (H, W), got {index.shape}")
    zz = np.asarray(z, dtype=np.float64)
    if zz.ndim != 1:
        raise ValueError(f"z must have shape (M,), got {zz.shape}")
    H, W = index.shape
    hit = index >= 0
    if not hit.any() or max_area < 1:
        return index
    D = np.where(hit, zz[np.maximum(index, 0)], np.inf).astype(np.float32)
    r = int(np.ceil(0.5 * np.sqrt(max_area)))
    Dn = cv2.erode(np.where(hit, D, np.float32(3e38)), np.ones((2 * r + 1, 2 * r + 1), np.uint8),
                   borderType=cv2.BORDER_CONSTANT, borderValue=3e38)
    see = hit & (D > Dn + np.float32(tol))
    # empty or see-through regions, and (so that a slightly farther pixel next to an empty hole
    # does not spoil its outline test) empty regions on their own
    fill = _enclosed(~hit | see, D, tol, max_area) | _enclosed(~hit, D, tol, max_area)
    if not fill.any():
        return index
    # nearest pixel outside the holes (distance transform labels index the zero pixels)
    _, nl = cv2.distanceTransformWithLabels(fill.astype(np.uint8), cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    if _KERNELS and _kernels.available() and index.dtype == np.int64:
        return _kernels.fill_from_labels(index, fill, nl)
    zy, zx = np.nonzero(~fill)
    src = np.zeros(int(nl.max()) + 1, np.int64)
    src[nl[zy, zx]] = index[zy, zx]
    out = index.copy()
    fy, fx = np.nonzero(fill)
    out[fy, fx] = src[nl[fy, fx]]
    return out


def trim_edges(index: np.ndarray, uv: np.ndarray, z: np.ndarray, tol: float) -> np.ndarray:
    """Take back the one-pixel rim that footprint splats add at depth edges.

    A splat wider than a pixel covers pixels around the one its point lands in (its *halo*).
    Inside a surface the halos close the gaps between points; at a silhouette they stick out by
    up to half a footprint, over the background or over a farther object. Here a halo pixel whose
    4-neighbour lies farther than it by more than ``tol`` (or is empty), and so does the pixel
    beyond that one (so a one-pixel hole in a surface is no edge and does not grow), is handed to
    the nearest such farther neighbour's point (or emptied): each surface shrinks by one halo pixel against
    whatever lies behind it, never against a nearer surface, and never loses a pixel that a point
    of it (at the drawn depth, 1e-6 relative) lands in (so 1-pixel splats, points denser than
    pixels and thin objects keep every point).

    Parameters
    ----------
    index : (H, W) int64 point index per pixel, -1 = empty (from :func:`splat`)
    uv : (M, 2) float pixel coordinates of the points (x, y)
    z : (M,) point depths
    tol : depth jump that separates two surfaces (e.g. a few voxels)

    Returns
    -------
    (H, W) int64 index image. Conventions: a point at ``u`` lands in column ``floor(u + 0.5)``;
    all pixels are decided from the input image at once (one pixel of erosion, not a cascade).
    """
    index = np.asarray(index)
    if index.ndim != 2:
        raise ValueError(f"index must have shape (H, W), got {index.shape}")
    check_shape("uv", uv, (len(z), 2))
    H, W = index.shape
    hit = index >= 0
    if not hit.any():
        return index
    q = np.maximum(index, 0)
    zz = np.asarray(z, dtype=np.float64)
    D = np.where(hit, zz[q], np.inf).astype(np.float32)
    if _KERNELS and _kernels.available():
        edge, take = _kernels.edge_takes(index, D, tol)
    else:
        Dp = np.pad(D, 2, constant_values=np.inf)
        Ip = np.pad(index, 2, constant_values=-1)
        thr = D + np.float32(tol)
        edge = np.zeros((H, W), dtype=bool)
        best = np.full((H, W), np.inf, dtype=np.float32)
        take = np.full((H, W), -1, dtype=np.int64)
        for ey, ex in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nd = Dp[2 + ey : 2 + ey + H, 2 + ex : 2 + ex + W]
            # the pixel beyond must lie behind too: a one-pixel hole in a surface is not an edge
            nd2 = Dp[2 + 2 * ey : 2 + 2 * ey + H, 2 + 2 * ex : 2 + 2 * ex + W]
            far = (nd > thr) & (nd2 > thr)
            edge |= far
            b = far & (nd < best)
            best[b] = nd[b]
            take[b] = Ip[2 + ey : 2 + ey + H, 2 + ex : 2 + ex + W][b]
    ey, ex = np.nonzero(hit & edge)
    if len(ey) == 0:
        return index
    # landing pixels: the drawn point lands there, or another point at the drawn depth (ties,
    # points denser than pixels) does
    land = _landing_pixels(uv, zz, np.where(hit, zz[q], np.inf), rel_tol=1e-6)
    halo = ~land[ey, ex]
    ey, ex = ey[halo], ex[halo]
    out = index.copy()
    out[ey, ex] = take[ey, ex]
    return out


def shade(rgb: np.ndarray, depth: np.ndarray, cam, smooth: int = 5, ambient: float = 0.35, edges: bool = True) -> np.ndarray:
    """Lambert-shade a flat render using normals from its depth image (headlight from the camera).

    Parameters
    ----------
    rgb : (H, W, 3) uint8 flat colours
    depth : (H, W) float z-depth, 0 = background
    cam : the single-view ``Cameras`` or :class:`OrthoCamera` that made the render
    smooth : box-filter window (pixels) applied to the depth before differentiating (splats are
        piecewise flat, so raw gradients are noise)
    ambient : light that reaches surfaces facing away from the camera
    edges : darken silhouettes and depth discontinuities

    Returns
    -------
    (H, W, 3) uint8. Conventions: camera-frame normals from central differences of the
    back-projected depth.
    """
    import cv2

    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    H, W = depth.shape
    check_shape("rgb", rgb, (H, W, 3))
    valid = depth > 0
    d = depth.astype(np.float32)
    if smooth > 1:
        num = cv2.blur(np.where(valid, d, 0).astype(np.float32), (smooth, smooth), borderType=cv2.BORDER_CONSTANT)
        den = cv2.blur(valid.astype(np.float32), (smooth, smooth), borderType=cv2.BORDER_CONSTANT)
        with np.errstate(invalid="ignore", divide="ignore"):
            ds = np.where(valid, num / np.maximum(den, 1e-6), 0).astype(np.float32)
    else:
        ds = d
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    if isinstance(cam, OrthoCamera):
        X = (u - cam.cx) / cam.scale
        Y = (v - cam.cy) / cam.scale
        P = np.stack([X, Y, ds], axis=-1)
    else:
        K = cam.K[0]
        Y = (v - K[1, 2]) / K[1, 1]
        X = (u - K[0, 2] - K[0, 1] * Y) / K[0, 0]
        P = np.stack([X * ds, Y * ds, ds], axis=-1)
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1, keepdims=True)
    good = valid & (nn[..., 0] > 0)
    n = np.where(good[..., None], n / np.maximum(nn, 1e-12), 0)
    # light from slightly above-left of the camera, towards the scene
    if isinstance(cam, OrthoCamera):
        view = np.broadcast_to(np.array([0, 0, 1], np.float32), P.shape)
    else:
        view = P / np.maximum(np.linalg.norm(P, axis=-1, keepdims=True), 1e-12)
    light = view + np.array([-0.3, -0.4, 0.0], np.float32)
    light /= np.maximum(np.linalg.norm(light, axis=-1, keepdims=True), 1e-12)
    lam = np.abs(np.sum(n * light, axis=-1))
    lam = np.where(good, lam, 0.8)
    s = ambient + (1 - ambient) * lam
    if edges:
        # silhouettes: valid pixels next to background or a depth jump > 3 % of the depth
        pad = np.pad(d, 1, mode="constant")
        jump = np.zeros((H, W), dtype=bool)
        for sy, sx in ((0, 1), (2, 1), (1, 0), (1, 2)):
            nb = pad[sy : sy + H, sx : sx + W]
            jump |= (nb <= 0) | (nb - d > 0.03 * d)
        s = np.where(valid & jump, s * 0.55, s)
    out = rgb.astype(np.float32) * s[..., None]
    out = np.where(valid[..., None], out, rgb)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _clean_footprints(index, uv, z, sides, voxel_size: float, fill_holes: bool = True, edge_trim: bool = True):
    """Post-process an index image drawn with voxel footprints (``sides``: the footprint sides
    of the drawn pixels, in pixels): close pinholes and enclosed holes up to twice the footprint
    wide, then trim one halo pixel per pass at silhouettes, one pass per pixel of halo
    (``round(s / 2 - 0.5)`` for the median side ``s``; measured best at 160x120..1280x960: 1, 1,
    2, 4 passes for median sides of 1.1, 2.3, 4.6, 9.2 px)."""
    side50, side90 = np.percentile(sides, [50, 90]) if len(sides) else (1.0, 1.0)
    if fill_holes:
        index = fill_pinholes(index, z, tol=SEE_THROUGH_VOXELS * voxel_size)
        index = close_holes(index, z, SEE_THROUGH_VOXELS * voxel_size, int(np.ceil(2 * side90) ** 2))
    if edge_trim:
        for _ in range(max(1, int(round(side50 / 2 - 0.5)))):
            index = trim_edges(index, uv, z, EDGE_VOXELS * voxel_size)
    return index


def _ids_and_colors(ids, colors, M: int):
    """render_points' checked ``ids`` ((M,) or None) and (M, 3) uint8 ``colors`` (default: the
    palette colours of ``ids``, grey without ids)."""
    if ids is not None:
        ids = np.asarray(ids)
        check_shape("ids", ids, (M,))
    if colors is None:
        colors = id_colors(ids) if ids is not None else np.broadcast_to(np.array(UNASSIGNED, np.uint8), (M, 3))
    colors = np.asarray(colors)
    check_shape("colors", colors, (M, 3))
    if colors.dtype != np.uint8:
        raise ValueError(f"colors must be uint8, got {colors.dtype}")
    return ids, colors


def render_points(
    xyz: np.ndarray,
    camera: Cameras | OrthoCamera,
    frame: int = 0,
    colors: np.ndarray | None = None,
    ids: np.ndarray | None = None,
    size: tuple[int, int] | None = None,
    point_size: int | None = None,
    voxel_size: float | None = None,
    mode: str = "flat",
    background: Sequence[int] = BACKGROUND,
    near: float = 1e-6,
    max_splat: int = 15,
    splat_scale: float = 1.0,
    fill_holes: bool = True,
    edge_trim: bool = True,
    only: np.ndarray | None = None,
) -> Render:
    """Render a point cloud from one camera with the numpy z-buffered splatter.

    Parameters
    ----------
    xyz : (M, 3) float world points
    camera : Cameras (uses entry ``frame``) or OrthoCamera
    colors : (M, 3) uint8, optional; default: palette colours of ``ids`` (grey without ids)
    ids : (M,) int, optional instance id per point (-1 unassigned) for the id image
    size : (H, W) render size; default the camera's size (a pinhole camera is rescaled to it,
        see ``Cameras.rescaled``)
    point_size : splat side in pixels (constant k x k squares); else ``voxel_size`` makes each
        point cover its voxel's projected square, side ``splat_scale * f * voxel / z`` pixels at
        sub-pixel accuracy (at least :data:`MIN_FOOTPRINT_PX`, at most ``max_splat``, see
        :func:`splat`); with neither, 3 px
    mode : "flat" (unlit, decodable) or "shaded" (Lambert from depth-image normals + edges)
    fill_holes : close one-pixel gaps between splats (:func:`fill_pinholes`); with voxel
        footprints also pinholes through which a surface more than :data:`SEE_THROUGH_VOXELS`
        voxels farther shows, and enclosed holes up to twice the footprint wide
        (:func:`close_holes`)
    edge_trim : with voxel footprints, take back the halo rim that footprints add where a
        surface meets anything more than :data:`EDGE_VOXELS` voxels behind it
        (:func:`trim_edges`, one pass per pixel of halo: ``round(s / 2 - 0.5)`` for the median
        footprint side ``s``), so silhouettes match the surface's own instead of growing by up
        to half a footprint per side. Measured, min / median per-object IoU against
        ground-truth labels, 5 synthetic scenes x 4 views: 0.82 / 0.94 at 160x120, 0.91 / 0.97
        at 320x240, 0.90 / 0.96 at 640x480 (0.83 / 0.95 with one pass and no hole closing)
    only : (M,) bool, optional: render only these points; the picture is that of
        ``xyz[only]`` with ``colors[only]`` and ``ids[only]``, bit for bit, without copying them

    Returns
    -------
    :class:`Render` (rgb, ids, depth).

    Conventions: OpenCV camera-from-world, integer pixel centres, depth = camera z.
    """
    xyz = np.asarray(xyz)
    check_shape("xyz", xyz, (None, 3))
    M = len(xyz)
    if mode not in ("flat", "shaded"):
        raise ValueError(f"mode must be 'flat' or 'shaded', got {mode!r}")
    ids, colors = _ids_and_colors(ids, colors, M)
    cam, (H, W) = camera_at(camera, frame, size)
    # only the points that can touch the image go on (in their order, and with the whole cloud's
    # index bits, so the picture is the whole cloud's bit for bit): in front of the camera and
    # within the largest splat of the image. The others draw nothing, nor do they land in any
    # pixel at a drawn depth (trim_edges)
    if only is not None:
        only = np.asarray(only, dtype=bool)
        check_shape("only", only, (M,))
    # (the index bits of the points rendered: those of ``xyz[only]`` with ``only``)
    ibits = max(1, int((M if only is None else int(np.count_nonzero(only))) - 1).bit_length())
    pad = max_splat + 2
    if _KERNELS and _kernels.available() and not isinstance(cam, OrthoCamera):
        keep, uv, z = _kernels.project_cull(xyz, cam.K[0], cam.cam_from_world[0], (H, W), pad, only)
        if len(keep) == M:
            keep = None
    else:
        uv, z = project_view(cam, xyz)
        with np.errstate(invalid="ignore"):
            inside = (z > 0) & np.isfinite(z) & (uv[:, 0] > -pad) & (uv[:, 0] < W + pad) & (uv[:, 1] > -pad) & (uv[:, 1] < H + pad)
        if only is not None:
            inside &= only
        keep = None if inside.all() else np.flatnonzero(inside)
        if keep is not None:
            uv, z = uv[keep], z[keep]
    k, fp = _splat_sizes(cam, z, point_size, voxel_size, splat_scale)
    index = splat(uv, z, (H, W), k=k, footprint=fp, near=near, max_splat=max_splat, index_bits=ibits)
    if fp is not None:
        # voxel footprints: close pinholes (empty, or showing a farther surface through a nearer
        # one), then take back the halo rim the footprints add at silhouettes
        s_px = np.minimum(np.broadcast_to(fp, z.shape)[index[index >= 0]], max_splat)
        index = _clean_footprints(index, uv, z, s_px, float(voxel_size), fill_holes, edge_trim)
    elif fill_holes:
        index = fill_pinholes(index, z)
    if _KERNELS and _kernels.available():
        rgb, id_img, depth = _kernels.compose(index, keep, colors, ids, z, background)
        hi = index[index >= 0] if mode == "shaded" else None
    else:
        hit = index >= 0
        hi = index[hit]
        src = hi if keep is None else keep[hi]  # the drawn points' indices in the whole cloud
        rgb = np.empty((H, W, 3), dtype=np.uint8)
        rgb[...] = np.asarray(background, dtype=np.uint8)
        rgb[hit] = colors[src]
        id_img = np.zeros((H, W), dtype=np.int32)
        if ids is not None:
            id_img[hit] = ids[src]
        else:
            id_img[hit] = -1
        depth = np.zeros((H, W), dtype=np.float32)
        depth[hit] = z[hi]
    if mode == "shaded":
        side = k if fp is None else float(np.median(np.minimum(np.broadcast_to(fp, z.shape)[hi], max_splat))) if len(hi) else 1
        rgb = shade(rgb, depth, cam, smooth=int(2 * np.ceil(side) + 1))
    return Render(rgb, id_img, depth)
