"""Objects from the non-structure voxels: over-segmentation by normal and colour, then merging by
local convexity.

1. **Atoms** by Felzenszwalb-Huttenlocher graph segmentation over the 26-neighbour edges between
   free voxels (as ScanNet's mesh segmentator, on voxels): the weight of an edge is
   ``(1 - n_i . n_j)`` (squared on convex joins, so a box's rounded edge costs little and the
   crease where two touching objects meet costs much) plus ``colour distance / color_scale`` (CIE
   Lab, lightness weighted by ``lightness_weight`` so shading matters less than hue); concave joins
   beyond ``concave_tol`` (``(n_j - n_i) . (p_j - p_i) / |p_j - p_i| < -concave_tol``) are never
   joined. Two components join across an edge lighter than both internal differences plus
   ``fh_k / size``, so a gradual colour ramp through mixed voxels at a contact (depth noise
   scatters each object's points into its neighbour's voxels) does not chain two objects.
2. **Merging.** Two adjacent atoms merge when their common boundary is clearly convex (mean
   convexity above ``convex_merge`` over at least ``min_boundary`` edges: the faces of one box
   seen under different shading; their mean colours must still agree within ``convex_color``, so
   two touching objects of different colours never merge) or when it is hardly concave (a concave share below
   ``concave_share``) and their mean colours agree within ``color_merge`` (one object split by
   noisy normals). A concave crease or a colour change with no convex evidence keeps them apart.
   A colour change (mean colours beyond ``color_merge``) is crossed by convexity only where the
   two regions it separates (the atoms joined on either side without crossing a colour change)
   meet along a boundary that is hardly concave as a whole (``group_convex``: concave share below
   ``concave_share`` over all edges between the two regions): the differently shaded faces of a
   box meet along a convex edge, while a white mug and a dark pen cup standing side by side meet
   in a crease and touch convexly only at a rim.
   On noisy (far) surfaces (both atoms' mean depth-noise std above ``noisy_sigma`` voxels), whose
   normals scatter so that half of any boundary reads concave, a boundary of at least ``noise_boundary`` edges between same-coloured atoms also merges when its
   mean convexity is above ``-noise_merge`` x the std of the convexity inside the two atoms (a curved
   surface's steady convexity is not scatter): only a crease
   that stands out of the surfaces' own scatter separates them (a seated person, a far chair).
3. **Small atoms** (fewer than ``min_atom`` voxels) join the neighbour they share most edges with.

Everything is vectorised over edges and atoms (``np.unique`` over atom pairs); no per-voxel loops.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

__all__ = ["segment_objects", "edge_features", "felzenszwalb"]


def felzenszwalb(n: int, a: np.ndarray, b: np.ndarray, w: np.ndarray, k: float) -> np.ndarray:
    """Felzenszwalb-Huttenlocher segmentation of a graph of ``n`` nodes with edges ``(a, b)`` of
    weight ``w``: (n,) int64 component label (the root node) per node. Edges are visited by
    increasing weight (stable order: deterministic)."""
    from samv3d.segment import kernels as K

    o = K.stable_argsort(w) if K.HAVE_NUMBA else np.argsort(w, kind="stable")
    return K.fh_merge(int(n), np.ascontiguousarray(a[o], np.int64), np.ascontiguousarray(b[o], np.int64),
                      np.ascontiguousarray(w[o], np.float64), float(k))


def edge_features(graph, edges: np.ndarray, lightness_weight: float = 0.5, normals=None) -> tuple[np.ndarray, np.ndarray]:
    """(convexity, colour distance) of each edge; convexity > 0 is convex, < 0 concave.
    ``normals``: the edges' end normals ``(normal[i], normal[j])`` when the caller has them."""
    i, j = edges[:, 0], edges[:, 1]
    d = graph.mean[j] - graph.mean[i]
    ni, nj = normals if normals is not None else (graph.normal[i], graph.normal[j])
    conv = np.einsum("ij,ij->i", nj - ni, d) / (np.linalg.norm(d, axis=1) + 1e-12)
    dl = (graph.lab[j] - graph.lab[i]).astype(np.float64)
    dl[:, 0] *= lightness_weight
    return conv, np.sqrt((dl**2).sum(1))


