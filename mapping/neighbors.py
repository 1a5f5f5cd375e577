"""Fixed-radius neighbour queries on a hashed grid: the nearest point within ``r``, or whether
any point within ``r`` passes a per-point test.

:class:`RadiusGrid` buckets points into cubic cells of side ``r`` (cell keys packed 21 bits per
axis; cells grouped in 4x4x4 blocks, an open-addressing hash table from block key to the block's
64 cell ranges, points stored block by block), so a query looks at the 27 cells around its own
and only at points near it, and cells near each other lie near each other in memory. Work per query is bounded by the points within
about ``2 r`` of it, whatever the size of the indexed set: a frame's pixels touch only the part
of the map they see. Answers equal ``scipy.spatial.cKDTree.query(k=1,
distance_upper_bound=r)`` (a point counts when its squared distance is ``< r**2``, float64):
the same nearest point up to exact ties in distance. Ties go to the point listed first (exact
duplicates share a cell, so the lower index wins); cKDTree's pick among ties depends on its tree
layout.

The kernels are compiled with numba; a compiled call never calls back into Python, so an
interrupt (Ctrl-C, SIGTERM) is raised when it returns (the threaded
``cKDTree.query(workers=-1)`` this replaces could crash the process on Ctrl-C). A query of
128 k points or more is cut into pieces answered by a few worker threads of a process-wide pool
(``SAMV3D_THREADS``, default the usable CPUs up to 4); each answer depends on its query alone,
so the result does not depend on the thread count, and the arrays stay referenced by the
waiting call until every piece is done. Without numba the same queries run through
``cKDTree`` with one worker.

Conventions: world points (M, 3), metres (or scene units); NaN query points find nothing.
"""

from __future__ import annotations

import numpy as np

from samv3d.scene import check_shape

__all__ = ["RadiusGrid", "HAVE_NUMBA"]

try:  # pragma: no cover - exercised by whichever environment runs the tests
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False

_OFF = 1 << 20
_LIM = 1 << 21
_EMPTY = np.int64(-1)


def _jit(fn):
    return numba.njit(cache=True, nogil=True)(fn) if HAVE_NUMBA else fn


@_jit
def _hash(key, mask):
    # Fibonacci hashing: the top bits of the product depend on every bit of the key
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    h ^= h >> np.uint64(29)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    return np.int64((h >> np.uint64(32)) & np.uint64(mask))


@_jit
def _build_table(block_keys, size):
    """Open-addressing table of the (sorted, unique) block keys: ``tab[h] = (key, block index)``
    (key -1: empty), both in one row so a probe reads one cache line."""
    mask = size - 1
    tab = np.full((size, 2), -1, np.int64)
    for i in range(len(block_keys)):
        k = block_keys[i]
        h = _hash(k, mask)
        while tab[h, 0] != -1:
            h = (h + 1) & mask
        tab[h, 0] = k
        tab[h, 1] = i
    return tab


@_jit
def _lookup(tab, key):
    mask = len(tab) - 1
    h = _hash(key, mask)
    while True:
        k = tab[h, 0]
        if k == key:
            return tab[h, 1]
        if k == -1:
            return -1
        h = (h + 1) & mask


# the 27 neighbour cells, own cell first, then faces, edges and corners (so the nearest point
# found early prunes the farther cells)
_ORDER = np.array(sorted(((x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)),
                         key=lambda o: (abs(o[0]) + abs(o[1]) + abs(o[2]), o)), dtype=np.int64)


_CHUNK = 2048


