"""Compiled kernels of the geometric segmenter (numba through ``samv3d.jit``).

Each kernel that replaces a numpy computation of the segmenter keeps that computation as its
reference (used when numba does not import) and gives the same bits: the same float64 operations
in the same order, integer results otherwise (tested in ``tests/segment/test_segment_kernels.py``).
The kernels are serial; :func:`half_neighbours` runs its walks (one per offset) on the worker
threads, as the segmenter runs :func:`frame_labels` per frame, each piece's results its own, so
results never depend on the number of threads.

- :func:`frame_labels`: one frame's full-resolution label map by one voxel look-up per pixel
  (unprojection, voxel key and hash probe fused), the stride fill, and each label's bounding box;
- :func:`voxel_sums`, :func:`half_neighbours`, :func:`patch_moments`: the voxel graph (point
  sums in point order, the 13 forward neighbours by a merge walk over the sorted keys, the
  3x3x3-patch moments in edge order);
- :func:`plane_scores`: RANSAC hypothesis scores; :func:`grid_components`,
  :func:`tag_components`: union-find components numbered as scipy numbers them;
  :func:`cell_moments`, :func:`cell_residuals`: the local support fits;
- :func:`free_edge_terms`, :func:`stable_argsort`, :func:`fh_merge`, :func:`atom_pairs`: the
  over-segmentation's edge features, Felzenszwalb-Huttenlocher's edge order and merge loop, and
  the atom-boundary statistics.
"""

from __future__ import annotations

import numpy as np

from mapping.kernels import VoxelHash, _claim, _slot, _vslot
from samv3d.jit import HAVE_NUMBA, njit

__all__ = ["HAVE_NUMBA", "voxel_hash", "frame_labels", "voxel_sums", "half_neighbours", "patch_moments", "plane_scores",
           "grid_components", "tag_components", "cell_moments", "cell_residuals", "free_edge_terms", "stable_argsort",
           "atom_pairs", "fh_merge"]

_OFF = 1 << 20  # mapping.fuse.pack_keys' offset (21 bits per axis)


def voxel_hash(keys: np.ndarray) -> VoxelHash:
    """Hash of unique packed keys: key -> its index in ``keys``."""
    h = VoxelHash(2 * len(keys) + 2)
    h.insert(np.ascontiguousarray(keys, np.int64))
    return h


@njit
def _probe(tk, tv, shift, q):
    mask = len(tk) - 1
    h = _vslot(q, shift)
    while True:
        t = tk[h]
        if t == -1:
            return -1
        if t == q:
            return tv[h]
        h = (h + 1) & mask


@njit
def _pixel_key(x, y, z, R, t, lo, vs, lim):
    # the packed voxel key of the world point at depth z on the ray (x, y, 1), -1 out of range;
    # mapping.camera.unproject_pixels' operations: ((R[i,0] x) + (R[i,1] y)) + R[i,2], * z, + t
    q = 0
    for i in range(3):
        p = (R[i, 0] * x + R[i, 1] * y) + R[i, 2]
        p = p * z + t[i]
        f = np.floor((p - lo[i]) / vs)
        if not (f >= 0.0 and f < lim):
            return -1
        q = (q << 21) | (np.int64(f) + _OFF)
    return q


RAY_STEPS = 6  # at most this many half-voxel steps each way along a ray (frame_labels)


def ray_steps(z, a3: float, vs: float):
    """Half-voxel steps each way along a pixel's ray that ``frame_labels`` probes at depth ``z``:
    ``ceil(max(a3 z^2, vs) / (vs / 2))``, at most ``RAY_STEPS``."""
    tol = np.maximum(a3 * z * z, vs)
    return np.minimum(np.ceil(tol / (0.5 * vs)), RAY_STEPS).astype(np.int64)