def _cc(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))
    return connected_components(g, directed=False)[1].astype(np.int64)


def _free_edges(graph, free: np.ndarray, lightness_weight: float):
    """The edges between free voxels with their convexity, colour distance and normal dot product."""
    from samv3d.segment import kernels as K

    if K.HAVE_NUMBA:
        return K.free_edge_terms(graph, free, lightness_weight)
    e = graph.edges[free[graph.edges[:, 0]] & free[graph.edges[:, 1]]]
    ni, nj = graph.normal[e[:, 0]], graph.normal[e[:, 1]]
    conv, dcol = edge_features(graph, e, lightness_weight, normals=(ni, nj))
    return e, conv, dcol, np.einsum("ij,ij->i", ni, nj)


def _atoms(n, a, b, conv, dcol, ndot, concave_tol, color_tol, color_scale, fh_k):
    """Step 1: Felzenszwalb-Huttenlocher atoms over the free edges, numbered 0..A-1 by first voxel,
    and the edges' concave flags."""
    concave = conv < -concave_tol
    keep = ~concave & (dcol <= color_tol)
    dn = 1.0 - np.clip(ndot, -1.0, 1.0)
    dn = np.where(conv > 0, dn * dn, dn)
    w = dn + (dcol / color_scale if np.isfinite(color_scale) else 0.0)
    atom = felzenszwalb(n, a[keep], b[keep], w[keep], fh_k)
    _, atom = np.unique(atom, return_inverse=True)
    return atom.reshape(-1), concave


class _Boundaries:
    """Boundary statistics between adjacent atoms: per pair (``pa`` < ``pb``) its edge count ``ne``,
    concave count ``ncc``, mean convexity ``mconv`` and mean-colour distance ``dmean``; per atom its
    voxel count and the moments of the convexity of its inner edges."""

    def __init__(self, graph, idx, atom, a, b, conv, concave, lightness_weight):
        from samv3d.segment import kernels as K

        na = self.na = int(atom.max()) + 1
        size = np.bincount(atom, weights=graph.count[idx], minlength=na)
        self.nvox = np.bincount(atom, minlength=na)
        lab = np.stack([np.bincount(atom, weights=graph.lab[idx, k] * graph.count[idx], minlength=na) for k in range(3)], 1) / np.maximum(size, 1)[:, None]
        A, B = atom[a], atom[b]
        self.empty = False
        if K.HAVE_NUMBA:
            pair, ne, ncc, sconv, n_in, s_in, s2_in = K.atom_pairs(A, B, conv, concave, na)
            if len(pair) == 0:
                self.empty = True
                return
        else:
            cross = A != B
            if not cross.any():
                self.empty = True
                return
            lo, hi = np.minimum(A[cross], B[cross]), np.maximum(A[cross], B[cross])
            pair, pinv = np.unique(lo * na + hi, return_inverse=True)
            pinv = pinv.reshape(-1)
            ne = np.bincount(pinv, minlength=len(pair))
            ncc = np.bincount(pinv, weights=concave[cross], minlength=len(pair))
            sconv = np.bincount(pinv, weights=conv[cross], minlength=len(pair))
            inside = ~cross
            n_in = np.bincount(A[inside], minlength=na)
            s_in = np.bincount(A[inside], weights=conv[inside], minlength=na)
            s2_in = np.bincount(A[inside], weights=conv[inside] ** 2, minlength=na)
        self.pa, self.pb = pair // na, pair % na
        self.ne, self.ncc, self.n_in, self.s_in, self.s2_in = ne, ncc, n_in, s_in, s2_in
        self.mconv = sconv / ne
        dl = lab[self.pa] - lab[self.pb]
        dl[:, 0] *= lightness_weight
        self.dmean = np.sqrt((dl**2).sum(1))