@_jit
def _query(pts, orig, q, cell, r2, tab, cstart, count, only, frame, mode, order):
    """Per query point: mode 0, the index of the nearest point with d2 < r2 (-1 none); mode 1,
    the index of some point with d2 < r2 and ``count >= 2 or only != frame`` (-1 none); mode 2,
    of some point with d2 < r2.

    Points are sorted by 4x4x4 block of cells, then by cell in the block: block ``b``'s cell
    ``loc`` holds ``cstart[b, loc]:cstart[b, loc + 1]``, so cells near each other are near each
    other in memory. The 27 cells around a query are visited own cell first, then faces, edges
    and corners (``order``); a cell farther than the best distance so far is skipped, and ties
    in distance go to the point first in (cell key, input index) order. Consecutive queries in
    one cell (neighbouring pixels) reuse its cells' point ranges. Each answer depends on its
    query alone. (One flat loop: numba passes arrays to a called function with reference
    counting, which cost more than the search itself.)"""
    M = q.shape[0]
    out = np.full(M, -1, np.int64)
    nbs = np.full(27, -2, np.int64)
    nbe = np.full(27, -2, np.int64)
    sq = np.zeros((3, 3), np.float64)
    n_chunks = (M + _CHUNK - 1) // _CHUNK
    for c in range(n_chunks):
        nbs[:] = -2
        lx = ly = lz = np.int64(-1)
        lastbk = np.int64(-1)
        lastbi = np.int64(-1)
        for i in range(c * _CHUNK, min(M, (c + 1) * _CHUNK)):
            x = q[i, 0]
            y = q[i, 1]
            z = q[i, 2]
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                continue
            fx = np.floor(x / cell)
            fy = np.floor(y / cell)
            fz = np.floor(z / cell)
            cx = np.int64(fx) + _OFF
            cy = np.int64(fy) + _OFF
            cz = np.int64(fz) + _OFF
            if cx != lx or cy != ly or cz != lz:
                nbs[:] = -2
                lx = cx
                ly = cy
                lz = cz
            # squared distances from the query to the neighbouring slabs of cells (0 for its own),
            # per axis: sq[axis, o + 1] for offset o
            dxl = x - fx * cell
            dxh = (fx + 1.0) * cell - x
            dyl = y - fy * cell
            dyh = (fy + 1.0) * cell - y
            dzl = z - fz * cell
            dzh = (fz + 1.0) * cell - z
            sq[0, 0] = dxl * dxl
            sq[0, 2] = dxh * dxh
            sq[1, 0] = dyl * dyl
            sq[1, 2] = dyh * dyh
            sq[2, 0] = dzl * dzl
            sq[2, 2] = dzh * dzh
            mx = min(sq[0, 0], sq[0, 2])
            my = min(sq[1, 0], sq[1, 2])
            mz = min(sq[2, 0], sq[2, 2])
            # the nearest edge and corner cells: no edge (corner) is nearer, so when these are no
            # nearer than the best so far, each of the group's own tests would skip it too
            emin = min(mx + my, mx + mz, my + mz)
            cmin = mx + my + mz
            best = r2
            bi = -1
            bkey = np.int64(-1)
            for n in range(27):
                if n == 7 and emin >= best:
                    break
                if n == 19 and cmin >= best:
                    break
                ox = order[n, 0]
                oy = order[n, 1]
                oz = order[n, 2]
                if (sq[0, ox + 1] + sq[1, oy + 1]) + sq[2, oz + 1] >= best:
                    continue
                gx = cx + ox
                gy = cy + oy
                gz = cz + oz
                s = nbs[n]
                if s == -2:
                    s = 0
                    e = 0
                    if gx >= 0 and gx < _LIM and gy >= 0 and gy < _LIM and gz >= 0 and gz < _LIM:
                        bk = ((gx >> 2) << 42) | ((gy >> 2) << 21) | (gz >> 2)
                        if bk != lastbk:
                            lastbk = bk
                            lastbi = _lookup(tab, bk)
                        if lastbi >= 0:
                            loc = ((gx & 3) << 4) | ((gy & 3) << 2) | (gz & 3)
                            s = cstart[lastbi, loc]
                            e = cstart[lastbi, loc + 1]
                    nbs[n] = s
                    nbe[n] = e
                e = nbe[n]
                if s == e:
                    continue
                ckey = (gx << 42) | (gy << 21) | gz
                found = False
                for j in range(s, e):
                    ex = pts[j, 0] - x
                    ey = pts[j, 1] - y
                    ez = pts[j, 2] - z
                    d2 = ex * ex + ey * ey + ez * ez
                    if mode == 0:
                        if d2 < best or (d2 == best and bi >= 0 and (ckey < bkey or (ckey == bkey and orig[j] < orig[bi]))):
                            best = d2
                            bi = j
                            bkey = ckey
                    elif d2 < r2 and (mode == 2 or count[j] >= 2 or only[j] != frame):
                        bi = j
                        found = True
                        break
                if found:
                    break
            out[i] = bi
    return out