@njit
def _ray_probe(z, x, y, R, t, lo, vs, tk, tv, shift, voxel_id, a3, lim):
    # a pixel whose voxel holds no lifted point: depth noise moved its point along its ray, so the
    # first voxel found half a voxel at a time nearer then farther along it, within
    # max(3 sigma, one voxel), gives its label (ray_steps' count, the same float64 operations)
    tol = max(a3 * z * z, vs)
    half = 0.5 * vs
    K = min(np.ceil(tol / half), RAY_STEPS)
    for k in range(1, np.int64(K) + 1):
        for sg in (-1, 1):
            q = _pixel_key(x, y, z + np.float64(sg * k) * half, R, t, lo, vs, lim)
            if q >= 0:
                j = _probe(tk, tv, shift, q)
                if j >= 0:
                    return voxel_id[j]
    return 0


@njit
def _frame_labels(depth, xn, yn, R, t, lo, vs, tk, tv, shift, voxel_id, s, a3, n_ids, labels, box):
    H, W = depth.shape
    lim = float(1 << 20)
    last_q, last_j = -1, -1  # neighbouring pixels mostly fall in the same voxel
    for v in range(H):
        for u in range(W):
            d = depth[v, u]
            lab = 0
            if np.isfinite(d) and d > 0:
                z = np.float64(d)
                q = _pixel_key(xn[u], yn[v], z, R, t, lo, vs, lim)
                if q >= 0:
                    if q != last_q:
                        last_q, last_j = q, _probe(tk, tv, shift, q)
                    j = last_j
                    if j >= 0:
                        lab = voxel_id[j]
                    else:
                        lab = _ray_probe(z, xn[u], yn[v], R, t, lo, vs, tk, tv, shift, voxel_id, a3, lim)
            labels[v, u] = lab
    if s > 1:
        # pixels whose own voxel holds no lifted point take the label of their cell's lifted
        # pixel (its first row and column) when the depths agree within 3 sigma (or one voxel);
        # in place: a lifted pixel is its own fill source, so it never changes
        for v in range(H):
            for u in range(W):
                if labels[v, u] != 0:
                    continue
                d = depth[v, u]
                if not (np.isfinite(d) and d > 0):
                    continue
                cv, cu = (v // s) * s, (u // s) * s
                ul = labels[cv, cu]
                if ul <= 0:
                    continue
                tol = max(a3 * np.float64(d) * np.float64(d), vs)
                if abs(d - depth[cv, cu]) < tol:
                    labels[v, u] = ul
    for i in range(n_ids + 1):
        box[i, 0] = H
        box[i, 1] = -1
        box[i, 2] = W
        box[i, 3] = -1
    for v in range(H):
        for u in range(W):
            lab = labels[v, u]
            if lab > 0:
                if v < box[lab, 0]:
                    box[lab, 0] = v
                if v > box[lab, 1]:
                    box[lab, 1] = v
                if u < box[lab, 2]:
                    box[lab, 2] = u
                if u > box[lab, 3]:
                    box[lab, 3] = u


def frame_labels(depth, xn, yn, world_from_cam, lo, vs, h: VoxelHash, voxel_id, s: int, noise_f: float, n_ids: int):
    """One frame's (H, W) int64 label map (``voxel_id`` of the voxel each valid pixel's world
    point falls in, else of the first voxel along its ray within ``max(3 noise_f z^2, vs)`` in
    half-voxel steps nearer then farther, 0 where none; with ``s > 1`` unlabelled pixels take their ``s x s`` cell's
    lifted pixel's label when the depths agree within ``max(3 noise_f z^2, vs)``) and the
    (n_ids + 1, 4) inclusive bounding box ``(v0, v1, u0, u1)`` of each label (``v1 = -1``: absent).
    Equals the numpy path of ``geometric._frame_masks`` bit for bit."""
    depth = np.ascontiguousarray(depth)
    H, W = depth.shape
    labels = np.empty((H, W), np.int64)
    box = np.empty((n_ids + 1, 4), np.int64)
    wfc = np.asarray(world_from_cam, np.float64)
    _frame_labels(depth, np.ascontiguousarray(xn, np.float64), np.ascontiguousarray(yn, np.float64),
                  np.ascontiguousarray(wfc[:3, :3]), np.ascontiguousarray(wfc[:3, 3]), np.asarray(lo, np.float64),
                  float(vs), h.tk, h.tv, h.shift, np.ascontiguousarray(voxel_id, np.int64), int(s),
                  float(3 * np.float64(noise_f)), int(n_ids), labels, box)
    return labels, box


@njit
def _voxel_sums(inv, c, lab, sigma, view, V):
    # per-voxel sums in point order (np.bincount's order): count, S1 (3), S2 (6: xx xy xz yy yz zz),
    # lab (3), sigma, view (3)
    cnt = np.zeros(V, np.int64)
    S = np.zeros((V, 16))
    for i in range(len(inv)):
        v = inv[i]
        cnt[v] += 1
        x, y, z = c[i, 0], c[i, 1], c[i, 2]
        S[v, 0] += x
        S[v, 1] += y
        S[v, 2] += z
        S[v, 3] += x * x
        S[v, 4] += x * y
        S[v, 5] += x * z
        S[v, 6] += y * y
        S[v, 7] += y * z
        S[v, 8] += z * z
        S[v, 9] += np.float64(lab[i, 0])
        S[v, 10] += np.float64(lab[i, 1])
        S[v, 11] += np.float64(lab[i, 2])
        S[v, 12] += sigma[i]
        S[v, 13] += view[i, 0]
        S[v, 14] += view[i, 1]
        S[v, 15] += view[i, 2]
    return cnt, S


def voxel_sums(inv, c, lab, sigma, view, V: int):
    """(cnt (V,) int64, sums (V, 16)): per voxel ``inv`` the number of points and the sums of
    ``c`` (3), its products xx xy xz yy yz zz (6), ``lab`` (3), ``sigma`` (1) and ``view`` (3),
    each added in point order (``np.bincount``'s bits)."""
    return _voxel_sums(np.ascontiguousarray(inv, np.int64), np.ascontiguousarray(c, np.float64),
                       np.ascontiguousarray(lab), np.ascontiguousarray(sigma, np.float64),
                       np.ascontiguousarray(view, np.float64), int(V))


@njit
def _offset_key(k, off):
    # packed key k moved by the voxel offset off (3,), -1 where a coordinate leaves the grid
    qx = ((k >> 42) & 0x1FFFFF) + off[0]
    qy = ((k >> 21) & 0x1FFFFF) + off[1]
    qz = (k & 0x1FFFFF) + off[2]
    if not (0 <= qx <= 0x1FFFFF and 0 <= qy <= 0x1FFFFF and 0 <= qz <= 0x1FFFFF):
        return -1
    return (qx << 42) | (qy << 21) | qz


@njit
def _half_walk(keys, offs, o0, o1, nb):
    # keys sorted and unique: within one offset, a neighbour's key keys[i] + delta grows with i
    # (no field carries while every coordinate stays in range), so one forward walk per offset
    # (offsets o0..o1-1) finds them: nb[o, i] = j, else left -1
    V = len(keys)
    for o in range(o0, o1):
        j = 0
        for i in range(V):
            q = _offset_key(keys[i], offs[o])
            if q < 0:
                continue
            while j < V and keys[j] < q:
                j += 1
            if j < V and keys[j] == q:
                nb[o, i] = j


@njit
def _half_edges(nb):
    O, V = nb.shape
    n = 0
    for o in range(O):
        for i in range(V):
            if nb[o, i] >= 0:
                n += 1
    e = np.empty((n, 2), np.int64)
    t = 0
    for o in range(O):  # offset by offset, voxels in order: the numpy path's edge order
        for i in range(V):
            j = nb[o, i]
            if j >= 0:
                e[t, 0] = i
                e[t, 1] = j
                t += 1
    return e


def _ranges(n: int, k: int) -> list[tuple[int, int]]:
    step = -(-n // max(1, k)) if n else 1
    return [(a, min(n, a + step)) for a in range(0, n, step)] or [(0, 0)]


def half_neighbours(keys: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(E, 2) edges ``(i, j)`` of the sorted unique packed ``keys``: voxel ``j`` is voxel ``i``'s
    grid neighbour at one of ``offsets`` (O, 3) (each offset's neighbour keys ascend with ``i``:
    one merge walk per offset, the offsets shared out over the worker threads); offset by
    offset, ``i`` increasing within each."""
    from samv3d.threads import n_threads, ordered_map

    keys = np.ascontiguousarray(keys, np.int64)
    if len(keys) > 1 and not (keys[1:] > keys[:-1]).all():
        raise ValueError("half_neighbours: keys must be sorted and unique")
    offs = np.ascontiguousarray(offsets, np.int64)
    nb = np.full((len(offs), len(keys)), -1, np.int64)
    k = n_threads() if len(keys) >= 1 << 15 else 1
    for _ in ordered_map(lambda r: _half_walk(keys, offs, r[0], r[1], nb), _ranges(len(offs), k), k):
        pass
    return _half_edges(nb)


@njit
def _patch_moments(W10, e):
    V, C = W10.shape
    acc = W10.copy()
    for d in range(2):  # as np.bincount(a, W10[b, k]) added to acc, one direction then the other
        T = np.zeros((V, C))
        for t in range(len(e)):
            a, b = e[t, d], e[t, 1 - d]
            for k in range(C):
                T[a, k] += W10[b, k]
        for v in range(V):
            for k in range(C):
                acc[v, k] += T[v, k]
    return acc


def patch_moments(W10: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """``W10`` (V, C) plus the sums of its rows over each voxel's edge neighbours, first over
    ``edges[:, 1]`` at ``edges[:, 0]``, then the other way (the numpy path's bits)."""
    return _patch_moments(np.ascontiguousarray(W10, np.float64), np.ascontiguousarray(edges, np.int64))


@njit
def _plane_scores(D, A, d_h, t, near_share, cos_n, count):
    n, H = D.shape
    score = np.zeros(H, np.int64)
    for i in range(n):
        ti = t[i]
        tn = near_share * ti
        c = count[i]
        for h in range(H):
            dist = abs(D[i, h] + d_h[h])
            if dist < ti and (dist < tn or abs(A[i, h]) > cos_n):
                score[h] += c
    return score


def plane_scores(D, A, d_h, t, near_share: float, cos_n: float, count):
    """(H,) int64 RANSAC score of each plane hypothesis ``h``: the point count of the voxels ``i``
    with ``|D[i, h] + d_h[h]| < t[i]`` and (that distance ``< near_share t[i]`` or
    ``|A[i, h]| > cos_n``), ``D`` / ``A`` the voxels' positions / normals dotted with the
    hypotheses' normals (the numpy expression's bits: the same comparisons, an exact integer sum)."""
    return _plane_scores(np.ascontiguousarray(D, np.float64), np.ascontiguousarray(A, np.float64),
                         np.ascontiguousarray(d_h, np.float64), np.ascontiguousarray(t, np.float64),
                         float(near_share), float(cos_n), np.ascontiguousarray(count, np.int64))


@njit
def _find(parent, x):
    r = x
    while parent[r] != r:
        r = parent[r]
    while parent[x] != r:
        nx = parent[x]
        parent[x] = r
        x = nx
    return r


@njit
def fh_merge(n, a, b, w, k):
    """Felzenszwalb-Huttenlocher's merge loop over edges ``(a, b)`` already in increasing weight
    ``w``: two components join across an edge no heavier than both their internal differences
    plus ``k / size``; (n,) int64 root node per node. Plain Python without numba (same labels)."""
    parent = np.arange(n)
    size = np.ones(n, np.int64)
    internal = np.zeros(n)
    for t in range(len(a)):
        ra, rb = _find(parent, a[t]), _find(parent, b[t])
        if ra == rb:
            continue
        if w[t] <= min(internal[ra] + k / size[ra], internal[rb] + k / size[rb]):
            if size[ra] < size[rb]:
                ra, rb = rb, ra
            parent[rb] = ra
            size[ra] += size[rb]
            internal[ra] = max(internal[ra], internal[rb], w[t])
    out = np.empty(n, np.int64)
    for i in range(n):
        out[i] = _find(parent, i)
    return out


@njit
def _union(parent, a, b):
    ra, rb = _find(parent, a), _find(parent, b)
    if ra != rb:
        if ra < rb:
            parent[rb] = ra
        else:
            parent[ra] = rb


@njit
def _label_roots(parent, nodes):
    # components numbered by their smallest node (scipy.sparse.csgraph.connected_components' order)
    lab = np.full(len(parent), -1, np.int64)
    out = np.empty(len(nodes), np.int64)
    n = 0
    for t in range(len(nodes)):
        r = _find(parent, nodes[t])
        if lab[r] < 0:
            lab[r] = n
            n += 1
        out[t] = lab[r]
    return out, n


@njit
def _grid_components(skeys, order, offs):
    M = len(skeys)
    parent = np.arange(M)
    for o in range(len(offs)):
        j = 0
        for p in range(M):
            q = _offset_key(skeys[p], offs[o])
            if q < 0:
                continue
            while j < M and skeys[j] < q:
                j += 1
            if j < M and skeys[j] == q:  # the first of the sorted voxels with that key
                _union(parent, order[p], order[j])
    return _label_roots(parent, np.arange(M))


def grid_components(skeys: np.ndarray, order: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, int]:
    """Components of voxels with packed keys ``keys`` (``skeys = keys[order]`` sorted): voxel
    ``i`` joins the first voxel (in ``order``) of each key ``key_i + offset`` (a merge walk per
    offset: the keys searchsorted would find), labels numbered by smallest voxel index as
    ``scipy.sparse.csgraph.connected_components`` numbers them. Returns (labels, count)."""
    lab, n = _grid_components(np.ascontiguousarray(skeys, np.int64), np.ascontiguousarray(order, np.int64),
                              np.ascontiguousarray(offsets, np.int64))
    return lab, int(n)


@njit
def _tag_components(edges, tag):
    parent = np.arange(len(tag))
    for t in range(len(edges)):
        i, j = edges[t, 0], edges[t, 1]
        if tag[i] >= 0 and tag[i] == tag[j]:
            _union(parent, i, j)
    nodes = np.nonzero(tag >= 0)[0]
    lab = np.full(len(tag), -1, np.int64)
    comp, _ = _label_roots(parent, nodes)
    for t in range(len(nodes)):
        lab[nodes[t]] = comp[t]
    return lab


def tag_components(edges: np.ndarray, tag: np.ndarray) -> np.ndarray:
    """(n,) connected components of the voxels with ``tag >= 0`` over the ``edges`` joining two
    voxels of the same tag (each tag's sub-graph, all at once), numbered by smallest voxel as
    scipy numbers them; -1 where untagged."""
    return _tag_components(np.ascontiguousarray(edges, np.int64), np.ascontiguousarray(tag, np.int64))


@njit
def _cell_moments(flat, uv, r, idx, ncell):
    G = np.zeros((ncell, 10))
    for t in range(len(idx)):
        i = idx[t]
        f = flat[i]
        x, y, z = uv[i, 0], uv[i, 1], r[i]
        G[f, 0] += 1.0
        G[f, 1] += x
        G[f, 2] += y
        G[f, 3] += x * x
        G[f, 4] += x * y
        G[f, 5] += y * y
        G[f, 6] += z
        G[f, 7] += x * z
        G[f, 8] += y * z
        G[f, 9] += z * z
    return G


def cell_moments(flat, uv, r, idx, ncell: int) -> np.ndarray:
    """(ncell, 10) sums of ``1, x, y, xx, xy, yy, z, xz, yz, zz`` (``x, y = uv``, ``z = r``) of
    the points ``idx`` per cell ``flat`` (``np.bincount``'s order and bits)."""
    return _cell_moments(np.ascontiguousarray(flat, np.int64), np.ascontiguousarray(uv, np.float64),
                         np.ascontiguousarray(r, np.float64), np.ascontiguousarray(idx, np.int64), int(ncell))


@njit
def _cell_residuals(flat, inside, ok, coef, rms, r, uv, floor, idx):
    m = len(idx)
    e = np.empty(m)
    s = np.empty(m)
    good = np.zeros(m, np.bool_)
    for t in range(m):
        i = idx[t]
        f = flat[i]
        if inside[i] and ok[f]:
            good[t] = True
            e[t] = r[i] - (coef[f, 0] + coef[f, 1] * uv[i, 0] + coef[f, 2] * uv[i, 1])
            v = rms[f]
            s[t] = v if (v >= floor or v != v) else floor  # np.maximum: NaN propagates
        else:
            e[t] = np.nan
            s[t] = np.nan
    return e, s, good


def cell_residuals(flat, inside, ok, coef, rms, r, uv, floor: float, idx):
    """For the points ``idx``: height above their cell's plane ``coef`` (``r - (c0 + c1 u +
    c2 v)``), ``max(rms, floor)`` of the cell, NaN both where outside the grid or the cell's fit
    is not ``ok``; and that validity. The numpy expression's bits."""
    return _cell_residuals(np.ascontiguousarray(flat, np.int64), np.ascontiguousarray(inside, np.bool_),
                           np.ascontiguousarray(ok, np.bool_), np.ascontiguousarray(coef, np.float64),
                           np.ascontiguousarray(rms, np.float64), np.ascontiguousarray(r, np.float64),
                           np.ascontiguousarray(uv, np.float64), float(floor), np.ascontiguousarray(idx, np.int64))


@njit
def _free_edge_terms(edges, free, mean, normal, lab, lw):
    n = 0
    for t in range(len(edges)):
        if free[edges[t, 0]] and free[edges[t, 1]]:
            n += 1
    e = np.empty((n, 2), np.int64)
    conv = np.empty(n)
    dcol = np.empty(n)
    ndot = np.empty(n)
    m = 0
    for t in range(len(edges)):
        i, j = edges[t, 0], edges[t, 1]
        if not (free[i] and free[j]):
            continue
        e[m, 0] = i
        e[m, 1] = j
        d0, d1, d2 = mean[j, 0] - mean[i, 0], mean[j, 1] - mean[i, 1], mean[j, 2] - mean[i, 2]
        n0, n1, n2 = normal[j, 0] - normal[i, 0], normal[j, 1] - normal[i, 1], normal[j, 2] - normal[i, 2]
        # np.einsum("ij,ij->i") over 3 terms adds (p0 + p2) + p1; np.linalg.norm and sum(1) add in order
        conv[m] = ((n0 * d0 + n2 * d2) + n1 * d1) / (np.sqrt((d0 * d0 + d1 * d1) + d2 * d2) + 1e-12)
        l0 = np.float64(lab[j, 0] - lab[i, 0]) * lw
        l1 = np.float64(lab[j, 1] - lab[i, 1])
        l2 = np.float64(lab[j, 2] - lab[i, 2])
        dcol[m] = np.sqrt((l0 * l0 + l1 * l1) + l2 * l2)
        ndot[m] = (normal[i, 0] * normal[j, 0] + normal[i, 2] * normal[j, 2]) + normal[i, 1] * normal[j, 1]
        m += 1
    return e, conv, dcol, ndot


def free_edge_terms(graph, free: np.ndarray, lightness_weight: float):
    """The edges between ``free`` voxels (in edge order) with their convexity and colour distance
    (``objects.edge_features``) and normal dot product, in one pass (the numpy expressions'
    bits, tested)."""
    return _free_edge_terms(np.ascontiguousarray(graph.edges, np.int64), np.ascontiguousarray(free, np.bool_),
                            np.ascontiguousarray(graph.mean, np.float64), np.ascontiguousarray(graph.normal, np.float64),
                            np.ascontiguousarray(graph.lab, np.float32), float(lightness_weight))


@njit
def _stable_argsort(w):
    n = len(w)
    key = np.empty(n, np.uint64)
    bits = w.view(np.uint64)
    top = np.uint64(1) << np.uint64(63)
    for i in range(n):
        b = bits[i]
        if w[i] != w[i]:  # NaN last, as numpy sorts them
            key[i] = np.uint64(0xFFFFFFFFFFFFFFFF)
        elif b & top:  # negative: all bits flipped (and -0.0 next to +0.0, equal as numpy compares)
            key[i] = ~b if w[i] != 0.0 else top
        else:
            key[i] = b | top
    # LSD radix sort (stable), 11 bits a pass, keys moved with their indices; all six
    # histograms in one read
    R, P = 11, 6
    mask = np.uint64((1 << R) - 1)
    hist = np.zeros((P, (1 << R) + 1), np.int64)
    for i in range(n):
        k = key[i]
        for p in range(P):
            hist[p, np.int64((k >> np.uint64(R * p)) & mask) + 1] += 1
    order = np.arange(n)
    k2 = np.empty(n, np.uint64)
    o2 = np.empty(n, np.int64)
    for p in range(P):
        h = hist[p]
        if h[1:].max() == n:  # every key has this digit: nothing moves
            continue
        for d in range(1 << R):
            h[d + 1] += h[d]
        sh = np.uint64(R * p)
        for t in range(n):
            k = key[t]
            d = np.int64((k >> sh) & mask)
            j = h[d]
            k2[j] = k
            o2[j] = order[t]
            h[d] = j + 1
        key, k2 = k2, key
        order, o2 = o2, order
    return order


def stable_argsort(w: np.ndarray) -> np.ndarray:
    """``np.argsort(w, kind="stable")`` of float64 ``w`` by an LSD radix sort of the IEEE bits
    (the same permutation: equal values keep their order, -0.0 equals 0.0, NaN last)."""
    return _stable_argsort(np.ascontiguousarray(w, np.float64))


@njit
def _atom_pairs(A, B, conv, concave, na):
    m = len(A)
    nc = 0
    for t in range(m):
        if A[t] != B[t]:
            nc += 1
    cap, lg = 16, 4
    while cap < 2 * nc:
        cap *= 2
        lg += 1
    shift = 64 - lg
    tk = np.full(cap, -1, np.int64)
    tv = np.empty(cap, np.int64)
    keys = np.empty(nc, np.int64)
    ne = np.zeros(nc, np.int64)
    ncc = np.zeros(nc)
    sconv = np.zeros(nc)
    n_in = np.zeros(na, np.int64)
    s_in = np.zeros(na)
    s2_in = np.zeros(na)
    nu = 0
    for t in range(m):
        x, y = A[t], B[t]
        c = conv[t]
        if x == y:
            n_in[x] += 1
            s_in[x] += c
            s2_in[x] += c * c
            continue
        k = min(x, y) * na + max(x, y)
        j = _claim(tk, tv, _slot(k, shift), k, nu)[1]
        if j == nu:
            keys[nu] = k
            nu += 1
        ne[j] += 1
        if concave[t]:
            ncc[j] += 1.0
        sconv[j] += c
    o = np.argsort(keys[:nu])  # unique keys: any sort gives np.unique's order
    return keys[o], ne[o], ncc[o], sconv[o], n_in, s_in, s2_in


def atom_pairs(A, B, conv, concave, na: int):
    """Boundary and interior statistics of atom labels ``A``, ``B`` at the two ends of each
    edge: the sorted unique pair keys ``min * na + max`` of the edges between two atoms with
    their edge count, concave count and convexity sum, and per atom the count, convexity sum and
    squared-convexity sum of its inner edges; every sum in edge order (``np.unique`` +
    ``np.bincount``'s bits)."""
    return _atom_pairs(np.ascontiguousarray(A, np.int64), np.ascontiguousarray(B, np.int64),
                       np.ascontiguousarray(conv, np.float64), np.ascontiguousarray(concave, np.bool_), int(na))