def _merges(bd: _Boundaries, graph, idx, atom, p: dict) -> tuple[np.ndarray, np.ndarray]:
    """Step 2 and 3: the atom pairs to join (``ma``, ``mb``) by the merge rules of the module."""
    pa, pb, ne, ncc, mconv, dmean, nvox, na = bd.pa, bd.pb, bd.ne, bd.ncc, bd.mconv, bd.dmean, bd.nvox, bd.na
    small_a, small_b = nvox[pa] < p["min_atom"], nvox[pb] < p["min_atom"]
    convex = (mconv > p["convex_merge"]) & (ne >= p["min_boundary"]) & (dmean < p["convex_color"])
    merge = (convex & (dmean < p["color_merge"])) | ((ncc / ne < p["concave_share"]) & (dmean < p["color_merge"]))
    if p["noise_merge"] > 0:
        # noisy far surfaces: their normals scatter so much that half of any boundary reads
        # concave; there a boundary only separates when its mean convexity is clearly below
        # the scatter of the atoms' own convexity (a real crease), not merely its concave share
        n_in1 = np.maximum(bd.n_in, 1)
        m_in = bd.s_in / n_in1
        var = np.maximum(bd.s2_in / n_in1 - m_in**2, 0.0)
        tau = p["noise_merge"] * np.sqrt(0.5 * (var[pa] + var[pb]))
        sig = np.bincount(atom, weights=graph.sigma[idx], minlength=na) / np.maximum(nvox, 1)
        noisy = (sig[pa] > p["noisy_sigma"] * graph.size) & (sig[pb] > p["noisy_sigma"] * graph.size)
        merge |= noisy & (mconv > -tau) & (ne >= p["noise_boundary"]) & (dmean < p["color_merge"])
    # small atoms never merge by the criteria above: each joins exactly one neighbour, the one
    # with the most shared edges discounted by colour distance, so a small atom at a contact
    # can never chain two objects together
    merge &= ~small_a & ~small_b
    best = np.full(na, -1, np.int64)
    src, dst = np.r_[pa, pb], np.r_[pb, pa]
    sc = np.r_[ne, ne] * np.exp(-np.r_[dmean, dmean] / p["convex_color"])
    sm = nvox[src] < p["min_atom"]
    if sm.any():
        o = np.lexsort((dst[sm], -sc[sm], src[sm]))
        ss, tt = src[sm][o], dst[sm][o]
        first = np.r_[True, ss[1:] != ss[:-1]]
        best[ss[first]] = tt[first]
    ma, mb = pa[merge], pb[merge]
    sm = np.nonzero(best >= 0)[0]
    ma = np.r_[ma, sm]
    mb = np.r_[mb, best[sm]]
    cross_col = convex & (dmean >= p["color_merge"]) & ~small_a & ~small_b
    if cross_col.any():
        if p["group_convex"]:
            cross_col &= _hardly_concave_groups(na, ma, mb, pa, pb, ne, ncc, p["concave_share"])
        ma, mb = np.r_[ma, pa[cross_col]], np.r_[mb, pb[cross_col]]
    return ma, mb


def _hardly_concave_groups(na, ma, mb, pa, pb, ne, ncc, concave_share) -> np.ndarray:
    """Per atom pair: True where the two regions it joins (the atoms joined by ``ma``/``mb``, not
    across a colour change) are one region, or meet along a boundary whose concave share is below
    ``concave_share`` as a whole. A colour change is crossed at a convex boundary only there: a
    white mug and a dark pen cup standing side by side meet in a crease with a convex contact at
    their rims; a box's differently shaded faces meet along a convex edge."""
    grp = _cc(na, ma, mb)
    ga, gb = grp[pa], grp[pb]
    diff = ga != gb
    glo, ghi = np.minimum(ga, gb)[diff], np.maximum(ga, gb)[diff]
    gpair, ginv = np.unique(glo * na + ghi, return_inverse=True)
    ginv = ginv.reshape(-1)
    gshare = np.bincount(ginv, weights=ncc[diff], minlength=len(gpair)) / np.maximum(
        np.bincount(ginv, weights=ne[diff], minlength=len(gpair)), 1)
    if not len(gpair):
        return np.ones(len(pa), bool)
    pos = np.searchsorted(gpair, np.minimum(ga, gb) * na + np.maximum(ga, gb))
    return ~diff | (gshare[np.minimum(pos, len(gpair) - 1)] < concave_share)