@_jit
def _cell_keys(P, radius):
    """Per point its sort key (the cell's 4x4x4 block, 19 bits per axis, then the cell's place in
    it; cells ``floor(p / radius) + 2**20``), as the numpy layout computes it; ``bad``: a point
    is not finite or its cell lies outside the 2**21 cells per axis."""
    n = P.shape[0]
    keys = np.empty(n, np.int64)
    bad = False
    lo = -float(_OFF)
    hi = float(_LIM - _OFF)
    for i in range(n):
        fx = np.floor(P[i, 0] / radius)
        fy = np.floor(P[i, 1] / radius)
        fz = np.floor(P[i, 2] / radius)
        if not (fx >= lo and fx < hi and fy >= lo and fy < hi and fz >= lo and fz < hi):
            bad = True
            keys[i] = 0
            continue
        gx = np.int64(fx) + _OFF
        gy = np.int64(fy) + _OFF
        gz = np.int64(fz) + _OFF
        keys[i] = ((((gx >> 2) << 38) | ((gy >> 2) << 19) | (gz >> 2)) << 6) | ((gx & 3) << 4) | ((gy & 3) << 2) | (gz & 3)
    return keys, bad


@_jit
def _layout(keys, order, P, cnt, onl):
    """The points, counts and frames in key order, each block's cell starts (``cstart``) and the
    blocks' keys (21 bits per axis), as the numpy layout builds them."""
    n = len(order)
    pts = np.empty((n, 3), np.float64)
    count = np.empty(n, np.int64)
    only = np.empty(n, np.int64)
    nb = 0
    prev = np.int64(-1)
    for j in range(n):
        i = order[j]
        pts[j, 0] = P[i, 0]
        pts[j, 1] = P[i, 1]
        pts[j, 2] = P[i, 2]
        count[j] = cnt[i]
        only[j] = onl[i]
        bk = keys[i] >> 6
        if j == 0 or bk != prev:
            nb += 1
            prev = bk
    # cstart[b, loc] (flat: b * 65 + loc): the points before block b's cell loc, i.e. the
    # first point at or after it in key order (the block's end at loc 64)
    cstart = np.empty((nb, 65), np.int64)
    flat = cstart.reshape(-1)
    block_keys = np.empty(nb, np.int64)
    b = -1
    t = 0
    for j in range(n):
        k = keys[order[j]]
        bk = k >> 6
        if j == 0 or bk != prev:
            b += 1
            prev = bk
            block_keys[b] = (((bk >> 38) & 0x7FFFF) << 42) | (((bk >> 19) & 0x7FFFF) << 21) | (bk & 0x7FFFF)
        f = b * 65 + (k & 63)
        while t <= f:
            flat[t] = j
            t += 1
    while t < nb * 65:
        flat[t] = n
        t += 1
    return pts, count, only, cstart, block_keys


@_jit
def _labels_of(j, order, lab):
    """``max(lab[order[j]], 0)`` where ``j >= 0``, else 0 (``nearest_label`` from the kernel's
    answers, in one pass)."""
    out = np.zeros(len(j), np.int64)
    for i in range(len(j)):
        if j[i] >= 0:
            v = lab[order[j[i]]]
            out[i] = v if v > 0 else 0
    return out


_MIN_PIECE = 32 * _CHUNK  # queries per thread at least
#: build the grid's layout with the compiled kernels (False: the numpy reference, same arrays)
_BUILD_KERNELS = True
_POOL: list = []  # [(pid, executor or None)]


