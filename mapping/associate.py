"""Associating masks across views by 3D overlap (and the overlap measure fusion's merge uses).

Masks are compared through the voxels they cover: mask ``A`` and mask ``B`` overlap by
``|A & B| / min(|A|, |B|)`` (voxel counts), the measure SAM3D and ConceptGraphs use, which
tolerates partial views (a side view covers only part of the object). Per-view masks (plain SAM
per frame, per-view label maps) are grouped greedily, strongest overlap first, with one
constraint that prevents the chain merges of plain union-find: **a group never holds two masks of
the same frame** (one object appears at most once per view). This is MaskClustering's
"one mask per view" observation applied to a greedy agglomeration.

Everything here works on packed arrays: ``cells`` (voxel keys) and ``labels`` (mask or instance
codes) of unique ``(cell, label)`` support rows.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["cooccurrence", "overlap_scores", "associate_masks", "union_find_merge"]


def _subsample_cells(cells: np.ndarray, keep_every: int) -> np.ndarray:
    """Deterministic hash subsample of cells: keep ~1/keep_every of the distinct cells."""
    h = (cells.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)
    return (h % np.uint64(keep_every)) == 0


def _lex_sorted(cells: np.ndarray, labels: np.ndarray) -> bool:
    """Whether the rows are sorted by cell, then label (``np.lexsort((labels, cells))`` would
    give the identity)."""
    if len(cells) < 2:
        return True
    c0, c1 = cells[:-1], cells[1:]
    return bool(((c1 > c0) | ((c1 == c0) & (labels[1:] >= labels[:-1]))).all())


def cooccurrence(cells: np.ndarray, labels: np.ndarray, max_pairs: int = 20_000_000):
    """Pairwise intersections of label supports.

    Parameters
    ----------
    cells : (R,) int64
        Voxel key of each support row.
    labels : (R,) int64
        Label of each row; ``(cell, label)`` rows must be unique.
    max_pairs : int
        When the co-occurrence pairs would exceed this, cells are subsampled by a deterministic
        hash (sizes are counted on the same subsample, so ratios stay unbiased).

    Returns
    -------
    a, b : (P,) int64 label pairs with ``a < b``
    inter : (P,) int64 number of shared cells
    sizes : dict label -> int64 number of cells (on the possibly subsampled cells)
    sample : int, the subsampling factor used (1 = exact)
    """
    cells = np.asarray(cells, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    if cells.shape != labels.shape or cells.ndim != 1:
        raise ValueError(f"cells and labels must be (R,) arrays, got {cells.shape} and {labels.shape}")
    if not _lex_sorted(cells, labels):  # (fusion's support rows come sorted: lexsort's identity)
        order = np.lexsort((labels, cells))
        cells, labels = cells[order], labels[order]
    sample = 1
    while True:
        if len(cells):
            starts = np.flatnonzero(np.r_[True, cells[1:] != cells[:-1]])
            gsize = np.diff(np.r_[starts, len(cells)])
            n_pairs = int((gsize * (gsize - 1) // 2).sum())
        else:
            n_pairs = 0
        if n_pairs <= max_pairs:
            break
        sample *= max(2, int(np.ceil(n_pairs / max_pairs)))
        keep = _subsample_cells(cells, sample)
        cells, labels = cells[keep], labels[keep]
    if len(labels) and 0 <= labels.min() and labels.max() < 4 * len(labels) + 1024:  # np.unique's counts, no sort
        cnt = np.bincount(labels)
        ul = np.flatnonzero(cnt)
        cnt = cnt[ul]
    else:
        ul, cnt = np.unique(labels, return_counts=True)
    sizes = dict(zip(ul.tolist(), cnt.tolist()))
    if n_pairs == 0:
        z = np.zeros(0, np.int64)
        return z, z, z, sizes, sample
    # pos inside its cell group, group size per row
    gid = np.repeat(np.arange(len(starts)), gsize)
    pos = np.arange(len(cells)) - starts[gid]
    gs = gsize[gid]
    pa, pb = [], []
    active = np.flatnonzero(gs > 1)
    d = 1
    while len(active):
        active = active[pos[active] + d < gs[active]]
        if not len(active):
            break
        pa.append(labels[active])
        pb.append(labels[active + d])
        d += 1
    a = np.concatenate(pa)
    b = np.concatenate(pb)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    L = int(hi.max()) + 1
    key = lo * L + hi
    uk, inter = np.unique(key, return_counts=True)
    return uk // L, uk % L, inter.astype(np.int64), sizes, sample


def overlap_scores(a: np.ndarray, b: np.ndarray, inter: np.ndarray, sizes: dict) -> np.ndarray:
    """``inter / min(|a|, |b|)`` per pair."""
    sa = np.array([sizes[int(x)] for x in a], dtype=np.float64)
    sb = np.array([sizes[int(x)] for x in b], dtype=np.float64)
    return inter / np.maximum(np.minimum(sa, sb), 1)


class _DSU:
    def __init__(self, n: int) -> None:
        self.p = list(range(n))

    def find(self, x: int) -> int:
        p = self.p
        while p[x] != x:
            p[x] = p[p[x]]
            x = p[x]
        return x


def union_find_merge(n: int, a: np.ndarray, b: np.ndarray, score: np.ndarray, threshold: float,
                     frames: Sequence[set] | None = None) -> np.ndarray:
    """Greedy agglomeration of ``n`` items over edges ``(a, b, score)``, strongest first.

    Edges with ``score >= threshold`` merge their groups, unless ``frames`` is given and the two
    groups share a frame (then the edge is skipped). Returns (n,) int64 group representatives
    (the smallest member index of each group).
    """
    dsu = _DSU(n)
    fr = [set(f) for f in frames] if frames is not None else None
    order = np.lexsort((b, a, -score))
    for i in order:
        if score[i] < threshold:
            break
        ra, rb = dsu.find(int(a[i])), dsu.find(int(b[i]))
        if ra == rb:
            continue
        if fr is not None:
            if fr[ra] & fr[rb]:
                continue
        r, o = (ra, rb) if ra < rb else (rb, ra)
        dsu.p[o] = r
        if fr is not None:
            fr[r] |= fr[o]
            fr[o] = set()
    return np.array([dsu.find(i) for i in range(n)], dtype=np.int64)


def associate_masks(
    cells: np.ndarray,
    masks: np.ndarray,
    n_masks: int,
    mask_frames: Sequence[set],
    threshold: float = 0.5,
    max_pairs: int = 20_000_000,
) -> tuple[np.ndarray, dict]:
    """Group per-view masks into objects by voxel overlap (one mask per frame per object).

    Parameters
    ----------
    cells : (R,) int64, masks : (R,) int64
        Unique ``(voxel, mask index)`` support rows (mask indices in ``[0, n_masks)``).
    n_masks : int
    mask_frames : list of set of int
        Frames each mask lives in (one frame for per-view masks).
    threshold : float
        Minimum ``|A & B| / min(|A|, |B|)`` to link two masks.

    Returns
    -------
    group : (n_masks,) int64
        Object index per mask, ``0..G-1`` ordered by decreasing total support (masks with no
        support get their own groups at the end).
    report : dict
        ``{"pairs", "links", "groups", "sample"}``.
    """
    a, b, inter, sizes, sample = cooccurrence(cells, masks, max_pairs)
    sc = overlap_scores(a, b, inter, sizes) if len(a) else np.zeros(0)
    rep = union_find_merge(n_masks, a, b, sc, threshold, mask_frames)
    size = np.array([sizes.get(i, 0) for i in range(n_masks)], dtype=np.int64)
    roots, inv = np.unique(rep, return_inverse=True)
    tot = np.bincount(inv, weights=size, minlength=len(roots))
    rank = np.empty(len(roots), dtype=np.int64)
    rank[np.lexsort((roots, -tot))] = np.arange(len(roots))
    return rank[inv], {"pairs": int(len(a)), "links": int((sc >= threshold).sum()), "groups": int(len(roots)), "sample": int(sample)}
