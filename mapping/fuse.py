"""Fusion: stream lifted frames into a voxel hash with weighted instance votes -> ``InstanceMap``.

Algorithm (all vectorised numpy; memory is bounded by the number of occupied voxels, not by the
number of frames):

1. **Stream.** Each frame is lifted (``mapping.lift.lift_frames``) and reduced to its voxels
   (``floor(p / voxel_size)``, world-origin grid) with one sort of packed int64 keys (with
   numba, :func:`reduce_frame`: one compiled pass from the frame's kept pixels, same bits). Voxel keys
   map to voxel ids through a sorted key array (new keys are inserted per frame). Per voxel we
   accumulate the point sum (-> centroid), colour sum, point count, confidence sum and the number
   of masked points; per ``(voxel, label)`` the vote weight, point/colour sums and the number of
   frames, where a point inside mask ``k`` votes ``confidence x score_k`` for ``k`` and a point
   covered by no mask votes ``confidence x background_weight`` for background, tagged with the
   set of masks present in its frame (boundary-abstaining points only add geometry).
2. **Associate** (per-view masks only, ``Tracks.consistent == False``): masks are grouped across
   views by voxel overlap (``mapping.associate``), then their votes are pooled per group.
3. **Merge** labels whose vote supports overlap by ``>= merge_overlap``.
4. **Label** each voxel with the winning instance: its weight must beat every single opposing
   label (each other instance, and the background votes of frames in which that instance was
   segmented: a view that missed an object says nothing about it) and its share must be
   ``>= vote_threshold``; else -1 (kept as unassigned scene points). Then a 3D majority filter
   over the observed voxels (``smooth_iterations``) fills holes where most neighbours hold one
   object and the voxel has votes for it, and objects are extended over unassigned voxels of
   their surface that no view opposes (``grow_iterations``, ``mapping.missed``: masks missed or
   eroded there).
5. **Parts**: a voxel can hold two surfaces (an object resting on the table). Minority
   instances with share ``>= part_share`` seen in ``>= part_min_views`` frames, or with share
   ``>= part_offset_share`` whose points lie ``>= part_offset_voxels`` off the plane of the
   surface that owns the voxel, keep their points as their own map point; the voxel's remaining
   points form an unassigned point when they are substantial. The map therefore has one point
   per (voxel, surface part), at the centroid of that part's points.
6. **Split** each instance into 3D-connected parts; the largest keeps the id, the rest become
   unassigned (reported). Instances under ``min_object_voxels`` dissolve.

>>> import numpy as np
>>> from samv3d.synth import wall_scene
>>> geometry, tracks = wall_scene()      # two views of a wall 1 m away, two objects on it
>>> m = fuse(geometry, tracks)           # voxel size derived from the depth
>>> [o.id for o in m.objects], m.meta["fuse"]["unassigned_masked_fraction"]
([1, 2], 0.0)
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Iterable, NamedTuple, Sequence

import numpy as np

from mapping.associate import associate_masks, cooccurrence, overlap_scores, union_find_merge
from mapping.config import FuseConfig, LiftConfig
from mapping.instance_map import InstanceMap, stable_order
from mapping.lift import FramePixels, LiftedPoints, lift_frames
from mapping import missed
from mapping.missed import against_label, extend_unopposed
from samv3d.scene import Cameras, Frames, Geometry, Tracks

__all__ = ["fuse", "fuse_points", "auto_voxel_size", "reduce_batch", "reduce_frame", "FrameVotes", "VoxelVotes", "pack_keys", "unpack_keys"]

log = logging.getLogger("samv3d.mapping")

_OFF = 1 << 20  # voxel coordinate offset (21 bits per axis, signed range +-2^20)
_AX = (1 << 21) - 1
_CODE_BITS = 24  # vote keys: voxel id << 24 | label code
_CODE_MASK = (1 << _CODE_BITS) - 1
BG_FLAG = 1 << 23  # background vote codes: BG_FLAG | signature id (the set of masks present in its frame)
ANY_SIG = BG_FLAG - 1  # signature of collapsed background votes: they count against every instance


def pack_keys(g: np.ndarray) -> np.ndarray:
    """(M, 3) int voxel coordinates -> (M,) int64 keys (21 bits per axis, x major).

    Conventions: coordinates ``floor(p / voxel_size)`` must lie in ``[-2^20, 2^20)``.
    """
    g = np.asarray(g, dtype=np.int64) + _OFF
    if len(g) and (g.min() < 0 or g.max() > _AX):
        raise ValueError("voxel coordinates exceed +-2^20 voxels per axis: the voxel size is too small for this scene")
    return (g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2]


def unpack_keys(k: np.ndarray) -> np.ndarray:
    """(M,) int64 keys -> (M, 3) int64 voxel coordinates (inverse of :func:`pack_keys`)."""
    k = np.asarray(k, dtype=np.int64)
    return np.stack([(k >> 42) & _AX, (k >> 21) & _AX, k & _AX], axis=1) - _OFF


def _bits(x: int) -> int:
    return max(1, int(x).bit_length())


def _kernels():
    """The compiled kernels module (imported on first use: numba's import is not free)."""
    from mapping import kernels

    return kernels


def resolve_kernel(kernel: str) -> str:
    """``"auto"`` -> ``"numba"`` when numba imports, else ``"numpy"``; ``"numba"`` without numba is
    an error naming the extra."""
    if kernel == "auto":
        return "numba" if _kernels().available() else "numpy"
    if kernel == "numba" and not _kernels().available():
        raise ImportError("fusion kernel 'numba' needs numba: pip install 'samv3d[fast]'")
    if kernel not in ("numpy", "numba"):
        raise ValueError(f"unknown fusion kernel {kernel!r}; expected 'auto', 'numpy' or 'numba'")
    return kernel


# --------------------------------------------------------------------------------------------
# voxel size
# --------------------------------------------------------------------------------------------


def auto_voxel_size(geometry: Geometry, max_frames: int = 8, stride: int = 4) -> float:
    """A data-derived voxel size: ``max(median_depth / 200, 1.5 x median pixel footprint)``.

    Over up to ``max_frames`` evenly spaced frames (every ``stride``-th pixel): the median valid
    z-depth sets the scale of the scene (0.5 cm at 1 m, 1.5 cm at 3 m; works unchanged for
    non-metric VGGT depth) and the pixel footprint ``z / fx`` bounds it from below so that every
    view puts at least one point in each surface voxel (no holes at low resolution).
    """
    n = len(geometry)
    idx = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
    Z, F = [], []
    for f in idx:
        d = geometry.depth[f, ::stride, ::stride]
        ok = np.isfinite(d) & (d > 0)
        if ok.any():
            Z.append(d[ok].astype(np.float64))
            F.append(d[ok] / geometry.cameras.K[f, 0, 0])
    if not Z:
        raise ValueError("auto_voxel_size: no valid depth in the sampled frames")
    vs = max(float(np.median(np.concatenate(Z))) / 200.0, 1.5 * float(np.median(np.concatenate(F))))
    if not (vs > 0 and np.isfinite(vs)):
        raise ValueError("auto_voxel_size: degenerate depth")
    return vs


# --------------------------------------------------------------------------------------------
# streaming accumulator
# --------------------------------------------------------------------------------------------


@dataclass
class FrameVotes:
    """One batch of lifted points (usually one frame) reduced to its ``(voxel, label)`` pairs.

    Pure data, made by :func:`reduce_batch` without touching the accumulator, so fusion reduces
    frame ``f + 1`` in a worker thread while :meth:`VoxelVotes.add_reduced` folds in frame ``f``.
    """

    n_points: int
    #: (T, 3) int64 rows ``(track index, frame, lifted mask pixels)``, or None without masks
    track_frame_counts: np.ndarray | None
    #: per local frame of the batch: the track indices with a mask there (the signature of the
    #: frame's background votes)
    present: list
    #: (V,) sorted packed keys of the batch's voxels
    voxel_keys: np.ndarray
    #: (V,) masked points per voxel (primary rows of instance pairs)
    masked: np.ndarray
    #: (9, V) float64 per voxel: weight, sum x y z, sum r g b, sum conf, points
    voxel_sums: np.ndarray
    #: (P,) index into ``voxel_keys`` of each pair
    pair_voxel: np.ndarray
    #: (P,) ``k + 1`` for an instance pair of track ``k``; ``-1 - i`` for the background pair of
    #: local frame ``i``
    pair_label: np.ndarray
    #: (9, P) float64 per pair: weight, sum x y z, sum r g b, points, views (1)
    pair_sums: np.ndarray
    #: per entry of ``present``: the track index its background votes are a near miss of
    #: (``LiftedPoints.near_track``), -1 none; None: all -1
    near: list | None = None


def _empty_votes() -> FrameVotes:
    z = np.zeros(0, np.int64)
    return FrameVotes(0, None, [], z, np.zeros(0), np.zeros((9, 0)), z, z, np.zeros((9, 0)))


def _vote_rows(pts: LiftedPoints, use_confidence: bool, background_weight: float):
    """The rows a batch votes with: one per (point, covering mask), one background (or
    abstaining, weight 0) row for a point covered by no mask.

    Returns ``(rp, prim, w, mask_rows)``: the point of each row (None when rows are points),
    the (R,) float32 primary-row flag (None when rows are points), the (R,) float32 vote
    weight (``confidence x weight x score`` or ``x background_weight``), and the (R,) bool
    "row of a mask". A point's geometry is counted on its primary (first) row only.
    """
    M = len(pts)
    nm = np.diff(pts.mask_ptr)
    cw = pts.conf * pts.weight if use_confidence else np.ones(M, np.float32) * pts.weight
    w = np.where(pts.labelled, np.float32(background_weight), np.float32(0.0))
    w *= cw
    if len(pts.mask_track) == 0 or int(nm.max()) <= 1:
        has = nm > 0
        if len(pts.mask_track):
            w[has] = cw[has] * pts.mask_score
        return None, None, w, has
    nrow = np.maximum(nm, 1)
    rp = np.repeat(np.arange(M), nrow)
    has_row = nm[rp] > 0
    prim = np.zeros(len(rp), np.float32)
    prim[np.r_[0, np.cumsum(nrow)[:-1]]] = 1.0
    w = w[rp]
    w[has_row] = cw[rp][has_row] * pts.mask_score
    return rp, prim, w, has_row


def _batch_frames(pts: LiftedPoints, K: int):
    """Per-track pixel counts and the per-frame mask sets of a batch.

    Returns ``(counts, present, frame_of_point)``: (T, 3) rows ``(track, frame, pixels)`` (None
    without masks), the sorted track indices with a mask in each local frame, and the local frame
    index of every point (None for a one-frame batch).
    """
    M = len(pts)
    mt = pts.mask_track
    f0, f1 = int(pts.frame.min()), int(pts.frame.max())
    if f0 == f1:
        if not len(mt):
            return None, [np.zeros(0, np.int64)], None
        c = np.bincount(mt, minlength=K)
        k = np.flatnonzero(c)
        return np.stack([k, np.full(len(k), f0), c[k]], axis=1).astype(np.int64), [k], None
    ufr, finv = np.unique(pts.frame, return_inverse=True)
    mframe = pts.frame[np.repeat(np.arange(M), np.diff(pts.mask_ptr))]
    mloc = finv[np.repeat(np.arange(M), np.diff(pts.mask_ptr))]
    counts = None
    if len(mt):
        F = f1 + 1
        uk, c = np.unique(mt.astype(np.int64) * F + mframe, return_counts=True)
        counts = np.stack([uk // F, uk % F, c], axis=1)
    present = [np.unique(mt[mloc == i]).astype(np.int64) for i in range(len(ufr))]
    return counts, present, finv


def _near_groups(pts: LiftedPoints, K: int, floc: np.ndarray | None, present: list):
    """Background groups of a batch: its local frames, split by the near-miss track of the
    points (``LiftedPoints.near_track``). Returns ``(group of every point or None, the track
    set of each group, the near-miss track of each group or None)``; without near misses the
    groups are the frames (unchanged)."""
    nt = pts.near_track
    if nt is None or not (nt >= 0).any():
        return floc, present, None
    fl = np.zeros(len(pts), np.int64) if floc is None else floc.astype(np.int64)
    ug, ginv = np.unique(fl * (K + 1) + (nt.astype(np.int64) + 1), return_inverse=True)
    return ginv, [present[int(g) // (K + 1)] for g in ug], [int(g) % (K + 1) - 1 for g in ug]


def _local_voxels(xyz: np.ndarray, voxel_size: float):
    """Per-axis voxel coordinates ``floor(p / voxel_size)`` (float32 arithmetic) relative to the
    batch's lowest voxel: ``(g (3 arrays of (M,) int64), lo (3,) int64, bits (bx, by, bz))``."""
    vs32 = np.float32(voxel_size)
    M = len(xyz)
    g = []
    lo = np.zeros(3, np.int64)
    ext = []
    tmp = np.empty(M, np.float32)
    for i in range(3):  # per axis: contiguous 1-D passes (numpy is slow on (M, 3) reductions)
        np.divide(xyz[:, i], vs32, out=tmp)
        np.floor(tmp, out=tmp)
        gi = tmp.astype(np.int64)
        lo[i] = gi.min()
        gi -= lo[i]
        ext.append(int(gi.max()))
        g.append(gi)
    return g, lo, tuple(_bits(e) for e in ext)


def _pair_keys(g, bits, cb: int, code: np.ndarray, rp: np.ndarray | None) -> np.ndarray:
    """Packed local ``(voxel, label code)`` keys of the rows: x | y | z | code, x major."""
    bx, by, bz = bits
    if bx + by + bz + cb > 63:  # pragma: no cover
        raise ValueError("frame spans too many voxels / labels for the packed keys; use a larger voxel_size")
    key = g[0]
    key <<= by + bz
    g[1] <<= bz
    key |= g[1]
    key |= g[2]
    if rp is not None:
        key = key[rp]
    key <<= cb
    key |= code
    return key


def _sorted_runs(key: np.ndarray):
    """Unique sorted keys and the pair id of every row, via one sort of the raster-order runs
    (neighbouring pixels share voxels): ``(unique keys (P,), pair id per row (R,))``."""
    R = len(key)
    rs = np.flatnonzero(key[1:] != key[:-1])
    rs += 1
    rs = np.concatenate([[0], rs])
    kr = key[rs]
    o = np.argsort(kr, kind="stable")
    ks = kr[o]
    newp = np.empty(len(ks), bool)
    newp[0] = True
    np.not_equal(ks[1:], ks[:-1], out=newp[1:])
    pid_run = np.empty(len(rs), np.int64)
    pid_run[o] = np.cumsum(newp) - 1
    return ks[newp], np.repeat(pid_run, np.diff(np.append(rs, R)))


def reduce_batch(pts: LiftedPoints, voxel_size: float, use_confidence: bool = True,
                 background_weight: float = 1.0, kernel: str = "numpy") -> FrameVotes:
    """Reduce one batch of lifted points to its ``(voxel, label)`` pairs: THE per-frame reducer.

    Rows (:func:`_vote_rows`) get a local label code (background of local frame ``i``: ``i``;
    the batch's masks: after those), are packed with their voxel into int64 keys, and summed per
    unique key with float64 ``bincount`` over compact pair ids in row order (no float32 partial
    sums), then per voxel. Works for any batch (overlapping masks, several frames); pure, so it
    runs in a worker thread.

    Conventions: voxels ``floor(p / voxel_size)`` on the world-origin grid (float32 division).
    """
    M = len(pts)
    K = len(pts.track_ids)
    if K >= BG_FLAG:
        raise ValueError(f"more than {BG_FLAG - 1} tracks are not supported")
    if M == 0:
        return _empty_votes()
    counts, present, floc = _batch_frames(pts, K)
    floc, present, near = _near_groups(pts, K, floc, present)
    F = len(present)
    rp, prim, w, mrow = _vote_rows(pts, use_confidence, background_weight)
    mt = pts.mask_track
    tracks_in = np.flatnonzero(np.bincount(mt, minlength=K)) if len(mt) else np.zeros(0, np.int64)
    # local label codes: 0..F-1 background of each local frame, F.. the batch's masks (compact)
    lut = np.zeros(K, np.int64)
    lut[tracks_in] = np.arange(F, F + len(tracks_in))
    code = np.zeros(len(w), np.int64)
    if floc is not None:
        code[:] = floc if rp is None else floc[rp]
    if len(mt):
        code[mrow] = lut[mt]
    cb = _bits(F - 1 + len(tracks_in))
    g, lo, bits = _local_voxels(pts.xyz, voxel_size)
    key = _pair_keys(g, bits, cb, code, rp)
    del g
    if kernel == "numba":
        kp, Sp, pair_vox, vstart, Sv, masked_v = _kernels().reduce_pairs(key, w, pts.xyz, pts.rgb, pts.conf, rp, prim, cb, F)
        lc = kp & ((1 << cb) - 1)
        kv = kp >> cb
        is_inst = lc >= F
    else:
        kp, pid = _sorted_runs(key)
        P = len(kp)
        # per-pair sums (float64): weight, x y z, r g b, conf, points
        Sp = np.empty((9, P), np.float64)
        Sp[0] = np.bincount(pid, weights=w, minlength=P)
        for i in range(3):
            x, c = pts.xyz[:, i], pts.rgb[:, i]
            if rp is not None:  # geometry on primary rows only
                x, c = x[rp] * prim, c[rp] * prim
            Sp[1 + i] = np.bincount(pid, weights=x, minlength=P)
            Sp[4 + i] = np.bincount(pid, weights=c, minlength=P)
        Sp[7] = np.bincount(pid, weights=pts.conf if rp is None else pts.conf[rp] * prim, minlength=P)
        Sp[8] = np.bincount(pid, minlength=P) if rp is None else np.bincount(pid, weights=prim, minlength=P)
        kv = kp >> cb
        lc = kp & ((1 << cb) - 1)
        vstart = np.flatnonzero(np.r_[True, kv[1:] != kv[:-1]])
        pair_vox = np.repeat(np.arange(len(vstart)), np.diff(np.r_[vstart, P]))
        # per voxel: its pairs added in key order (bincount: sequential, as the compiled kernel)
        Sv = np.empty((9, len(vstart)), np.float64)
        for i in range(9):
            Sv[i] = np.bincount(pair_vox, weights=Sp[i], minlength=len(vstart))
        is_inst = lc >= F
        masked_v = np.bincount(pair_vox[is_inst], weights=Sp[8, is_inst], minlength=len(vstart))
    return _frame_votes(M, counts, present, near, F, tracks_in, cb, lo, bits, kv, lc, is_inst, Sp, pair_vox, vstart,
                        Sv, masked_v)


def _frame_votes(M, counts, present, near, F, tracks_in, cb, lo, bits, kv, lc, is_inst, Sp, pair_vox, vstart, Sv,
                 masked_v) -> FrameVotes:
    """The :class:`FrameVotes` of a batch's sorted local pair keys (``kv`` voxel part, ``lc``
    label code) and sums: global labels and voxel keys."""
    label = np.where(is_inst, np.r_[np.zeros(F, np.int64), tracks_in + 1][lc], -1 - lc)
    bx, by, bz = bits
    vl = kv[vstart]
    gk = pack_keys(np.stack([vl >> (by + bz), (vl >> bz) & ((1 << by) - 1), vl & ((1 << bz) - 1)], axis=1) + lo)
    Sp[7] = Sp[8]
    Sp[8] = 1.0  # rows: weight, x y z, r g b, points, views
    return FrameVotes(M, counts, present, gk, masked_v, Sv, pair_vox, label, Sp, near)


def reduce_frame(px: FramePixels, voxel_size: float, use_confidence: bool = True, background_weight: float = 1.0,
                 kernel: str = "numpy") -> FrameVotes:
    """One frame after lifting's filters (``lift_frames(..., points=False)``) -> its
    :class:`FrameVotes`: ``reduce_batch(px.points(), ...)``, which the numpy path runs. The
    numba path runs :func:`mapping.kernels.frame_pairs` instead, one compiled pass from the
    depth pixels and the frame's track map to the pairs (no per-point arrays; same bits), where
    masks are exclusive and the intrinsics skew-free (else the reference)."""
    fr = px.data
    K = len(px.track_ids)
    trk = px.track_map()
    rays = px.cache.rays(fr.K, fr.H, fr.W)
    if kernel != "numba" or rays is None or (px.has_masks and trk is None) or K >= BG_FLAG:
        return reduce_batch(px.points(), voxel_size, use_confidence, background_weight, kernel)
    out = _kernels().frame_pairs(px.keep, fr.d, rays[0], rays[1], px.world_from_cam, voxel_size, trk,
                                 px.labelled, px.near, px.image, fr.conf, px.weight,
                                 np.zeros(0, np.float32) if fr.scores is None else fr.scores, K,
                                 use_confidence, background_weight)
    if out is None:
        return _empty_votes()
    M, c, near_groups, tracks_in, label, gk, Sp, pair_vox, Sv, masked_v = out
    counts = None
    if len(tracks_in):
        counts = np.stack([tracks_in, np.full(len(tracks_in), px.frame), c[tracks_in]], axis=1).astype(np.int64)
    near = None
    if near_groups[-1] > 0:  # near misses: one background group per near-miss track (and frame)
        near = [int(g) - 1 for g in near_groups]
    # (the labels, voxel keys and pair rows of _frame_votes made in the kernel)
    return FrameVotes(M, counts, [tracks_in.astype(np.int64)] * len(near_groups), gk, masked_v, Sv, pair_vox, label, Sp,
                      near)


class VoxelVotes:
    """Streaming voxel hash with per-voxel statistics and per-(voxel, label) vote weights.

    Label codes: 0 = background, ``k + 1`` = track index ``k``. Feed frames with :meth:`add`,
    then read :meth:`votes` (consolidated, sorted by voxel then code).
    """

    def __init__(self, voxel_size: float, use_confidence: bool = True, background_weight: float = 1.0,
                 kernel: str = "numpy") -> None:
        self.voxel_size = float(voxel_size)
        self.use_confidence = bool(use_confidence)
        self.background_weight = float(background_weight)
        self.kernel = resolve_kernel(kernel)
        #: numba kernels: packed key -> voxel id hash (else the sorted ``keys`` / ``kid`` arrays)
        self.hash = _kernels().VoxelHash() if self.kernel == "numba" else None
        #: numba kernels: the vote table as a hash (:class:`mapping.kernels.PairTable`, same bits
        #: and schedule as the sorted ``_tab_k`` / ``_tab_w`` table and its buffer)
        self.pairs = _kernels().PairTable() if self.kernel == "numba" else None
        self.keys = np.zeros(0, np.int64)  # sorted packed voxel keys
        self.kid = np.zeros(0, np.int64)  # voxel id of each sorted key
        self.n = 0
        self._cap = 0
        self.vkey = np.zeros(0, np.int64)  # packed key per voxel id
        self.sum_xyz = np.zeros((0, 3), np.float64)
        self.sum_rgb = np.zeros((0, 3), np.float32)  # exact integers up to 2^24 / 255 observations
        self.count = np.zeros(0, np.int32)
        self.sum_conf = np.zeros(0, np.float32)
        self.masked = np.zeros(0, np.int32)
        self.near_vox = np.zeros(0, bool)  # voxels with a near-miss background row (never collapsed)
        self._vk: list[np.ndarray] = []
        self._vw: list[np.ndarray] = []
        self._buffered = 0
        self._tab_k = np.zeros(0, np.int64)
        self._tab_w = np.zeros((9, 0), np.float64)  # rows: weight, sum x y z, sum r g b, points, views
        self.track_frame_counts: list[np.ndarray] = []  # rows (track, frame, pixels)
        self.signatures: list[np.ndarray] = []  # per signature id: track indices present in its frames
        self.signature_near: list[int] = []  # per signature id: the track its votes are a near miss of, -1
        self._sig_index: dict[tuple, int] = {}
        self.n_points = 0
        self.n_frames = 0

    # -- growth ------------------------------------------------------------------------------
    def _grow(self, n_new: int) -> None:
        need = self.n + n_new
        if need <= self._cap:
            return
        cap = max(need, int(self._cap * 1.5) + 1024)
        for name in ("vkey", "sum_xyz", "sum_rgb", "count", "sum_conf", "masked", "near_vox"):
            a = getattr(self, name)
            b = np.zeros((cap,) + a.shape[1:], a.dtype)
            b[: self.n] = a[: self.n]
            setattr(self, name, b)
        self._cap = cap

    def _voxel_ids(self, gk: np.ndarray) -> np.ndarray:
        """Ids of sorted unique keys ``gk``, inserting the new ones (ids in key order)."""
        if self.hash is not None:
            ids = self.hash.insert(gk)
            nn = self.hash.n - self.n
            if nn:
                self._grow(nn)
                new = ids >= self.n
                self.vkey[ids[new]] = gk[new]
                self.n += nn
            return ids
        pos = np.searchsorted(self.keys, gk)
        found = np.zeros(len(gk), dtype=bool)
        inr = pos < len(self.keys)
        found[inr] = self.keys[pos[inr]] == gk[inr]
        ids = np.empty(len(gk), dtype=np.int64)
        ids[found] = self.kid[pos[found]]
        new = ~found
        nn = int(new.sum())
        if nn:
            self._grow(nn)
            nid = np.arange(self.n, self.n + nn, dtype=np.int64)
            ids[new] = nid
            self.keys = np.insert(self.keys, pos[new], gk[new])
            self.kid = np.insert(self.kid, pos[new], nid)
            self.vkey[self.n : self.n + nn] = gk[new]
            self.n += nn
        return ids

    # -- one frame ---------------------------------------------------------------------------
    def _signature(self, tracks_present: np.ndarray, near: int = -1) -> int:
        tp = np.ascontiguousarray(tracks_present, dtype=np.int64)
        key = (tp.tobytes(), int(near))
        sid = self._sig_index.get(key)
        if sid is None:
            sid = len(self.signatures)
            if sid >= BG_FLAG:
                raise ValueError("too many distinct per-frame mask sets")
            self._sig_index[key] = sid
            self.signatures.append(tp.copy())
            self.signature_near.append(int(near))
        return sid

    def add(self, pts: LiftedPoints) -> None:
        """Accumulate one batch of lifted points (usually one frame): :func:`reduce_batch`, then
        :meth:`add_reduced`.

        Instance votes get code ``k + 1`` (track index ``k``); background votes get
        ``BG_FLAG | s`` where ``s`` identifies the set of tracks that have a mask in the point's
        frame (:attr:`signatures`), so fusion counts a "no mask here" vote only against objects
        that the segmenter did detect in that frame.
        """
        self.add_reduced(reduce_batch(pts, self.voxel_size, self.use_confidence, self.background_weight, self.kernel))

    def add_reduced(self, r: FrameVotes) -> None:
        """Accumulate one batch reduced by :func:`reduce_batch`."""
        self.n_frames += 1
        if r.n_points == 0:
            return
        self.n_points += r.n_points
        if r.track_frame_counts is not None:
            self.track_frame_counts.append(r.track_frame_counts)
        near = r.near if r.near is not None else [-1] * len(r.present)
        sids = np.array([self._signature(p, n) for p, n in zip(r.present, near)], np.int64)
        Sv = r.voxel_sums
        if self.pairs is not None and self.n_frames == 1:
            # the chunk fills up to flush_rows before its first fold whatever the scene: room
            # for that (and as many voxels) at once, not by doublings (copies, fresh pages)
            rows = min(self.flush_rows, 16 * r.pair_sums.shape[1]) + r.pair_sums.shape[1]
            self.hash.reserve(rows)
            self.pairs.reserve(rows, rows)
            self._grow(rows)
        ids = self._voxel_ids(r.voxel_keys)
        if r.near is not None:
            near_row = (r.pair_label < 0) & (np.asarray(near, np.int64)[np.maximum(-1 - r.pair_label, 0)] >= 0)
            self.near_vox[ids[r.pair_voxel[near_row]]] = True
        if self.hash is not None:
            _kernels().fold_sums(ids, Sv, r.masked, self.sum_xyz, self.sum_rgb, self.sum_conf, self.masked, self.count)
        else:
            self.sum_xyz[ids] += Sv[1:4].T
            self.sum_rgb[ids] += Sv[4:7].T
            self.sum_conf[ids] += Sv[7]
            self.masked[ids] += np.rint(r.masked).astype(np.int32)
            self.count[ids] += np.rint(Sv[8]).astype(np.int32)
        if self.pairs is not None:  # (the codes made in the kernel)
            self.pairs.add_frame(ids, r.pair_voxel, r.pair_label, sids, r.pair_sums, self.n)
        else:
            pcode = np.where(r.pair_label > 0, r.pair_label, BG_FLAG | sids[np.maximum(-1 - r.pair_label, 0)])
            self._vk.append((ids[r.pair_voxel] << _CODE_BITS) | pcode)
            self._vw.append(r.pair_sums)
        self._buffered += r.pair_sums.shape[1]
        if self._buffered > max(self.flush_rows, self.table_rows):  # amortised: table at most doubles
            self._consolidate()

    #: buffered vote rows that trigger a consolidation (at least the table's size)
    flush_rows = 1_000_000

    @property
    def table_rows(self) -> int:
        """Rows of the consolidated vote table (as of the last consolidation)."""
        return self.pairs.live if self.pairs is not None else len(self._tab_k)

    def _consolidate(self, collapse: bool = True) -> None:
        """Fold the buffered per-frame rows into the sorted vote table.

        The buffered rows are sorted and summed on their own, then merged into the table
        (``searchsorted``: matching keys add, new keys are inserted), so the table is never
        re-sorted. With ``collapse`` (while streaming), voxels with no instance vote so far and
        no near-miss row (``mapping.missed``): their per-signature background rows are collapsed
        into one "against any" row to bound the table; every row of such a voxel is a background
        row, so the collapsed keys keep the table sorted. The last fold (:meth:`votes`) keeps
        them: ``mapping.missed`` reads which frames voted background on voxels with no instance
        vote (the table is at its largest then anyway). With numba kernels,
        :meth:`mapping.kernels.PairTable.consolidate` does the same (same bits).
        """
        if self.pairs is not None:
            self.pairs.consolidate(self.n, collapse, self.near_vox[: self.n])
            self._buffered = 0
            return
        if not self._vk:
            return
        k, w = _reduce(np.concatenate(self._vk), np.concatenate(self._vw, axis=1), self.kernel)
        self._vk, self._vw, self._buffered = [], [], 0
        if len(self._tab_k):
            k, w = _merge_sorted(self._tab_k, self._tab_w, k, w)
        if not collapse:
            self._tab_k, self._tab_w = k, w
            return
        code = k & _CODE_MASK
        vid = k >> _CODE_BITS
        inst_vox = np.zeros(self.n, dtype=bool)
        inst_vox[vid[code < BG_FLAG]] = True
        any_code = BG_FLAG | ANY_SIG
        col = (code >= BG_FLAG) & (code != any_code) & ~inst_vox[vid]
        # voxels with a near-miss row keep all their rows (mapping.missed reads them on voxels
        # with no instance vote); they are few (mask rims), and the keys stay sorted
        col &= ~self.near_vox[vid]
        if col.any():
            k[col] = (vid[col] << _CODE_BITS) | any_code
            st = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
            if len(st) < len(k):
                k, w = k[st], np.add.reduceat(w, st, axis=1)
        self._tab_k, self._tab_w = k, w

    # -- results -----------------------------------------------------------------------------
    def votes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Consolidated ``(voxel_id, code, payload)`` rows sorted by voxel then code; ``payload``
        is (9, R) float64: vote weight, sum of x, y, z, sum of r, g, b, point count, number of
        batches (frames) that voted it."""
        self._consolidate(collapse=False)
        if self.pairs is not None:
            return self.pairs.rows(self.n, False)[:3]
        return self._tab_k >> _CODE_BITS, self._tab_k & _CODE_MASK, self._tab_w

    def track_frames(self) -> np.ndarray:
        """(T, 3) int64 rows ``(track index, frame, lifted mask pixels)`` summed over batches."""
        if not self.track_frame_counts:
            return np.zeros((0, 3), np.int64)
        a = np.concatenate(self.track_frame_counts)
        F = int(a[:, 1].max()) + 1
        key = a[:, 0] * F + a[:, 1]
        uk, inv = np.unique(key, return_inverse=True)
        c = np.bincount(inv, weights=a[:, 2]).astype(np.int64)
        return np.stack([uk // F, uk % F, c], axis=1)

    @property
    def centroids(self) -> np.ndarray:
        return (self.sum_xyz[: self.n] / np.maximum(self.count[: self.n], 1)[:, None])

    @property
    def colors(self) -> np.ndarray:
        c = self.sum_rgb[: self.n] / np.maximum(self.count[: self.n], 1)[:, None]
        return np.clip(np.rint(c), 0, 255).astype(np.uint8)


def _merge_sorted(ka: np.ndarray, wa: np.ndarray, kb: np.ndarray, wb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge two sorted unique key tables with (C, R) payloads: equal keys add, new keys insert.
    ``wa`` may be updated in place where keys match. The numpy path's vote table only: with
    numba kernels the table is a :class:`mapping.kernels.PairTable`."""
    pos = np.searchsorted(ka, kb)
    hit = np.zeros(len(kb), dtype=bool)
    inr = pos < len(ka)
    hit[inr] = ka[pos[inr]] == kb[inr]
    if hit.any():
        wa[:, pos[hit]] += wb[:, hit]
    new = ~hit
    if not new.any():
        return ka, wa
    return np.insert(ka, pos[new], kb[new]), np.insert(wa, pos[new], wb[:, new], axis=1)


def _reduce(k: np.ndarray, w: np.ndarray, kernel: str = "numpy") -> tuple[np.ndarray, np.ndarray]:
    """Sum ``w`` ((R,) or (C, R)) per unique ``k``; returns sorted unique keys and sums."""
    if len(k) == 0:
        return k.astype(np.int64), w.astype(np.float64)
    if kernel == "numba" and w.ndim == 2:
        return _kernels().reduce_sorted(k, w)
    o = np.argsort(k, kind="stable")
    ks = k[o]
    st = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    if w.ndim == 2:
        if len(st) == len(ks):  # already unique: a permutation, no sums
            return ks, np.take(w, o, axis=1)
        # sums per unique key with bincount over the inverse index: no (C, R) gather; the rows
        # of a key are added in their input order, as reduceat over the stable sort would
        inv = np.empty(len(k), np.int64)
        inv[o] = np.repeat(np.arange(len(st)), np.diff(np.append(st, len(ks))))
        out = np.empty((w.shape[0], len(st)), np.float64)
        for i in range(w.shape[0]):
            out[i] = np.bincount(inv, weights=w[i], minlength=len(st))
        return ks[st], out
    return ks[st], np.add.reduceat(w[o].astype(np.float64), st)


# --------------------------------------------------------------------------------------------
# labelling steps
# --------------------------------------------------------------------------------------------


class InstanceRows(NamedTuple):
    """Consolidated instance vote rows, sorted by voxel then code."""

    vox: np.ndarray  #: (R,) int64 voxel id
    code: np.ndarray  #: (R,) int64 label code ``k + 1`` (a track, later a group)
    payload: np.ndarray  #: (9, R) float64 weight, sum x y z, sum r g b, points, views

    @property
    def weight(self) -> np.ndarray:
        return self.payload[0]

    def remap(self, new_code: np.ndarray, kernel: str = "numpy") -> "InstanceRows":
        """Relabel codes (``new_code[code]``) and re-sum per (voxel, code)."""
        k, w = _reduce((self.vox << _CODE_BITS) | new_code[self.code], self.payload, kernel)
        return InstanceRows(k >> _CODE_BITS, k & _CODE_MASK, w)


class BackgroundRows(NamedTuple):
    """Consolidated background ("no mask here") vote rows, sorted by voxel."""

    vox: np.ndarray  #: (B,) int64 voxel id
    sig: np.ndarray  #: (B,) int64 signature id (the set of masks present in the vote's frame)
    weight: np.ndarray  #: (B,) float64 vote weight


class Winners(NamedTuple):
    """The label of every voxel (:func:`_winners`)."""

    label: np.ndarray  #: (V,) int64 winning code, -1 unassigned
    score: np.ndarray  #: (V,) float64 the winner's share (unassigned: the top label's share)
    weight: np.ndarray  #: (V,) float64 the winner's vote weight
    denominator: np.ndarray  #: (V,) float64 the winner's share denominator
    row: np.ndarray  #: (V,) int64 the winning instance row, -1
    row_share: np.ndarray  #: (R,) float64 every instance row's share of its voxel
    #: (V, 3) :func:`_owner_centroids` of ``row`` once computed (the growth and the parts read it), else None
    owner_centroids: np.ndarray | None = None

    def owners(self, inst: "InstanceRows", vsum: np.ndarray, kernel: str = "numpy") -> "Winners":
        """These winners with their owners' centroids (computed once per ``row``)."""
        if self.owner_centroids is not None:
            return self
        return self._replace(owner_centroids=_owner_centroids(inst.vox, inst.payload, self.row, vsum, kernel))


class MapPoints(NamedTuple):
    """The map's points before ids: one per (voxel, surface part) (:func:`_parts`)."""

    vox: np.ndarray  #: (E,) int64 voxel id
    group: np.ndarray  #: (E,) int64 group (object candidate), -1 unassigned
    sums: np.ndarray  #: (7, E) float64 sum x y z, sum r g b, points
    score: np.ndarray  #: (E,) float64 vote share
    win_weight: np.ndarray  #: (E,) float64 its vote weight (0 for unassigned rest points)
    denominator: np.ndarray  #: (E,) float64 its share denominator


def _split_rows(acc: "VoxelVotes") -> tuple[InstanceRows, BackgroundRows]:
    if acc.pairs is not None:  # split as the hash table is read out (no boolean passes over the table)
        acc._consolidate(collapse=False)  # the last fold, as votes()
        iv, ic, iW, bv, bs, bw = acc.pairs.rows(acc.n, True)
        return InstanceRows(iv, ic, iW), BackgroundRows(bv, bs, bw)
    vid, code, W = acc.votes()
    isbg = code >= BG_FLAG
    inst = InstanceRows(vid[~isbg], code[~isbg], W[:, ~isbg])
    bg = BackgroundRows(vid[isbg], code[isbg] - BG_FLAG, W[0][isbg])
    return inst, bg


def _winners(inst: InstanceRows, bg: BackgroundRows, member: np.ndarray, n_vox: int, vote_threshold: float,
             kernel: str = "numpy") -> Winners:
    """Label each voxel from its instance rows and background rows.

    ``member[s, c]`` says whether a background vote of signature ``s`` counts against instance
    code ``c`` (its frame had a mask of ``c``). Instance ``k`` wins a voxel when its weight beats
    every single opposing label (each other instance, and the background counted against ``k``),
    strictly, and its share ``P_k / (P_k + other instances + background against k)`` is
    ``>= vote_threshold``. ``kernel="numba"``: :func:`mapping.kernels.winners` (same bits).
    """
    if kernel == "numba":
        return Winners(*_kernels().winners(inst.vox, inst.code, inst.weight, bg.vox, bg.sig, bg.weight, member, n_vox,
                                           vote_threshold))
    iv, ic, iw = inst.vox, inst.code, inst.weight
    bv, bs, bw = bg
    ni = len(iv)
    lab = np.full(n_vox, -1, np.int64)
    win_row = np.full(n_vox, -1, np.int64)
    row_share = np.zeros(ni)
    score = np.zeros(n_vox)
    win_w = np.zeros(n_vox)
    den_v = np.zeros(n_vox)
    bg_tot = np.bincount(bv, weights=bw, minlength=n_vox)
    inst_tot = np.bincount(iv, weights=iw, minlength=n_vox)
    if ni:
        bstart = np.searchsorted(bv, iv, "left")
        cnt = np.searchsorted(bv, iv, "right") - bstart
        npair = int(cnt.sum())
        if npair:
            rep_i = np.repeat(np.arange(ni), cnt)
            off = np.cumsum(cnt) - cnt
            pos = bstart[rep_i] + np.arange(npair) - off[rep_i]
            against_bg = np.bincount(rep_i, weights=bw[pos] * member[bs[pos], ic[rep_i]], minlength=ni)
        else:
            against_bg = np.zeros(ni)
        others = np.maximum(inst_tot[iv] - iw, 0.0)
        # strongest single other instance in the voxel
        o = np.lexsort((ic, -iw, iv))
        first = np.flatnonzero(np.r_[True, iv[o][1:] != iv[o][:-1]])
        top1 = np.zeros(n_vox)
        top2 = np.zeros(n_vox)
        top1_row = np.full(n_vox, -1, np.int64)
        v1 = iv[o[first]]
        top1[v1] = iw[o[first]]
        top1_row[v1] = o[first]
        has2 = np.r_[first[1:], ni] - first >= 2
        top2[v1[has2]] = iw[o[first[has2] + 1]]
        max_other = np.where(top1_row[iv] == np.arange(ni), top2[iv], top1[iv])
        den = iw + others + against_bg
        with np.errstate(invalid="ignore", divide="ignore"):
            share = np.where(den > 0, iw / den, 0.0)
        o2 = np.lexsort((ic, -iw, -share, iv))
        f2 = np.flatnonzero(np.r_[True, iv[o2][1:] != iv[o2][:-1]])
        r = o2[f2]
        v = iv[r]
        ok = (iw[r] > np.maximum(max_other[r], against_bg[r])) & (share[r] >= vote_threshold) & (den[r] > 0)
        lab[v[ok]] = ic[r[ok]]
        win_row[v[ok]] = r[ok]
        row_share = share
        score[v[ok]] = share[r[ok]]
        win_w[v[ok]] = iw[r[ok]]
        den_v[v[ok]] = den[r[ok]]
    un = lab < 0
    tot = bg_tot + inst_tot
    best = np.maximum(bg_tot, np.zeros(n_vox) if not ni else _vmax(iv, iw, n_vox))
    with np.errstate(invalid="ignore", divide="ignore"):
        score[un] = np.where(tot[un] > 0, best[un] / tot[un], 0.0)
    return Winners(lab, score, win_w, den_v, win_row, row_share)


_OFFS26 = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                    if (dx, dy, dz) != (0, 0, 0)], dtype=np.int64)


def _neighbour_ids(acc: "VoxelVotes", vox: np.ndarray) -> np.ndarray:
    """(len(vox), 26) voxel ids of the 26 grid neighbours of voxels ``vox`` (-1: not observed).
    With numba: from the voxels in dense blocks (:class:`mapping.kernels.VoxelBlocks`, made once
    per voxel count and kept on ``acc``; the answers of the sorted-key look-up without numba)."""
    if acc.hash is not None:
        blocks = getattr(acc, "_blocks", None)
        if blocks is None or blocks.n != acc.n:
            blocks = acc._blocks = _kernels().VoxelBlocks(acc.vkey[: acc.n])
        return blocks.neighbours(acc.vkey[vox])
    g = unpack_keys(acc.vkey[vox])
    out = np.full((len(vox), 26), -1, np.int64)
    n = len(acc.keys)
    for j, off in enumerate(_OFFS26):
        q = g + off
        ok = np.all((q >= -_OFF) & (q < _OFF), axis=1)
        qk = pack_keys(q[ok])
        pos = np.minimum(np.searchsorted(acc.keys, qk), n - 1)
        hit = acc.keys[pos] == qk
        col = np.full(len(qk), -1, np.int64)
        col[hit] = acc.kid[pos[hit]]
        out[ok, j] = col
    return out


class _Neighbours:
    """:func:`_neighbour_ids` that keeps the table of its first query (sorted unique voxels) and
    reads later queries of those voxels from it: the growth's later passes ask about voxels of
    its first, the part offsets about voxels of the majority filter (the same ids either way)."""

    def __init__(self, acc: "VoxelVotes") -> None:
        self.acc = acc
        self.vox: np.ndarray | None = None
        self.nb: np.ndarray | None = None

    def __call__(self, vox: np.ndarray) -> np.ndarray:
        vox = np.asarray(vox, np.int64)
        if self.vox is None:
            nb = _neighbour_ids(self.acc, vox)
            if len(vox) and bool((vox[1:] > vox[:-1]).all()):
                self.vox, self.nb = vox, nb
            return nb
        pos = np.minimum(np.searchsorted(self.vox, vox), len(self.vox) - 1)
        hit = self.vox[pos] == vox
        if hit.all():
            return self.nb[pos]
        out = np.empty((len(vox), 26), np.int64)
        out[hit] = self.nb[pos[hit]]
        out[~hit] = _neighbour_ids(self.acc, vox[~hit])
        return out


def _owner_centroids(iv, iP, win_row, vsum, kernel: str = "numpy") -> np.ndarray:
    """(V, 3) centroid of each voxel's *owner*: the winning instance's points, else its points
    outside every instance row (the background part); NaN where the owner has no points.
    ``iP``: (9, R) instance-row payload (weight, sum x y z, sum r g b, points, views); ``vsum``:
    (7, V) per-voxel sums (x y z r g b points). ``kernel="numba"``: :func:`mapping.kernels.owner_centroids`
    (same bits)."""
    if kernel == "numba":
        return _kernels().owner_centroids(iv, iP, win_row, vsum)
    n_vox = vsum.shape[1]
    own_xyz = vsum[0:3] - np.stack([np.bincount(iv, weights=iP[1 + j], minlength=n_vox) for j in range(3)])
    own_n = vsum[6] - np.bincount(iv, weights=iP[7], minlength=n_vox)
    won = win_row >= 0
    own_xyz[:, won] = iP[1:4, win_row[won]]
    own_n[won] = iP[7, win_row[won]]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.ascontiguousarray(np.where(own_n > 0.5, own_xyz / own_n, np.nan).T)  # rows gathered by voxel


def _plane_offsets(acc: "VoxelVotes", cen: np.ndarray, lab: np.ndarray, vox: np.ndarray, want: np.ndarray,
                   query: np.ndarray, neighbours=None) -> np.ndarray:
    """Distance of points ``query`` (C, 3) from a local surface plane near voxels ``vox`` (C,).

    The plane is fitted (PCA) through the centroids ``cen`` (V, 3; NaN = none) of voxel ``vox``
    itself and of its 26 neighbours labelled ``want`` (C,) in ``lab``; the result is ``nan`` where
    no plane fits (fewer than 5 centroids, or an edge or corner: the smallest eigenvalue above a
    quarter of the middle one). Conventions: world coordinates, geometry units. ``neighbours``:
    the look-up of the 26 neighbours (default :func:`_neighbour_ids`).
    """
    if len(vox) == 0:
        return np.zeros(0)
    nb = np.concatenate([vox[:, None], (neighbours or (lambda v: _neighbour_ids(acc, v)))(vox)], axis=1)  # (C, 27)
    if acc.kernel == "numba":  # the moments compiled (same bits), the eigen solve where a plane can fit
        cnt, mean, cov = _kernels().plane_moments(nb, cen, lab, want)
        out = np.full(len(vox), np.nan)
        sel = np.flatnonzero(cnt >= 5)
        sel = sel[~_surely_not_planar(cov[sel])]  # NaN there whatever the solve (~3 in 5 rows)
        if len(sel):
            evals, evecs = _kernels().eigh(cov[sel])  # numpy's, in pieces on the worker threads
            d = np.abs(np.einsum("ci,ci->c", query[sel] - mean[sel], evecs[:, :, 0]))
            out[sel] = np.where(evals[:, 0] <= 0.25 * evals[:, 1], d, np.nan)
        return out
    ok = nb >= 0
    nbc = np.maximum(nb, 0)
    ok &= np.isfinite(cen[nbc, 0])
    ok[:, 1:] &= lab[nbc[:, 1:]] == want[:, None]
    P = np.where(ok[..., None], cen[nbc], 0.0)  # (C, 27, 3)
    cnt = ok.sum(1)
    mean = P.sum(1) / np.maximum(cnt, 1)[:, None]
    D = np.where(ok[..., None], P - mean[:, None], 0.0)
    cov = np.einsum("cki,ckj->cij", D, D) / np.maximum(cnt, 1)[:, None, None]
    evals, evecs = np.linalg.eigh(cov)
    d = np.abs(np.einsum("ci,ci->c", query - mean, evecs[:, :, 0]))
    planar = (cnt >= 5) & (evals[:, 0] <= 0.25 * evals[:, 1])
    return np.where(planar, d, np.nan)


def _surely_not_planar(cov: np.ndarray) -> np.ndarray:
    """(C,) bool: the (C, 3, 3) covariances whose smallest eigenvalue surely exceeds a quarter of
    the middle one (no plane for :func:`_plane_offsets`, whatever the eigen solve gives). A
    closed-form estimate of the eigenvalues (Smith's) only picks a shift ``t`` between ``l1 / 4``
    and ``l0``; Sylvester's law of inertia certifies ``l0 > t`` (``cov - t I`` positive definite)
    and ``l1 < 4 t`` (``cov - 4 t I`` has two eigenvalues below 0), every minor clear of 0 by
    ``1e-12 trace**k`` (``mapping.missed.shifted_minors``)."""
    if not len(cov):
        return np.zeros(0, bool)
    a, d, f = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    q = (a + d + f) / 3
    p1 = cov[:, 0, 1] ** 2 + cov[:, 0, 2] ** 2 + cov[:, 1, 2] ** 2
    p = np.sqrt(((a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2 * p1) / 6)
    with np.errstate(all="ignore"):  # p = 0 (a multiple of I): NaN estimates, no row left out
        r = np.clip(missed.shifted_minors(cov, q)[2] / p**3 / 2, -1.0, 1.0)  # det((cov - q I) / p) / 2
        phi = np.arccos(r) / 3
    l2 = q + 2 * p * np.cos(phi)
    l0 = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    l1 = 3 * q - l0 - l2
    t = (l0 + l1 / 4) / 2
    m1, m2, m3, tr = missed.shifted_minors(cov, t)
    eps = 1e-12
    pd = (m1 > eps * tr) & (m2 > eps * tr**2) & (m3 > eps * tr**3)
    n1, n2, n3, _ = missed.shifted_minors(cov, 4 * t)
    clear = (np.abs(n1) > eps * tr) & (np.abs(n2) > eps * tr**2) & (np.abs(n3) > eps * tr**3)
    sg = np.stack([np.ones_like(n1), np.sign(n1), np.sign(n2), np.sign(n3)])
    below = (sg[1:] != sg[:-1]).sum(0)  # eigenvalues of cov below 4 t
    return (l0 > l1 / 4) & (t > 0) & pd & clear & (below >= 2)


def _sorted_unique(x: np.ndarray) -> np.ndarray:
    """``np.unique`` of an already sorted array (no sort)."""
    return x[np.r_[True, x[1:] != x[:-1]]] if len(x) else x


def _mode_filter(acc, iv, ic, lab, win_row, iterations, majority, neighbours=None):
    """3D majority hole filling over the observed-voxel graph (26-neighbourhood).

    An unassigned (or differently labelled) voxel with instance votes takes object label ``L``
    when more than ``majority`` of its observed neighbours (at least 6) hold ``L`` and the
    voxel itself has votes for ``L``: mask noise (a single-view hole from an eroded or jittered
    boundary, flipped pixels, a dropped view) is outvoted by the coherent surface around it, but
    a voxel never takes a label that no view saw there. Labels are never removed (dropping
    weakly supported object voxels also erodes true object rims with exact masks).
    Only voxels with a vote for a label other than their own are visited: the others cannot
    change (a voxel only takes a label it has votes for), so the result is the same as visiting
    every voxel. Returns new labels and winner rows, and a count. ``neighbours``: the look-up of
    the 26 neighbours (default :func:`_neighbour_ids`).
    """
    cand = _sorted_unique(iv[ic != lab[iv]])
    nb = (neighbours or (lambda v: _neighbour_ids(acc, v)))(cand)
    if acc.kernel == "numba":  # the iterations compiled (same labels and rows)
        lab, win_row = np.ascontiguousarray(lab, np.int64), np.ascontiguousarray(win_row, np.int64)
        filled = _kernels().mode_filter(nb, cand, lab, win_row, iv, ic, len(lab), iterations, majority)
        return lab, win_row, {"filled": filled}
    rk = (iv << _CODE_BITS) | ic  # instance rows by (voxel, code) for lookups
    ro = np.argsort(rk, kind="stable")
    rks = rk[ro]
    filled = 0
    for _ in range(iterations):
        nl = np.where(nb >= 0, lab[np.maximum(nb, 0)], -2)  # -2: not observed
        n_obs = (nl != -2).sum(axis=1)
        # most frequent object label among the neighbours (ties: the smaller code)
        srt = np.sort(nl, axis=1)
        best = np.full(len(cand), -1, np.int64)
        best_n = np.zeros(len(cand), np.int64)
        run = np.ones(len(cand), np.int64)
        for j in range(1, 27):
            same = srt[:, j] == srt[:, j - 1] if j < 26 else np.zeros(len(cand), bool)
            prev = srt[:, j - 1]
            upd = ~same & (prev >= 0) & (run > best_n)
            best = np.where(upd, prev, best)
            best_n = np.where(upd, run, best_n)
            run = np.where(same, run + 1, 1)
        cur = lab[cand]
        q = (cand << _CODE_BITS) | np.maximum(best, 0)
        pos = np.minimum(np.searchsorted(rks, q), len(rks) - 1)
        ok = (best >= 0) & (best != cur) & (n_obs >= 6) & (best_n > majority * n_obs) & (rks[pos] == q)
        if not ok.any():
            break
        lab[cand[ok]] = best[ok]
        win_row[cand[ok]] = ro[pos[ok]]
        filled += int(ok.sum())
    return lab, win_row, {"filled": filled}


def _vmax(v, w, n):
    """Per-voxel max of the weights ``w`` (>= 0) of rows ``v`` (sorted), 0 where none."""
    out = np.zeros(n)
    if len(v):
        st = np.flatnonzero(np.r_[True, v[1:] != v[:-1]])
        out[v[st]] = np.maximum(np.maximum.reduceat(w, st), 0.0)
    return out


def _split_components(vkey: np.ndarray, lab: np.ndarray, gap: int, kernel: str = "numpy") -> tuple[np.ndarray, dict]:
    """Keep each label's largest 3D-connected part; others -> -1. Returns new labels + report.
    ``kernel="numba"``: the nodes by :func:`mapping.kernels.split_nodes` and the components by
    :func:`mapping.kernels.node_components` (same keys; same numbering as scipy's
    ``connected_components``, so the same parts are kept)."""
    rep = {"parts_dropped": 0, "voxels_dropped": 0, "per_label": {}}
    if gap <= 0 or not (lab > 0).any():
        return lab, rep
    sel, L, b, node_key = (_kernels().split_nodes if kernel == "numba" else _split_nodes)(vkey, lab, gap)
    nodes, inv = _unique_inverse(node_key)
    if kernel == "numba":
        comp, ncomp = _kernels().node_components(nodes, b)
    else:
        comp, ncomp = _node_components(nodes, b)
    return _keep_largest(sel, L, inv, comp, ncomp, lab, rep)


def _split_nodes(vkey: np.ndarray, lab: np.ndarray, gap: int):
    """The labelled points ``sel`` (``lab > 0``), their labels, the bits per axis of the cells of
    ``gap`` voxels and the node keys ``label << sum(bits) | cell`` (cells from the grid's corner)."""
    sel = np.flatnonzero(lab > 0)
    g = unpack_keys(vkey[sel]) // gap
    for j in range(3):  # column by column: numpy's axis-0 min / max of (N, 3) crawl
        g[:, j] -= g[:, j].min()
    b = [_bits(int(g[:, j].max()) + 1) for j in range(3)]
    L = lab[sel]
    lb = _bits(int(L.max()))
    if sum(b) + lb > 63:
        raise ValueError("scene too large for the connectivity grid; increase voxel_size")
    cell = (((g[:, 0] << b[1]) | g[:, 1]) << b[2]) | g[:, 2]
    return sel, L, b, (L << sum(b)) | cell


def _unique_inverse(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(k, return_inverse=True)`` of 1-D int64 keys ``k >= 0``: one ``np.sort`` of
    ``k << b | index`` (numpy's vectorised sort of distinct values, no argsort; 44 -> ~20 ms on 0.8 M
    keys) when key and index fit in 63 bits, else ``np.unique``. The unique keys and the inverse
    do not depend on how the sort orders equal keys: the same arrays."""
    n = len(k)
    ib = _bits(n)
    if n == 0 or int(k.min()) < 0 or _bits(int(k.max())) + ib > 63:
        return np.unique(k, return_inverse=True)
    s = np.sort((k << ib) | np.arange(n, dtype=np.int64))
    ks = s >> ib
    first = np.empty(n, bool)
    first[0] = True
    np.not_equal(ks[1:], ks[:-1], out=first[1:])
    inv = np.empty(n, np.intp)
    inv[s & ((1 << ib) - 1)] = np.cumsum(first) - 1
    return ks[first], inv


def _node_components(nodes: np.ndarray, b) -> tuple[np.ndarray, int]:
    """Components of the sorted node keys ``label | cell`` (``b``: bits per cell axis) over
    26-neighbour cells of the same label (scipy's ``connected_components``)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nl = nodes >> sum(b)
    ncell = nodes & ((1 << sum(b)) - 1)
    nc = np.stack([ncell >> (b[1] + b[2]), (ncell >> b[2]) & ((1 << b[1]) - 1), ncell & ((1 << b[2]) - 1)], axis=1)
    rows, cols = [], []
    offs = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)]
    lim = np.array([(1 << bb) - 1 for bb in b])
    for off in offs:
        q = nc + np.array(off)
        inb = np.all((q >= 0) & (q <= lim), axis=1)
        qi = np.flatnonzero(inb)
        qk = (nl[qi] << sum(b)) | ((((q[qi, 0] << b[1]) | q[qi, 1]) << b[2]) | q[qi, 2])
        pos = np.clip(np.searchsorted(nodes, qk), 0, len(nodes) - 1)
        hit = nodes[pos] == qk
        rows.append(qi[hit])
        cols.append(pos[hit])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    n = len(nodes)
    adj = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n, n))
    ncomp, comp = connected_components(adj, directed=False)
    return comp, ncomp


def _keep_largest(sel, L, inv, comp, ncomp, lab, rep) -> tuple[np.ndarray, dict]:
    """The largest component of each label is kept, the others' voxels -> -1 (and reported)."""
    vcomp = comp[inv]  # component per labelled voxel
    csize = np.bincount(vcomp, minlength=ncomp)
    clab = np.zeros(ncomp, np.int64)
    clab[vcomp] = L
    # largest component per label (ties: lowest component index)
    o = np.lexsort((np.arange(ncomp), -csize, clab))
    first = np.r_[True, clab[o][1:] != clab[o][:-1]]
    keep = np.zeros(ncomp, dtype=bool)
    keep[o[first]] = True
    drop_v = ~keep[vcomp]
    out = lab.copy()
    out[sel[drop_v]] = -1
    rep["parts_dropped"] = int((~keep).sum())
    rep["voxels_dropped"] = int(drop_v.sum())
    dl = clab[~keep]
    if len(dl):
        ul, cnt = np.unique(dl, return_counts=True)
        vv = np.bincount(np.searchsorted(ul, clab[vcomp[drop_v]]), minlength=len(ul))
        rep["per_label"] = {int(u): {"parts": int(n_), "voxels": int(x)} for u, n_, x in zip(ul, cnt, vv)}
    return out, rep


# --------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------


def _prefetch(it: Iterable, depth: int = 2):
    """Run an iterator in a background thread, ``depth`` items ahead (numpy releases the GIL,
    so lifting frame f+1 overlaps fusing frame f; memory stays bounded by ``depth`` frames)."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def work():
        try:
            for x in it:
                while not stop.is_set():
                    try:
                        q.put((True, x), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put((True, done))
        except BaseException as e:  # forwarded to the consumer
            q.put((False, e))

    t = threading.Thread(target=work, name="samv3d-lift", daemon=True)
    t.start()
    try:
        while True:
            ok, x = q.get()
            if not ok:
                raise x
            if x is done:
                return
            yield x
    finally:
        stop.set()


def _stream(batches: Iterable[LiftedPoints], cfg: FuseConfig, lrep: dict) -> tuple["VoxelVotes", np.ndarray | None]:
    """Step 1: reduce every batch (worker thread) and fold it into a :class:`VoxelVotes`."""
    acc = VoxelVotes(cfg.voxel_size, cfg.use_confidence, cfg.background_weight, cfg.kernel)
    ids_seen = None

    def reduced(it):  # per-frame reduction in its own thread (numpy / nogil kernels, releases the GIL)
        for b in it:
            red = reduce_frame if isinstance(b, FramePixels) else reduce_batch
            yield b, red(b, acc.voxel_size, acc.use_confidence, acc.background_weight, acc.kernel)

    for b, r in _prefetch(reduced(_prefetch(batches))):
        if ids_seen is None:
            ids_seen = b.track_ids
        acc.add_reduced(r)
        for k, v in b.report.items():
            lrep[k] = lrep.get(k, 0) + int(v)
    return acc, ids_seen


def _associate(acc: "VoxelVotes", inst: InstanceRows, tf: np.ndarray, K: int, cfg: FuseConfig,
               frep: dict) -> tuple[np.ndarray, InstanceRows]:
    """Step 2 (per-view masks only): group masks across views by voxel overlap and pool their
    votes per group. Returns the group of every track and the remapped rows."""
    fac = int(cfg.associate_voxel_factor)
    iv, ic = inst.vox, inst.code
    sup = inst.weight > 0
    cells = iv[sup] if fac == 1 else pack_keys(unpack_keys(acc.vkey[iv[sup]]) // fac)
    _, cell_idx = np.unique(cells, return_inverse=True)
    pair = np.unique((cell_idx.astype(np.int64) << _CODE_BITS) | (ic[sup] - 1))
    rows = np.stack([pair >> _CODE_BITS, pair & _CODE_MASK], axis=1)
    mframes = [set() for _ in range(K)]
    for k, f, _c in tf.tolist():
        mframes[k].add(f)
    group_of_track, arep = associate_masks(rows[:, 0], rows[:, 1], K, mframes, cfg.associate_overlap, cfg.max_pairs)
    frep["association"] = arep
    return group_of_track, inst.remap(np.r_[0, group_of_track + 1].astype(np.int64), acc.kernel)


def _merge(n_vox: int, inst: InstanceRows, bg: BackgroundRows, n_groups: int, cfg: FuseConfig,
           frep: dict, kernel: str = "numpy") -> tuple[np.ndarray, InstanceRows]:
    """Step 3: merge groups whose vote supports overlap by ``>= merge_overlap``; the group with
    the most vote weight represents a merged set. Returns ``merged_into`` and the rows."""
    merged_into = np.arange(n_groups, dtype=np.int64)
    if cfg.merge_overlap is not None and n_groups > 1:
        iv, ic, iw = inst.vox, inst.code, inst.weight
        total = np.bincount(iv, weights=iw, minlength=n_vox) + np.bincount(bg.vox, weights=bg.weight, minlength=n_vox)
        with np.errstate(invalid="ignore", divide="ignore"):
            share = np.where(total[iv] > 0, iw / total[iv], 0.0)
        sup = share >= cfg.support_share
        a, b_, inter, sizes, _s = cooccurrence(iv[sup], ic[sup] - 1, cfg.max_pairs)
        if len(a):
            sc = overlap_scores(a, b_, inter, sizes)
            gw = np.bincount(ic - 1, weights=iw, minlength=n_groups)
            rep = union_find_merge(n_groups, a, b_, sc, cfg.merge_overlap)
            for r in np.unique(rep):
                mem = np.flatnonzero(rep == r)
                merged_into[mem] = mem[np.argmax(gw[mem])]
            frep["merged"] = int((merged_into != np.arange(n_groups)).sum())
            if frep["merged"]:
                inst = inst.remap(np.r_[0, merged_into + 1].astype(np.int64), kernel)
    frep.setdefault("merged", 0)
    return merged_into, inst


def _label(acc: "VoxelVotes", inst: InstanceRows, bg: BackgroundRows, group_of_final_track: np.ndarray,
           n_groups: int, cfg: FuseConfig, frep: dict, vsum: np.ndarray, neighbours=None) -> Winners:
    """Step 4: the winning instance of every voxel (:func:`_winners`), then the 3D majority
    hole filling (:func:`_mode_filter`), then objects extended over unopposed voxels of their
    surface (``mapping.missed``). ``group_of_final_track``: (K,) the (merged) group of each
    track, to know which background votes count against which group; ``vsum``: (7, V)
    per-voxel sums (x y z r g b points); ``neighbours``: the majority filter's look-up of the 26
    neighbours (a :class:`_Neighbours`, kept for :func:`_parts`)."""
    n_sig = len(acc.signatures)
    member = np.ones((n_sig + 1, n_groups + 1), dtype=bool)  # last row: collapsed "any" votes
    if cfg.presence_aware_background:
        member[:n_sig] = False
        for sidx, tr_present in enumerate(acc.signatures):
            if len(tr_present):
                member[sidx, group_of_final_track[tr_present] + 1] = True
    bg = bg._replace(sig=np.where(bg.sig == ANY_SIG, n_sig, bg.sig))
    win = _winners(inst, bg, member, acc.n, cfg.vote_threshold, acc.kernel)
    if cfg.smooth_iterations > 0 and len(inst.vox):
        lab, row, frep["smoothed"] = _mode_filter(acc, inst.vox, inst.code, win.label, win.row,
                                                 int(cfg.smooth_iterations), float(cfg.smooth_majority), neighbours)
        _winner_rows(win, inst, row, acc.kernel)
        win = win._replace(label=lab, row=row)
    if cfg.grow_iterations > 0 and len(inst.vox):
        opposed = _opposed(acc.n, inst, bg, n_sig, acc.kernel)
        # a near miss of an object's mask is no evidence against extending that object
        member = member.copy()
        for sidx, t in enumerate(acc.signature_near):
            if t >= 0:
                member[sidx, group_of_final_track[t] + 1] = False
        win = win.owners(inst, vsum, acc.kernel)
        lab, grown, frep["grown"] = extend_unopposed(
            win.label, _Neighbours(acc), win.owner_centroids, opposed,
            lambda v, c: against_label(bg.vox, bg.sig, bg.weight, member, v, c),
            acc.voxel_size, int(cfg.grow_iterations), acc.kernel)
        win.score[grown] = 0.0
        win = win._replace(label=lab)
    return win


def _winner_rows(win: Winners, inst: InstanceRows, row: np.ndarray, kernel: str = "numpy") -> None:
    """The share, weight and share denominator of every voxel with a winning row ``row`` (the
    majority filter's) from that row, in place in ``win``. With numba:
    :func:`mapping.kernels.winner_rows` (same bits)."""
    if kernel == "numba":
        return _kernels().winner_rows(row, win.row_share, inst.weight, win.score, win.weight, win.denominator)
    on = row >= 0
    r_on = row[on]
    win.score[on] = win.row_share[r_on]
    win.weight[on] = inst.weight[r_on]
    win.denominator[on] = inst.weight[r_on] / np.maximum(win.row_share[r_on], 1e-12)


def _opposed(n_vox: int, inst: InstanceRows, bg: BackgroundRows, any_sig: int, kernel: str = "numpy") -> np.ndarray:
    """(V,) bool: the voxels the growth never takes: voted by some view (the winner rule decided
    them) or with a collapsed background vote (signature ``any_sig``: against every object).
    With numba: :func:`mapping.kernels.opposed` (the same flags)."""
    if kernel == "numba":
        return _kernels().opposed(n_vox, inst.vox, bg.vox, bg.sig, bg.weight, any_sig)
    opposed = np.zeros(n_vox, bool)
    opposed[inst.vox] = True
    opposed[bg.vox[(bg.sig == any_sig) & (bg.weight > 0)]] = True
    return opposed


def _parts(acc: "VoxelVotes", inst: InstanceRows, win: Winners, vsum: np.ndarray, cfg: FuseConfig,
           frep: dict, neighbours=None) -> MapPoints:
    """Step 5: the map's points: the winner of each voxel, minority instances whose share passes
    ``part_share`` (seen in ``part_min_views`` frames) or that lie off the surface owning the
    voxel (``part_offset_voxels``), and the rest of the voxel's points as an unassigned point
    when it is substantial. ``vsum``: (7, V) per-voxel sums (x y z r g b points); ``neighbours``:
    the look-up of the 26 neighbours (:func:`_label`'s)."""
    iv, ic, iP = inst.vox, inst.code, inst.payload
    iw = iP[0]
    n_vox = acc.n
    row_share, win_row = win.row_share, win.row
    is_win = np.zeros(len(iv), dtype=bool)
    is_win[win_row[win_row >= 0]] = True
    part = is_win.copy()
    if cfg.part_share is not None and len(iv):
        part |= (row_share >= cfg.part_share) & (iP[7] > 0) & (iP[8] >= cfg.part_min_views) & ~is_win
    if cfg.part_offset_voxels is not None and len(iv):
        # minority parts that lie off the surface owning the voxel (an object's lowest points
        # above the table it rests on) need neither part_share nor part_min_views
        cand = np.flatnonzero(~part & (row_share >= cfg.part_offset_share) & (iP[7] > 0))
        win = win.owners(inst, vsum, acc.kernel)  # (the growth changes labels, not the winning rows)
        own_c = win.owner_centroids
        cv = iv[cand]
        d = _plane_offsets(acc, own_c, win.label, cv, win.label[cv], (iP[1:4, cand] / iP[7, cand]).T, neighbours)
        off = cand[d >= cfg.part_offset_voxels * float(acc.voxel_size)]
        part[off] = True
        frep["offset_parts"] = int(len(off))
    frac = 0.0 if cfg.part_share is None else cfg.part_share
    if acc.kernel == "numba":  # the points compiled (same bits)
        out = MapPoints(*_kernels().part_points(part, is_win, iv, ic, iP, vsum, row_share, win.score, win.denominator,
                                                win.label, win.row, cfg.part_share is not None, frac))  # (and _grown_rest)
        frep["minority_parts"] = int(np.count_nonzero(part) - is_win.sum())
        return out
    pr = np.flatnonzero(part)
    p_vox, p_grp = iv[pr], ic[pr] - 1
    p_sum = iP[1:8, pr]  # x y z r g b n
    used = np.empty((7, n_vox))
    for j in range(7):  # bincount adds in index order, as np.add.at does (same bits, ~10x faster)
        used[j] = np.bincount(p_vox, weights=p_sum[j], minlength=n_vox)
    rest = vsum - used
    has_part = used[6] > 0
    # the rest of a voxel is its own (unassigned) point when it is a real surface there: at least
    # part_share of the voxel's points (a few stray background votes inside an object are not)
    rest_ok = (rest[6] > 0.5) & (~has_part | ((cfg.part_share is not None) & (rest[6] >= frac * vsum[6])))
    rv = np.flatnonzero(rest_ok)
    frep["minority_parts"] = int(len(pr) - is_win.sum())
    return _grown_rest(MapPoints(
        vox=np.concatenate([p_vox, rv]),
        group=np.concatenate([p_grp, np.full(len(rv), -1, np.int64)]),
        sums=np.concatenate([p_sum, rest[:, rv]], axis=1),
        score=np.concatenate([row_share[pr], win.score[rv]]),
        win_weight=np.concatenate([iw[pr], np.zeros(len(rv))]),
        denominator=np.concatenate([np.where(is_win[pr], win.denominator[p_vox], iw[pr] / np.maximum(row_share[pr], 1e-12)),
                                    np.zeros(len(rv))]),
    ), win)


def _grown_rest(pts: MapPoints, win: Winners) -> MapPoints:
    """The rest point of a voxel that an object was extended over (a label with no winning
    instance row, ``mapping.missed``) is that object's."""
    g = (pts.group < 0) & (win.row[pts.vox] < 0) & (win.label[pts.vox] > 0)
    if not g.any():
        return pts
    return pts._replace(group=np.where(g, win.label[pts.vox] - 1, pts.group))


def _split(acc: "VoxelVotes", pts: MapPoints, n_groups: int, cfg: FuseConfig, frep: dict) -> tuple[MapPoints, dict]:
    """Step 6: keep each group's largest 3D-connected part (the rest -> unassigned), then
    dissolve groups under ``min_object_voxels``. Returns the points and the split report."""
    lab_e, srep = _split_components(acc.vkey[pts.vox], np.where(pts.group >= 0, pts.group + 1, -1), int(cfg.split_gap_voxels),
                                    acc.kernel)
    e_grp = np.where(lab_e > 0, lab_e - 1, -1)
    frep["split"] = srep
    gsz = np.bincount(e_grp[e_grp >= 0], minlength=n_groups)
    tiny = (gsz > 0) & (gsz < cfg.min_object_voxels)
    if tiny.any():
        e_grp[(e_grp >= 0) & tiny[np.maximum(e_grp, 0)]] = -1
    frep["dissolved_small"] = int(tiny.sum())
    return pts._replace(group=e_grp), srep


class ObjectIds(NamedTuple):
    """Step 7's result: object ids and per-object records."""

    instance: np.ndarray  #: (E,) int64 object id of every map point, -1 unassigned
    final: np.ndarray  #: sorted groups that became objects
    frames: dict  #: id -> {frame: pixels}
    scores: dict  #: id -> vote share
    source_ids: dict  #: id -> track id (consistent masks) or None
    meta: dict  #: id -> extra record
    #: (E,) the points in the map's packed order: objects by id (stable), then the unassigned
    #: ones in point order (``InstanceMap.from_points``' order)
    order: np.ndarray | None = None
    #: (V,) per voxel its points in objects (``_masked_report``)
    assigned: np.ndarray | None = None


def _assign_ids(pts: MapPoints, n_groups: int, members: list, merged_into: np.ndarray, track_ids: np.ndarray,
                consistent: bool, tf: np.ndarray, srep: dict, n_vox: int, kernel: str = "numpy") -> ObjectIds:
    """Step 7: object ids (consistent masks keep their track id; per-view groups are numbered by
    size), per-object frames, scores and provenance. ``n_vox``: the voxels (for
    :attr:`ObjectIds.assigned`)."""
    e_grp = pts.group
    K = len(track_ids)
    gsz = np.bincount(e_grp[e_grp >= 0], minlength=n_groups)  # groups are 0..n_groups-1
    final = np.flatnonzero(gsz)  # np.unique of the groups, without a sort
    reps_all = [[] for _ in range(n_groups)]
    for g in range(n_groups):
        reps_all[int(merged_into[g])].extend(members[g])
    oid_of_group = np.full(max(n_groups, 1), -1, np.int64)
    if consistent and (len(track_ids) == 0 or track_ids.max() <= np.iinfo(np.int32).max):
        oid_of_group[final] = track_ids[final]  # group g == track g when consistent
    else:
        sz = gsz[final]
        order = final[np.lexsort((final, -sz))]
        oid_of_group[order] = np.arange(1, len(order) + 1)
    instance, order, run_ids, run_off, den_s, ww_s, assigned = _object_runs(e_grp, oid_of_group, final, pts, n_vox, kernel)

    track_to_final = np.full(K, -1, np.int64)
    for g in final.tolist():
        for k in reps_all[g]:
            track_to_final[k] = oid_of_group[g]
    object_frames: dict[int, dict[int, int]] = {}
    for k, f, c in tf.tolist():
        o = int(track_to_final[k])
        if o > 0:
            d = object_frames.setdefault(o, {})
            d[int(f)] = d.get(int(f), 0) + int(c)
    object_scores, source_ids, object_meta = {}, {}, {}
    # each object's points as one contiguous run, in point order (:func:`_object_runs`): the
    # per-object np.sum over a run adds the same values in the same (pairwise) order as over
    # the boolean selection ``instance == o``, without a pass over all points per object
    for g in final.tolist():
        o = int(oid_of_group[g])
        r = int(np.searchsorted(run_ids, o))
        s0, s1 = (int(run_off[r]), int(run_off[r + 1])) if r < len(run_ids) and run_ids[r] == o else (0, 0)
        tw = den_s[s0:s1].sum()
        object_scores[o] = float(ww_s[s0:s1].sum() / tw) if tw > 0 else 0.0
        mem = sorted(reps_all[g])
        source_ids[o] = int(track_ids[g]) if consistent else None
        meta = {}
        if consistent and len(mem) > 1:
            meta["merged_ids"] = [int(track_ids[k]) for k in mem]
        if not consistent:
            meta["n_masks"] = len(mem)
        pl = srep["per_label"].get(g + 1)
        if pl:
            meta["dropped_parts"] = pl["parts"]
            meta["dropped_voxels"] = pl["voxels"]
        object_meta[o] = meta
    srep["per_label"] = {str(int(oid_of_group[g - 1])) if g - 1 < n_groups and oid_of_group[g - 1] > 0 else f"dissolved:{g - 1}": v
                         for g, v in srep["per_label"].items()}
    return ObjectIds(instance, final, object_frames, object_scores, source_ids, object_meta, order, assigned)


def _object_runs(e_grp: np.ndarray, oid_of_group: np.ndarray, final: np.ndarray, pts: MapPoints, n_vox: int,
                 kernel: str = "numpy"):
    """The object id of every point (``oid_of_group`` of its group, -1 none), the points in the
    map's packed order (ids > 0 by id, stable, then the others in point order), the sorted ids
    > 0 with the offsets of their runs in that order, the runs' denominators and vote weights,
    and per voxel the points with an id > 0. ``final``: the groups with points. With numba:
    :func:`mapping.kernels.object_runs` (same arrays: a counting sort over the ranks of the ids)."""
    if kernel == "numba":
        return _kernels().object_runs(e_grp, oid_of_group, final, pts.vox, pts.sums[6], pts.denominator,
                                      pts.win_weight, n_vox)
    instance = np.where(e_grp >= 0, oid_of_group[np.maximum(e_grp, 0)], -1)
    on = np.flatnonzero(instance > 0)
    srt = on[stable_order(instance[on])]
    ids_s = instance[srt]
    st = np.flatnonzero(np.r_[True, ids_s[1:] != ids_s[:-1]]) if len(ids_s) else np.zeros(0, np.int64)
    order = np.concatenate([srt, np.flatnonzero(instance <= 0)])  # (ids 0 / < -1: from_points raises)
    assigned = np.bincount(pts.vox[on], weights=pts.sums[6, on], minlength=n_vox).astype(np.float64, copy=False)
    return (instance, order, ids_s[st], np.r_[st, len(ids_s)].astype(np.int64), pts.denominator[srt],
            pts.win_weight[srt], assigned)


def _map_rows(order: np.ndarray, pts: MapPoints, instance: np.ndarray, acc: "VoxelVotes"):
    """The map's point arrays in the packed ``order`` (:class:`ObjectIds`): ``(xyz float32 (E, 3),
    rgb uint8 (E, 3), instance, score float32, n_obs int32, conf float32, voxel int64)``, each
    point at the centroid of its sums with their mean colour, its voxel's mean confidence. With
    numba: :func:`mapping.kernels.map_rows` (same bits, one pass)."""
    n_vox = acc.n
    if acc.kernel == "numba":
        return _kernels().map_rows(order, pts.sums, pts.score, pts.vox, instance, acc.sum_conf[:n_vox], acc.count[:n_vox])
    e_sum = pts.sums[:, order]
    n_e = np.maximum(e_sum[6], 1.0)
    # C-ordered (N, 3) rows as from_points keeps them (a transposed astype is F-ordered: copied there)
    xyz = np.ascontiguousarray((e_sum[0:3] / n_e).T, dtype=np.float32)
    rgb = np.ascontiguousarray(np.clip(np.rint(e_sum[3:6] / n_e), 0, 255).T, dtype=np.uint8)
    vconf = acc.sum_conf[:n_vox] / np.maximum(acc.count[:n_vox], 1)
    vox = pts.vox[order]
    return (xyz, rgb, instance[order], pts.score[order].astype(np.float32), np.rint(e_sum[6]).astype(np.int32),
            vconf[vox].astype(np.float32), vox.astype(np.int64))


def _masked_report(acc: "VoxelVotes", pts: MapPoints, instance: np.ndarray, frep: dict,
                   assigned: np.ndarray | None = None) -> None:
    """Masked points that ended up in no object part. ``assigned``: per voxel its points in
    objects when known (:attr:`ObjectIds.assigned`)."""
    n_vox = acc.n
    masked = acc.masked[:n_vox].astype(np.float64)
    n_masked = float(masked.sum())
    if assigned is None:
        asg = instance > 0
        assigned = np.bincount(pts.vox[asg], weights=pts.sums[6, asg], minlength=n_vox)
    frep["masked_points"] = int(n_masked)
    frep["unassigned_masked_fraction"] = float(np.maximum(masked - assigned, 0).sum() / n_masked) if n_masked else 0.0


def fuse_points(
    batches: Iterable[LiftedPoints] | Iterable[FramePixels],
    config: FuseConfig,
    *,
    track_ids: np.ndarray | None = None,
    consistent: bool = True,
    cameras: Cameras | None = None,
    frame_names: Sequence[str] | None = None,
    metric: bool = True,
    lift_report: dict | None = None,
) -> InstanceMap:
    """Fuse batches of lifted points (e.g. ``lift_frames(...)``) into an :class:`InstanceMap`.

    The steps of the module docstring, one function each: :func:`_stream`, :func:`_associate`,
    :func:`_merge`, :func:`_label`, :func:`_parts`, :func:`_split`, :func:`_assign_ids`.

    Parameters
    ----------
    batches : iterable of LiftedPoints or of FramePixels
        Consumed once, streaming (one frame at a time keeps memory bounded). ``FramePixels``
        (``lift_frames(..., points=False)``, what :func:`fuse` passes) are reduced by
        :func:`reduce_frame` (same votes as their points).
    config : FuseConfig
        With ``voxel_size`` resolved (:func:`fuse` derives it from the geometry when None).
    track_ids : (K,) int, optional
        Ids of the tracks the batches' ``mask_track`` indices refer to (default: from the
        first batch).
    consistent : bool
        True: track ids are one object across views (ids kept as object ids). False: per-view
        masks, associated across views by 3D overlap first.
    cameras, frame_names, metric
        Stored in the map.
    lift_report : dict, optional
        Lifting counts to start the map's ``meta["lift"]`` from.
    """
    if not isinstance(config, FuseConfig):
        raise TypeError(f"fuse_points: config must be a FuseConfig, got {type(config).__name__}")
    if config.voxel_size is None:
        raise ValueError("fuse_points: config.voxel_size must be resolved (fuse() derives it with auto_voxel_size)")
    t0 = time.perf_counter()
    cfg = config
    voxel_size = float(cfg.voxel_size)
    lrep: dict[str, int] = dict(lift_report or {})
    acc, ids_seen = _stream(batches, cfg, lrep)
    t_stream = time.perf_counter() - t0
    if track_ids is None:
        track_ids = ids_seen if ids_seen is not None else np.zeros(0, np.int64)
    track_ids = np.asarray(track_ids, dtype=np.int64)
    K = len(track_ids)
    n_vox = acc.n
    inst, bg = _split_rows(acc)
    tf = acc.track_frames()  # (track, frame, pixels)
    frep: dict = {"voxel_size": voxel_size, "voxels": int(n_vox), "vote_rows": int(len(inst.vox) + len(bg.vox)),
                  "points": int(acc.n_points), "frames": int(acc.n_frames), "tracks": K,
                  "frame_mask_sets": len(acc.signatures)}

    # per-view masks: track k -> group (associated object); consistent: group == track
    group_of_track = np.arange(K, dtype=np.int64)
    if not consistent and K:
        group_of_track, inst = _associate(acc, inst, tf, K, cfg, frep)
    n_groups = int(group_of_track.max()) + 1 if K else 0
    members = [[] for _ in range(n_groups)]
    for k in range(K):
        members[int(group_of_track[k])].append(k)
    merged_into, inst = _merge(n_vox, inst, bg, n_groups, cfg, frep, acc.kernel)
    vsum = np.empty((7, n_vox))  # C-ordered (a concatenation of the transposed columns is not: the kernels copied it)
    vsum[0:3], vsum[3:6], vsum[6] = acc.sum_xyz[:n_vox].T, acc.sum_rgb[:n_vox].T, acc.count[:n_vox]
    nbrs = _Neighbours(acc)  # the majority filter's candidates hold the part-offset candidates
    win = _label(acc, inst, bg, merged_into[group_of_track], n_groups, cfg, frep, vsum, nbrs)
    pts = _parts(acc, inst, win, vsum, cfg, frep, nbrs)
    pts, srep = _split(acc, pts, n_groups, cfg, frep)
    ids = _assign_ids(pts, n_groups, members, merged_into, track_ids, consistent, tf, srep, n_vox, acc.kernel)
    _masked_report(acc, pts, ids.instance, frep, ids.assigned)
    frep["objects"] = int(len(ids.final))
    frep["unassigned_points"] = int((ids.instance < 0).sum())
    frep["time_stream_s"] = t_stream
    frep["time_total_s"] = time.perf_counter() - t0
    # the points in the map's packed order already (from_points then gathers nothing)
    xyz, rgb, instance, score, n_obs, conf, vox = _map_rows(ids.order, pts, ids.instance, acc)
    m = InstanceMap.from_points(
        xyz, rgb, instance, score, voxel_size,
        cameras=cameras, frame_names=frame_names, object_frames=ids.frames,
        object_scores=ids.scores, source_ids=ids.source_ids, object_meta=ids.meta,
        point_attrs={"n_obs": n_obs, "conf": conf, "voxel": vox},
        meta={"metric": bool(metric), "units": "m" if metric else "arbitrary", "lift": lrep, "fuse": frep,
              "fuse_config": cfg.to_dict(), "consistent_ids": bool(consistent)},
        packed=True,
    )
    log.info("fused %d points from %d frames into %d voxels (%d map points), %d objects", acc.n_points, acc.n_frames,
             n_vox, len(pts.vox), len(ids.final))
    return m


def fuse(
    geometry: Geometry,
    tracks: Tracks | None,
    frames: Frames | None = None,
    lift_config: LiftConfig = LiftConfig(),
    fuse_config: FuseConfig = FuseConfig(),
    frame_indices: Sequence[int] | None = None,
    progress: bool = False,
) -> InstanceMap:
    """Lift and fuse every frame into an :class:`InstanceMap` (streaming, bounded memory).

    Parameters
    ----------
    geometry : Geometry
    tracks : Tracks or None
        ``tracks.consistent`` selects the consistent-id path or per-view association.
        ``None`` gives a map with no objects (all points unassigned).
    frames : Frames or None
        Colours.
    lift_config, fuse_config : see :mod:`mapping.config`.
    frame_indices : frames to use (default all).
    progress : tqdm bar over frames.

    Conventions: OpenCV camera-from-world, z-depth, integer pixel centres; map units = the
    geometry's (metres when ``geometry.metric``).
    """
    if not isinstance(fuse_config, FuseConfig):
        raise TypeError(f"fuse: fuse_config must be a FuseConfig, got {type(fuse_config).__name__}")
    cfg = fuse_config
    if cfg.voxel_size is None:
        cfg = cfg.replace(voxel_size=auto_voxel_size(geometry))
    names = list(frames.names) if frames is not None else [f"{i:06d}" for i in range(len(geometry))]
    batches = lift_frames(geometry, tracks, frames, lift_config, frame_indices, progress, points=False)
    m = fuse_points(
        batches, cfg,
        track_ids=tracks.ids if tracks is not None else np.zeros(0, np.int64),
        consistent=True if tracks is None else tracks.consistent,
        cameras=geometry.cameras, frame_names=names, metric=geometry.metric,
    )
    m.meta["fuse_config"] = fuse_config.to_dict()  # as given (the resolved size is in meta["fuse"])
    m.meta["lift_config"] = lift_config.to_dict()
    m.meta["voxel_size_auto"] = fuse_config.voxel_size is None
    m.meta["geometry_source"] = geometry.source
    return m