def _pool():
    """The process's query thread pool (None with one thread or without numba); a forked child
    (whose copy of the pool has no threads) makes its own."""
    import os

    if not HAVE_NUMBA:
        return None
    if not _POOL or _POOL[0][0] != os.getpid():
        from concurrent.futures import ThreadPoolExecutor

        from samv3d.threads import n_threads

        n = n_threads()
        _POOL[:] = [(os.getpid(), ThreadPoolExecutor(max_workers=n, thread_name_prefix="radiusgrid") if n > 1 else None)]
    return _POOL[0][1]


def _layout_numpy(P, radius, cnt, onl):
    """``(order, points, count, only, cstart, block_keys)`` of a grid (the reference of
    :func:`_cell_keys` + :func:`_layout`)."""
    n = len(P)
    g = np.floor(P / radius).astype(np.int64) + _OFF
    if n and (g.min() < 0 or g.max() >= _LIM):
        raise ValueError("RadiusGrid: points span more than 2^21 cells per axis; use a larger radius")
    # sort key: the cell's 4x4x4 block (19 bits per axis), then the cell's place in it
    b = g >> 2
    keys = (((b[:, 0] << 38) | (b[:, 1] << 19) | b[:, 2]) << 6) | ((g[:, 0] & 3) << 4) | ((g[:, 1] & 3) << 2) | (g[:, 2] & 3)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    pts = np.ascontiguousarray(P[order])
    count = np.ascontiguousarray(cnt[order])
    only = np.ascontiguousarray(onl[order])
    bkeys = keys >> 6
    if n:
        first = np.flatnonzero(np.r_[True, bkeys[1:] != bkeys[:-1]])
        ub = bkeys[first]
        bid = np.repeat(np.arange(len(first)), np.diff(np.r_[first, n]))
        # cstart[block, loc]: first point of the block's cell loc (or of the next non-empty one)
        flat = bid * 65 + (keys & 63)
        cs = np.zeros(len(first) * 65, np.int64)
        np.cumsum(np.bincount(flat, minlength=len(first) * 65)[:-1], out=cs[1:])
        cstart = cs.reshape(len(first), 65)  # [b, 64]: the block's end
        bx, by, bz = (ub >> 38) & 0x7FFFF, (ub >> 19) & 0x7FFFF, ub & 0x7FFFF
        block_keys = (bx << 42) | (by << 21) | bz
    else:
        cstart = np.zeros((0, 65), np.int64)
        block_keys = np.zeros(0, np.int64)
    return order, pts, count, only, cstart, block_keys


