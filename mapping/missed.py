"""Missed and eroded masks: extend objects over voxels that no view votes against.

A segmenter that drops an object's mask in a view, or shrinks it by a few pixels, leaves that
view's pixels of the object with no mask, and a voxel of the object seen only by such views
has no vote for it and stays unassigned: the object loses its rims and the parts few views see.
Two kinds of evidence are *no* evidence against an object:

- a background vote from a frame with no mask of it (``FuseConfig.presence_aware_background``;
  the vote table's last fold keeps the per-frame rows of voxels with no instance vote for this);
- a *near miss*: a pixel covered by no mask within ``LiftConfig.mask_fit_px`` of a mask
  that looks eroded, i.e. whose object's silhouette (depth steps) lies outside it
  (``mapping.lift._mask_fit``). Its background vote still counts in the winner rule
  (``mapping.fuse._winners``); it only does not stop the extension below. An exact mask's
  near pixels count in full, so exact masks give the same map.

(The converse, a mask that looks dilated, casts no vote on its rim: ``mask_dilated_rim``.)

:func:`extend_unopposed` fills those voxels from the object's support in 3D. An unassigned
voxel with no instance vote takes object ``L`` when

1. it is unopposed: no background vote there counts against ``L`` once near misses of ``L``
   are left out;
2. ``L`` holds most of its labelled 26-neighbours;
3. it continues a surface: the centroids of its ``L`` and unassigned neighbours (``L``'s own
   points in ``L``'s voxels) are at least ``MIN_SUPPORT``, spread over a patch and lie within
   ``FLAT_VOXELS`` voxels of one plane, and so does its own. Where an object meets the table the
   neighbourhood is a crease, so the rim of table around its base is not taken.

It runs ``iterations`` passes, each growing by at most one voxel. Deterministic and vectorised.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["extend_unopposed", "against_label", "FLAT_VOXELS"]

#: Largest distance (in voxels) of a neighbourhood centroid from the fitted plane for it to
#: count as one surface.
FLAT_VOXELS = 0.35
#: The neighbours' centroids must spread at least this far (second principal deviation, in
#: voxels) across the plane: a patch, not a line.
SPREAD_VOXELS = 0.25
#: Fewest neighbours of the object that define its surface at a voxel.
MIN_SUPPORT = 4


def against_label(bg_vox: np.ndarray, bg_sig: np.ndarray, bg_w: np.ndarray, member: np.ndarray,
                  vox: np.ndarray, code: np.ndarray) -> np.ndarray:
    """(C,) background weight at voxels ``vox`` counted against codes ``code``.

    ``bg_vox`` sorted; ``member[s, c]``: a background vote of signature ``s`` counts against
    code ``c``."""
    lo = np.searchsorted(bg_vox, vox, "left")
    cnt = np.searchsorted(bg_vox, vox, "right") - lo
    n = int(cnt.sum())
    if n == 0:
        return np.zeros(len(vox))
    rep = np.repeat(np.arange(len(vox)), cnt)
    pos = lo[rep] + np.arange(n) - (np.cumsum(cnt) - cnt)[rep]
    return np.bincount(rep, weights=bg_w[pos] * member[bg_sig[pos], code[rep]], minlength=len(vox))


def _kernels():
    from mapping import kernels

    return kernels


def _majority(nl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Most frequent label >= 1 per row of ``nl`` (C, 26) (ties: the smaller), and its count."""
    srt = np.sort(nl, axis=1)
    C = len(nl)
    best = np.full(C, -1, np.int64)
    best_n = np.zeros(C, np.int64)
    run = np.ones(C, np.int64)
    for j in range(1, nl.shape[1] + 1):
        same = srt[:, j] == srt[:, j - 1] if j < nl.shape[1] else np.zeros(C, bool)
        prev = srt[:, j - 1]
        upd = ~same & (prev >= 1) & (run > best_n)
        best = np.where(upd, prev, best)
        best_n = np.where(upd, run, best_n)
        run = np.where(same, run + 1, 1)
    return best, best_n


