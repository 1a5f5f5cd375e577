"""Compiled fusion kernels (numba, the optional ``samv3d[fast]`` extra).

Each kernel has a numpy reference in ``mapping.fuse``; the two give the same bits (the same
float64 additions in the same order, integer results otherwise; tested in
``tests/mapping/test_kernels.py``). The kernels are serial, so results do not depend on the
number of threads. ``available()`` says whether numba imports; ``FuseConfig.kernel`` picks.

- :class:`VoxelHash`: open-addressing hash of packed voxel keys -> voxel ids (replaces the
  sorted key array that takes an ``np.insert`` per frame);
- :func:`neighbour_ids`: the 26 grid neighbours of voxels through the hash;
- :func:`scatter_add_rows`: per-voxel running sums;
- :func:`merge_sorted` / :func:`reduce_sorted`: the vote table's consolidation.
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["available", "VoxelHash", "neighbour_ids", "scatter_add_rows", "merge_sorted", "reduce_sorted"]

try:  # pragma: no cover - exercised where numba is installed
    import numba as _nb

    _njit = _nb.njit(cache=True, nogil=True)
    _HAVE = True
except ImportError:  # pragma: no cover
    _nb = None
    _HAVE = False

    def _njit(f):
        return f


_AX = (1 << 21) - 1


def available() -> bool:
    """True when numba imports (the ``samv3d[fast]`` extra)."""
    return _HAVE


@_njit
def _slot(k, shift):
    """Fibonacci hash of key ``k`` into a table of 2**(64 - shift) slots."""
    return np.int64((np.uint64(k) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift))


@_njit
def _insert(tk, tv, shift, keys, n0):
    mask = len(tk) - 1
    ids = np.empty(len(keys), np.int64)
    n = n0
    for i in range(len(keys)):
        k = keys[i]
        h = _slot(k, shift)
        while True:
            t = tk[h]
            if t == -1:
                tk[h] = k
                tv[h] = n
                ids[i] = n
                n += 1
                break
            if t == k:
                ids[i] = tv[h]
                break
            h = (h + 1) & mask
    return ids, n


@_njit
def _lookup(tk, tv, shift, keys):
    mask = len(tk) - 1
    out = np.empty(len(keys), np.int64)
    for i in range(len(keys)):
        k = keys[i]
        h = _slot(k, shift)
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


@_njit
def _neighbours(tk, tv, shift, vkeys):
    mask = len(tk) - 1
    C = len(vkeys)
    out = np.full((C, 26), -1, np.int64)
    for i in range(C):
        k = vkeys[i]
        x = (k >> 42) & 0x1FFFFF
        y = (k >> 21) & 0x1FFFFF
        z = k & 0x1FFFFF
        j = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    if dx == 0 and dy == 0 and dz == 0:
                        continue
                    qx, qy, qz = x + dx, y + dy, z + dz
                    if 0 <= qx <= 0x1FFFFF and 0 <= qy <= 0x1FFFFF and 0 <= qz <= 0x1FFFFF:
                        q = (qx << 42) | (qy << 21) | qz
                        h = _slot(q, shift)
                        while True:
                            t = tk[h]
                            if t == -1:
                                break
                            if t == q:
                                out[i, j] = tv[h]
                                break
                            h = (h + 1) & mask
                    j += 1
    return out


class VoxelHash:
    """Packed voxel key -> voxel id, ids ``0, 1, ...`` in order of first insertion.

    Linear probing over a power-of-two table kept at most half full (doubled and rehashed in
    insertion order when needed, so ids never change).
    """

    def __init__(self, capacity: int = 1 << 16) -> None:
        cap = 1 << max(4, int(capacity - 1).bit_length())
        self._alloc(cap)
        self.n = 0
        self._order = np.zeros(0, np.int64)  # keys by id (for rehashing)

    def _alloc(self, cap: int) -> None:
        self.tk = np.full(cap, -1, np.int64)
        self.tv = np.zeros(cap, np.int64)
        self.shift = 64 - (cap.bit_length() - 1)

    def insert(self, keys: np.ndarray) -> np.ndarray:
        """Ids of unique ``keys`` (int64 >= 0), inserting the new ones (ids in key order)."""
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        need = 2 * (self.n + len(keys))
        if need > len(self.tk):
            cap = len(self.tk)
            while cap < need:
                cap *= 2
            old = self._order[: self.n]
            self._alloc(cap)
            _insert(self.tk, self.tv, self.shift, old, 0)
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

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Ids of ``keys``, -1 where absent."""
        return _lookup(self.tk, self.tv, self.shift, np.ascontiguousarray(keys, dtype=np.int64))