class RadiusGrid:
    """Points bucketed for queries within ``radius`` (see the module docstring).

    Parameters
    ----------
    points : (N, 3) float world points (kept as float64)
    radius : query radius, > 0
    count, only : (N,) int, optional
        Per-point frame count and, where the count is 1, the one frame; :meth:`any_other`
        asks for points seen by a frame other than a given one.
    """

    def __init__(self, points: np.ndarray, radius: float, count: np.ndarray | None = None, only: np.ndarray | None = None):
        P = np.ascontiguousarray(points, dtype=np.float64)
        check_shape("points", P, (None, 3))
        if not radius > 0:
            raise ValueError(f"radius must be positive, got {radius}")
        self.radius = float(radius)
        self.n = len(P)
        cnt = np.full(self.n, 2, np.int64) if count is None else np.asarray(count, np.int64)
        onl = np.full(self.n, -1, np.int64) if only is None else np.asarray(only, np.int64)
        check_shape("count", cnt, (self.n,))
        check_shape("only", onl, (self.n,))
        if not HAVE_NUMBA:
            from scipy.spatial import cKDTree

            self._pts, self._count, self._only = P, cnt, onl
            self._tree = cKDTree(P) if self.n else None
            return
        if _BUILD_KERNELS:
            keys, bad = _cell_keys(P, self.radius)
            if bad:
                raise ValueError("RadiusGrid: points span more than 2^21 cells per axis; use a larger radius")
            self.order = np.argsort(keys, kind="stable")
            self._pts, self._count, self._only, self._cstart, block_keys = _layout(
                keys, self.order, P, np.ascontiguousarray(cnt), np.ascontiguousarray(onl))
        else:
            self.order, self._pts, self._count, self._only, self._cstart, block_keys = _layout_numpy(P, self.radius, cnt, onl)
        size = 1 << max(4, int(2 * len(block_keys)).bit_length())
        self._tab = _build_table(block_keys, size)

    def _run(self, Q: np.ndarray, frame: int, mode: int) -> np.ndarray:
        """``_query`` over ``Q``; a large query is cut into pieces (at multiples of the kernel's
        chunk) answered by worker threads (the compiled kernel releases the GIL). Each answer
        depends on its query alone, so the result is the same whatever the number of threads."""
        args = (self.radius, self.radius**2, self._tab, self._cstart, self._count, self._only, int(frame), mode, _ORDER)
        pool, n = _pool(), len(Q)
        if pool is None or n < 2 * _MIN_PIECE:
            return _query(self._pts, self.order, Q, *args)
        k = min(pool._max_workers, n // _MIN_PIECE)
        step = -(-n // k // _CHUNK) * _CHUNK
        futs = [pool.submit(_query, self._pts, self.order, Q[a : a + step], *args) for a in range(0, n, step)]
        return np.concatenate([f.result() for f in futs])

    def _q(self, q: np.ndarray) -> np.ndarray:
        Q = np.ascontiguousarray(q, dtype=np.float64)
        check_shape("query points", Q, (None, 3))
        return Q

    def nearest(self, q: np.ndarray) -> np.ndarray:
        """(M,) int64 index (into the original ``points``) of the nearest point closer than the
        radius to each query point, -1 where there is none."""
        Q = self._q(q)
        if self.n == 0 or len(Q) == 0:
            return np.full(len(Q), -1, np.int64)
        if not HAVE_NUMBA:
            ok = np.all(np.isfinite(Q), axis=1)
            out = np.full(len(Q), -1, np.int64)
            d, i = self._tree.query(Q[ok], k=1, distance_upper_bound=self.radius, workers=1)
            out[np.flatnonzero(ok)] = np.where(np.isfinite(d), i, -1)
            return out
        j = self._run(Q, -1, 0)
        return np.where(j >= 0, self.order[np.maximum(j, 0)], -1)

    def any_other(self, q: np.ndarray, frame: int) -> np.ndarray:
        """(M,) bool: some point closer than the radius has ``count >= 2`` or ``only != frame``
        (seen by a frame other than ``frame``)."""
        Q = self._q(q)
        if self.n == 0 or len(Q) == 0:
            return np.zeros(len(Q), bool)
        if not HAVE_NUMBA:
            ok = np.all(np.isfinite(Q), axis=1)
            keep = (self._count >= 2) | (self._only != frame)
            out = np.zeros(len(Q), bool)
            if keep.any() and ok.any():
                from scipy.spatial import cKDTree

                d, _ = cKDTree(self._pts[keep]).query(Q[ok], k=1, distance_upper_bound=self.radius, workers=1)
                out[np.flatnonzero(ok)] = np.isfinite(d)
            return out
        r = self._run(Q, frame, 1)
        return r >= 0

    def nearest_label(self, q: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """(M,) int64 ``max(labels[nearest point closer than the radius], 0)``, 0 where there is
        none; ``labels`` (N,) int per original point."""
        lab = np.asarray(labels, np.int64)
        check_shape("labels", lab, (self.n,))
        if HAVE_NUMBA and _BUILD_KERNELS and self.n:
            Q = self._q(q)
            if len(Q) == 0:
                return np.zeros(0, np.int64)
            return _labels_of(self._run(Q, -1, 0), self.order, lab)
        j = self.nearest(q)
        return np.where(j >= 0, np.maximum(lab[np.maximum(j, 0)], 0), 0)
