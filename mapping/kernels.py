"""Compiled fusion kernels (numba, the optional ``samv3d[fast]`` extra).

Each kernel has a numpy reference in ``mapping.fuse``; the two give the same bits (the same
float64 additions in the same order, integer results otherwise; tested in
``tests/mapping/test_kernels.py``). The kernels are serial, so results do not depend on the
number of threads. ``available()`` says whether numba imports; ``FuseConfig.kernel`` picks.

- :class:`VoxelHash`: open-addressing hash of packed voxel keys -> voxel ids (replaces the
  sorted key array that takes an ``np.insert`` per frame);
- :class:`VoxelBlocks`: the 26 grid neighbours of voxels from dense 4x4x4 blocks;
- :func:`fold_sums`: per-voxel running sums;
- :func:`frame_pairs`: one frame's kept depth pixels + track map -> its (voxel, label) pair
  sums in one compiled pass (``mapping.fuse.reduce_frame``; the reference is the frame's
  lifted points through ``reduce_batch``);
- :func:`reduce_sorted`: per-(voxel, code) sums when rows are relabelled
  (``InstanceRows.remap``); the streaming vote table itself is :class:`PairTable`.
"""

from __future__ import annotations

import threading

import numpy as np

from samv3d.jit import HAVE_NUMBA as _HAVE
from samv3d.jit import njit as _njit

__all__ = ["available", "VoxelHash", "VoxelBlocks", "fold_sums", "reduce_sorted", "frame_pairs"]


_AX = (1 << 21) - 1


def available() -> bool:
    """True when numba imports (the ``samv3d[fast]`` extra)."""
    return _HAVE


# --------------------------------------------------------------------------------------------
# worker threads for the labelling passes (each output element depends on its own input only,
# so the pieces give the same bits whatever the number of threads, SAMV3D_THREADS=1 included)
# --------------------------------------------------------------------------------------------

#: elements (queries, voxels, matrices) per piece at least: smaller inputs stay on the caller
MIN_PIECE = 1 << 16
_POOL: list = []  # [(pid, executor or None)]


def _pool():
    """The process's labelling thread pool (None with one thread); a forked child, whose copy of
    the pool has no threads, makes its own."""
    import os

    if not _POOL or _POOL[0][0] != os.getpid():
        from concurrent.futures import ThreadPoolExecutor

        from samv3d.threads import n_threads

        n = n_threads() if _HAVE else 1
        _POOL[:] = [(os.getpid(), ThreadPoolExecutor(max_workers=n, thread_name_prefix="samv3d-fuse") if n > 1 else None)]
    return _POOL[0][1]