def segment_objects(
    graph,
    free: np.ndarray,
    concave_tol: float = 0.2,
    color_tol: float = 18.0,
    convex_merge: float = 0.15,
    concave_share: float = 0.25,
    color_merge: float = 12.0,
    convex_color: float = 30.0,
    fh_k: float = 0.5,
    color_scale: float = 40.0,
    min_boundary: int = 6,
    min_atom: int = 8,
    lightness_weight: float = 0.5,
    noise_merge: float = 0.5,
    noise_boundary: int = 20,
    noisy_sigma: float = 0.2,
    group_convex: bool = True,
    atom_filter=None,
) -> np.ndarray:
    """(V,) int64 object segment per voxel (0..K-1, numbered by first voxel), -1 where not free.

    ``atom_filter(voxels, atom)``, when given, sees the atoms before merging (``voxels``: the free
    voxel indices, ``atom``: their atom label) and returns a bool per atom: those atoms leave the
    objects (their voxels get -1; the caller has given them to structure)."""
    p = dict(concave_share=concave_share, color_merge=color_merge, convex_color=convex_color,
             convex_merge=convex_merge, min_boundary=min_boundary, min_atom=min_atom, noise_merge=noise_merge,
             noise_boundary=noise_boundary, noisy_sigma=noisy_sigma, group_convex=group_convex)
    V = len(graph)
    out = np.full(V, -1, np.int64)
    idx = np.nonzero(free)[0]
    if len(idx) == 0:
        return out
    remap = np.full(V, -1, np.int64)
    remap[idx] = np.arange(len(idx))
    e, conv, dcol, ndot = _free_edges(graph, free, lightness_weight)
    a, b = remap[e[:, 0]], remap[e[:, 1]]
    atom, concave = _atoms(len(idx), a, b, conv, dcol, ndot, concave_tol, color_tol, color_scale, fh_k)
    if atom_filter is not None:
        gone = np.asarray(atom_filter(idx, atom), bool)
        if gone.any():
            stay = ~gone[atom]
            remap[idx[~stay]] = -1
            remap[idx[stay]] = np.arange(int(stay.sum()))
            ke = stay[a] & stay[b]
            idx, atom = idx[stay], np.unique(atom[stay], return_inverse=True)[1].reshape(-1)
            a, b = remap[e[ke, 0]], remap[e[ke, 1]]
            conv, concave = conv[ke], concave[ke]
            if len(idx) == 0:
                return out
    for _ in range(2):
        bd = _Boundaries(graph, idx, atom, a, b, conv, concave, lightness_weight)
        if bd.empty:
            break
        ma, mb = _merges(bd, graph, idx, atom, p)
        if len(ma) == 0:
            break
        atom = _cc(bd.na, ma, mb)[atom]
    _, atom = np.unique(atom, return_inverse=True)
    out[idx] = atom.reshape(-1)
    return out