def _flat(cen: np.ndarray, c: np.ndarray, nb: np.ndarray, use: np.ndarray, tol: float, spread: float,
          kernel: str = "numpy") -> np.ndarray:
    """(C,) bool: voxel ``c``'s centroid continues the surface of its neighbours ``nb`` (C, 26)
    where ``use``: at least ``MIN_SUPPORT`` of them with centroids spanning a patch (not a line:
    the second principal deviation at least ``spread``), all within ``tol`` of their plane, and
    ``c`` within ``tol`` of it. ``kernel="numba"``: :func:`_flat_compiled` (same result)."""
    if kernel == "numba":
        return _flat_compiled(cen, c, nb, use, tol, spread)
    P = cen[np.maximum(nb, 0)]
    ok = use & np.isfinite(P[..., 0])
    cnt = ok.sum(1)
    mean = np.where(ok[..., None], P, 0.0).sum(1) / np.maximum(cnt, 1)[:, None]
    D = np.where(ok[..., None], P - mean[:, None], 0.0)
    evals, evecs = np.linalg.eigh(np.einsum("cki,ckj->cij", D, D) / np.maximum(cnt, 1)[:, None, None])
    n = evecs[:, :, 0]
    res = np.where(ok, np.abs(np.einsum("cki,ci->ck", D, n)), 0.0).max(axis=1)
    d = np.abs(np.einsum("ci,ci->c", cen[c] - mean, n))
    return (cnt >= MIN_SUPPORT) & (evals[:, 1] >= spread * spread) & (res <= tol) & (d <= tol)