def pieces(n: int, min_piece: int | None = None) -> list[tuple[int, int]]:
    """``[0, n)`` cut into one range per worker thread (at least ``min_piece``, default
    :data:`MIN_PIECE`, each; one range with one thread or a small ``n``)."""
    pool = _pool()
    mp = MIN_PIECE if min_piece is None else min_piece
    k = 1 if pool is None else max(1, min(pool._max_workers, n // max(1, mp)))
    step = -(-n // k) if n else 1
    return [(a, min(n, a + step)) for a in range(0, n, step)] or [(0, 0)]


def eigh(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh`` of (C, 3, 3) matrices, pieces on the worker threads (each matrix is
    solved on its own and numpy releases the GIL: the same bits)."""
    cov = np.ascontiguousarray(cov, np.float64)
    w, v = np.empty(cov.shape[:2]), np.empty(cov.shape)

    def solve(a, b):
        w[a:b], v[a:b] = np.linalg.eigh(cov[a:b])

    in_threads(solve, pieces(len(cov), MIN_PIECE // 4))
    return w, v


def in_threads(fn, ranges: list) -> list:
    """``[fn(a, b) for a, b in ranges]``, on the worker threads when there are several ranges
    (``fn`` should spend its time in nogil kernels or numpy calls that release the GIL)."""
    pool = _pool()
    if pool is None or len(ranges) < 2:
        return [fn(a, b) for a, b in ranges]
    futs = [pool.submit(fn, a, b) for a, b in ranges[1:]]
    first = fn(*ranges[0])  # the caller takes a range itself
    return [first] + [f.result() for f in futs]


@_njit
def _slot(k, shift):
    """Fibonacci hash of key ``k`` into a table of 2**(64 - shift) slots."""
    return np.int64((np.uint64(k) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift))


@_njit
def _vslot(k, shift):
    """Slot of packed voxel key ``k`` in a table of 2**(64 - shift) slots: voxels in 4x4x4
    blocks, the block's Fibonacci hash in the high bits and the voxel's place in its block in
    the low 6, so a voxel's grid neighbours (and a frame's voxels, which come in runs) are
    probed in the same few cache lines instead of at random."""
    x, y, z = (k >> 42) & 0x1FFFFF, (k >> 21) & 0x1FFFFF, k & 0x1FFFFF
    b = ((x >> 2) << 42) | ((y >> 2) << 21) | (z >> 2)
    loc = ((x & 3) << 4) | ((y & 3) << 2) | (z & 3)
    return (np.int64((np.uint64(b) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift + 6)) << 6) | loc


@_njit
def _claim(tk, tv, h, k, n):
    """Open-addressing find-or-insert of key ``k`` from slot ``h`` (linear probing, ``tk`` -1 =
    empty, ``len(tk)`` a power of two): ``(slot, id)``, the id ``n`` given to ``k`` when it is new
    (the caller then counts it)."""
    mask = len(tk) - 1
    while True:
        t = tk[h]
        if t == -1:
            tk[h] = k
            tv[h] = n
            return h, n
        if t == k:
            return h, tv[h]
        h = (h + 1) & mask


@_njit
def _insert(tk, tv, shift, keys, n0):
    ids = np.empty(len(keys), np.int64)
    n = n0
    for i in range(len(keys)):
        j = _claim(tk, tv, _vslot(keys[i], shift), keys[i], n)[1]
        ids[i] = j
        if j == n:
            n += 1
    return ids, n


@_njit
def _lookup(tk, tv, shift, keys):
    mask = len(tk) - 1
    out = np.empty(len(keys), np.int64)
    for i in range(len(keys)):
        k = keys[i]
        h = _vslot(k, shift)
        out[i] = -1
        while True:
            t = tk[h]
            if t == -1:
                break
            if t == k:
                out[i] = tv[h]
                break
            h = (h + 1) & mask
    return out


class VoxelHash:
    """Packed voxel key -> voxel id, ids ``0, 1, ...`` in order of first insertion.

    Linear probing over a power-of-two table kept at most half full (doubled and rehashed in
    insertion order when needed, so ids never change).
    """

    def __init__(self, capacity: int = 1 << 16) -> None:
        cap = 1 << max(7, int(capacity - 1).bit_length())  # at least two 64-slot blocks
        self._alloc(cap)
        self.n = 0
        self._order = np.zeros(0, np.int64)  # keys by id (for rehashing)

    def _alloc(self, cap: int) -> None:
        self.tk = np.full(cap, -1, np.int64)
        self.tv = np.zeros(cap, np.int64)
        self.shift = 64 - (cap.bit_length() - 1)

    def reserve(self, n: int) -> None:
        """Room for ``n`` keys in all without rehashing (ids unchanged)."""
        self._make_room(2 * int(n))

    def insert(self, keys: np.ndarray) -> np.ndarray:
        """Ids of unique ``keys`` (int64 >= 0), inserting the new ones (ids in key order)."""
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        self._make_room(2 * (self.n + len(keys)))
        ids, n = _insert(self.tk, self.tv, self.shift, keys, self.n)
        if n > self.n:
            new = ids >= self.n
            if len(self._order) < n:
                grown = np.zeros(max(n, 2 * len(self._order)), np.int64)
                grown[: self.n] = self._order[: self.n]
                self._order = grown
            self._order[ids[new]] = keys[new]
            self.n = int(n)
        return ids

    def _make_room(self, need: int) -> None:
        if need > len(self.tk):
            cap = len(self.tk)
            while cap < need:
                cap *= 2
            old = self._order[: self.n]
            self._alloc(cap)
            _insert(self.tk, self.tv, self.shift, old, 0)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Ids of ``keys``, -1 where absent."""
        return _lookup(self.tk, self.tv, self.shift, np.ascontiguousarray(keys, dtype=np.int64))


@_njit
def _fold_sums(ids, Sv, msrc, sum_xyz, sum_rgb, sum_conf, masked, count):
    # VoxelVotes.add_reduced's five per-voxel sums in one pass (one addition per element)
    for i in range(len(ids)):
        r = ids[i]
        for c in range(3):
            sum_xyz[r, c] += Sv[1 + c, i]
        for c in range(3):
            sum_rgb[r, c] += Sv[4 + c, i]
        sum_conf[r] += Sv[7, i]
        masked[r] += np.int32(np.rint(msrc[i]))
        count[r] += np.int32(np.rint(Sv[8, i]))


def fold_sums(ids, Sv, msrc, sum_xyz, sum_rgb, sum_conf, masked, count) -> None:
    """Per-voxel running sums at the unique voxel ids ``ids`` from a frame's (9, V) voxel sums
    ``Sv`` and masked points ``msrc``, in place: ``sum_xyz[ids] += Sv[1:4].T``, ``sum_rgb[ids] +=
    Sv[4:7].T``, ``sum_conf[ids] += Sv[7]``, and the int32 ``masked[ids] += rint(msrc)``,
    ``count[ids] += rint(Sv[8])``."""
    c = np.ascontiguousarray
    _fold_sums(c(ids, np.int64), c(Sv, np.float64), c(msrc, np.float64), sum_xyz, sum_rgb, sum_conf, masked, count)


@_njit
def _sum_runs(ks, order, w):
    # ks sorted keys, order the stable sort permutation; sums per unique key in input order
    R = len(ks)
    nu = 0
    for i in range(R):
        if i == 0 or ks[i] != ks[i - 1]:
            nu += 1
    C = w.shape[0]
    ku = np.empty(nu, np.int64)
    out = np.zeros((C, nu), np.float64)
    u = -1
    for i in range(R):
        if i == 0 or ks[i] != ks[i - 1]:
            u += 1
            ku[u] = ks[i]
        r = order[i]
        for c in range(C):
            out[c, u] += w[c, r]
    return ku, out


def reduce_sorted(k: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum (C, R) payloads ``w`` per unique key ``k``: sorted unique keys and float64 sums,
    each key's rows added in input order (as ``np.bincount`` over the stable sort)."""
    o = np.argsort(k, kind="stable")
    ks = k[o]
    if len(ks) < 2 or bool(np.all(ks[1:] != ks[:-1])):  # already unique: a permutation, no sums
        return ks, np.take(w, o, axis=1)
    return _sum_runs(ks, o, np.ascontiguousarray(w, dtype=np.float64))


@_njit
def _group_rows(key, w, xyz, rgb, conf, rp, prim, tk, tv, us, uk, S):
    # rows -> unique (voxel, code) keys ``uk[:n]`` in first-seen order (a hash over the
    # raster-order runs: neighbouring pixels share a voxel) and ``S[:n]`` (n, 9) sums per key,
    # each key's rows added in row order from 0.0 (as np.bincount adds). ``tk`` (all -1), ``tv``,
    # ``us``, ``uk``, ``S`` (all 0) are scratch of a reused workspace (see _reset)
    R = len(key)
    has_rp = len(rp) > 0
    lg = 0
    while (1 << lg) < len(tk):
        lg += 1
    shift = np.uint64(64 - lg)
    n = 0
    j = 0
    for r in range(R):
        k = key[r]
        if r == 0 or k != key[r - 1]:
            h, j = _claim(tk, tv, _slot(k, shift), k, n)
            if j == n:
                us[n] = h
                uk[n] = k
                n += 1
        S[j, 0] += np.float64(w[r])
        if has_rp:
            p = rp[r]
            q = prim[r]
            for c in range(3):
                S[j, 1 + c] += np.float64(xyz[p, c] * q)
                S[j, 4 + c] += np.float64(np.float32(rgb[p, c]) * q)
            S[j, 7] += np.float64(conf[p] * q)
            S[j, 8] += np.float64(q)
        else:
            for c in range(3):
                S[j, 1 + c] += np.float64(xyz[r, c])
                S[j, 4 + c] += np.float64(rgb[r, c])
            S[j, 7] += np.float64(conf[r])
            S[j, 8] += 1.0
    return n


@_njit
def _reset(tk, us, S, n):
    for i in range(n):
        tk[us[i]] = -1
        for c in range(9):
            S[i, c] = 0.0


class _Scratch(threading.local):
    """Per-thread scratch of :func:`reduce_pairs`, reused from batch to batch (fresh pages of a
    few MB per frame cost more than the arithmetic)."""

    def __init__(self) -> None:
        self.R = 0

    def get(self, R: int):
        if R > self.R:
            R = max(R, 2 * self.R)
            cap = 16
            while cap < 2 * R:
                cap *= 2
            self.tk = np.full(cap, -1, np.int64)
            self.tv = np.empty(cap, np.int64)
            self.us = np.empty(R, np.int64)
            self.uk = np.empty(R, np.int64)
            self.S = np.zeros((R, 9), np.float64)
            self.R = R
        return self.tk, self.tv, self.us, self.uk, self.S


_SCRATCH = _Scratch()


@_njit
def _voxel_sums(kp, S, order, cb, F):
    # pairs in key order: (P, 9) sums (the caller's (9, P) view: rows written whole), the voxel
    # of each pair, the first pair of each voxel, (9, V) per-voxel sums (a voxel's pairs added
    # in key order from 0.0) and masked points
    n = len(kp)
    nv = 0
    for i in range(n):
        if i == 0 or (kp[i] >> cb) != (kp[i - 1] >> cb):
            nv += 1
    Sp = np.empty((n, 9), np.float64)
    pair_vox = np.empty(n, np.int64)
    vstart = np.empty(nv, np.int64)
    Sv = np.zeros((9, nv), np.float64)
    masked = np.zeros(nv, np.float64)
    lcm = (np.int64(1) << cb) - 1
    v = -1
    for i in range(n):
        if i == 0 or (kp[i] >> cb) != (kp[i - 1] >> cb):
            v += 1
            vstart[v] = i
        pair_vox[i] = v
        o = order[i]
        for c in range(9):
            x = S[o, c]
            Sp[i, c] = x
            Sv[c, v] += x
        if (kp[i] & lcm) >= F:
            masked[v] += S[o, 8]
    return Sp, pair_vox, vstart, Sv, masked


def reduce_pairs(key, w, xyz, rgb, conf, rp, prim, cb: int, F: int):
    """One batch's rows -> ``(kp, Sp, pair_vox, vstart, Sv, masked)`` as ``mapping.fuse.reduce_batch``'s
    numpy reference computes them: sorted unique pair keys, (9, P) per-pair sums (weight, x y z,
    r g b, conf, points), the voxel of each pair, the first pair of each voxel, (9, V) per-voxel
    sums and the masked points per voxel. ``rp`` / ``prim``: the point and primary flag of each
    row, or None when rows are points."""
    e = np.zeros(0, np.int64)
    tk, tv, us, uk, S = _SCRATCH.get(len(key))
    n = 0
    try:
        n = _group_rows(np.ascontiguousarray(key, np.int64), np.ascontiguousarray(w, np.float32),
                        np.ascontiguousarray(xyz, np.float32), np.ascontiguousarray(rgb, np.uint8),
                        np.ascontiguousarray(conf, np.float32), e if rp is None else np.ascontiguousarray(rp, np.int64),
                        np.zeros(0, np.float32) if prim is None else np.ascontiguousarray(prim, np.float32),
                        tk, tv, us, uk, S)
        order = np.argsort(uk[:n])  # unique keys: every sort gives this order (numpy's is the fast one)
        kp = uk[order]
        Sp, pair_vox, vstart, Sv, masked = _voxel_sums(kp, S, order, int(cb), int(F))
        return kp, Sp.T, pair_vox, vstart, Sv, masked  # (9, P) view of the (P, 9) rows
    finally:
        _reset(tk, us, S, n)


# --------------------------------------------------------------------------------------------
# one frame's pixels -> its (voxel, label) pairs (mapping.fuse.reduce_frame), no point arrays
# --------------------------------------------------------------------------------------------


@_njit
def _column_products(R, xn):
    # (W, 3) R[i, 0] * xn[u]: the world point's column terms (_frame_group)
    ax = np.empty((len(xn), 3))
    for u in range(len(xn)):
        for i in range(3):
            ax[u, i] = R[i, 0] * xn[u]
    return ax


@_njit
def _frame_group(keep, d, xn, yn, R, t, vs, trk, all_lab, lab, near, rgb, conf, weight, scores, use_conf, bgw,
                 ht, us, uk, ug, S, ckey, cgc, cj, counts, near_seen, lo, hi):
    # one pass over the kept pixels (raster order = lifting's point order): the world point
    # (float64 arithmetic as camera.unproject_pixels, float32 result), its voxel floor(p / vs)
    # (float32 division as fuse._local_voxels), its label (a mask's track k -> K + 1 + k for
    # labelled pixels, else the near-miss track + 1 of a labelled uncovered pixel, else 0), its
    # vote weight (fuse._vote_rows), grouped by (voxel, label) in point order (the key of the
    # point to the left or above, else a hash probed by 4x4x4 voxel blocks as _vslot); per key
    # the sums of _group_rows (weight, x y z, r g b, conf, points), each key's points added in
    # point order from 0.0. ``ckey`` / ``cgc`` / ``cj`` (W,) the last key (all -1) per image
    # column; ``ht`` (C, 2) the hash (key, label << 32 | id; key -1: empty). Also per-track
    # point counts, the near-miss labels seen, the voxel range (lo, hi). Returns the number of
    # keys (uk[:n] packed voxel, ug[:n] label, S[:n] sums), or -1 - n when the hash reached
    # half full (the caller grows it and runs the frame again)
    W = len(xn)
    K = len(counts)
    C = len(ht)
    lg = 0
    while (1 << lg) < C:
        lg += 1
    shift = np.uint64(64 - lg + 6)
    mask = C - 1
    full = C // 2
    l0, l1, l2 = lo[0], lo[1], lo[2]
    h0, h1, h2 = hi[0], hi[1], hi[2]
    has_lab = len(lab) > 0
    has_near = len(near) > 0
    has_rgb = rgb.shape[0] > 0
    has_w = len(weight) > 0
    n = 0
    j = 0
    pk = np.int64(-1)
    pg = np.int64(-1)
    # the ray products made once per column / row (same products, same order): no division per pixel
    ax = _column_products(R, xn)
    r02, r12, r22 = R[0, 2], R[1, 2], R[2, 2]
    t0, t1, t2 = t[0], t[1], t[2]
    for v in range(len(keep) // W):
        b0 = R[0, 1] * yn[v]
        b1 = R[1, 1] * yn[v]
        b2 = R[2, 1] * yn[v]
        for u in range(W):
            p = v * W + u
            if not keep[p]:
                continue
            z = np.float64(d[p])
            x0 = np.float32(((ax[u, 0] + b0) + r02) * z + t0)
            x1 = np.float32(((ax[u, 1] + b1) + r12) * z + t1)
            x2 = np.float32(((ax[u, 2] + b2) + r22) * z + t2)
            g0 = np.int64(np.floor(x0 / vs))
            g1 = np.int64(np.floor(x1 / vs))
            g2 = np.int64(np.floor(x2 / vs))
            l0, l1, l2 = min(l0, g0), min(l1, g1), min(l2, g2)
            h0, h1, h2 = max(h0, g0), max(h1, g1), max(h2, g2)
            ok = all_lab or (has_lab and lab[p])
            k = trk[p] if ok else -2
            if k >= 0:
                counts[k] += 1
                near_seen[0] = True  # (the near-miss groups are over every point, as fuse._near_groups)
                gc = np.int64(K + 1 + k)
            else:
                nr = near[p] if (has_near and k == -1) else -1
                near_seen[nr + 1] = True
                gc = np.int64(nr + 1)
            # voxel key of the (offset) coordinates: 21 bits per axis as fuse.pack_keys (range
            # checked there); the hash slot by 4x4x4 blocks
            a0, a1, a2 = (g0 + 1048576) & 0x1FFFFF, (g1 + 1048576) & 0x1FFFFF, (g2 + 1048576) & 0x1FFFFF
            key = (a0 << 42) | (a1 << 21) | a2
            if key != pk or gc != pg:
                if ckey[u] == key and cgc[u] == gc:
                    j = cj[u]
                else:
                    blk = ((a0 >> 2) << 42) | ((a1 >> 2) << 21) | (a2 >> 2)
                    h = (np.int64((np.uint64(blk) * np.uint64(0x9E3779B97F4A7C15)) >> shift) << 6) | (
                        ((a0 & 3) << 4) | ((a1 & 3) << 2) | (a2 & 3))
                    while True:
                        e = ht[h, 0]
                        if e == -1:
                            if n == full:
                                return -1 - n
                            ht[h, 0] = key
                            ht[h, 1] = (gc << 32) | n
                            us[n] = h
                            uk[n] = key
                            ug[n] = gc
                            for c in range(9):  # (a new key's sums from 0.0: no zeroing pass after the frame)
                                S[n, c] = 0.0
                            j = n
                            n += 1
                            break
                        if e == key and (ht[h, 1] >> 32) == gc:
                            j = ht[h, 1] & 0xFFFFFFFF
                            break
                        h = (h + 1) & mask
                pk = key
                pg = gc
            ckey[u] = key
            cgc[u] = gc
            cj[u] = j
            cf = np.float32(conf[p])
            wt = weight[p] if has_w else np.float32(1.0)
            cw = cf * wt if use_conf else wt
            if k >= 0:
                w = cw * scores[k]
            elif k == -1:
                w = bgw * cw
            else:
                w = np.float32(0.0) * cw
            S[j, 0] += np.float64(w)
            S[j, 1] += np.float64(x0)
            S[j, 2] += np.float64(x1)
            S[j, 3] += np.float64(x2)
            for c in range(3):  # (grey without colour)
                S[j, 4 + c] += np.float64(rgb[p, c]) if has_rgb else 128.0
            S[j, 7] += np.float64(cf)
            S[j, 8] += 1.0
    lo[0], lo[1], lo[2] = l0, l1, l2
    hi[0], hi[1], hi[2] = h0, h1, h2
    return n


@_njit
def _frame_keys(uk, ug, n, lo, by, bz, cb, code, out):
    # the local sortable key of each of the frame's (voxel, label) pairs, as fuse.reduce_batch
    # packs it: voxel relative to the frame's lowest, x major, then the local label code
    for i in range(n):
        k = uk[i]
        x = ((k >> 42) & 0x1FFFFF) - 1048576 - lo[0]
        y = ((k >> 21) & 0x1FFFFF) - 1048576 - lo[1]
        z = (k & 0x1FFFFF) - 1048576 - lo[2]
        out[i] = ((((x << (by + bz)) | (y << bz) | z)) << cb) | code[ug[i]]


@_njit
def _frame_reset(ht, us, n):
    for i in range(n):
        ht[us[i], 0] = -1


class _FrameScratch(threading.local):
    """Per-thread scratch of :func:`frame_pairs`, reused from frame to frame (fresh pages of
    several MB per frame cost more than the arithmetic): the sums of up to one pair per point and
    a hash sized by the pairs of the frames so far (about 8 slots per pair, so that a frame's
    4x4x4 voxel blocks rarely share slots; grown when a frame fills half of it). The hash is left
    empty (keys -1) after each frame; a key's sums are zeroed as the key is made."""

    def __init__(self) -> None:
        self.R = 0
        self.ht = np.full((0, 2), -1, np.int64)
        self.pairs = 0

    def sums(self, R: int):
        if R > self.R:
            self.R = R = max(R, 2 * self.R, 64)
            self.us = np.empty(R, np.int64)
            self.uk = np.empty(R, np.int64)
            self.ug = np.empty(R, np.int64)
            self.S = np.empty((R, 9), np.float64)
        return self.us, self.uk, self.ug, self.S

    def table(self, pairs: int):
        cap = 128
        while cap < 8 * pairs:
            cap *= 2
        if cap > len(self.ht):
            self.ht = np.full((cap, 2), -1, np.int64)
        return self.ht


_FRAME = _FrameScratch()


def _bits(x: int) -> int:
    return max(1, int(x).bit_length())


def frame_pairs(keep, depth, xn, yn, world_from_cam, voxel_size: float, trk, labelled, near, rgb, conf, weight,
                scores, n_tracks: int, use_confidence: bool, background_weight: float):
    """One frame's kept pixels -> its ``(voxel, label)`` pairs, as ``mapping.fuse.reduce_batch``
    computes them from the frame's lifted points (same bits), in one compiled pass over the
    pixels without making the points.

    ``keep`` (H, W) bool; ``depth``, ``conf`` (H, W); ``xn`` (W,), ``yn`` (H,) the normalised
    pixel coordinates (``camera.RayTables.rays``); ``trk`` (H * W,) int32 track of each pixel's
    mask (exclusive masks; None: no mask evidence); ``labelled`` (H, W) bool or None (all, with
    masks); ``near`` (H, W) int32 near-miss tracks or None; ``rgb`` (H, W, 3) uint8 or None
    (grey); ``weight`` (H, W) float32 or None (1); ``scores`` (K,) float32.

    Returns None for a frame with no kept pixel, else ``(M, counts, near_groups, tracks_in,
    label, voxel_keys, Sp, pair_vox, Sv, masked)``: the points, (K,) points per track, the
    sorted near-miss tracks + 1 of the background groups, the tracks with points, then the
    ``mapping.fuse.FrameVotes`` arrays (``pair_label``, ``voxel_keys``, ``pair_sums``,
    ``pair_voxel``, ``voxel_sums``, ``masked``).
    """
    H, W = keep.shape
    keep = np.ascontiguousarray(keep).reshape(-1)
    M = int(np.count_nonzero(keep))
    if M == 0:
        return None
    K = int(n_tracks)
    counts = np.zeros(K, np.int64)
    near_seen = np.zeros(K + 1, np.bool_)
    lo = np.full(3, np.iinfo(np.int64).max, np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, np.int64)
    e32 = np.zeros(0, np.int32)
    has_masks = trk is not None
    lab = np.zeros(0, np.bool_) if labelled is None or not has_masks else np.ascontiguousarray(labelled).reshape(-1)
    us, uk, ug, S = _FRAME.sums(M)
    ht = _FRAME.table(_FRAME.pairs or M // 4)
    n = 0
    try:
        args = (keep, np.ascontiguousarray(depth).reshape(-1), np.ascontiguousarray(xn, np.float64),
                np.ascontiguousarray(yn, np.float64), np.ascontiguousarray(world_from_cam[:3, :3], np.float64),
                np.ascontiguousarray(world_from_cam[:3, 3], np.float64), np.float32(voxel_size),
                e32 if trk is None else np.ascontiguousarray(trk, np.int32), has_masks and labelled is None, lab,
                e32 if near is None else np.ascontiguousarray(near, np.int32).reshape(-1),
                np.zeros((0, 3), np.uint8) if rgb is None else np.ascontiguousarray(rgb, np.uint8).reshape(-1, 3),
                np.ascontiguousarray(conf).reshape(-1),
                np.zeros(0, np.float32) if weight is None else np.ascontiguousarray(weight, np.float32).reshape(-1),
                np.ascontiguousarray(scores, np.float32), bool(use_confidence), np.float32(background_weight))
        while True:
            n = _frame_group(*args, ht, us, uk, ug, S, np.full(W, -1, np.int64), np.full(W, -1, np.int64),
                             np.zeros(W, np.int64), counts, near_seen, lo, hi)
            if n >= 0:
                break
            _frame_reset(ht, us, -1 - n)  # half full: a bigger hash, the frame again
            n = 0
            ht = _FRAME.table(len(ht) // 4)  # twice the slots
            counts[:], near_seen[:] = 0, False
            lo[:], hi[:] = np.iinfo(np.int64).max, np.iinfo(np.int64).min
        _FRAME.pairs = max(_FRAME.pairs, n)
        near_groups = np.flatnonzero(near_seen)
        F = len(near_groups)
        tracks_in = np.flatnonzero(counts)
        # local label codes: the background groups (near-miss label order), then the tracks
        code = np.zeros(2 * K + 1, np.int64)
        code[near_groups] = np.arange(F)
        code[K + 1 + tracks_in] = np.arange(F, F + len(tracks_in))
        cb = _bits(F - 1 + len(tracks_in))
        bits = tuple(_bits(int(e)) for e in hi - lo)
        bx, by, bz = bits
        if bx + by + bz + cb > 63:  # pragma: no cover
            raise ValueError("frame spans too many voxels / labels for the packed keys; use a larger voxel_size")
        key = np.empty(n, np.int64)
        _frame_keys(uk, ug, n, lo, by, bz, cb, code, key)
        ib = _bits(n)
        if bx + by + bz + cb + ib <= 63:  # unique keys: the argsort order, by one sort of key << ib | index
            key <<= ib
            key |= np.arange(n)
            key.sort()
            order = key & ((1 << ib) - 1)
            kp = key >> ib
        else:  # pragma: no cover - frames spanning over 2^(63 - ib) keys
            order = np.argsort(key)  # unique keys: every sort gives this order
            kp = key[order]
        Sp, pair_vox, vstart, Sv, masked = _voxel_sums(kp, S, order, int(cb), int(F))
        label, gk, ok = _frame_labels(kp, vstart, int(cb), int(F), tracks_in, lo, by, bz, Sp)
        if not ok:
            raise ValueError("voxel coordinates exceed +-2^20 voxels per axis: the voxel size is too small for this scene")
        # the pair sums as a (9, P) view of (P, 9) rows: PairTable.add_frame reads a pair's sums together
        return (M, counts, near_groups, tracks_in, label, gk, Sp.T, pair_vox, Sv, masked)
    finally:
        _frame_reset(ht, us, n)


@_njit
def _frame_labels(kp, vstart, cb, F, tracks_in, lo, by, bz, Sp):
    # what mapping.fuse._frame_votes derives from the sorted local pair keys, in one pass: per
    # pair its label (track k + 1 for code F + i of tracks_in[i] = k, -1 - i for background
    # group i) and its last two sums made (points, views = 1); per voxel its world key as
    # fuse.pack_keys packs it (21 bits per axis, x major), False when out of the +-2^20 range
    P = len(kp)
    V = len(vstart)
    lcm = (np.int64(1) << cb) - 1
    label = np.empty(P, np.int64)
    for i in range(P):
        lc = kp[i] & lcm
        label[i] = tracks_in[lc - F] + 1 if lc >= F else -1 - lc
        Sp[i, 7] = Sp[i, 8]
        Sp[i, 8] = 1.0
    gk = np.empty(V, np.int64)
    my = (np.int64(1) << by) - 1
    mz = (np.int64(1) << bz) - 1
    ok = True
    for v in range(V):
        kv = kp[vstart[v]] >> cb
        x = (kv >> (by + bz)) + lo[0] + 1048576
        y = ((kv >> bz) & my) + lo[1] + 1048576
        z = (kv & mz) + lo[2] + 1048576
        if min(x, y, z) < 0 or max(x, y, z) > 0x1FFFFF:
            ok = False
        gk[v] = (x << 42) | (y << 21) | z
    return label, gk, ok


@_njit
def _winners_kernel(iv, ic, iw, bv, bs, bw, member, n_vox, thr):
    # mapping.fuse._winners' numpy reference, one pass over the voxels' instance rows (sorted by
    # voxel, then code) and background rows (sorted by voxel): every sum adds the same terms in
    # the same order from 0.0 as its np.bincount
    ni, nb = len(iv), len(bv)
    lab = np.full(n_vox, -1, np.int64)
    win_row = np.full(n_vox, -1, np.int64)
    share = np.zeros(ni)
    score = np.zeros(n_vox)
    win_w = np.zeros(n_vox)
    den_v = np.zeros(n_vox)
    bg_tot = np.zeros(n_vox)
    inst_tot = np.zeros(n_vox)
    vmax = np.zeros(n_vox)
    for j in range(nb):
        bg_tot[bv[j]] += bw[j]
    b0 = 0
    a = 0
    while a < ni:
        v = iv[a]
        e = a + 1
        while e < ni and iv[e] == v:
            e += 1
        while b0 < nb and bv[b0] < v:
            b0 += 1
        b1 = b0
        while b1 < nb and bv[b1] == v:
            b1 += 1
        tot = 0.0
        t1 = -1
        for r in range(a, e):
            tot += iw[r]
            if t1 < 0 or iw[r] > iw[t1]:
                t1 = r
        inst_tot[v] = tot
        m = iw[t1]
        vmax[v] = m if m > 0.0 else 0.0
        t2w = 0.0  # the weight of the strongest row other than t1
        has2 = False
        for r in range(a, e):
            if r != t1 and (not has2 or iw[r] > t2w):
                t2w = iw[r]
                has2 = True
        best = -1
        bsh = 0.0
        bag_best = 0.0
        den_best = 0.0
        mo_best = 0.0
        for r in range(a, e):
            c = ic[r]
            ag = 0.0
            for q in range(b0, b1):
                ag += bw[q] if member[bs[q], c] else 0.0
            oth = tot - iw[r]
            if not (oth > 0.0):
                oth = 0.0
            den = iw[r] + oth + ag
            sh = iw[r] / den if den > 0 else 0.0
            share[r] = sh
            mo = t2w if r == t1 else iw[t1]
            if best < 0 or sh > bsh or (sh == bsh and iw[r] > iw[best]):
                best, bsh, bag_best, den_best, mo_best = r, sh, ag, den, mo
        lim = mo_best if mo_best > bag_best else bag_best
        if iw[best] > lim and bsh >= thr and den_best > 0:
            lab[v] = ic[best]
            win_row[v] = best
            score[v] = bsh
            win_w[v] = iw[best]
            den_v[v] = den_best
        a = e
        b0 = b1
    for v in range(n_vox):
        if lab[v] < 0:
            t = bg_tot[v] + inst_tot[v]
            bst = bg_tot[v] if bg_tot[v] > vmax[v] else vmax[v]
            score[v] = bst / t if t > 0 else 0.0
    return lab, score, win_w, den_v, win_row, share


def winners(iv, ic, iw, bv, bs, bw, member, n_vox: int, vote_threshold: float):
    """``mapping.fuse._winners`` (same bits): ``(label, score, weight, denominator, row, row_share)``."""
    c = np.ascontiguousarray
    return _winners_kernel(c(iv, np.int64), c(ic, np.int64), c(iw, np.float64), c(bv, np.int64), c(bs, np.int64),
                           c(bw, np.float64), c(member, np.bool_), int(n_vox), float(vote_threshold))


@_njit
def _row_moments(cen, nbrow, ok, c, cnt, mean, cov):
    # row c's count, mean and covariance of the centroids cen[nbrow[k]] where ok[k] (nbrow -1
    # read as 0), each sum over k in order from 0.0 with 0.0 for the neighbours left out (the
    # numpy references' masked sums); the covariance divided by max(count, 1) as the mean
    n = 0
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    K = len(ok)
    for k in range(K):
        if ok[k]:
            j = max(nbrow[k], 0)
            n += 1
            s0 += cen[j, 0]
            s1 += cen[j, 1]
            s2 += cen[j, 2]
        else:
            s0 += 0.0
            s1 += 0.0
            s2 += 0.0
    d = n if n > 1 else 1
    m0, m1, m2 = s0 / d, s1 / d, s2 / d
    cnt[c] = n
    mean[c, 0], mean[c, 1], mean[c, 2] = m0, m1, m2
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for k in range(K):
        if ok[k]:
            j = max(nbrow[k], 0)
            x, y, z = cen[j, 0] - m0, cen[j, 1] - m1, cen[j, 2] - m2
        else:
            x = y = z = 0.0
        a00 += x * x
        a01 += x * y
        a02 += x * z
        a11 += y * y
        a12 += y * z
        a22 += z * z
    cov[c, 0, 0], cov[c, 0, 1], cov[c, 0, 2] = a00 / d, a01 / d, a02 / d
    cov[c, 1, 0], cov[c, 1, 1], cov[c, 1, 2] = a01 / d, a11 / d, a12 / d
    cov[c, 2, 0], cov[c, 2, 1], cov[c, 2, 2] = a02 / d, a12 / d, a22 / d


@_njit
def _plane_moments(nb, cen, lab, want):
    # mapping.fuse._plane_offsets' numpy reference up to the eigen decomposition: over each
    # candidate's 27 voxels (itself, then its 26 neighbours; -1 = not observed) the count,
    # mean and covariance of the finite centroids (neighbours only where labelled ``want``),
    # each sum over k = 0..26 in order from 0.0 with 0.0 for the voxels left out
    C = nb.shape[0]
    cnt = np.zeros(C, np.int64)
    mean = np.zeros((C, 3))
    cov = np.zeros((C, 3, 3))
    ok = np.zeros(27, np.bool_)
    for c in range(C):
        for k in range(27):
            j = nb[c, k]
            o = j >= 0
            if o:
                o = np.isfinite(cen[j, 0])
                if o and k > 0:
                    o = lab[j] == want[c]
            ok[k] = o
        _row_moments(cen, nb[c], ok, c, cnt, mean, cov)
    return cnt, mean, cov


def plane_moments(nb, cen, lab, want):
    """``(cnt, mean, cov)`` of ``mapping.fuse._plane_offsets`` (same bits): ``nb`` (C, 27) voxel ids
    (the candidate, then its 26 neighbours), ``cen`` (V, 3) centroids (NaN = none), ``lab`` (V,)
    labels, ``want`` (C,) the label a neighbour must hold."""
    c = np.ascontiguousarray
    return _plane_moments(c(nb, np.int64), c(cen, np.float64), c(lab, np.int64), c(want, np.int64))


# --------------------------------------------------------------------------------------------
# the (voxel, label) vote table as a hash (VoxelVotes' sorted table + buffer, same bits)
# --------------------------------------------------------------------------------------------

_CODE_BITS = 24
_CODE_MASK = (1 << _CODE_BITS) - 1
_BG_FLAG = 1 << 23
_ANY_CODE = _BG_FLAG | (_BG_FLAG - 1)
_TOMB = -2


@_njit
def _pt_find(ht, shift, k):
    # hash entries ht (H, 2): key (0 empty: code 0 is never used; -2 freed), slot. The table is
    # zero-initialised (lazily mapped pages: no pass over it). A voxel's rows start in a group of
    # 4 entries (one cache line; + 2 bits of the code) at the Fibonacci hash of its id: groups
    # by voxel id in order (4 * id) made one run of the neighbouring voxels that overflow theirs
    # (a voxel with more than 4 rows: background rows of many frame mask sets, on long
    # sequences), so that probes walked thousands of entries (TUM fr1/rpy past ~150 frames:
    # 5-7 s per frame in this kernel)
    mask = len(ht) - 1
    g = np.int64((np.uint64(k >> _CODE_BITS) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(32))
    h = ((g << 2) | (k & 3)) & mask
    while True:
        t = ht[h, 0]
        if t == 0 or t == k:
            return h
        h = (h + 1) & mask


@_njit
def _pt_add_frame(ht, shift, key, nxt, head, cpos, cslot, T, C, n, nc, ids, pair_vox, label, sids, WT):
    # a mapping.fuse.FrameVotes' rows (unique) += WT (P, 9) into the chunk accumulator C, each
    # key's chunk sum from 0.0 in row order (as the buffered rows' stable-sort reduction): row i's
    # voxel ids[pair_vox[i]], its code the label (> 0: a track) or _BG_FLAG | the signature id
    # sids[-1 - label] of its background group
    for i in range(len(pair_vox)):
        v = ids[pair_vox[i]]
        lb = label[i]
        c0 = lb if lb > 0 else (_BG_FLAG | sids[max(-1 - lb, 0)])
        k = (v << _CODE_BITS) | c0
        h = _pt_find(ht, shift, k)
        if ht[h, 0] == 0:
            ht[h, 0] = k
            ht[h, 1] = n
            key[n] = k
            nxt[n] = head[v]
            head[v] = n
            cpos[n] = -1
            T[n, 0] = np.nan  # not in the table yet
            n += 1
        p = ht[h, 1]
        q = cpos[p]
        if q < 0:
            q = nc
            cpos[p] = q
            cslot[q] = p
            nc += 1
            for c in range(9):
                C[q, c] = 0.0
        for c in range(9):
            C[q, c] += WT[i, c]
    return n, nc


@_njit
def _pw_block(x, a, n):
    # numpy's pairwise summation of x[a:a+n] for n <= 128 (the float64 add.reduce inner loop)
    if n < 8:
        s = 0.0
        for i in range(a, a + n):
            s += x[i]
        return s
    r0, r1, r2, r3 = x[a], x[a + 1], x[a + 2], x[a + 3]
    r4, r5, r6, r7 = x[a + 4], x[a + 5], x[a + 6], x[a + 7]
    i = 8
    while i < n - (n % 8):
        r0 += x[a + i]
        r1 += x[a + i + 1]
        r2 += x[a + i + 2]
        r3 += x[a + i + 3]
        r4 += x[a + i + 4]
        r5 += x[a + i + 5]
        r6 += x[a + i + 6]
        r7 += x[a + i + 7]
        i += 8
    s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        s += x[a + i]
        i += 1
    return s


@_njit
def _np_pairwise(x, a, n):
    # numpy's pairwise summation of x[a:a+n]: blocks of <= 128 summed by _pw_block, larger
    # ranges split at n // 2 rounded down to a multiple of 8 and the halves added. Written as a
    # post-order walk with an explicit stack (numba's cache mishandles recursive functions)
    if n <= 128:
        return _pw_block(x, a, n)
    sa = np.empty(64, np.int64)
    sn = np.empty(64, np.int64)
    st = np.zeros(64, np.int64)
    vals = np.empty(64)
    nv = 0
    top = 0
    sa[0], sn[0] = a, n
    while top >= 0:
        a_, n_ = sa[top], sn[top]
        if n_ <= 128:
            vals[nv] = _pw_block(x, a_, n_)
            nv += 1
            top -= 1
            continue
        n2 = n_ // 2
        n2 -= n2 % 8
        if st[top] == 0:
            st[top] = 1
            top += 1
            sa[top], sn[top], st[top] = a_, n2, 0
        elif st[top] == 1:
            st[top] = 2
            top += 1
            sa[top], sn[top], st[top] = a_ + n2, n_ - n2, 0
        else:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@_njit
def _voxel_rows(head, nxt, key, v, buf):
    # the slots of voxel v sorted by code (insertion sort: a voxel has few rows); buf may grow
    m = 0
    p = head[v]
    while p >= 0:
        if m == len(buf):
            nb = np.empty(2 * len(buf), np.int64)
            nb[:m] = buf[:m]
            buf = nb
        k = key[p]
        j = m
        while j > 0 and key[buf[j - 1]] > k:
            buf[j] = buf[j - 1]
            j -= 1
        buf[j] = p
        m += 1
        p = nxt[p]
    return m, buf


@_njit
def _pt_consolidate(ht, shift, key, T, nxt, head, cpos, cslot, C, nc, inst_vox, vmark, collapse, keep_vox):
    # fold the chunk into the table (existing keys: table + chunk sum; new keys: the chunk sum),
    # then (``collapse``) collapse the background rows of every voxel with no instance row and
    # not in ``keep_vox`` into one "any" row summed in code order as np.add.reduceat does (first
    # row + pairwise sum of the rest). Returns the number of slots it freed (their keys become
    # -1, their hash entries -2).
    for q in range(nc):
        p = cslot[q]
        if T[p, 0] != T[p, 0]:  # NaN marks a slot not in the table yet
            for c in range(9):
                T[p, c] = C[q, c]
        else:
            for c in range(9):
                T[p, c] = T[p, c] + C[q, c]
        cpos[p] = -1
        if (key[p] & _CODE_MASK) < _BG_FLAG:
            inst_vox[key[p] >> _CODE_BITS] = True
    buf = np.empty(64, np.int64)
    x = np.empty(64)
    freed = 0
    for q in range(nc if collapse else 0):
        k0 = key[cslot[q]]
        if k0 < 0:  # freed by its voxel's collapse above
            continue
        v = k0 >> _CODE_BITS
        if inst_vox[v] or vmark[v] or keep_vox[v]:
            continue
        vmark[v] = True
        m, buf = _voxel_rows(head, nxt, key, v, buf)
        last = buf[m - 1]
        if m == 1 and (key[last] & _CODE_MASK) == _ANY_CODE:
            continue
        if len(x) < m:
            x = np.empty(len(buf))
        keep = last if (key[last] & _CODE_MASK) == _ANY_CODE else buf[0]
        for c in range(9):
            for j in range(m):
                x[j] = T[buf[j], c]
            x[0] = x[0] + _np_pairwise(x, 1, m - 1) if m > 1 else x[0]
            T[keep, c] = x[0]
        for j in range(m):
            p = buf[j]
            if p != keep:
                ht[_pt_find(ht, shift, key[p]), 0] = _TOMB
                key[p] = -1
                freed += 1
        if (key[keep] & _CODE_MASK) != _ANY_CODE:
            ht[_pt_find(ht, shift, key[keep]), 0] = _TOMB
            k = (v << _CODE_BITS) | _ANY_CODE
            h = _pt_find(ht, shift, k)
            ht[h, 0] = k
            ht[h, 1] = keep
            key[keep] = k
        head[v] = keep
        nxt[keep] = -1
    return freed


@_njit
def _pt_unmark(vmark):
    for i in range(len(vmark)):
        vmark[i] = False


@_njit
def _pt_rehash(old, ht, shift):
    # move the live entries of ``old`` into the empty table ``ht``
    used = 0
    for i in range(len(old)):
        k = old[i, 0]
        if k > 0:
            h = _pt_find(ht, shift, k)
            ht[h, 0] = k
            ht[h, 1] = old[i, 1]
            used += 1
    return used


@_njit
def _pt_rehash_slots(ht, shift, key, n):
    # the table of slots 0..n-1 (no chunk)
    used = 0
    for p in range(n):
        k = key[p]
        if k >= 0:
            h = _pt_find(ht, shift, k)
            ht[h, 0] = k
            ht[h, 1] = p
            used += 1
    return used


@_njit
def _pt_compact(key, T, nxt, head, n, n_vox):
    # drop freed slots (key -1), keeping the live ones in order; rebuild the voxel lists
    j = 0
    for p in range(n):
        if key[p] >= 0:
            key[j] = key[p]
            for c in range(9):
                T[j, c] = T[p, c]
            j += 1
    for p in range(j, n):
        key[p] = -1
        for c in range(9):
            T[p, c] = np.nan
    for v in range(n_vox):
        head[v] = -1
    for p in range(j - 1, -1, -1):
        v = key[p] >> _CODE_BITS
        nxt[p] = head[v]
        head[v] = p
    return j


@_njit
def _pt_count(key, head, nxt, v0, v1, split):
    # rows of voxels v0..v1: (instance, background) with split, else (all, 0)
    ni = nb = 0
    for v in range(v0, v1):
        p = head[v]
        while p >= 0:
            if not split or (key[p] & _CODE_MASK) < _BG_FLAG:
                ni += 1
            else:
                nb += 1
            p = nxt[p]
    return ni, nb


@_njit
def _pt_emit(key, T, head, nxt, v0, v1, split, a, b, iv, ic, iW, bv, bs, bw):
    # the rows of voxels v0..v1 sorted by (voxel, code) from entries a (instance rows: vox, code,
    # (9, R) payload) and b (split: background rows: vox, signature, weight)
    buf = np.empty(64, np.int64)
    for v in range(v0, v1):
        if head[v] < 0:
            continue
        m, buf = _voxel_rows(head, nxt, key, v, buf)
        for j in range(m):
            p = buf[j]
            code = key[p] & _CODE_MASK
            if split and code >= _BG_FLAG:
                bv[b] = v
                bs[b] = code - _BG_FLAG
                bw[b] = T[p, 0]
                b += 1
            else:
                iv[a] = v
                ic[a] = code
                for c in range(9):
                    iW[c, a] = T[p, c]
                a += 1


class PairTable:
    """``(voxel id, label code)`` -> 9 float64 sums (weight, x y z, r g b, points, views): the
    numba form of ``mapping.fuse.VoxelVotes``' sorted vote table and its per-frame buffer, with
    the same bits and the same consolidation schedule (the caller says when to consolidate).

    An open-addressing hash of packed keys ``voxel << 24 | code`` -> slot whose probes start at
    ``4 x voxel id`` (a frame's rows are probed in runs, as its voxel ids come), per-slot sums
    ``T``, a chunk accumulator ``C`` for the rows added since the last consolidation, and
    per-voxel linked lists of slots (``head`` / ``nxt``) so that consolidation and output visit
    a voxel's rows without sorting the table. No per-frame sorts, no ``np.insert``.
    """

    def __init__(self, capacity: int = 1 << 16) -> None:
        cap = 1 << max(4, int(capacity - 1).bit_length())
        self.n = 0  # slots used (live + freed)
        self.live = 0  # rows in the table after the last consolidation
        self.used = 0  # hash entries used (live keys + freed)
        self.nc = 0  # rows in the chunk
        # per-slot arrays: entries below n are set as slots are made (no fill pass)
        self.key = np.empty(cap, np.int64)
        self.T = np.empty((cap, 9))
        self.nxt = np.empty(cap, np.int64)
        self.cpos = np.empty(cap, np.int64)
        self.cslot = np.empty(cap, np.int64)
        self.C = np.empty((cap, 9))
        self.head = np.full(1024, -1, np.int64)
        self.inst_vox = np.zeros(1024, np.bool_)
        self.vmark = np.zeros(1024, np.bool_)
        self.ht = np.zeros((2 * cap, 2), np.int64)
        self.shift = 0  # (unused: probes start at the voxel id)

    def _reserve(self, n_vox: int, P: int) -> None:
        if n_vox > len(self.head):
            cap = max(n_vox, 2 * len(self.head))
            for name, fill in (("head", -1), ("inst_vox", False), ("vmark", False)):
                a = getattr(self, name)
                b = np.full(cap, fill, a.dtype)
                b[: len(a)] = a
                setattr(self, name, b)
        if self.n + P > len(self.key):
            cap = max(self.n + P, 2 * len(self.key))
            for name in ("key", "T", "nxt", "cpos"):
                a = getattr(self, name)
                b = np.empty((cap,) + a.shape[1:], a.dtype)
                b[: self.n] = a[: self.n]
                setattr(self, name, b)
        if self.nc + P > len(self.cslot):
            cap = max(self.nc + P, 2 * len(self.cslot))
            cs, C = np.empty(cap, np.int64), np.empty((cap, 9))
            cs[: self.nc], C[: self.nc] = self.cslot[: self.nc], self.C[: self.nc]
            self.cslot, self.C = cs, C
        if 2 * (self.used + P) > len(self.ht) or 4 * n_vox > len(self.ht):
            h = len(self.ht)
            while 2 * (self.used + P) > h or 4 * n_vox > h:
                h *= 2
            ht = np.zeros((h, 2), np.int64)
            self.used = _pt_rehash(self.ht, ht, self.shift)
            self.ht = ht

    def reserve(self, n_vox: int, rows: int) -> None:
        """Room for ``n_vox`` voxels and ``rows`` more rows (slots and chunk) without regrowing."""
        self._reserve(int(n_vox), int(rows))

    def add_frame(self, ids: np.ndarray, pair_vox: np.ndarray, label: np.ndarray, sids: np.ndarray, W: np.ndarray,
                  n_vox: int) -> None:
        """A frame's pairs (``mapping.fuse.FrameVotes``, unique) with (9, P) payloads ``W``: voxel
        ``ids[pair_vox]``, code the ``label`` when > 0 (a track), else ``_BG_FLAG | sids[-1 - label]``."""
        P = len(pair_vox)
        self._reserve(int(n_vox), P)
        n0 = self.n
        WT = np.ascontiguousarray(np.asarray(W, np.float64).T)
        c = np.ascontiguousarray
        self.n, self.nc = _pt_add_frame(self.ht, self.shift, self.key, self.nxt, self.head, self.cpos, self.cslot,
                                        self.T, self.C, self.n, self.nc, c(ids, np.int64), c(pair_vox, np.int64),
                                        c(label, np.int64), c(sids, np.int64), WT)
        self.used += self.n - n0

    def consolidate(self, n_vox: int, collapse: bool = True, keep_vox: np.ndarray | None = None) -> None:
        """Fold the chunk into the table and (``collapse``) collapse background-only voxels not in
        ``keep_vox`` ((n_vox,) bool; see ``VoxelVotes._consolidate``)."""
        if self.nc == 0:
            return
        self._reserve(int(n_vox), 0)
        kv = np.zeros(len(self.head), np.bool_)
        if keep_vox is not None:
            kv[: len(keep_vox)] = keep_vox
        freed = _pt_consolidate(self.ht, self.shift, self.key, self.T, self.nxt, self.head, self.cpos, self.cslot,
                                self.C, self.nc, self.inst_vox, self.vmark, bool(collapse), kv)
        _pt_unmark(self.vmark)
        self.nc = 0
        self.live = int(np.count_nonzero(self.key[: self.n] >= 0))
        if freed and self.n - self.live > self.live // 2:  # many freed slots: compact and rehash
            self.n = _pt_compact(self.key, self.T, self.nxt, self.head, self.n, len(self.head))
            self.ht = np.zeros_like(self.ht)
            self.used = _pt_rehash_slots(self.ht, self.shift, self.key, self.n)
        else:
            self.used = int(np.count_nonzero(self.ht[:, 0]))  # live keys + freed entries

    def rows(self, n_vox: int, split: bool):
        """The consolidated table sorted by (voxel, code): split -> instance rows (vox, code,
        (9, R) payload) and background rows (vox, signature, weight); else all rows (vox, code,
        (9, R)) and three empty arrays: :func:`table_rows` (the slots in slot order; the same arrays
        as the per-voxel list walk :func:`_pt_emit`, which reads the slots at random)."""
        self._reserve(int(n_vox), 0)
        return table_rows(self.key, self.T, self.n, int(n_vox), split)


# --------------------------------------------------------------------------------------------
# lifting: a frame's mask pixels and track map (mapping.lift._FrameData), the flying pixels
# --------------------------------------------------------------------------------------------


@_njit
def _mask_pixels(bits, start, y0, x0, h, w, ks, W, mpix, mk, trk, first):
    # the set pixels of each mask crop (``bits[start[i]:]``, h[i] x w[i] at (y0[i], x0[i]))
    # in mask order, row-major within a crop: flat pixel and track (a mask's pixels come in runs
    # along its rows, so the branch on the bit is well predicted), ``first[i]`` the first of
    # mask i's; then the track map (the last mask written wins) and whether no pixel has two masks
    n = 0
    for i in range(len(ks)):
        first[i] = n
        s = start[i]
        k = ks[i]
        for r in range(h[i]):
            o = (y0[i] + r) * W + x0[i]
            q = s + r * w[i]
            for c in range(w[i]):
                if bits[q + c]:
                    mpix[n] = o + c
                    mk[n] = k
                    n += 1
    first[len(ks)] = n
    exclusive = True
    for j in range(n):
        p = mpix[j]
        exclusive &= trk[p] < 0
        trk[p] = mk[j]
    return n, exclusive


def mask_pixels(masks, H: int, W: int):
    """``mapping.lift._mask_pixels`` of masks at the geometry's resolution (``(k, y0, x0, crop)``
    each) and the track map: ``(mpix (P,) int64, mk (P,) int32, trk (H * W,) int32 track of
    each pixel's mask (-1: none), exclusive, tracks)``; ``trk`` is that of
    ``_FrameData.track_map`` where no pixel has two masks (``exclusive``), ``tracks`` the sorted
    track indices with a pixel (``_FrameData.mask_tracks``)."""
    m = len(masks)
    y0, x0, h, w, ks = (np.empty(m, np.int64) for _ in range(5))
    for i, (k, a, b, crop) in enumerate(masks):
        ks[i], y0[i], x0[i], h[i], w[i] = k, a, b, crop.shape[0], crop.shape[1]
    start = np.zeros(m + 1, np.int64)
    np.cumsum(h * w, out=start[1:])
    bits = np.concatenate([np.asarray(c, bool).reshape(-1) for _, _, _, c in masks]) if m else np.zeros(0, bool)
    P = int(np.count_nonzero(bits))
    mpix, mk, trk = np.empty(P, np.int64), np.empty(P, np.int32), np.full(H * W, -1, np.int32)
    first = np.empty(m + 1, np.int64)
    _n, exclusive = _mask_pixels(bits, start, y0, x0, h, w, ks.astype(np.int32), int(W), mpix, mk, trk, first)
    tracks = np.unique(ks[np.diff(first) > 0])  # (= np.flatnonzero(np.bincount(mk)))
    return mpix, mk, trk, bool(exclusive), tracks


@_njit
def _fill_row(d, valid, o, W, buf):
    # buf[1:W + 1]: the row's float32 depths, +inf where invalid (buf[0], buf[W + 1] stay +inf)
    for x in range(W):
        buf[x + 1] = np.float32(d[o + x]) if valid[o + x] else np.float32(np.inf)


@_njit
def _closer_neighbour(d, valid, scale, H, W, out):
    # mapping.lift._closer_neighbour: a valid pixel with a valid 4-neighbour closer than
    # d x scale (float32 neighbour depths, +inf for none; d x scale in the depth's dtype), in
    # branch-free row passes over three padded rows
    up = np.full(W + 2, np.inf, np.float32)
    cur = np.full(W + 2, np.inf, np.float32)
    dn = np.full(W + 2, np.inf, np.float32)
    _fill_row(d, valid, 0, W, cur)
    for y in range(H):
        o = y * W
        if y + 1 < H:
            _fill_row(d, valid, o + W, W, dn)
        else:
            dn[:] = np.inf
        for x in range(W):
            a, b = cur[x], cur[x + 2]
            c, e = up[x + 1], dn[x + 1]
            m = a if a < b else b
            m2 = c if c < e else e
            m = m if m < m2 else m2
            out[o + x] = valid[o + x] & (m < d[o + x] * scale[0])
        up, cur, dn = cur, dn, up


def closer_neighbour(d: np.ndarray, valid: np.ndarray, jump: float) -> np.ndarray:
    """``mapping.lift._closer_neighbour`` (the far side of a depth edge: a valid 4-neighbour
    closer than ``(1 - jump) * d``), one pass; ``d`` (H, W) float32 or float64."""
    H, W = d.shape
    out = np.empty(H * W, np.bool_)
    dc = np.ascontiguousarray(d)
    _closer_neighbour(dc.reshape(-1), np.ascontiguousarray(valid, np.bool_).reshape(-1),
                      np.array([1.0 - jump], dc.dtype), H, W, out)
    return out.reshape(H, W)


# --------------------------------------------------------------------------------------------
# lifting: mask parts behind the silhouette (mapping.lift._behind_silhouette), one pass per frame
# --------------------------------------------------------------------------------------------


@_njit
def _uf_find(parent, p):
    while parent[p] != p:
        parent[p] = parent[parent[p]]
        p = parent[p]
    return p


@_njit
def _select(x, lo, hi, k):
    # the k-th smallest of x[lo:hi] (k absolute), partitioning x in place (Wirth; finite values)
    l, r = lo, hi - 1
    while l < r:
        pivot = x[k]
        i, j = l, r
        while True:
            while x[i] < pivot:
                i += 1
            while pivot < x[j]:
                j -= 1
            if i <= j:
                x[i], x[j] = x[j], x[i]
                i += 1
                j -= 1
            if i > j:
                break
        if j < k:
            l = i
        if k < i:
            r = j
    return x[k]


@_njit
def _core_map(d, surv, dil, H, W, jump, core):
    # (N,) the pixels off the depth edges (mapping.lift._depth_edges): valid with no step to a
    # valid 4-neighbour (float32 |a - b| > jump x min(a, b)); with ``dil`` (noisy depth) only
    # the edges within a pixel of a median step count. Branch-free row passes
    hj = np.zeros(W + 1, np.bool_)  # hj[x + 1]: a step between x and x + 1 of the row
    up = np.zeros(W, np.bool_)
    dn = np.zeros(W, np.bool_)
    for y in range(H):
        o = y * W
        for x in range(W - 1):
            a, b = np.float32(d[o + x]), np.float32(d[o + x + 1])
            hj[x + 1] = surv[o + x] & surv[o + x + 1] & (abs(a - b) > jump * min(a, b))
        for x in range(W):
            if y + 1 < H:
                a, b = np.float32(d[o + x]), np.float32(d[o + W + x])
                dn[x] = surv[o + x] & surv[o + W + x] & (abs(a - b) > jump * min(a, b))
            else:
                dn[x] = False
        for x in range(W):
            core[o + x] = surv[o + x] > (hj[x] | hj[x + 1] | up[x] | dn[x])  # (valid and no step)
        if len(dil):
            for x in range(W):
                core[o + x] |= not dil[o + x]
        up, dn = dn, up


@_njit
def _core_runs(trk, core, H, W, rs, rl, rk, parent):
    # the runs (row segments) of core pixels of one mask, numbered in raster order, and a union
    # find over them (4-connected: a run and the runs of the same mask above it that share a
    # column), linking to the lower index: a component's root is its first run, so components
    # numbered by root come in the raster order of their first pixels (OpenCV's order)
    above = np.full(W, -1, np.int32)
    cur = np.full(W, -1, np.int32)
    n = 0
    for y in range(H):
        r = -1
        last = -1
        for x in range(W):
            p = y * W + x
            k = trk[p]
            if k < 0 or not core[p]:
                r = -1
                cur[x] = -1
                continue
            if r < 0 or rk[r] != k:
                r = n
                rs[r], rl[r], rk[r], parent[r] = p, 0, k, r
                n += 1
                last = -1
            rl[r] += 1
            cur[x] = r
            q = above[x]
            if q >= 0 and q != last and rk[q] == k:
                last = q
                a, b = _uf_find(parent, r), _uf_find(parent, q)
                if a < b:
                    parent[b] = a
                elif b < a:
                    parent[a] = b
        above, cur = cur, above
    return n


@_njit
def _silhouette_runs(trk, surv, d, dil, H, W, jump, n_masks, behind, is32, out, rs, rl, rk, parent, core, zs):
    # mapping.lift._behind_silhouette's flags of exclusive masks (``trk`` (N,) track index per
    # pixel, -1 none), over the runs of core pixels (_core_runs): the parts (4-connected
    # components) of each mask, the largest (ties: first in raster order) the main one; with
    # >= 2 parts, a part whose lower median depth is beyond the main part's lower median by
    # ``behind`` (relative) is flagged in ``out`` (N,), and so are the mask's edge pixels behind
    # it. ``rs`` .. ``zs``: (N,) scratch (_SilhouetteScratch). Returns the number of flagged masks
    N = H * W
    _core_map(d, surv, dil, H, W, jump, core)
    nr = _core_runs(trk, core, H, W, rs, rl, rk, parent)
    cid = np.empty(nr, np.int32)
    size = np.zeros(nr, np.int64)
    comp_mask = np.zeros(nr, np.int64)
    nc = 0
    for r in range(nr):  # a root precedes its runs: components numbered in root order
        root = _uf_find(parent, r)
        if root == r:
            cid[r] = nc
            nc += 1
        else:
            cid[r] = cid[root]
        size[cid[r]] += rl[r]
        comp_mask[cid[r]] = rk[r]
    ncomp = np.zeros(n_masks, np.int64)
    main = np.full(n_masks, -1, np.int64)
    for c in range(nc):  # raster order of first pixels: strict > keeps the first of equal sizes
        k = comp_mask[c]
        ncomp[k] += 1
        if main[k] < 0 or size[c] > size[main[k]]:
            main[k] = c
    # the main part's lower median depth (a selection over its depths in raster order) per
    # mask with >= 2 parts; another part is behind when at most (n - 1) // 2 of its n depths
    # are <= thr
    start = np.zeros(n_masks + 1, np.int64)
    for k in range(n_masks):
        start[k + 1] = start[k] + (size[main[k]] if ncomp[k] >= 2 else 0)
    fill = start[:n_masks].copy()
    le = np.zeros(nc, np.int64)
    for r in range(nr):
        k = rk[r]
        if ncomp[k] >= 2 and cid[r] == main[k]:
            for p in range(rs[r], rs[r] + rl[r]):
                zs[fill[k]] = np.float64(d[p])
                fill[k] += 1
    thr = np.zeros(n_masks)
    for k in range(n_masks):
        if ncomp[k] >= 2:
            thr[k] = _select(zs, start[k], start[k + 1], start[k] + (start[k + 1] - start[k] - 1) // 2) * (1.0 + behind)
    for r in range(nr):
        k = rk[r]
        c = cid[r]
        if ncomp[k] >= 2 and c != main[k]:
            for p in range(rs[r], rs[r] + rl[r]):
                if np.float64(d[p]) <= thr[k]:
                    le[c] += 1
    any_far = np.zeros(n_masks, np.bool_)
    far = np.zeros(nc, np.bool_)
    n_far = 0
    for c in range(nc):
        k = comp_mask[c]
        if ncomp[k] >= 2 and c != main[k] and le[c] <= (size[c] - 1) // 2:
            far[c] = True
            if not any_far[k]:
                n_far += 1
            any_far[k] = True
    if n_far == 0:
        return 0
    for p in range(N):  # the edge pixels of a flagged mask: behind its main part (at the depth's precision)
        k = trk[p]
        if k >= 0 and any_far[k]:
            t = thr[k]
            if is32:
                t = np.float64(np.float32(t))
            out[p] = np.float64(d[p]) > t
    for r in range(nr):  # its core pixels: their part's flag
        if any_far[rk[r]]:
            f = far[cid[r]]
            for p in range(rs[r], rs[r] + rl[r]):
                out[p] = f
    return n_far


def silhouette_flags(trk: np.ndarray, surv: np.ndarray, d: np.ndarray, dil: np.ndarray | None, jump: float,
                     behind: float) -> np.ndarray:
    """(H, W) bool: ``mapping.lift._behind_silhouette``'s flags of exclusive masks per pixel
    (``trk`` (H * W,) int32 track index of each pixel's mask, -1 none; ``surv`` (H, W) the
    valid pixels; ``d`` (H, W) depth, float32 or float64; ``dil`` (H, W) bool or None: with
    noisy depth, the pixels within a pixel of a step of the median depth), computed over the
    runs of pixels off the depth edges (the edges found on the fly, float32 as
    ``_depth_edges``)."""
    H, W = d.shape
    out = np.zeros(H * W, np.bool_)
    if len(trk):
        _silhouette_runs(np.ascontiguousarray(trk, np.int32), np.ascontiguousarray(surv, np.bool_).reshape(-1),
                         np.ascontiguousarray(d).reshape(-1),
                         np.zeros(0, np.bool_) if dil is None else np.ascontiguousarray(dil, np.bool_).reshape(-1),
                         H, W, np.float32(jump), int(trk.max()) + 1, float(behind), d.dtype == np.float32, out,
                         *_SILHOUETTE.get(H * W))
    return out.reshape(H, W)


class _SilhouetteScratch(threading.local):
    """Per-thread (N,) scratch of :func:`silhouette_flags` (runs, union find, core pixels, the
    main parts' depths), reused from frame to frame: fresh pages of several MB per frame cost
    more than the pass itself."""

    def __init__(self) -> None:
        self.N = -1

    def get(self, N: int):
        if N > self.N:
            self.N = N
            self.bufs = (np.empty(N, np.int64), np.empty(N, np.int32), np.empty(N, np.int32), np.empty(N, np.int32),
                         np.empty(N, np.bool_), np.empty(N, np.float64))
        return self.bufs


_SILHOUETTE = _SilhouetteScratch()


# --------------------------------------------------------------------------------------------
# lifting: the silhouette steps near each mask (mapping.lift._mask_fit), one pass per frame
# --------------------------------------------------------------------------------------------


@_njit
def _fit_counts(code, near, dist, d, valid, jump, r, n):
    # every 4-neighbour pair (a right of / below b) with a depth step (float32 |a - b| >
    # jump x min(a, b), both valid): outside (both uncovered, a within r px of a mask: a's
    # dilated code), across (one covered), inside (same mask, histogram of the nearer one's
    # distance to the mask's edge); counts as mapping.lift._mask_fit's bincounts
    H, W = code.shape
    outside = np.zeros(n + 1)
    across = np.zeros(n + 1)
    hist = np.zeros((n + 1) * (r + 2))
    for y in range(H):
        for x in range(W):
            if not valid[y, x]:
                continue
            for k in range(2):
                yb, xb = (y, x - 1) if k == 0 else (y - 1, x)
                if xb < 0 or yb < 0 or not valid[yb, xb]:
                    continue
                a, b = d[y, x], d[yb, xb]
                if not abs(a - b) > jump * min(a, b):
                    continue
                ca, cb = np.int64(code[y, x]), np.int64(code[yb, xb])
                if ca == 0 and cb == 0:
                    na = np.int64(near[y, x])
                    if na > 0:
                        outside[na] += 1.0
                elif (ca == 0) != (cb == 0):
                    across[max(ca, cb)] += 1.0
                elif ca == cb:
                    e = min(np.int64(dist[y, x]), np.int64(dist[yb, xb]))
                    if e <= r:
                        hist[ca * (r + 2) + e] += 1.0
    return outside, across, hist


def fit_counts(code, near, dist, d, valid, jump: float, r: int, n: int):
    """``mapping.lift._mask_fit``'s step counts per mask code (outside, across, the (n + 1) x
    (r + 2) inside-distance histogram flattened); ``d`` float32 depth, ``valid`` its pixels."""
    return _fit_counts(np.ascontiguousarray(code), np.ascontiguousarray(near), np.ascontiguousarray(dist),
                       np.ascontiguousarray(d, np.float32), np.ascontiguousarray(valid, np.bool_),
                       np.float32(jump), int(r), int(n))


@_njit
def _near_tracks(code, near, eroded, uk, out):
    for p in range(len(code)):
        n = np.int64(near[p])
        out[p] = np.int32(uk[n - 1]) if (code[p] == 0 and n > 0 and eroded[n]) else np.int32(-1)


def near_tracks(code: np.ndarray, near: np.ndarray, eroded: np.ndarray, uk: np.ndarray) -> np.ndarray:
    """``mapping.lift._near_masks``' map in one pass: (H, W) int32 ``uk[near - 1]`` where the
    pixel is uncovered (``code`` 0) and ``near`` (the code dilated) is an ``eroded`` mask, -1
    elsewhere."""
    out = np.empty(code.size, np.int32)
    _near_tracks(np.ascontiguousarray(code).reshape(-1), np.ascontiguousarray(near).reshape(-1),
                 np.ascontiguousarray(eroded, np.bool_), np.ascontiguousarray(uk, np.int64), out)
    return out.reshape(code.shape)


@_njit
def _dilated_rim(code, dist, dil, out):
    for p in range(len(code)):
        c = np.int64(code[p])
        out[p] = c > 0 and dist[p] <= dil[c]


def dilated_rim(code: np.ndarray, dist: np.ndarray, dil: np.ndarray) -> np.ndarray:
    """``mapping.lift._dilated_rim``'s map in one pass: (H, W) bool covered pixels (``code`` > 0)
    whose ``dist`` to the mask's edge is at most their mask's dilation ``dil[code]``."""
    out = np.empty(code.size, np.bool_)
    _dilated_rim(np.ascontiguousarray(code).reshape(-1), np.ascontiguousarray(dist).reshape(-1),
                 np.ascontiguousarray(dil, np.int64), out)
    return out.reshape(code.shape)


# --------------------------------------------------------------------------------------------
# labelling: the 3D majority filter (mapping.fuse._mode_filter)
# --------------------------------------------------------------------------------------------


@_njit
def _insert_sorted(vals, m, x):
    # insert x into the sorted vals[:m] (after equal values); returns the new length
    t = m
    while t > 0 and vals[t - 1] > x:
        vals[t] = vals[t - 1]
        t -= 1
    vals[t] = x
    return m + 1


@_njit
def _sorted_mode(vals, m):
    # the most frequent value of the sorted vals[:m] and its count (ties: the smaller; (-1, 0) if none)
    best, best_n = -1, 0
    t = 0
    while t < m:
        e = t + 1
        while e < m and vals[e] == vals[t]:
            e += 1
        if e - t > best_n:
            best, best_n = vals[t], e - t
        t = e
    return best, best_n


@_njit
def _mode_filter_kernel(nb, cand, lab, win_row, rstart, rend, ic, iterations, majority):
    # per iteration (all candidates from the same labels, then applied): the most frequent
    # object label among a candidate's observed neighbours (ties: the smaller), taken when it
    # differs, >= 6 neighbours are observed, more than ``majority`` of them hold it and the
    # voxel has an instance row for it (rows of voxel v: rstart[v]..rend[v], sorted by code)
    C = len(cand)
    best = np.empty(C, np.int64)
    brow = np.empty(C, np.int64)
    vals = np.empty(26, np.int64)
    filled = 0
    for _ in range(iterations):
        n_ok = 0
        for i in range(C):
            m = 0
            n_obs = 0
            for j in range(26):
                q = nb[i, j]
                if q >= 0:
                    n_obs += 1
                    x = lab[q]
                    if x >= 0:  # insertion sort of the object labels
                        m = _insert_sorted(vals, m, x)
            b, bn = _sorted_mode(vals, m)
            best[i] = -1
            v = cand[i]
            if b >= 0 and b != lab[v] and n_obs >= 6 and bn > majority * n_obs:
                for r in range(rstart[v], rend[v]):
                    if ic[r] == b:
                        best[i] = b
                        brow[i] = r
                        n_ok += 1
                        break
        if n_ok == 0:
            break
        for i in range(C):
            if best[i] >= 0:
                lab[cand[i]] = best[i]
                win_row[cand[i]] = brow[i]
        filled += n_ok
    return filled


def mode_filter(nb, cand, lab, win_row, iv, ic, n_vox: int, iterations: int, majority: float) -> int:
    """``mapping.fuse._mode_filter``'s iterations in place on ``lab`` / ``win_row`` (same
    result); ``iv`` / ``ic`` the instance rows sorted by (voxel, code). Returns the fill count."""
    rend = np.cumsum(np.bincount(iv, minlength=n_vox))  # iv sorted: voxel v's rows end here
    rstart = np.r_[0, rend[:-1]]
    return int(_mode_filter_kernel(np.ascontiguousarray(nb, np.int64), np.ascontiguousarray(cand, np.int64), lab, win_row,
                                   rstart, rend, np.ascontiguousarray(ic, np.int64), int(iterations), float(majority)))


@_njit
def _owner_centroids(iv, iP, win_row, vsum, r0, r1, v0, v1, out):
    # mapping.fuse._owner_centroids on voxels v0..v1 (their instance rows r0..r1): the rows'
    # per-voxel sums of x y z and points in row order from 0.0 (np.bincount's), subtracted from
    # the voxel's sums, or the winning row's sums; / points where more than 0.5, else NaN. The
    # rows are sorted by voxel: each voxel's sums made as its rows are passed (no (V, 4) array)
    r = r0
    for v in range(v0, v1):
        w = win_row[v]
        if w >= 0:
            while r < r1 and iv[r] == v:
                r += 1
            x, y, z, n = iP[1, w], iP[2, w], iP[3, w], iP[7, w]
        else:
            sx = sy = sz = sn = 0.0
            while r < r1 and iv[r] == v:
                sx += iP[1, r]
                sy += iP[2, r]
                sz += iP[3, r]
                sn += iP[7, r]
                r += 1
            x, y, z = vsum[0, v] - sx, vsum[1, v] - sy, vsum[2, v] - sz
            n = vsum[6, v] - sn
        if n > 0.5:
            out[v, 0], out[v, 1], out[v, 2] = x / n, y / n, z / n
        else:
            out[v, 0] = out[v, 1] = out[v, 2] = np.nan


def owner_centroids(iv, iP, win_row, vsum) -> np.ndarray:
    """``mapping.fuse._owner_centroids`` (same bits), (V, 3) C-ordered; ``iv`` sorted. Voxel
    ranges on the worker threads."""
    c = np.ascontiguousarray
    iv, iP, win_row, vsum = c(iv, np.int64), c(iP, np.float64), c(win_row, np.int64), c(vsum, np.float64)
    V = vsum.shape[1]
    out = np.empty((V, 3))
    rows = lambda v: int(np.searchsorted(iv, v))  # noqa: E731
    in_threads(lambda a, b: _owner_centroids(iv, iP, win_row, vsum, rows(a), rows(b), a, b, out), pieces(V))
    return out


# --------------------------------------------------------------------------------------------
# labelling: objects extended over unopposed voxels (mapping.missed)
# --------------------------------------------------------------------------------------------


@_njit
def _grow_votes(nb, lab):
    # mapping.missed._neighbour_votes without the (C, K) label array: per row the most frequent
    # label >= 1 of the neighbours lab[nb] (nb -1: none; ties: the smaller), its count and the
    # number of labelled neighbours
    C, K = nb.shape
    best = np.full(C, -1, np.int64)
    best_n = np.zeros(C, np.int64)
    n_lab = np.zeros(C, np.int64)
    vals = np.empty(K, np.int64)
    for i in range(C):
        m = 0
        for j in range(K):
            v = nb[i, j]
            if v >= 0 and lab[v] >= 1:
                m = _insert_sorted(vals, m, lab[v])
        n_lab[i] = m
        best[i], best_n[i] = _sorted_mode(vals, m)
    return best, best_n, n_lab


def grow_votes(nb: np.ndarray, lab: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``mapping.missed._neighbour_votes`` (same values): the most frequent label >= 1 among the
    neighbours ``lab[nb]`` of each row of ``nb`` (C, K) (-1 none; ties: the smaller), its count and
    the number of labelled neighbours."""
    return _grow_votes(np.ascontiguousarray(nb, np.int64), np.ascontiguousarray(lab, np.int64))


@_njit
def _grow_use(nb, lab, idx, best):
    K = nb.shape[1]
    use = np.zeros((len(idx), K), np.bool_)
    for r in range(len(idx)):
        i = idx[r]
        for j in range(K):
            v = nb[i, j]
            if v >= 0:
                x = lab[v]
                use[r, j] = x == best[i] or x == -1
    return use


def grow_use(nb: np.ndarray, lab: np.ndarray, idx: np.ndarray, best: np.ndarray) -> np.ndarray:
    """(len(idx), K) bool: the neighbours of rows ``idx`` of ``nb`` labelled ``best`` of the row or
    unassigned (-1), as ``mapping.missed.extend_unopposed``'s ``use`` from the label array."""
    c = np.ascontiguousarray
    return _grow_use(c(nb, np.int64), c(lab, np.int64), c(idx, np.int64), c(best, np.int64))


@_njit
def _flat_moments(cen, nb, use, c0, c1, cnt, mean, cov):
    # mapping.missed._flat's numpy reference up to the eigen decomposition, rows c0..c1: over
    # each row's neighbours k (nb -1 = none) the finite centroids where ``use``: their count,
    # mean and covariance, each sum over k in order from 0.0 with 0.0 for the neighbours left out
    K = nb.shape[1]
    ok = np.zeros(K, np.bool_)
    for c in range(c0, c1):
        for k in range(K):
            j = nb[c, k]
            if j < 0:
                j = 0
            ok[k] = use[c, k] and np.isfinite(cen[j, 0])
        _row_moments(cen, nb[c], ok, c, cnt, mean, cov)


@_njit
def _flat_within(cen, c, nb, use, s, mean, nrm, tol, r0, r1, out):
    # mapping.missed._flat's plane test on rows s[r0:r1]: every used finite neighbour centroid
    # and the voxel's own within tol of the plane (mean, normal nrm); dot products as numpy's
    # einsum (from 0.0, i = 0, 1, 2 in order)
    K = nb.shape[1]
    for r in range(r0, r1):
        out[r] = False
        i = s[r]
        m0, m1, m2 = mean[r, 0], mean[r, 1], mean[r, 2]
        n0, n1, n2 = nrm[r, 0], nrm[r, 1], nrm[r, 2]
        good = True
        for k in range(K):
            j = nb[i, k]
            if j < 0:
                j = 0
            if use[i, k] and np.isfinite(cen[j, 0]):
                e = 0.0
                e += (cen[j, 0] - m0) * n0
                e += (cen[j, 1] - m1) * n1
                e += (cen[j, 2] - m2) * n2
                if not abs(e) <= tol:
                    good = False
                    break
        if good:
            v = c[i]
            e = 0.0
            e += (cen[v, 0] - m0) * n0
            e += (cen[v, 1] - m1) * n1
            e += (cen[v, 2] - m2) * n2
            out[r] = abs(e) <= tol


def flat_within(cen, c, nb, use, s, mean, nrm, tol: float) -> np.ndarray:
    """``mapping.missed._flat``'s plane test (same result) on rows ``s`` of ``c`` / ``nb`` / ``use``
    with their planes' means and normals ``mean`` / ``nrm`` (len(s), 3)."""
    a = np.ascontiguousarray
    args = (a(cen, np.float64), a(c, np.int64), a(nb, np.int64), a(use, np.bool_), a(s, np.int64), a(mean, np.float64),
            a(nrm, np.float64), float(tol))
    out = np.empty(len(s), np.bool_)
    in_threads(lambda r0, r1: _flat_within(*args, r0, r1, out), pieces(len(s), MIN_PIECE // 4))
    return out


def flat_moments(cen, nb, use):
    """``(cnt, mean, cov)`` of ``mapping.missed._flat`` (same bits): ``cen`` (V, 3) centroids
    (NaN = none), ``nb`` (C, K) neighbour ids (-1 none), ``use`` (C, K) the neighbours that count.
    Row ranges on the worker threads."""
    c = np.ascontiguousarray
    cen, nb, use = c(cen, np.float64), c(nb, np.int64), c(use, np.bool_)
    C = len(nb)
    cnt, mean, cov = np.empty(C, np.int64), np.empty((C, 3)), np.empty((C, 3, 3))
    in_threads(lambda a, b: _flat_moments(cen, nb, use, a, b, cnt, mean, cov), pieces(C, MIN_PIECE // 4))
    return cnt, mean, cov


# --------------------------------------------------------------------------------------------
# the map's objects: per-run column statistics (mapping.instance_map.InstanceMap.from_points)
# --------------------------------------------------------------------------------------------


@_njit
def _run_stats(x, offsets):
    # per run [offsets[i], offsets[i + 1]) of the (M, 3) points x, in float64: the column sums
    # (row by row from 0.0, as numpy's axis-0 add.reduce of a C-ordered (N, 3) array), minima
    # and maxima
    R = len(offsets) - 1
    s = np.zeros((R, 3))
    lo = np.empty((R, 3))
    hi = np.empty((R, 3))
    for r in range(R):
        a, b = offsets[r], offsets[r + 1]
        for j in range(3):
            lo[r, j] = np.inf
            hi[r, j] = -np.inf
        for i in range(a, b):
            for j in range(3):
                v = np.float64(x[i, j])
                s[r, j] += v
                if v < lo[r, j] or v != v:
                    lo[r, j] = v
                if v > hi[r, j] or v != v:
                    hi[r, j] = v
    return s, lo, hi


def run_stats(x: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per run ``[offsets[i], offsets[i + 1])`` of (M, 3) points ``x`` (float32 or float64; runs
    non-empty): float64 column sums, minima and maxima, the bits of numpy's ``P.astype(np.float64)
    .sum(axis=0)`` / ``.min(axis=0)`` / ``.max(axis=0)`` (NaN propagates as in numpy)."""
    x = np.ascontiguousarray(x)
    if x.dtype != np.float32:
        x = np.ascontiguousarray(x, np.float64)
    return _run_stats(x, np.ascontiguousarray(offsets, np.int64))


# --------------------------------------------------------------------------------------------
# splitting: connected parts of each label (mapping.fuse._split_components)
# --------------------------------------------------------------------------------------------


@_njit
def _split_bounds(vkey, lab, gap):
    # mapping.fuse._split_nodes' grid: per axis the min and max of floor(coordinate / gap) over
    # the points with lab > 0 (coordinates unpacked from the packed keys), their count, max label
    lo = np.full(3, np.iinfo(np.int64).max, np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, np.int64)
    n = 0
    mL = 0
    for i in range(len(lab)):
        if lab[i] > 0:
            n += 1
            mL = max(mL, lab[i])
            k = vkey[i]
            for j in range(3):
                c = (((k >> (42 - 21 * j)) & _AX) - (1 << 20)) // gap
                lo[j] = min(lo[j], c)
                hi[j] = max(hi[j], c)
    return n, lo, hi, mL


@_njit
def _split_keys(vkey, lab, gap, lo, b0, b1, b2, n):
    # the points with lab > 0: their index, label and node key label << (b0 + b1 + b2) | cell
    sel = np.empty(n, np.int64)
    L = np.empty(n, np.int64)
    key = np.empty(n, np.int64)
    m = 0
    for i in range(len(lab)):
        if lab[i] > 0:
            k = vkey[i]
            g0 = (((k >> 42) & _AX) - (1 << 20)) // gap - lo[0]
            g1 = (((k >> 21) & _AX) - (1 << 20)) // gap - lo[1]
            g2 = ((k & _AX) - (1 << 20)) // gap - lo[2]
            sel[m] = i
            L[m] = lab[i]
            key[m] = (lab[i] << (b0 + b1 + b2)) | (((g0 << b1) | g1) << b2) | g2
            m += 1
    return sel, L, key


def split_nodes(vkey: np.ndarray, lab: np.ndarray, gap: int):
    """``mapping.fuse._split_nodes`` (same arrays) in two passes over the points: ``(sel, labels,
    bits, node keys)``."""
    vkey, lab = np.ascontiguousarray(vkey, np.int64), np.ascontiguousarray(lab, np.int64)
    n, lo, hi, mL = _split_bounds(vkey, lab, int(gap))
    b = [max(1, int(hi[j] - lo[j] + 1).bit_length()) for j in range(3)]
    if sum(b) + max(1, int(mL).bit_length()) > 63:
        raise ValueError("scene too large for the connectivity grid; increase voxel_size")
    sel, L, key = _split_keys(vkey, lab, int(gap), lo, b[0], b[1], b[2], n)
    return sel, L, b, key


@_njit
def _node_components(nodes, b0, b1, b2):
    # nodes: sorted unique keys label << (b0+b1+b2) | x << (b1+b2) | y << b2 | z. Two nodes of a
    # label are joined when their cells are 26-neighbours. A neighbour's key is the node's key
    # plus a constant per offset (when the offset stays inside the grid), so each of the 13
    # forward offsets is one merge-like sweep over the sorted keys. Union-find links to the lower
    # index, so components are numbered by their first node (as scipy's connected_components)
    N = len(nodes)
    parent = np.arange(N)
    mx, my, mz = (1 << b0) - 1, (1 << b1) - 1, (1 << b2) - 1
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                if not (dx > 0 or (dx == 0 and dy > 0) or (dx == 0 and dy == 0 and dz > 0)):
                    continue
                delta = (dx << (b1 + b2)) + (dy << b2) + dz
                j = 0
                for i in range(N):
                    k = nodes[i]
                    x, y, z = (k >> (b1 + b2)) & mx, (k >> b2) & my, k & mz
                    if not (0 <= x + dx <= mx and 0 <= y + dy <= my and 0 <= z + dz <= mz):
                        continue
                    t = k + delta
                    while j < N and nodes[j] < t:
                        j += 1
                    if j < N and nodes[j] == t:
                        a, b = _uf_find(parent, i), _uf_find(parent, j)
                        if a != b:
                            if a < b:
                                parent[b] = a
                            else:
                                parent[a] = b
    comp = np.empty(N, np.int64)
    nc = 0
    for i in range(N):
        r = _uf_find(parent, i)
        if r == i:
            comp[i] = nc
            nc += 1
        else:
            comp[i] = comp[r]
    return comp, nc


def node_components(nodes: np.ndarray, bits) -> tuple[np.ndarray, int]:
    """Component of every node (sorted keys ``label | x | y | z`` with ``bits`` per axis) over
    26-neighbour cells of the same label, numbered by first node; and the number of components."""
    b0, b1, b2 = (int(b) for b in bits)
    return _node_components(np.ascontiguousarray(nodes, np.int64), b0, b1, b2)


# --------------------------------------------------------------------------------------------
# parts: the map's points (the tail of mapping.fuse._parts)
# --------------------------------------------------------------------------------------------


@_njit
def _voxel_used(part, iv, iP, r, r1, v, u):
    # the part rows of voxel v, from its first row r (rows sorted by voxel): their sums of x y z
    # r g b points into u, each from 0.0 in row order (as np.bincount); returns the row after them
    for j in range(7):
        u[j] = 0.0
    while r < r1 and iv[r] == v:
        if part[r]:
            for j in range(7):
                u[j] += iP[1 + j, r]
        r += 1
    return r


@_njit
def _part_used(part, iv, iP, vsum, r0, r1, v0, v1, rest_share, frac, rest_ok):
    # voxels v0..v1 (their rows r0..r1): whether the voxel's rest (its points outside the
    # parts) is an unassigned point; returns the part rows and the rest points
    npr = 0
    for r in range(r0, r1):
        if part[r]:
            npr += 1
    nrv = 0
    u = np.empty(7)
    r = r0
    for v in range(v0, v1):
        r = _voxel_used(part, iv, iP, r, r1, v, u)
        rn = vsum[6, v] - u[6]
        ok = rn > 0.5 and (not (u[6] > 0) or (rest_share and rn >= frac * vsum[6, v]))
        rest_ok[v] = ok
        if ok:
            nrv += 1
    return npr, nrv


@_njit
def _part_emit(part, is_win, iv, ic, iP, vsum, row_share, win_score, win_den, win_label, win_row, rest_ok, r0, r1,
               v0, v1, ep, er, vox, grp, sums, score, ww, den):
    # the part rows r0..r1 from entry ep, the rests of voxels v0..v1 from entry er (elementwise
    # as the numpy reference); a rest is its voxel's object's where an object was extended over
    # the voxel (a label, no winning row: mapping.fuse._grown_rest)
    e = ep
    for r in range(r0, r1):
        if part[r]:
            v = iv[r]
            vox[e] = v
            grp[e] = ic[r] - 1
            for j in range(7):
                sums[j, e] = iP[1 + j, r]
            score[e] = row_share[r]
            ww[e] = iP[0, r]
            if is_win[r]:
                den[e] = win_den[v]
            else:
                s = row_share[r]
                den[e] = iP[0, r] / (s if s > 1e-12 else 1e-12)
            e += 1
    e = er
    u = np.empty(7)
    r = r0
    for v in range(v0, v1):
        r = _voxel_used(part, iv, iP, r, r1, v, u)
        if rest_ok[v]:
            vox[e] = v
            grp[e] = win_label[v] - 1 if win_row[v] < 0 and win_label[v] > 0 else -1
            for j in range(7):
                sums[j, e] = vsum[j, v] - u[j]
            score[e] = win_score[v]
            e += 1


def part_points(part, is_win, iv, ic, iP, vsum, row_share, win_score, win_den, win_label, win_row, rest_share: bool,
                frac: float):
    """``mapping.fuse._parts``' map points from the part flags (same bits): the part rows' points
    in row order, then each voxel's rest as an unassigned point where it is substantial (the
    object's where the object was extended over the voxel: ``mapping.fuse._grown_rest``):
    ``(vox, group, sums (7, E), score, win_weight, denominator)``. ``iv`` sorted; voxel ranges
    on the worker threads (each output entry depends on its own voxel only)."""
    c = np.ascontiguousarray
    part, is_win, iv, ic, iP = c(part, np.bool_), c(is_win, np.bool_), c(iv, np.int64), c(ic, np.int64), c(iP, np.float64)
    vsum, row_share = c(vsum, np.float64), c(row_share, np.float64)
    win_score, win_den = c(win_score, np.float64), c(win_den, np.float64)
    win_label, win_row = c(win_label, np.int64), c(win_row, np.int64)
    V = vsum.shape[1]
    rest_ok = np.zeros(V, np.bool_)  # (the part rows' per-voxel sums are made twice, per voxel: no (7, V) array)
    rng = [(a, b, int(np.searchsorted(iv, a)), int(np.searchsorted(iv, b))) for a, b in pieces(V)]
    idx = [(i, i) for i in range(len(rng))]

    def count(i, _):
        v0, v1, r0, r1 = rng[i]
        return _part_used(part, iv, iP, vsum, r0, r1, v0, v1, bool(rest_share), float(frac), rest_ok)

    cnt = in_threads(count, idx)
    ep = np.cumsum([0] + [a for a, _ in cnt])
    er = np.cumsum([0] + [b for _, b in cnt]) + ep[-1]
    E = int(er[-1])
    vox, grp, sums, score = np.empty(E, np.int64), np.empty(E, np.int64), np.empty((7, E)), np.empty(E)
    ww, den = np.zeros(E), np.zeros(E)

    def emit(i, _):
        v0, v1, r0, r1 = rng[i]
        _part_emit(part, is_win, iv, ic, iP, vsum, row_share, win_score, win_den, win_label, win_row, rest_ok, r0, r1,
                   v0, v1, int(ep[i]), int(er[i]), vox, grp, sums, score, ww, den)

    in_threads(emit, idx)
    return vox, grp, sums, score, ww, den


# --------------------------------------------------------------------------------------------
# the map's point arrays in packed order (mapping.fuse._map_rows)
# --------------------------------------------------------------------------------------------


@_njit
def _map_rows(order, sums, score, vox, instance, sum_conf, count, a, b, xyz, rgb, inst, sc, n_obs, conf, voxel):
    # entries a..b of the packed order: point order[i]'s centroid and colour from its sums (x y z
    # r g b points), float64 divisions and casts as numpy's (the colour rounded half to even and
    # clipped), its voxel's mean confidence (float32 sum / int32 count, in float64)
    for i in range(a, b):
        p = order[i]
        n = sums[6, p]
        if n < 1.0:  # np.maximum(n, 1.0)
            n = 1.0
        for j in range(3):
            xyz[i, j] = np.float32(sums[j, p] / n)
            c = np.rint(sums[3 + j, p] / n)
            if c < 0.0:
                c = 0.0
            elif c > 255.0:
                c = 255.0
            rgb[i, j] = np.uint8(c)
        v = vox[p]
        cn = count[v]
        if cn < 1:
            cn = 1
        conf[i] = np.float32(np.float64(sum_conf[v]) / np.float64(cn))
        inst[i] = instance[p]
        sc[i] = np.float32(score[p])
        n_obs[i] = np.int32(np.rint(sums[6, p]))
        voxel[i] = v


def map_rows(order, sums, score, vox, instance, sum_conf, count):
    """``mapping.fuse._map_rows`` (same bits) in one pass over the points in ``order``: ``(xyz
    float32 (E, 3), rgb uint8 (E, 3), instance int64, score float32, n_obs int32, conf float32,
    voxel int64)``; pieces on the worker threads (each entry depends on its own point only)."""
    c = np.ascontiguousarray
    order, sums, score, vox = c(order, np.int64), c(sums, np.float64), c(score, np.float64), c(vox, np.int64)
    instance, sum_conf, count = c(instance, np.int64), c(sum_conf, np.float32), c(count, np.int32)
    E = len(order)
    xyz, rgb = np.empty((E, 3), np.float32), np.empty((E, 3), np.uint8)
    inst, sc, n_obs = np.empty(E, np.int64), np.empty(E, np.float32), np.empty(E, np.int32)
    conf, voxel = np.empty(E, np.float32), np.empty(E, np.int64)
    in_threads(lambda a, b: _map_rows(order, sums, score, vox, instance, sum_conf, count, a, b, xyz, rgb, inst, sc,
                                      n_obs, conf, voxel), pieces(E))
    return xyz, rgb, inst, sc, n_obs, conf, voxel


# --------------------------------------------------------------------------------------------
# the vote table read out (PairTable.rows): slots in slot order, not per-voxel list walks
# --------------------------------------------------------------------------------------------


@_njit
def _ptr_count(key, n, split, ci, cb):
    # rows per voxel v into ci[v + 1] (instance rows, or all rows without split) and cb[v + 1]
    # (background rows), in one pass over the slots in slot order (freed slots: key -1)
    for p in range(n):
        k = key[p]
        if k >= 0:
            if split and (k & _CODE_MASK) >= _BG_FLAG:
                cb[(k >> _CODE_BITS) + 1] += 1
            else:
                ci[(k >> _CODE_BITS) + 1] += 1


@_njit
def _ptr_place(key, n, split, cur_i, cur_b, perm_i, perm_b):
    # each live slot at its voxel's next free entry (cur_*: the runs' starts, advanced): the runs
    # of slots per voxel, in slot order within a run
    for p in range(n):
        k = key[p]
        if k >= 0:
            v = k >> _CODE_BITS
            if split and (k & _CODE_MASK) >= _BG_FLAG:
                perm_b[cur_b[v]] = p
                cur_b[v] += 1
            else:
                perm_i[cur_i[v]] = p
                cur_i[v] += 1


@_njit
def _ptr_sort_run(key, perm, a, b):
    # a voxel's slots perm[a:b] sorted by key (= by code; insertion sort: a voxel has few rows)
    for i in range(a + 1, b):
        x = perm[i]
        kx = key[x]
        j = i
        while j > a and key[perm[j - 1]] > kx:
            perm[j] = perm[j - 1]
            j -= 1
        perm[j] = x


@_njit
def _ptr_gather(key, T, si, perm_i, sb, perm_b, v0, v1, iv, ic, iW, bv, bs, bw):
    # voxels v0..v1: their runs sorted by code, then their rows written (instance rows: vox,
    # code, (9, R) payload; background rows: vox, signature, weight)
    for v in range(v0, v1):
        a, b = si[v], si[v + 1]
        if b - a > 1:
            _ptr_sort_run(key, perm_i, a, b)
        for i in range(a, b):
            p = perm_i[i]
            iv[i] = v
            ic[i] = key[p] & _CODE_MASK
            for c in range(9):
                iW[c, i] = T[p, c]
        a, b = sb[v], sb[v + 1]
        if b - a > 1:
            _ptr_sort_run(key, perm_b, a, b)
        for i in range(a, b):
            p = perm_b[i]
            bv[i] = v
            bs[i] = (key[p] & _CODE_MASK) - _BG_FLAG
            bw[i] = T[p, 0]


def table_rows(key: np.ndarray, T: np.ndarray, n: int, n_vox: int, split: bool):
    """:class:`PairTable`'s rows sorted by (voxel, code) from its slots ``key[:n]`` (-1 freed) and
    sums ``T``: split -> instance rows ``(vox, code, (9, R) payload)`` and background rows ``(vox,
    signature, weight)``; else all rows and three empty arrays. Two passes over the slots in slot
    order (the runs of each voxel), then per voxel its run sorted by code and gathered (voxel
    ranges on the worker threads). The same arrays as the per-voxel list walk (:func:`_pt_emit`):
    the order of unique keys is unique."""
    sp = bool(split)
    ci, cb = np.zeros(n_vox + 1, np.int64), np.zeros(n_vox + 1, np.int64)
    _ptr_count(key, int(n), sp, ci, cb)
    si, sb = np.cumsum(ci), np.cumsum(cb)
    ni, nb = int(si[-1]), int(sb[-1])
    perm_i, perm_b = np.empty(ni, np.int64), np.empty(nb, np.int64)
    _ptr_place(key, int(n), sp, si[:-1].copy(), sb[:-1].copy(), perm_i, perm_b)
    iv, ic, iW = np.empty(ni, np.int64), np.empty(ni, np.int64), np.empty((9, ni))
    bv, bs, bw = np.empty(nb, np.int64), np.empty(nb, np.int64), np.empty(nb)
    in_threads(lambda a, b: _ptr_gather(key, T, si, perm_i, sb, perm_b, a, b, iv, ic, iW, bv, bs, bw), pieces(int(n_vox)))
    return iv, ic, iW, bv, bs, bw


# --------------------------------------------------------------------------------------------
# the labelling's neighbour look-ups: voxel ids in dense 4x4x4 blocks
# --------------------------------------------------------------------------------------------


@_njit
def _blk_key(x, y, z):
    return ((x >> 2) << 42) | ((y >> 2) << 21) | (z >> 2)


@_njit
def _blk_find(tb, shift, b):
    # slot of block key b in the open-addressing table tb (-1 empty): its own or the empty one
    mask = len(tb) - 1
    h = np.int64((np.uint64(b) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift))
    while True:
        t = tb[h]
        if t == -1 or t == b:
            return h
        h = (h + 1) & mask


@_njit
def _blk_build(vkeys, tb, ti, shift, bidx):
    # the block of every voxel (ids 0..n-1, keys vkeys): block indices in order of first voxel;
    # -1 when the table gets over half full (the caller doubles it)
    nb = 0
    last = -1
    li = -1
    for i in range(len(vkeys)):
        k = vkeys[i]
        b = _blk_key((k >> 42) & 0x1FFFFF, (k >> 21) & 0x1FFFFF, k & 0x1FFFFF)
        if b != last:
            h = _blk_find(tb, shift, b)
            if tb[h] == -1:
                if 2 * (nb + 1) > len(tb):
                    return -1
                tb[h] = b
                ti[h] = nb
                nb += 1
            last = b
            li = ti[h]
        bidx[i] = li
    return nb


@_njit
def _blk_fill(vkeys, bidx, dense):
    for i in range(len(vkeys)):
        k = vkeys[i]
        dense[bidx[i], (((k >> 42) & 3) << 4) | (((k >> 21) & 3) << 2) | (k & 3)] = i


@_njit
def _blk_lookup(tb, ti, shift, x, y, z):
    if x < 0 or y < 0 or z < 0 or x > 0x1FFFFF or y > 0x1FFFFF or z > 0x1FFFFF:
        return -1
    h = _blk_find(tb, shift, _blk_key(x, y, z))
    return ti[h] if tb[h] != -1 else -1


@_njit
def _blk_neighbours(tb, ti, shift, dense, vkeys, out):
    # the 26 neighbours of each voxel (order of mapping.fuse._OFFS26: dx, then dy, then dz): the
    # (up to 8) blocks around it looked up once, then the ids read from the blocks
    bi = np.empty((2, 2, 2), np.int64)
    for i in range(len(vkeys)):
        k = vkeys[i]
        x = (k >> 42) & 0x1FFFFF
        y = (k >> 21) & 0x1FFFFF
        z = k & 0x1FFFFF
        bx, by, bz = (x - 1) >> 2, (y - 1) >> 2, (z - 1) >> 2  # the lower blocks (-1 off the grid)
        nx = 2 if ((x + 1) >> 2) != bx else 1
        ny = 2 if ((y + 1) >> 2) != by else 1
        nz = 2 if ((z + 1) >> 2) != bz else 1
        for a in range(nx):
            for b in range(ny):
                for c in range(nz):
                    bi[a, b, c] = _blk_lookup(tb, ti, shift, (bx + a) << 2, (by + b) << 2, (bz + c) << 2)
        j = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    if dx == 0 and dy == 0 and dz == 0:
                        continue
                    qx, qy, qz = x + dx, y + dy, z + dz
                    r = -1
                    if 0 <= qx <= 0x1FFFFF and 0 <= qy <= 0x1FFFFF and 0 <= qz <= 0x1FFFFF:
                        t = bi[(qx >> 2) - bx, (qy >> 2) - by, (qz >> 2) - bz]
                        if t >= 0:
                            r = dense[t, ((qx & 3) << 4) | ((qy & 3) << 2) | (qz & 3)]
                    out[i, j] = r
                    j += 1


class VoxelBlocks:
    """The voxel ids of voxels ``0..n-1`` (packed keys ``vkeys``) in dense 4x4x4 blocks, found
    through a small hash of block keys: :meth:`neighbours` reads a voxel's 26 neighbours from the
    few blocks around it instead of probing the voxel hash 26 times (on a real capture ~6 probes
    each, many ending in a miss).
    Built in two passes over the voxels."""

    def __init__(self, vkeys: np.ndarray) -> None:
        vkeys = np.ascontiguousarray(vkeys, np.int64)
        self.n = len(vkeys)
        bidx = np.empty(self.n, np.int64)
        cap = 1 << max(6, (max(1, self.n // 8)).bit_length())  # ~20 voxels per block on a surface
        while True:
            tb, ti = np.full(cap, -1, np.int64), np.empty(cap, np.int64)
            shift = 64 - (cap.bit_length() - 1)
            nb = _blk_build(vkeys, tb, ti, shift, bidx)
            if nb >= 0:
                break
            cap *= 4
        self.tb, self.ti, self.shift = tb, ti, shift
        self.dense = np.full((max(nb, 1), 64), -1, np.int32 if self.n < 2**31 else np.int64)
        _blk_fill(vkeys, bidx, self.dense)

    def neighbours(self, vkeys: np.ndarray) -> np.ndarray:
        """(C, 26) int64 ids of the 26 grid neighbours of the voxels with keys ``vkeys`` (-1: not
        observed); pieces on the worker threads."""
        vkeys = np.ascontiguousarray(vkeys, dtype=np.int64)
        out = np.empty((len(vkeys), 26), np.int64)
        in_threads(lambda a, b: _blk_neighbours(self.tb, self.ti, self.shift, self.dense, vkeys[a:b], out[a:b]),
                   pieces(len(vkeys), MIN_PIECE // 4))
        return out


# --------------------------------------------------------------------------------------------
# the objects' points (mapping.fuse._object_runs): ids, the packed order, per-object runs
# --------------------------------------------------------------------------------------------


@_njit
def _object_runs(grp, oid, rank, n_ids, vox, npts, den, ww, instance, order, off, den_s, ww_s, assigned):
    # point i of group grp[i] (-1 none) gets id oid[grp[i]] (-1 none); the points with an id > 0
    # bucketed by the rank of their id (stable: a counting sort), then the others in point
    # order; per bucket its denominators and vote weights; per voxel the points with an id > 0
    # (in point order, as np.bincount)
    E = len(grp)
    for i in range(E):
        g = grp[i]
        if g >= 0 and rank[g] >= 0:
            off[rank[g] + 1] += 1
    for r in range(n_ids):
        off[r + 1] += off[r]
    cur = off[:n_ids].copy()
    u = off[n_ids]
    for i in range(E):
        g = grp[i]
        o = oid[g] if g >= 0 else -1
        instance[i] = o
        if g >= 0 and rank[g] >= 0:
            r = rank[g]
            j = cur[r]
            cur[r] = j + 1
            order[j] = i
            den_s[j] = den[i]
            ww_s[j] = ww[i]
            assigned[vox[i]] += npts[i]
        else:
            order[u] = i
            u += 1


def object_runs(grp, oid_of_group, final, vox, npts, den, ww, n_vox: int):
    """``mapping.fuse._object_runs`` (same arrays) in two passes over the points: ``(instance,
    order, ids, offsets, den_s, ww_s, assigned)``."""
    c = np.ascontiguousarray
    grp, oid_of_group, vox = c(grp, np.int64), c(oid_of_group, np.int64), c(vox, np.int64)
    npts, den, ww = c(npts, np.float64), c(den, np.float64), c(ww, np.float64)
    fo = oid_of_group[final]
    ids = np.unique(fo[fo > 0])
    rank = np.full(len(oid_of_group), -1, np.int64)
    rank[final] = np.where(fo > 0, np.searchsorted(ids, fo), -1)
    E = len(grp)
    if E and (vox.min() < 0 or vox.max() >= n_vox):  # (the kernel writes assigned[vox] unchecked)
        raise ValueError(f"object_runs: voxel ids must lie in [0, {n_vox}), got [{vox.min()}, {vox.max()}]")
    instance, order = np.empty(E, np.int64), np.empty(E, np.int64)
    off = np.zeros(len(ids) + 1, np.int64)
    den_s, ww_s, assigned = np.empty(E), np.empty(E), np.zeros(n_vox)
    _object_runs(grp, oid_of_group, rank, len(ids), vox, npts, den, ww, instance, order, off, den_s, ww_s, assigned)
    n_on = int(off[-1])
    return instance, order, ids, off, den_s[:n_on], ww_s[:n_on], assigned


# --------------------------------------------------------------------------------------------
# the labelling's bookkeeping (mapping.fuse._label): winners of the filled voxels, opposed voxels
# --------------------------------------------------------------------------------------------


@_njit
def _winner_rows(row, share, iw, score, weight, den):
    # every voxel with a winning row r: its share, weight and share denominator from the row
    # (iw / max(share, 1e-12), NaN kept as np.maximum keeps it)
    for v in range(len(row)):
        r = row[v]
        if r >= 0:
            s = share[r]
            score[v] = s
            weight[v] = iw[r]
            den[v] = iw[r] / (1e-12 if s < 1e-12 else s)


def winner_rows(row, share, iw, score, weight, den) -> None:
    """``mapping.fuse._winner_rows`` in place (same bits)."""
    _winner_rows(np.ascontiguousarray(row, np.int64), np.ascontiguousarray(share, np.float64),
                 np.ascontiguousarray(iw, np.float64), score, weight, den)


@_njit
def _opposed(n, iv, bv, bs, bw, any_sig):
    out = np.zeros(n, np.bool_)
    for i in range(len(iv)):
        out[iv[i]] = True
    for j in range(len(bv)):
        if bs[j] == any_sig and bw[j] > 0:
            out[bv[j]] = True
    return out


def opposed(n: int, iv, bv, bs, bw, any_sig: int) -> np.ndarray:
    """``mapping.fuse._opposed`` (the same flags) in one pass over the rows."""
    c = np.ascontiguousarray
    return _opposed(int(n), c(iv, np.int64), c(bv, np.int64), c(bs, np.int64), c(bw, np.float64), int(any_sig))