def neighbour_ids(h: VoxelHash, vkeys: np.ndarray) -> np.ndarray:
    """(C, 26) ids of the 26 grid neighbours of the voxels with packed keys ``vkeys`` (-1: not
    observed), in the order of ``mapping.fuse._OFFS26`` (dx, then dy, then dz)."""
    return _neighbours(h.tk, h.tv, h.shift, np.ascontiguousarray(vkeys, dtype=np.int64))


@_njit
def _scatter_add(dst, ids, src, transpose):
    # dst (N, C) += src (C, n).T at rows ids (unique): one addition per element
    for i in range(len(ids)):
        r = ids[i]
        for c in range(dst.shape[1]):
            dst[r, c] += src[c, i] if transpose else src[i, c]


def scatter_add_rows(dst: np.ndarray, ids: np.ndarray, src: np.ndarray) -> None:
    """``dst[ids] += src.T`` for unique ``ids``; ``dst`` (N, C) or (N,), ``src`` (C, n) or (n,)."""
    if dst.ndim == 1:
        _scatter_add(dst.reshape(-1, 1), ids, src.reshape(1, -1), True)
    else:
        _scatter_add(dst, ids, src, True)


@_njit
def _merge(ka, wa, kb, wb):
    na, nb = len(ka), len(kb)
    C = wa.shape[0]
    n = 0
    i = j = 0
    while i < na and j < nb:  # count the union first
        if ka[i] < kb[j]:
            i += 1
        elif ka[i] > kb[j]:
            j += 1
        else:
            i += 1
            j += 1
        n += 1
    n += (na - i) + (nb - j)
    ko = np.empty(n, np.int64)
    wo = np.empty((C, n), np.float64)
    i = j = o = 0
    while i < na or j < nb:
        if j >= nb or (i < na and ka[i] < kb[j]):
            ko[o] = ka[i]
            for c in range(C):
                wo[c, o] = wa[c, i]
            i += 1
        elif i >= na or ka[i] > kb[j]:
            ko[o] = kb[j]
            for c in range(C):
                wo[c, o] = wb[c, j]
            j += 1
        else:
            ko[o] = ka[i]
            for c in range(C):
                wo[c, o] = wa[c, i] + wb[c, j]
            i += 1
            j += 1
        o += 1
    return ko, wo


def merge_sorted(ka: np.ndarray, wa: np.ndarray, kb: np.ndarray, wb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge two sorted unique key tables with (C, R) float64 payloads: equal keys add."""
    return _merge(ka, np.ascontiguousarray(wa), kb, np.ascontiguousarray(wb))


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
    mask = len(tk) - 1
    n = 0
    j = 0
    for r in range(R):
        k = key[r]
        if r == 0 or k != key[r - 1]:
            h = _slot(k, shift)
            while True:
                t = tk[h]
                if t == -1:
                    tk[h] = k
                    tv[h] = n
                    us[n] = h
                    uk[n] = k
                    j = n
                    n += 1
                    break
                if t == k:
                    j = tv[h]
                    break
                h = (h + 1) & mask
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
    # pairs in key order: (9, P) sums, the voxel of each pair, the first pair of each voxel,
    # (9, V) per-voxel sums (a voxel's pairs added in key order from 0.0) and masked points
    n = len(kp)
    nv = 0
    for i in range(n):
        if i == 0 or (kp[i] >> cb) != (kp[i - 1] >> cb):
            nv += 1
    Sp = np.empty((9, n), np.float64)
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
            Sp[c, i] = x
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
        return (kp,) + _voxel_sums(kp, S, order, int(cb), int(F))
    finally:
        _reset(tk, us, S, n)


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