def merge_small(graph, obj: np.ndarray, min_voxels: int, color_gate: float = 25.0, enclosed: float = 0.5,
                lightness_weight: float = 0.5, rounds: int = 4, raised: np.ndarray | None = None,
                raised_share: float = 0.5, part_share: float = 0.25) -> tuple[np.ndarray, int]:
    """Fragments join their neighbours or go: every object (``obj`` labels, -1 none) of fewer than
    ``min_voxels`` voxels that touches a larger object joins the one of them it shares most edges
    with, when that one holds at least ``enclosed`` of the fragment's whole boundary (a piece of it,
    not clutter between things) and their mean colours are within ``color_gate`` (CIE Lab,
    lightness weighted), for ``rounds`` rounds (a chain of fragments ends in the largest). A fragment that touches larger
    objects but none of its colour is clutter between them (a brochure under a toy, cables): it is
    dropped (-1). Small objects touching no larger object (a mug alone on a table) stay.

    ``raised`` (V,) float, optional: 1 where a voxel stands above a support's local surface by more
    than its noise band, 0 within the band or below it, NaN out of every support's reach. An
    object with at least ``raised_share`` of its voxels within reach raised stands on the support
    (a toy, a cup; a tall one's upper part is out of reach), unlike what lies in it (papers,
    cables, the brochure under a toy). Such a fragment is not part of what lies flat around it:
    objects that are not raised leave its boundary (the support itself stays in it), it joins and
    is clutter between raised objects only, and a raised neighbour holding ``enclosed`` of its
    boundary takes it whatever its colour when it is a piece of something small (both are
    fragments: the red body and the blue disc of one toy) or a bit of fringe (fewer than
    ``part_share`` x ``min_voxels`` voxels). A raised fragment larger than that beside a whole raised
    object (``min_voxels`` or more) of another colour is a small object standing beside it (a box
    mostly hidden behind a taller one it touches): it neither joins it nor is clutter. Returns (new
    labels numbered 0..K-1 by first voxel, number of fragments dropped)."""
    obj = obj.copy()
    e = graph.edges
    # only the edges between two different objects or an object and nothing ever count, and
    # labels only merge or become -1: the others can be left out once, up front
    A, B = obj[e[:, 0]], obj[e[:, 1]]
    e = e[(A != B)]
    dropped = 0
    for r in range(rounds):
        sel = obj >= 0
        if not sel.any():
            break
        K = int(obj.max()) + 1
        sz = np.bincount(obj[sel], minlength=K)
        lab = np.stack([np.bincount(obj[sel], weights=graph.lab[sel, q], minlength=K) for q in range(3)], 1) / np.maximum(sz, 1)[:, None]
        A, B = obj[e[:, 0]], obj[e[:, 1]]
        bd = A != B
        up = np.zeros(K + 1, bool)  # up[K] (index -1): no object
        if raised is not None:
            known = np.isfinite(raised[sel])
            n_known = np.bincount(obj[sel][known], minlength=K)
            n_up = np.bincount(obj[sel][known], weights=raised[sel][known], minlength=K)
            up[:K] = (n_known > 0) & (n_up >= raised_share * n_known)
        # a raised object's boundary leaves out its edges to objects that are not raised
        cA = bd & (A >= 0) & (~up[A] | up[B] | (B < 0))
        cB = bd & (B >= 0) & (~up[B] | up[A] | (A < 0))
        border = np.bincount(A[cA], minlength=K) + np.bincount(B[cB], minlength=K)
        m = (A >= 0) & (B >= 0) & bd
        src, dst = np.r_[A[m], B[m]], np.r_[B[m], A[m]]
        ok = (sz[src] < min_voxels) & ((sz[dst] > sz[src]) | ((sz[dst] == sz[src]) & (dst < src))) & (~up[src] | up[dst])
        if not ok.any():
            break
        src, dst = src[ok], dst[ok]
        pair, ne = np.unique(src * K + dst, return_counts=True)
        ps, pd = pair // K, pair % K
        dl = lab[ps] - lab[pd]
        dl[:, 0] *= lightness_weight
        same = np.sqrt((dl**2).sum(1)) < color_gate
        both_up = up[ps] & up[pd]
        beside = both_up & ~same & (sz[pd] >= min_voxels) & (sz[ps] >= part_share * min_voxels)
        ps, pd, ne, same, both_up = ps[~beside], pd[~beside], ne[~beside], same[~beside], both_up[~beside]
        near = (same | both_up) & (ne >= enclosed * border[ps])
        has_bigger = np.zeros(K, bool)
        has_bigger[ps] = True
        fits = np.zeros(K, bool)
        fits[ps[near]] = True
        ps, pd, ne = ps[near], pd[near], ne[near]
        o = np.lexsort((pd, -ne, ps))
        first = np.r_[True, ps[o][1:] != ps[o][:-1]] if len(o) else np.zeros(0, bool)
        a, b = ps[o][first], pd[o][first]
        if r == rounds - 1 or not len(a):  # what is left without a fitting neighbour is clutter
            gone = has_bigger & ~fits
            dropped += int(gone.sum())
            obj[sel & gone[np.maximum(obj, 0)]] = -1
            if not len(a):
                break
        lab_new = _cc(K, a, b)
        sel = obj >= 0
        obj[sel] = lab_new[obj[sel]]
    sel = obj >= 0
    if sel.any():
        _, inv = np.unique(obj[sel], return_inverse=True)
        obj[sel] = inv.reshape(-1)
    return obj, dropped


