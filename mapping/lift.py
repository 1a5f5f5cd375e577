"""Lifting: depth pixels (and the masks covering them) -> world points, one vectorised pass per frame.

This is the one lifting code path of samv3d: fusion (``mapping.fuse``), the Point-SAM-style
baseline and the geometric segmenter all call :func:`lift` / :func:`lift_frames`. With
``tracks=None`` every valid pixel is lifted with no mask evidence.

Conventions: pixel (u, v) = (x, y), integer coordinates are pixel centres; ``K`` in pixels;
OpenCV camera-from-world extrinsics; depth is z along the optical axis (0 / non-finite =
invalid); world points in the geometry's units (metres when ``Geometry.metric``).

>>> import numpy as np
>>> from samv3d.synth import wall_scene
>>> geometry, tracks = wall_scene()      # two views of a wall 1 m away, two objects on it
>>> pts = lift(geometry, tracks)
>>> len(pts.xyz), pts.report["points"], pts.report["invalid_depth"]
(2048, 2048, 0)
>>> idx = pts.pixel_index(0)      # (H, W) point index per pixel of frame 0, -1 = none
>>> idx.shape, int((idx >= 0).sum())
((32, 32), 1024)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, NamedTuple, Sequence

import numpy as np

from mapping.config import LiftConfig
from samv3d.camera import RayTables, unproject_pixels
from samv3d.scene import Frames, Geometry, Tracks

__all__ = ["LiftedPoints", "FramePixels", "lift", "lift_frames", "FILTERS", "POINT_FILTERS", "EVIDENCE_FILTERS", "frame_masks_index"]


@dataclass
class LiftedPoints:
    """Points lifted from depth pixels, with the masks that cover each one.

    Attributes
    ----------
    xyz : (M, 3) float32
        World points.
    rgb : (M, 3) uint8
        Colour of the source pixel (128 grey when no frames were given).
    frame : (M,) int32
        Source frame index (into the geometry).
    pixel : (M, 2) int32
        Source pixel ``(u, v)`` at the geometry's resolution.
    depth : (M,) float32
        z-depth of the source pixel.
    conf : (M,) float32
        Depth confidence of the source pixel (1 when the geometry has none).
    weight : (M,) float32
        Evidence weight of the point's vote in [0.05, 1]: 1, or lower near mask boundaries with
        ``LiftConfig.boundary_soft_px`` (fusion multiplies the vote by it).
    labelled : (M,) bool
        True when the point carries mask evidence: its mask set below (possibly empty = "no
        object here") is meaningful. False for ``tracks=None`` and for pixels near mask
        boundaries with ``boundary_mode="abstain"`` (geometry only, no vote).
    mask_ptr : (M + 1,) int64
        CSR row pointer: the masks covering point ``i`` are entries ``mask_ptr[i]:mask_ptr[i+1]``
        of ``mask_track`` / ``mask_score`` (masks may overlap).
    mask_track : (nnz,) int32
        Track *index* (into ``track_ids``) of each covering mask.
    mask_score : (nnz,) float32
        Score of that mask (the track's score).
    primary_track : (M,) int32
        The highest-scoring covering mask's track index (ties: lower index), -1 when none.
    primary_score : (M,) float32
        Its score (0 when none).
    track_ids : (K,) int64
        Ids of the tracks (``Tracks.ids``); empty without tracks.
    sizes : (N, 2) int64
        (H, W) of every frame of the geometry (for :meth:`pixel_index`).
    report : dict str -> int
        Points removed per filter (see :data:`FILTERS`); ``mask_boundary`` counts pixels whose
        mask evidence was removed (points kept as geometry in ``"abstain"`` mode). Also
        ``"pixels"`` (pixels considered) and ``"points"`` (points kept).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    frame: np.ndarray
    pixel: np.ndarray
    depth: np.ndarray
    conf: np.ndarray
    weight: np.ndarray
    labelled: np.ndarray
    mask_ptr: np.ndarray
    mask_track: np.ndarray
    mask_score: np.ndarray
    primary_track: np.ndarray
    primary_score: np.ndarray
    track_ids: np.ndarray
    sizes: np.ndarray
    report: dict = field(default_factory=dict)
    #: (M,) int32 track index of a mask within ``LiftConfig.mask_fit_px`` of a point
    #: covered by no mask (a near miss, ``mapping.missed``), -1 none; None: not computed
    near_track: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def n_points(self) -> int:
        return len(self.xyz)

    @property
    def mask_id(self) -> np.ndarray:
        """(nnz,) int64 track ids of the covering masks (CSR values, see ``mask_ptr``)."""
        return self.track_ids[self.mask_track]

    @property
    def primary_id(self) -> np.ndarray:
        """(M,) int64 id of the primary mask, 0 where no mask covers the point."""
        out = np.zeros(len(self.xyz), dtype=np.int64)
        has = self.primary_track >= 0
        out[has] = self.track_ids[self.primary_track[has]]
        return out

    @property
    def n_masks(self) -> np.ndarray:
        """(M,) int64 number of masks covering each point."""
        return np.diff(self.mask_ptr)

    def masks_of(self, i: int) -> np.ndarray:
        """Track indices of the masks covering point ``i``."""
        return self.mask_track[self.mask_ptr[i] : self.mask_ptr[i + 1]]

    # -- inverse index: (frame, u, v) -> point ------------------------------------------------
    def pixel_index(self, frame: int) -> np.ndarray:
        """(H, W) int64 map of point indices for ``frame`` (-1 where no point was lifted).

        Conventions: indexed ``[v, u]``, geometry resolution.
        """
        H, W = (int(x) for x in self.sizes[frame])
        out = np.full((H, W), -1, dtype=np.int64)
        sel = np.flatnonzero(self.frame == frame)
        out[self.pixel[sel, 1], self.pixel[sel, 0]] = sel
        return out

    def point_at(self, frame: int | np.ndarray, u, v) -> np.ndarray:
        """Point index of pixel(s) ``(frame, u, v)`` (-1 where none); vectorised over arrays.

        Pixels are integer pixel centres (floats are rounded to the nearest centre).
        """
        f = np.asarray(frame, dtype=np.int64)
        uu = np.rint(np.asarray(u, dtype=np.float64)).astype(np.int64)
        vv = np.rint(np.asarray(v, dtype=np.float64)).astype(np.int64)
        f, uu, vv = np.broadcast_arrays(f, uu, vv)
        out = np.full(f.shape, -1, dtype=np.int64)
        if len(self.xyz) == 0:
            return out
        # packed (frame, v, u) keys, sorted once
        Wmax = int(self.sizes[:, 1].max()) + 1
        Hmax = int(self.sizes[:, 0].max()) + 1
        key = (self.frame.astype(np.int64) * Hmax + self.pixel[:, 1]) * Wmax + self.pixel[:, 0]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        inb = (uu >= 0) & (vv >= 0) & (uu < Wmax) & (vv < Hmax)
        q = (f * Hmax + vv) * Wmax + uu
        pos = np.clip(np.searchsorted(ks, q), 0, len(ks) - 1)
        hit = inb & (ks[pos] == q)
        out[hit] = order[pos[hit]]
        return out

    # -- combining ---------------------------------------------------------------------------
    @classmethod
    def concatenate(cls, parts: Sequence["LiftedPoints"], sizes: np.ndarray | None = None,
                    track_ids: np.ndarray | None = None) -> "LiftedPoints":
        """Concatenate per-frame results (same tracks) into one ``LiftedPoints``."""
        parts = list(parts)
        if not parts:
            if sizes is None:
                raise ValueError("concatenate: no parts and no sizes")
            return _empty(np.asarray(sizes), np.zeros(0, np.int64) if track_ids is None else track_ids)
        nn = np.array([len(p.mask_track) for p in parts], dtype=np.int64)
        base = np.concatenate([[0], np.cumsum(nn)])
        ptr = [parts[0].mask_ptr[:1]] + [p.mask_ptr[1:] + base[i] for i, p in enumerate(parts)]
        report: dict[str, int] = {}
        for p in parts:
            for k, v in p.report.items():
                report[k] = report.get(k, 0) + int(v)
        return cls(
            xyz=np.concatenate([p.xyz for p in parts]),
            rgb=np.concatenate([p.rgb for p in parts]),
            frame=np.concatenate([p.frame for p in parts]),
            pixel=np.concatenate([p.pixel for p in parts]),
            depth=np.concatenate([p.depth for p in parts]),
            conf=np.concatenate([p.conf for p in parts]),
            weight=np.concatenate([p.weight for p in parts]),
            labelled=np.concatenate([p.labelled for p in parts]),
            mask_ptr=np.concatenate(ptr).astype(np.int64),
            mask_track=np.concatenate([p.mask_track for p in parts]),
            mask_score=np.concatenate([p.mask_score for p in parts]),
            primary_track=np.concatenate([p.primary_track for p in parts]),
            primary_score=np.concatenate([p.primary_score for p in parts]),
            track_ids=parts[0].track_ids,
            sizes=parts[0].sizes,
            report=report,
            near_track=None if all(p.near_track is None for p in parts) else np.concatenate(
                [np.full(len(p), -1, np.int32) if p.near_track is None else p.near_track for p in parts]),
        )


def _empty(sizes: np.ndarray, track_ids: np.ndarray) -> LiftedPoints:
    return LiftedPoints(
        xyz=np.zeros((0, 3), np.float32), rgb=np.zeros((0, 3), np.uint8), frame=np.zeros(0, np.int32),
        pixel=np.zeros((0, 2), np.int32), depth=np.zeros(0, np.float32), conf=np.zeros(0, np.float32),
        weight=np.zeros(0, np.float32), labelled=np.zeros(0, bool), mask_ptr=np.zeros(1, np.int64), mask_track=np.zeros(0, np.int32),
        mask_score=np.zeros(0, np.float32), primary_track=np.zeros(0, np.int32),
        primary_score=np.zeros(0, np.float32), track_ids=np.asarray(track_ids, np.int64),
        sizes=np.asarray(sizes, np.int64), report={k: 0 for k in FILTERS} | {"pixels": 0, "points": 0},
    )


# --------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------


def frame_masks_index(tracks: Tracks) -> dict[int, list[tuple[int, int, int, np.ndarray]]]:
    """``{frame: [(k, y0, x0, crop), ...]}`` over all stored masks (built once, O(#masks))."""
    out: dict[int, list] = {}
    for k, f, y0, x0, crop in tracks.items():
        out.setdefault(int(f), []).append((int(k), int(y0), int(x0), crop))
    return out


def _check_inputs(geometry: Geometry, tracks: Tracks | None, frames: Frames | None) -> None:
    if not isinstance(geometry, Geometry):
        raise TypeError(f"lift: geometry must be a samv3d.scene.Geometry, got {type(geometry).__name__}")
    n = len(geometry)
    if tracks is not None:
        if not isinstance(tracks, Tracks):
            raise TypeError(f"lift: tracks must be samv3d.scene.Tracks or None, got {type(tracks).__name__}")
        if tracks.n_frames != n:
            raise ValueError(f"lift: tracks cover {tracks.n_frames} frames but the geometry has {n}")
    if frames is not None and len(frames) != n:
        raise ValueError(f"lift: {len(frames)} frames but the geometry has {n} depth maps")


def _frame_rgb(frames: Frames | None, f: int, H: int, W: int) -> np.ndarray | None:
    if frames is None:
        return None
    im = frames.images[f]
    if im.shape[:2] != (H, W):
        import cv2

        im = cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA)
    return im


def _resize_nearest_index(n_src: int, n_dst: int) -> np.ndarray:
    """Nearest source index of each destination pixel centre (pixel-centre convention)."""
    return np.minimum(((np.arange(n_dst) + 0.5) * (n_src / n_dst)).astype(np.int64), n_src - 1)


def _mask_pixels(masks, mask_size: tuple[int, int], H: int, W: int):
    """Flat pixel indices (geometry resolution) and track indices of every mask of one frame."""
    flats, ks = [], []
    Hm, Wm = mask_size
    resize = (Hm, Wm) != (H, W)
    if resize:
        ri = _resize_nearest_index(Hm, H)
        ci = _resize_nearest_index(Wm, W)
    for k, y0, x0, crop in masks:
        if resize:
            full = np.zeros((Hm, Wm), dtype=bool)
            full[y0 : y0 + crop.shape[0], x0 : x0 + crop.shape[1]] = crop
            flat = np.flatnonzero(full[ri][:, ci])
        else:  # (one flat pass: np.nonzero of a 2-D crop costs twice as much)
            fc = np.flatnonzero(crop)
            cw = crop.shape[1]
            flat = (fc // cw + y0) * W + (fc % cw + x0)
        flats.append(flat)
        ks.append(np.full(len(flat), k, dtype=np.int32))
    if not flats:
        return np.zeros(0, np.int64), np.zeros(0, np.int32)
    return np.concatenate(flats), np.concatenate(ks)


def _kernels_available() -> bool:
    """Whether lifting's compiled passes (``mapping.kernels``, numba) run; else their numpy
    references here (same bits)."""
    from mapping import kernels

    return kernels.available()


def _closer_neighbour(d: np.ndarray, valid: np.ndarray, jump: float) -> np.ndarray:
    """(H, W) bool: a valid 4-neighbour is closer than ``(1 - jump) * d`` (far side of an edge);
    the numpy reference of ``mapping.kernels.closer_neighbour``."""
    big = np.where(valid, d, np.inf).astype(np.float32)
    nmin = np.full(d.shape, np.inf, dtype=np.float32)
    np.minimum(nmin[:, 1:], big[:, :-1], out=nmin[:, 1:])
    np.minimum(nmin[:, :-1], big[:, 1:], out=nmin[:, :-1])
    np.minimum(nmin[1:, :], big[:-1, :], out=nmin[1:, :])
    np.minimum(nmin[:-1, :], big[1:, :], out=nmin[:-1, :])
    with np.errstate(invalid="ignore"):
        return valid & (nmin < d * (1.0 - jump))


def _mask_depth_edges(d, valid, mpix, mk, W, r, jump):
    """(P,) bool over the (pixel, mask) pairs: the pixel lies behind a depth edge of its own
    mask, i.e. some pixel of the same mask within Chebyshev radius ``r`` is closer than
    ``(1 - jump) * z``. Such pixels are where a mask bleeds past an object's silhouette onto the
    background behind it."""
    import cv2

    out = np.zeros(len(mpix), dtype=bool)
    H = d.shape[0]
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    order = np.argsort(mk, kind="stable")
    ks = mk[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ends = np.r_[starts[1:], len(ks)]
    for s0, e0 in zip(starts, ends):
        sel = order[s0:e0]
        fl = mpix[sel]
        vv, uu = fl // W, fl % W
        y0, y1 = max(int(vv.min()) - r, 0), min(int(vv.max()) + r + 1, H)
        x0, x1 = max(int(uu.min()) - r, 0), min(int(uu.max()) + r + 1, W)
        win = np.full((y1 - y0, x1 - x0), np.inf, np.float32)
        ok = valid.reshape(-1)[fl]
        win[vv[ok] - y0, uu[ok] - x0] = d.reshape(-1)[fl[ok]]
        near = cv2.erode(win, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
        z = win[vv - y0, uu - x0]
        out[sel] = ok & (near[vv - y0, uu - x0] < z * (1.0 - jump))
    return out


def _depth_edges(d: np.ndarray, valid: np.ndarray, jump: float) -> np.ndarray:
    """(H, W) bool: both sides of every depth discontinuity (a 4-neighbour whose depth differs
    by more than ``jump`` relative to the nearer one) and invalid pixels."""
    e = ~valid
    dd = np.where(valid, d, np.nan).astype(np.float32)
    with np.errstate(invalid="ignore"):
        for a, b in ((dd[:, 1:], dd[:, :-1]), (dd[1:, :], dd[:-1, :])):
            j = np.abs(a - b) > jump * np.fmin(a, b)
            if a.shape[1] != dd.shape[1]:
                e[:, 1:] |= j
                e[:, :-1] |= j
            else:
                e[1:, :] |= j
                e[:-1, :] |= j
    return e


def _relative_depth_noise(d: np.ndarray, valid: np.ndarray) -> float:
    """Robust estimate of the per-pixel relative depth noise (std of ``dz / z``) from horizontal
    second differences: ``median(|d[u-1] - 2 d[u] + d[u+1]| / d[u]) / (0.6745 * sqrt(6))`` over
    valid triples of every 4th row (smooth surfaces and steps barely move the median). 0 for
    exact depth."""
    valid, dd = valid[::4], np.asarray(d[::4], dtype=np.float32)
    ok = valid[:, :-2] & valid[:, 1:-1] & valid[:, 2:]
    if not ok.any():
        return 0.0
    lap = np.abs(dd[:, :-2] - 2 * dd[:, 1:-1] + dd[:, 2:])[ok] / dd[:, 1:-1][ok]
    return float(np.median(lap) / (0.6745 * np.sqrt(6.0)))


def _silhouette_thresholds(d, valid, jump):
    """``(behind, steps)`` of :func:`_behind_silhouette`: the relative depth beyond which a part
    is behind (``jump``, or the depth's noise where larger) and, with noisy depth, (H, W) bool
    the pixels within a pixel of a step of the 5x5 median depth (the only edges that count;
    None otherwise)."""
    import cv2

    noise = 3.0 * np.sqrt(2.0) * _relative_depth_noise(d, valid)
    behind = max(jump, noise)  # a part (or cut pixel) is behind only beyond the noise too
    if noise <= jump:
        return behind, None
    # noisy depth: keep only the raw steps within a pixel of a step of the median depth
    ds = cv2.medianBlur(np.where(valid, d, 0).astype(np.float32), 5)
    steps = _depth_edges(ds, valid & (ds > 0), jump)
    return behind, cv2.dilate(steps.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def _behind_silhouette(d, valid, mpix, mk, W, jump, kernel: str = "auto"):
    """(P,) bool over the (pixel, mask) pairs: the pixel lies in a part of its mask that is cut
    off from the mask's largest part by depth discontinuities and lies behind it (median depth
    more than ``jump`` relative farther): a mask bled past the object's silhouette onto the
    background (or into a hole of the object). Parts in front (a handle) are kept.

    Discontinuities are the raw depth's steps; where the depth's own noise
    (:func:`_relative_depth_noise`) would cross ``jump`` between neighbours (3 sigma), only those
    within a pixel of a step of the 5x5 median depth: sensor noise of 1 % would otherwise cut a
    face-on surface into pieces at thresholds near 1 %, while real steps survive a median.

    ``kernel``: ``"numpy"`` (the reference: one ``cv2.connectedComponents`` per mask), ``"numba"``
    (:func:`mapping.kernels.silhouette_flags`: one union-find pass over the runs of the frame's
    pixels, same flags; exclusive masks only, overlapping ones take the reference) or ``"auto"``
    (numba when it imports)."""
    import cv2

    out = np.zeros(len(mpix), dtype=bool)
    if len(mpix) == 0:
        return out
    behind, steps = _silhouette_thresholds(d, valid, jump)
    if kernel != "numpy":
        from mapping import kernels

        if kernels.available():
            trk = np.full(d.size, -1, np.int32)
            trk[mpix] = mk
            if np.count_nonzero(trk >= 0) == len(mpix):  # exclusive masks
                return kernels.silhouette_flags(trk, valid, d, steps, jump, behind).reshape(-1)[mpix]
    edge = _depth_edges(d, valid, jump)
    if steps is not None:
        edge &= steps
    df = d.reshape(-1)
    ef = edge.reshape(-1)
    order = np.argsort(mk, kind="stable")
    ks = mk[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ends = np.r_[starts[1:], len(ks)]
    for s0, e0 in zip(starts, ends):
        sel = order[s0:e0]
        fl = mpix[sel]
        core = ~ef[fl]
        if core.sum() < 2:
            continue
        vv, uu = fl // W, fl % W
        y0, x0 = int(vv.min()), int(uu.min())
        win = np.zeros((int(vv.max()) - y0 + 1, int(uu.max()) - x0 + 1), np.uint8)
        win[vv[core] - y0, uu[core] - x0] = 1
        n, lab = cv2.connectedComponents(win, connectivity=4)
        if n <= 2:
            continue
        comp = lab[vv - y0, uu - x0]  # 0 for edge pixels
        z = df[fl]
        size = np.bincount(comp[core], minlength=n)
        main = int(np.argmax(size[1:])) + 1
        # lower median depth per part: the main part's by selection, the (small) others by one
        # sort by (part, depth) taking the middle element; the edge pixels (0) need none
        in_main = comp == main
        zm = z[in_main]
        zmain = float(np.partition(zm, (len(zm) - 1) // 2)[(len(zm) - 1) // 2])
        med = np.zeros(n)
        med[main] = zmain
        rest = np.flatnonzero(~in_main & (comp > 0))
        if len(rest):
            o = rest[np.lexsort((z[rest], comp[rest]))]
            cs = comp[o]
            first = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
            cnt = np.diff(np.r_[first, len(cs)])
            med[cs[first]] = z[o[first + (cnt - 1) // 2]]
        far = med > zmain * (1.0 + behind)
        far[0] = False
        if far.any():
            # the far side of the cut itself (edge pixels behind the main part) goes with it
            out[sel] = far[comp] | ((comp == 0) & (z > zmain * (1.0 + behind)))
    return out


def _boundary_weight(code_map: np.ndarray, soft_px: float) -> np.ndarray:
    """(H, W) float32 evidence weight ``clip((dist + 0.5) / soft_px, 0.05, 1)`` where ``dist`` is
    the Euclidean pixel distance to the nearest label change (both sides of an edge are at 0)."""
    import cv2

    edge = _boundary(code_map, 1)
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)
    return np.clip((dist + 0.5) / soft_px, 0.05, 1.0).astype(np.float32)


def _boundary(code_map: np.ndarray, r: int) -> np.ndarray:
    """(H, W) bool: pixels within Chebyshev distance ``r`` of a change of label."""
    import cv2

    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    hi = cv2.dilate(code_map, kernel, borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(code_map, kernel, borderType=cv2.BORDER_REPLICATE)
    return hi != lo


# --------------------------------------------------------------------------------------------
# lifting
# --------------------------------------------------------------------------------------------


class _LiftCache(RayTables):
    """Per-call tables that do not change from frame to frame: camera poses (inverted once) and
    the camera kernel's per-(K, size) ray tables, pixel grids and scratch buffers."""

    def __init__(self, geometry: Geometry) -> None:
        super().__init__()
        self.Twc = geometry.cameras.world_from_cam  # (N, 4, 4), inverted once (not per frame)


class _FrameData:
    """One frame's inputs and the per-pixel quantities the filters share (computed once)."""

    def __init__(self, geometry: Geometry, f: int, masks: list | None, mask_size: tuple[int, int] | None,
                 scores: np.ndarray | None, cfg: LiftConfig) -> None:
        self.f = f
        self.cfg = cfg
        self.H, self.W = geometry.size
        self.K = geometry.cameras.K[f]
        self.d = np.asarray(geometry.depth[f])
        self.conf = np.asarray(geometry.confidence_or_ones(f))
        self.masks = masks
        self.scores = scores
        with np.errstate(invalid="ignore"):
            self.valid = np.isfinite(self.d) & (self.d > 0)
        self.in_range = None
        if cfg.depth_min > 0 or np.isfinite(cfg.depth_max):
            with np.errstate(invalid="ignore"):
                self.in_range = (self.d >= cfg.depth_min) & (self.d <= cfg.depth_max)
        self._trk = None
        self._tracks = None
        # (pixel, track) pairs of the frame's masks, at the geometry's resolution
        if masks is not None and tuple(mask_size) == (self.H, self.W) and _kernels_available():
            from mapping import kernels  # (one compiled pass, the track map with it)

            self.mpix, self.mk, trk, exclusive, self._tracks = kernels.mask_pixels(masks, self.H, self.W)
            self._trk = (trk if exclusive else None,)
        elif masks is not None:
            self.mpix, self.mk = _mask_pixels(masks, mask_size, self.H, self.W)
        else:
            self.mpix, self.mk = np.zeros(0, np.int64), np.zeros(0, np.int32)
        self._code = None
        self._fit = None
        self._fit_maps = None
        self.surviving = self.valid  # pixels that passed the point filters (set by _apply_filters)

    @property
    def valid_in_range(self) -> np.ndarray:
        return self.valid if self.in_range is None else self.valid & self.in_range

    def pixel_flags(self, bad: np.ndarray) -> np.ndarray:
        """(H, W) bool: the pixels of the (pixel, mask) pairs flagged ``bad``."""
        flag = np.zeros(self.H * self.W, dtype=bool)
        flag[self.mpix[bad]] = True
        return flag.reshape(self.H, self.W)

    def mask_tracks(self) -> np.ndarray:
        """The sorted track indices with a mask in the frame (the local codes' order)."""
        if self._tracks is None:
            self._tracks = np.flatnonzero(np.bincount(self.mk)) if len(self.mk) else np.zeros(0, np.int64)
        return self._tracks

    def track_map(self) -> np.ndarray | None:
        """(H * W,) int32 track index of each pixel's mask (-1: none), None where masks overlap."""
        if self._trk is None:
            trk = np.full(self.H * self.W, -1, dtype=np.int32)
            trk[self.mpix] = self.mk
            self._trk = (trk if np.count_nonzero(trk >= 0) == len(self.mpix) else None,)
        return self._trk[0]

    def code_map(self) -> np.ndarray:
        """(H, W) exclusive mask code map, best score on top (as ``Tracks.label_map``), local
        codes 1..n; uint16 (float32 beyond 65534 masks, for OpenCV)."""
        if self._code is None:
            H, W, mpix, mk = self.H, self.W, self.mpix, self.mk
            code = np.zeros(H * W, dtype=np.uint16 if len(self.masks) < 65535 else np.int32)
            trk = self.track_map()
            if len(mpix) and trk is not None:  # exclusive masks: no priorities to settle
                uk = self.mask_tracks()
                local = np.zeros(int(uk[-1]) + 2, code.dtype)
                local[uk + 1] = np.arange(1, len(uk) + 1)
                code = local[trk + 1]
            elif len(mpix):
                prio = np.lexsort((-mk, self.scores[mk]))  # ascending score, then higher index first
                _uk, local = np.unique(mk, return_inverse=True)
                code[mpix[prio]] = (local[prio] + 1).astype(code.dtype)
            code = code.reshape(H, W)
            self._code = code if code.dtype == np.uint16 else code.astype(np.float32)
        return self._code


# -- point filters: (name, predicate) with predicate(frame, keep) -> pixels that pass, or None (off)


def _pass_valid_depth(fr: _FrameData, keep: np.ndarray):
    return fr.valid


def _pass_depth_range(fr: _FrameData, keep: np.ndarray):
    return fr.in_range


def _pass_confidence(fr: _FrameData, keep: np.ndarray):
    return fr.conf >= fr.cfg.conf_min if fr.cfg.conf_min > 0 else None


def _pass_confidence_percentile(fr: _FrameData, keep: np.ndarray):
    p = fr.cfg.conf_drop_percentile
    if not (p > 0 and keep.any()):
        return None
    return fr.conf >= np.percentile(fr.conf[keep], p)


def _pass_not_flying(fr: _FrameData, keep: np.ndarray):
    j = fr.cfg.flying_pixel_jump
    if not j > 0:
        return None
    if _kernels_available():
        from mapping import kernels

        return ~kernels.closer_neighbour(fr.d, fr.valid_in_range, float(j))
    return ~_closer_neighbour(fr.d, fr.valid_in_range, float(j))


#: Filters that remove points, in the order they run; a point is counted by the first that removes it.
POINT_FILTERS = (
    ("invalid_depth", _pass_valid_depth),
    ("depth_range", _pass_depth_range),
    ("confidence", _pass_confidence),
    ("confidence_percentile", _pass_confidence_percentile),
    ("flying_pixel", _pass_not_flying),
)


# -- mask-evidence filters: (name, predicate) with predicate(frame) -> (H, W) pixels whose mask
# evidence is removed (they keep their point, cast no vote), or None (off)


def _bleeds_past_edge(fr: _FrameData):
    r = int(fr.cfg.mask_depth_edge_px)
    if r <= 0 or not len(fr.mpix):
        return None
    return fr.pixel_flags(_mask_depth_edges(fr.d, fr.surviving, fr.mpix, fr.mk, fr.W, r, float(fr.cfg.mask_depth_jump)))


def _bleeds_past_silhouette(fr: _FrameData):
    cfg = fr.cfg
    if not (cfg.mask_silhouette_jump > 0 or cfg.mask_silhouette_slope > 0) or not len(fr.mpix):
        return None
    if cfg.mask_silhouette_jump > 0:
        jump = float(cfg.mask_silhouette_jump)
    else:  # in pixel footprints: slope * z / f
        jump = float(cfg.mask_silhouette_slope) / (0.5 * float(fr.K[0, 0] + fr.K[1, 1]))
    trk = fr.track_map()
    if trk is not None and _kernels_available():  # exclusive masks: the compiled pass, per pixel
        from mapping import kernels

        behind, steps = _silhouette_thresholds(fr.d, fr.surviving, jump)
        return kernels.silhouette_flags(trk, fr.surviving, fr.d, steps, jump, behind)
    # overlapping masks (no track map) or no numba: the numpy reference (the compiled path of
    # _behind_silhouette would rebuild the same track map only to find it overlapping)
    return fr.pixel_flags(_behind_silhouette(fr.d, fr.surviving, fr.mpix, fr.mk, fr.W, jump, kernel="numpy"))


def _near_mask_boundary(fr: _FrameData):
    r = int(fr.cfg.boundary_erosion_px)
    return _boundary(fr.code_map(), r) if r > 0 else None


#: A mask looks eroded (dilated) when its silhouette steps outside (inside) it outnumber the
#: other kinds this many times (:func:`_mask_fit`; at 1, exact masks of touching boxes were
#: taken for dilated ones).
FIT_MARGIN = 2.0


def _fit_maps(code: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_mask_fit`'s maps of a code map: ``near`` (H, W) the code dilated by ``r`` px
    (Chebyshev; uncovered pixels take a mask within ``r`` px, the highest code) and ``dist``
    (H, W) float32 the Chebyshev distance of a covered pixel to the nearest uncovered one (1 on
    the mask's edge), clipped at ``r + 1``."""
    import cv2

    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    near = cv2.dilate(code, k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return near, np.minimum(cv2.distanceTransform((code > 0).astype(np.uint8), cv2.DIST_C, 3), r + 1)


def _mask_fit(code: np.ndarray, d: np.ndarray, valid: np.ndarray, jump: float, r: int,
              kernel: str = "auto", maps: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Which masks look eroded or dilated, over the local mask codes of ``code`` (index 0
    unused): ``(eroded (n + 1,) bool, dilation (n + 1,) int px, 0 when not dilated)``.

    A silhouette is a depth step (4-neighbours more than ``jump`` apart relative to the nearer).
    Each step near a mask is one of: across the mask's edge (an exact mask), within ``r`` px
    inside it (of an uncovered pixel), both pixels in the mask (a dilated mask: the step is the
    object's true edge), or within ``r`` px outside it, both pixels uncovered (an eroded mask:
    the object goes on past the mask's edge). A mask looks eroded (dilated) when its steps
    outside (inside) outnumber the other two kinds together ``FIT_MARGIN`` times; its dilation
    is the median distance of its inside steps from the mask's edge. Contacts without a step
    (an object on the table) count for none.

    ``kernel``: ``"numpy"`` (the reference), ``"numba"`` (:func:`mapping.kernels.fit_counts`:
    the counts in one pass over the pixel pairs, same numbers) or ``"auto"``. ``maps``:
    :func:`_fit_maps` of ``code`` when already made."""
    jump = float(jump)  # (a Python float: float32 arithmetic with the float32 depth)
    n = int(code.max()) if code.size else 0
    near, dist = _fit_maps(code, r) if maps is None else maps
    from mapping import kernels

    if kernel != "numpy" and kernels.available():
        outside, across, depth_hist = kernels.fit_counts(code, near, dist, d, valid, jump, r, n)
    else:
        outside, across, depth_hist = _fit_counts(code.astype(np.int64), near.astype(np.int64), dist.astype(np.int64),
                                                  d, valid, jump, r, n)
    hist = depth_hist.reshape(n + 1, r + 2)
    inside = hist.sum(axis=1)
    dilated = inside > FIT_MARGIN * (across + outside)
    width = np.argmax(np.cumsum(hist, axis=1) >= 0.5 * inside[:, None], axis=1)
    return outside > FIT_MARGIN * (across + inside), np.where(dilated, width, 0)


def _fit_counts(ci, near, dist, d, valid, jump, r, n):
    """:func:`_mask_fit`'s step counts, the numpy reference of ``mapping.kernels.fit_counts``."""
    dd = np.where(valid, d, np.nan).astype(np.float32)
    outside, across = np.zeros(n + 1), np.zeros(n + 1)
    depth_hist = np.zeros((n + 1) * (r + 2))
    with np.errstate(invalid="ignore"):
        for a, b, ca, cb, na, da, db in (
            (dd[:, 1:], dd[:, :-1], ci[:, 1:], ci[:, :-1], near[:, 1:], dist[:, 1:], dist[:, :-1]),
            (dd[1:, :], dd[:-1, :], ci[1:, :], ci[:-1, :], near[1:, :], dist[1:, :], dist[:-1, :]),
        ):
            step = np.abs(a - b) > jump * np.fmin(a, b)
            sel = step & (ca == 0) & (cb == 0) & (na > 0)
            outside += np.bincount(na[sel], minlength=n + 1)
            sel = step & ((ca == 0) != (cb == 0))
            across += np.bincount(np.maximum(ca, cb)[sel], minlength=n + 1)
            e = np.minimum(da, db)
            sel = step & (ca == cb) & (ca > 0) & (e <= r)
            depth_hist += np.bincount(ca[sel] * (r + 2) + e[sel], minlength=len(depth_hist))
    return outside, across, depth_hist


def _fit_radius(fr: _FrameData) -> int:
    return int(fr.cfg.mask_fit_px)


def _frame_mask_fit(fr: _FrameData):
    """:func:`_mask_fit` of the frame's code map (cached on the frame), None when off."""
    r = _fit_radius(fr)
    if r <= 0 or not len(fr.mpix):
        return None
    if fr._fit is None:
        slope = float(fr.cfg.mask_silhouette_slope) or 6.0
        jump = fr.cfg.mask_silhouette_jump or slope / (0.5 * float(fr.K[0, 0] + fr.K[1, 1]))
        fr._fit_maps = _fit_maps(fr.code_map(), r)
        fr._fit = _mask_fit(fr.code_map(), fr.d, fr.valid, float(jump), r, maps=fr._fit_maps)
    return fr._fit


def _dilated_rim(fr: _FrameData):
    """Pixels of a mask that looks dilated (:func:`_mask_fit`) within its dilation of its edge
    (towards uncovered pixels): they may be background, so they cast no vote for it."""
    fit = _frame_mask_fit(fr)
    if fit is None or not fit[1].any():
        return None
    code = fr.code_map()
    # (a dilation is at most mask_fit_px: the distance clipped at mask_fit_px + 1 compares alike)
    if _kernels_available():
        from mapping import kernels

        return kernels.dilated_rim(code, fr._fit_maps[1], fit[1])
    return (code > 0) & (fr._fit_maps[1] <= fit[1][code.astype(np.int64)])


def _near_masks(fr: _FrameData) -> np.ndarray | None:
    """(H, W) int32: for a pixel covered by no mask, the track index of a mask within
    ``mask_fit_px`` (Chebyshev; the best-scored on top wins, as in the code map) that
    looks eroded (:func:`_eroded_masks`), else -1; None when off. Such a pixel is a *near miss*
    of that mask: an eroded mask leaves a rim of its object uncovered (``mapping.missed``)."""
    fit = _frame_mask_fit(fr)
    if fit is None or not fit[0].any():
        return None
    eroded, code = fit[0], fr.code_map()
    uk = fr.mask_tracks()
    if _kernels_available():
        from mapping import kernels

        return kernels.near_tracks(code, fr._fit_maps[0], eroded, uk)
    near = fr._fit_maps[0].astype(np.int64)
    sel = (code == 0) & (near > 0) & eroded[near]
    return np.where(sel, uk[np.maximum(near - 1, 0)], -1).astype(np.int32)


#: Filters that remove mask evidence, in the order they run (``boundary_mode="drop"`` also
#: removes the points of ``mask_boundary``); a pixel is counted by the first that flags it.
EVIDENCE_FILTERS = (
    ("mask_depth_edge", _bleeds_past_edge),
    ("mask_depth_edge", _bleeds_past_silhouette),
    ("mask_boundary", _near_mask_boundary),
    ("mask_dilated_rim", _dilated_rim),
)

#: Filter names in the order they run; ``LiftedPoints.report`` has one count per name.
FILTERS = tuple(dict.fromkeys(name for name, _ in POINT_FILTERS + EVIDENCE_FILTERS))


def _apply_filters(fr: _FrameData, report: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """Run :data:`POINT_FILTERS` then (with masks) :data:`EVIDENCE_FILTERS`, counting each
    removal under its name. Returns ``keep`` (H, W) bool (pixels that become points) and
    ``labelled`` (H, W) bool (pixels whose mask evidence stands; None: all).

    The mask-evidence filters see the pixels that passed every point filter (``fr.surviving``,
    before ``pixel_stride``): a flying pixel is no surface to cut a mask along.
    """
    s = int(fr.cfg.pixel_stride)
    surv = np.ones((fr.H, fr.W), dtype=bool)
    grid = None
    if s > 1:
        grid = np.zeros((fr.H, fr.W), dtype=bool)
        grid[::s, ::s] = True
    n = int(fr.H * fr.W if grid is None else np.count_nonzero(grid))
    report["pixels"] = n
    for name, passes in POINT_FILTERS:
        ok = passes(fr, surv if grid is None else surv & grid)
        if ok is None:
            continue
        surv &= ok
        n0, n = n, int(np.count_nonzero(surv if grid is None else surv & grid))
        report[name] = n0 - n
    fr.surviving = surv
    keep = surv if grid is None else surv & grid
    if fr.masks is None:
        return keep, None
    labelled = None
    for name, flags in EVIDENCE_FILTERS:
        bad = flags(fr)
        if bad is None or not bad.any():
            continue
        new = bad if labelled is None else bad & labelled
        report[name] += int(np.count_nonzero(keep & new))
        labelled = ~bad if labelled is None else labelled & ~bad
        if name == "mask_boundary" and fr.cfg.boundary_mode == "drop":
            keep = keep & ~bad
    return keep, labelled


class _MaskRows(NamedTuple):
    """The masks covering each kept point as CSR rows, and its primary (best) mask."""

    ptr: np.ndarray  #: (M + 1,) int64
    track: np.ndarray  #: (nnz,) int32
    score: np.ndarray  #: (nnz,) float32
    primary_track: np.ndarray  #: (M,) int32, -1 none
    primary_score: np.ndarray  #: (M,) float32


def _mask_rows(fr: _FrameData, flat: np.ndarray, labelled: np.ndarray) -> _MaskRows:
    """The (point, mask) rows of the kept pixels ``flat`` whose evidence stands (``labelled``)."""
    M = len(flat)
    mpix, mk, scores = fr.mpix, fr.mk, fr.scores
    trk = fr.track_map()
    if trk is not None:
        # exclusive masks (label maps, NMS'd SAM masks): at most one mask per pixel, so the
        # CSR rows are a cumulative count and the primary mask is the only one
        ptrack = trk[flat]
        ptrack[~labelled] = -1
        has = ptrack >= 0
        ptr = np.zeros(M + 1, np.int64)
        np.cumsum(has, out=ptr[1:])
        mtrack = ptrack[has]
        mscore = scores[mtrack].astype(np.float32)
        pscore = np.zeros(M, np.float32)
        pscore[has] = mscore
        return _MaskRows(ptr, mtrack, mscore, ptrack, pscore)
    pt_of_pix = np.full(fr.H * fr.W, -1, dtype=np.int64)
    pt_of_pix[flat] = np.arange(M)
    pidx = pt_of_pix[mpix]
    ok = pidx >= 0
    ok[ok] &= labelled[pidx[ok]]
    pidx = pidx[ok]
    mtrack = mk[ok]
    order = np.lexsort((mtrack, pidx))
    pidx = pidx[order]
    mtrack = mtrack[order].astype(np.int32)
    mscore = scores[mtrack].astype(np.float32)
    counts = np.bincount(pidx, minlength=M)
    ptr = np.zeros(M + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    ptrack = np.full(M, -1, np.int32)
    pscore = np.zeros(M, np.float32)
    if len(pidx):
        # primary = highest score, ties -> lower index: sort by (point, -score, track)
        o2 = np.lexsort((mtrack, -mscore, pidx))
        first = np.ones(len(o2), dtype=bool)
        first[1:] = pidx[o2][1:] != pidx[o2][:-1]
        sel = o2[first]
        ptrack[pidx[sel]] = mtrack[sel]
        pscore[pidx[sel]] = mscore[sel]
    return _MaskRows(ptr, mtrack, mscore, ptrack, pscore)


def _no_mask_rows(M: int) -> _MaskRows:
    return _MaskRows(np.zeros(M + 1, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32),
                     np.full(M, -1, np.int32), np.zeros(M, np.float32))


@dataclass
class FramePixels:
    """One frame after lifting's filters, before any point is made (``lift_frames(...,
    points=False)``): which pixels become points and the mask evidence of each, per pixel.

    :meth:`points` makes the frame's :class:`LiftedPoints` (what ``points=True`` yields); fusion's
    compiled per-frame pass (``mapping.kernels.frame_pairs``) reads the pixels directly instead.
    """

    frame: int
    #: (H, W) bool: the pixels that become points
    keep: np.ndarray
    #: (H, W) bool: kept pixels whose mask evidence stands (None: all, with masks)
    labelled: np.ndarray | None
    #: (H, W) float32 evidence weight (None: 1)
    weight: np.ndarray | None
    #: (H, W) int32 track index of a mask within ``mask_fit_px`` of an uncovered pixel (None: none)
    near: np.ndarray | None
    #: (H, W, 3) colour at the depth's resolution (None: grey)
    image: np.ndarray | None
    report: dict
    track_ids: np.ndarray
    sizes: np.ndarray
    #: the frame's inputs (depth, confidence, intrinsics, masks), its pose, the per-call tables
    data: _FrameData
    world_from_cam: np.ndarray
    cache: "_LiftCache"

    @property
    def has_masks(self) -> bool:
        return self.data.masks is not None

    def mask_tracks(self) -> np.ndarray:
        """The sorted track indices with a mask in the frame (the local codes' order)."""
        if self._tracks is None:
            self._tracks = np.flatnonzero(np.bincount(self.mk)) if len(self.mk) else np.zeros(0, np.int64)
        return self._tracks

    def track_map(self) -> np.ndarray | None:
        """(H * W,) int32 track index of the mask covering each pixel, -1 none; None where masks
        overlap (or without masks)."""
        return self.data.track_map() if self.has_masks else None

    def points(self) -> LiftedPoints:
        """The frame's lifted points (world points, colours, mask rows, near misses)."""
        fr = self.data
        H, W = fr.H, fr.W
        flat = np.flatnonzero(self.keep)
        M = len(flat)
        z = np.take(fr.d.reshape(-1), flat)
        xyz = unproject_pixels(fr.K, self.world_from_cam, (H, W), flat, z, self.cache)
        im = self.image
        if im is None:
            rgb = np.full((M, 3), 128, dtype=np.uint8)
        else:
            rgb = np.take(np.asarray(im).reshape(-1, 3), flat, axis=0)
        if not self.has_masks:
            labelled = np.zeros(M, dtype=bool)
            rows = _no_mask_rows(M)
        else:
            labelled = np.ones(M, dtype=bool) if self.labelled is None else self.labelled.reshape(-1)[flat]
            rows = _mask_rows(fr, flat, labelled)
        near_track = None
        if self.near is not None:
            near_track = self.near.reshape(-1)[flat]
            near_track[~labelled | (np.diff(rows.ptr) > 0)] = -1
        report = dict(self.report)
        report["points"] = M
        return LiftedPoints(
            xyz=xyz,
            rgb=np.ascontiguousarray(rgb, dtype=np.uint8),
            frame=np.full(M, self.frame, dtype=np.int32),
            pixel=np.take(self.cache.pixels(H, W), flat).view(np.int32).reshape(M, 2),
            depth=z.astype(np.float32, copy=False),
            conf=fr.conf.reshape(-1)[flat].astype(np.float32),
            weight=np.ones(M, np.float32) if self.weight is None else self.weight.reshape(-1)[flat],
            labelled=labelled,
            mask_ptr=rows.ptr,
            mask_track=rows.track.astype(np.int32, copy=False),
            mask_score=rows.score,
            primary_track=rows.primary_track.astype(np.int32, copy=False),
            primary_score=rows.primary_score,
            track_ids=self.track_ids,
            sizes=self.sizes,
            report=report,
            near_track=near_track,
        )


def _lift_one(
    geometry: Geometry,
    f: int,
    masks: list | None,
    mask_size: tuple[int, int] | None,
    scores: np.ndarray | None,
    track_ids: np.ndarray,
    frames: Frames | None,
    cfg: LiftConfig,
    cache: _LiftCache | None = None,
    points: bool = True,
) -> LiftedPoints | FramePixels:
    """Lift one frame: filters (:func:`_apply_filters`), then (``points``) world points, colours,
    mask rows; ``points=False`` stops after the filters (:class:`FramePixels`).

    ``masks``: the frame's ``(k, y0, x0, crop)`` masks at ``mask_size`` (None: no mask
    evidence); ``scores``: (K,) float32 track scores.
    """
    if cache is None:
        cache = _LiftCache(geometry)
    fr = _FrameData(geometry, f, masks, mask_size, scores, cfg)
    H, W = fr.H, fr.W
    report = {k: 0 for k in FILTERS}
    keep, labelled_full = _apply_filters(fr, report)
    weight_full = None
    if masks is not None and cfg.boundary_soft_px > 0:
        weight_full = _boundary_weight(fr.code_map(), float(cfg.boundary_soft_px))
    near = _near_masks(fr) if masks is not None else None
    report["points"] = int(np.count_nonzero(keep))
    px = FramePixels(f, keep, labelled_full, weight_full, near, _frame_rgb(frames, f, H, W), report, track_ids,
                     geometry.cameras.sizes, fr, cache.Twc[f], cache)
    return px.points() if points else px


def lift_frames(
    geometry: Geometry,
    tracks: Tracks | None,
    frames: Frames | None = None,
    config: LiftConfig = LiftConfig(),
    frame_indices: Sequence[int] | None = None,
    progress: bool = False,
    points: bool = True,
) -> Iterator[LiftedPoints] | Iterator[FramePixels]:
    """Lift frame by frame (memory bounded by one frame): yields one ``LiftedPoints`` per frame
    (``points=False``: one :class:`FramePixels`, the frame after the filters, whose
    :meth:`FramePixels.points` are those points).

    Parameters
    ----------
    geometry : Geometry
        Depth (N, H, W), optional confidence, cameras.
    tracks : Tracks or None
        Masks over the same N frames (any resolution; resized to the depth's by nearest pixel
        centre). ``None`` lifts every valid pixel with no mask evidence.
    frames : Frames or None
        RGB for point colours (resized to the depth's resolution when it differs).
    config : LiftConfig
        Filters (see :class:`mapping.config.LiftConfig`).
    frame_indices : sequence of int, optional
        Frames to lift (default all, in order).
    progress : bool
        Show a tqdm progress bar.

    Conventions: integer (u, v) pixel centres, OpenCV camera-from-world, z-depth.
    """
    _check_inputs(geometry, tracks, frames)
    if not isinstance(config, LiftConfig):
        raise TypeError(f"lift: config must be a LiftConfig, got {type(config).__name__}")
    n = len(geometry)
    idx = range(n) if frame_indices is None else [int(i) for i in frame_indices]
    for i in idx:
        if not 0 <= i < n:
            raise IndexError(f"lift: frame index {i} out of range [0, {n})")
    index = frame_masks_index(tracks) if tracks is not None else None
    scores = tracks.scores.astype(np.float32) if tracks is not None else None
    track_ids = tracks.ids.astype(np.int64) if tracks is not None else np.zeros(0, np.int64)
    cache = _LiftCache(geometry)
    it = idx
    if progress:
        from tqdm import tqdm

        it = tqdm(idx, desc="lift", unit="frame")
    for f in it:
        masks = None
        msize = None
        if tracks is not None:
            masks = index.get(f, [])
            msize = (int(tracks.frame_sizes[f][0]), int(tracks.frame_sizes[f][1]))
        yield _lift_one(geometry, f, masks, msize, scores, track_ids, frames, config, cache, points)


def lift(
    geometry: Geometry,
    tracks: Tracks | None,
    frames: Frames | None = None,
    config: LiftConfig = LiftConfig(),
    frame_indices: Sequence[int] | None = None,
    progress: bool = False,
) -> LiftedPoints:
    """Lift all (or the given) frames into one ``LiftedPoints`` (see :func:`lift_frames`).

    Conventions: integer (u, v) pixel centres, OpenCV camera-from-world, z-depth; output points
    in world coordinates.
    """
    parts = list(lift_frames(geometry, tracks, frames, config, frame_indices, progress))
    ids = tracks.ids.astype(np.int64) if tracks is not None else np.zeros(0, np.int64)
    return LiftedPoints.concatenate(parts, sizes=geometry.cameras.sizes, track_ids=ids)