def shifted_minors(cov: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The leading principal minors of ``cov - t I`` for (C, 3, 3) symmetric ``cov`` and (C,)
    shifts ``t``, and the traces of ``cov``. Their signs give the number of eigenvalues of
    ``cov`` below ``t`` (Sylvester's law of inertia: the sign changes of ``1, m1, m2, m3``)
    where none is near 0: the callers ask for ``|m_k| > 1e-12 trace**k``, far above the rounding
    of the minors and of the covariance sums (~1e-15 trace**k)."""
    a, b, c2 = cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2]
    d, e, f = cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]
    A, D, F = a - t, d - t, f - t
    m2 = A * D - b * b
    m3 = A * (D * F - e * e) - b * (b * F - e * c2) + c2 * (b * e - D * c2)
    return A, m2, m3, a + d + f


def _thick(cov: np.ndarray, tol: float) -> np.ndarray:
    """(C,) bool: the (C, 3, 3) covariances whose smallest eigenvalue surely exceeds ``tol**2``,
    so that :func:`_flat` is False there whatever the eigen solve gives: the mean square distance
    of the centroids from any plane through their mean is at least that eigenvalue, so one of
    them lies farther than ``tol``. Certified by Sylvester's criterion: ``cov - t I`` positive
    definite (:func:`shifted_minors` all above their margins) with ``t = tol**2 + 1e-9 trace``."""
    tr = np.trace(cov, axis1=1, axis2=2)
    m1, m2, m3, tr = shifted_minors(cov, tol * tol + 1e-9 * tr)
    return (m1 > 1e-12 * tr) & (m2 > 1e-12 * tr * tr) & (m3 > 1e-12 * tr * tr * tr)


def _flat_compiled(cen, c, nb, use, tol, spread) -> np.ndarray:
    """:func:`_flat` with the moments and the plane test compiled (``mapping.kernels.flat_moments``,
    ``flat_within``: the same float64 operations in numpy's order) around numpy's eigen solve,
    which runs only on the rows with ``MIN_SUPPORT`` neighbours that :func:`_thick` does not rule
    out (each matrix on its own: the same bits on a subset); the plane test only where the patch
    is wide enough."""
    out = np.zeros(len(c), bool)
    cnt, mean, cov = _kernels().flat_moments(cen, nb, use)
    s = np.flatnonzero(cnt >= MIN_SUPPORT)
    s = s[~_thick(cov[s], tol)]  # (about 3 in 4 of the rows on a real capture)
    if not len(s):
        return out
    evals, evecs = _kernels().eigh(cov[s])
    wide = evals[:, 1] >= spread * spread
    s = s[wide]
    out[s] = _kernels().flat_within(cen, c, nb, use, s, mean[s], evecs[wide][:, :, 0], tol)
    return out


def _neighbour_votes(nb: np.ndarray, lab: np.ndarray, kernel: str):
    """The neighbours' labels ``nl`` (``lab[nb]``, -2 where ``nb`` is -1), their most frequent label
    >= 1 and its count (:func:`_majority`) and the number of labelled neighbours. ``kernel="numba"``:
    in one pass (``mapping.kernels.grow_votes``, same values) and ``nl`` None."""
    if kernel == "numba":
        return (*_kernels().grow_votes(nb, lab), None)
    nl = np.where(nb >= 0, lab[np.maximum(nb, 0)], -2)
    best, best_n = _majority(nl)
    return best, best_n, (nl >= 1).sum(axis=1), nl


def extend_unopposed(lab: np.ndarray, neighbours: Callable[[np.ndarray], np.ndarray], centroids: np.ndarray,
                     opposed: np.ndarray, against: Callable[[np.ndarray, np.ndarray], np.ndarray],
                     voxel_size: float, iterations: int, kernel: str = "numpy") -> tuple[np.ndarray, np.ndarray, dict]:
    """Grow object labels into unopposed unassigned voxels (module docstring).

    ``lab``: (V,) voxel labels (codes >= 1, -1 unassigned), not modified; ``neighbours(vox)``:
    (len(vox), 26) neighbour voxel ids (-1 none); ``centroids``: (V, 3); ``against(vox, code)``:
    background weight at ``vox`` counted against ``code``; ``opposed``: (V,) bool, voxels never taken (with an
    instance vote, or a background vote against every object). Returns the new labels, the (V,)
    bool grown mask and a report. ``kernel="numba"``: the neighbours' majority and the surface
    moments compiled (``mapping.kernels.grow_votes`` / ``grow_use`` / ``flat_moments``; same result).
    """
    lab = lab.copy()
    grown = np.zeros(len(lab), bool)
    rep = {"grown": 0, "unopposed": 0, "no_majority": 0, "opposed": 0, "off_surface": 0}
    if iterations <= 0 or not (lab > 0).any():
        return lab, grown, rep
    tol = FLAT_VOXELS * float(voxel_size)
    if kernel == "numba":
        centroids = np.ascontiguousarray(centroids, np.float64)  # once, not per pass
    frontier = None
    for _ in range(int(iterations)):
        if frontier is None:  # first pass: from the side of the (fewer) unopposed voxels
            cand = np.flatnonzero((lab < 0) & ~opposed)
            rep["unopposed"] = int(len(cand))
            nb = neighbours(cand)
        else:
            nbf = neighbours(frontier).reshape(-1)
            nbf = nbf[nbf >= 0]
            cand = np.unique(nbf[(lab[nbf] < 0) & ~opposed[nbf]])
            nb = neighbours(cand)
        best, best_n, n_lab, nl = _neighbour_votes(nb, lab, kernel)
        if frontier is None:  # those touching an object
            touch = n_lab > 0
            cand, nb, best, best_n, n_lab = cand[touch], nb[touch], best[touch], best_n[touch], n_lab[touch]
            nl = None if nl is None else nl[touch]
        if not len(cand):
            break
        ok = (best >= 1) & (2 * best_n > n_lab)
        idx = np.flatnonzero(ok)
        rep["no_majority"] += int(len(cand) - len(idx))
        if len(idx):
            w = against(cand[idx], best[idx])
            rep["opposed"] += int((w > 0).sum())
            idx = idx[w <= 0]
        if len(idx):
            if nl is None:
                use = _kernels().grow_use(nb, lab, idx, best)
            else:
                use = (nl[idx] == best[idx, None]) | (nl[idx] == -1)
            flat = _flat(centroids, cand[idx], nb[idx], use, tol, SPREAD_VOXELS * float(voxel_size), kernel)
            rep["off_surface"] += int((~flat).sum())
            idx = idx[flat]
        if not len(idx):
            break
        lab[cand[idx]] = best[idx]
        grown[cand[idx]] = True
        rep["grown"] += int(len(idx))
        frontier = cand[idx]
    return lab, grown, rep