def adopt_dust(graph, obj: np.ndarray, min_voxels: int, radius: float, color_delta: float = 12.0,
               lightness_weight: float = 0.5, min_island: int = 4) -> int:
    """Objects of ``min_island`` to fewer than ``min_voxels`` voxels (which would be dropped) join the nearest
    object of ``min_voxels`` or more within ``radius`` voxels (centre to centre) when their mean
    colours agree within ``color_delta`` (CIE Lab, lightness weighted): a face of a box seen by
    one view only, at a grazing angle, scatters with the depth noise into islands a few voxels
    off the rest of it. Smaller islands carry no shape (most are single voxels of noise: 25 k of
    the 35 k fragments on TUM fr1/rpy) and stay out: pairs within the radius cost time.
    ``obj`` changes in place; returns the number of fragments that joined."""
    from scipy.spatial import cKDTree

    if obj.max(initial=-1) < 0:
        return 0
    K = int(obj.max()) + 1
    sel = obj >= 0
    cnt = np.bincount(obj[sel], minlength=K)
    big = cnt >= min_voxels
    frags = np.nonzero((cnt >= min_island) & ~big)[0]
    kept = np.nonzero(big)[0]
    if not len(frags) or not len(kept):
        return 0
    # the voxels grouped by object (ids in order): object k's are order[start[k]:start[k] + cnt[k]]
    vox = np.nonzero(sel)[0]
    order = vox[np.argsort(obj[vox], kind="stable")]
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    ijk = graph.ijk[order].astype(np.float64)
    lab = graph.lab[order].astype(np.float64)
    has = np.nonzero(cnt)[0]
    lo, hi, mean = (np.zeros((K, 3)) for _ in range(3))
    lo[has] = np.minimum.reduceat(ijk, start[has])
    hi[has] = np.maximum.reduceat(ijk, start[has])
    mean[has] = np.add.reduceat(lab, start[has]) / cnt[has, None]
    # per fragment the nearest kept object of its colour and within reach (bounding boxes): each
    # kept object's voxels are searched only from those fragments' voxels (objects in id order,
    # a tie keeps the lower id)
    w = np.array([lightness_weight, 1.0, 1.0])
    same = np.sqrt((((mean[frags][:, None, :] - mean[kept][None, :, :]) * w) ** 2).sum(2)) < color_delta
    same &= np.all((lo[frags][:, None] <= hi[kept][None] + radius) & (lo[kept][None] <= hi[frags][:, None] + radius), 2)
    best_d = np.full(len(frags), np.inf)
    best_o = np.full(len(frags), -1)
    for c in np.nonzero(same.any(0))[0]:
        fi = np.nonzero(same[:, c])[0]
        n = cnt[frags[fi]]
        first = np.r_[0, np.cumsum(n)[:-1]]
        rows = np.repeat(start[frags[fi]] - first, n) + np.arange(int(n.sum()))  # their voxels, fragment by fragment
        k = kept[c]
        d, _ = cKDTree(ijk[start[k] : start[k] + cnt[k]]).query(ijk[rows], distance_upper_bound=radius)
        dmin = np.minimum.reduceat(d, first)
        better = dmin < best_d[fi]
        best_d[fi[better]], best_o[fi[better]] = dmin[better], k
    ok = best_o >= 0
    remap = np.arange(K)
    remap[frags[ok]] = best_o[ok]
    obj[sel] = remap[obj[sel]]
    return int(ok.sum())
