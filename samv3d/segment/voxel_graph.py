"""A voxel adjacency graph with per-voxel surface statistics, for the geometric segmenter.

``VoxelGraph.build(xyz, rgb, sigma, view)`` voxelises lifted points and keeps, per occupied voxel:
the mean point, the mean colour (CIE Lab), the mean depth-noise std of its points, the number of
points, a surface normal and a planarity residual from the second moments of the voxel and its
26 neighbours (PCA over a 3x3x3 voxel patch; oriented towards the cameras that saw it), and the
26-neighbour edges (each undirected edge once). Everything is vectorised: neighbour look-ups are
``searchsorted`` on sorted voxel keys (memory linear in the occupied voxels, never a dense grid).

Conventions: world coordinates, metres when metric; voxel ``ijk = floor((p - origin) / size)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VoxelGraph", "HALF_OFFSETS", "rgb_to_lab"]

#: 13 of the 26 neighbour offsets (the other 13 are their negatives)
HALF_OFFSETS = np.array([o for o in np.ndindex(3, 3, 3) if o > (1, 1, 1)], dtype=np.int64) - 1


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """(M, 3) uint8 RGB -> (M, 3) float32 CIE Lab (L in 0..100)."""
    import cv2

    rgb = np.ascontiguousarray(np.asarray(rgb, np.uint8).reshape(-1, 1, 3))
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    return lab.reshape(-1, 3)


def colmin(a: np.ndarray) -> np.ndarray:
    """``a.min(0)`` of an (N, C) array, column by column (the same values; numpy's axis-0
    reduction over a few columns is ~20x slower)."""
    return np.array([a[:, k].min() for k in range(a.shape[1])], dtype=a.dtype)


def colmax(a: np.ndarray) -> np.ndarray:
    """``a.max(0)`` of an (N, C) array, column by column (see :func:`colmin`)."""
    return np.array([a[:, k].max() for k in range(a.shape[1])], dtype=a.dtype)


def _lookup(sorted_keys: np.ndarray, order: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of each query key among the voxels, -1 where absent."""
    pos = np.minimum(np.searchsorted(sorted_keys, query), len(sorted_keys) - 1)
    hit = sorted_keys[pos] == query
    return np.where(hit, order[pos], -1)


@dataclass
class VoxelGraph:
    """Occupied voxels and their 26-neighbour edges (see the module docstring).

    Attributes
    ----------
    size : float
    origin : (3,) float64
    ijk : (V, 3) int64
    keys : (V,) int64 packed keys (``mapping.fuse.pack_keys``)
    count : (V,) int64 points per voxel
    mean : (V, 3) float64 mean point
    lab : (V, 3) float32 mean colour (CIE Lab)
    sigma : (V,) float64 mean depth-noise std (metres) of the voxel's points
    normal : (V, 3) float64 unit normal of the 3x3x3 patch, towards the cameras
    residual : (V,) float64 std of the patch's points along the normal
    edges : (E, 2) int64, i < j not guaranteed; each undirected edge once
    point_voxel : (M,) int64 voxel of each input point
    """

    size: float
    origin: np.ndarray
    ijk: np.ndarray
    keys: np.ndarray
    count: np.ndarray
    mean: np.ndarray
    lab: np.ndarray
    sigma: np.ndarray
    normal: np.ndarray
    residual: np.ndarray
    edges: np.ndarray
    point_voxel: np.ndarray

    def __len__(self) -> int:
        return len(self.keys)

    @classmethod
    def build(cls, xyz: np.ndarray, lab: np.ndarray, sigma: np.ndarray, view: np.ndarray, size: float,
              origin: np.ndarray | None = None, kernel: bool | None = None) -> "VoxelGraph":
        """Voxelise ``xyz`` (M, 3) with colours ``lab`` (M, 3), noise ``sigma`` (M,) and unit
        point-to-camera directions ``view`` (M, 3). ``kernel``: the compiled sums and neighbour
        look-ups (``segment.kernels``, default where numba imports) or the numpy reference (the
        same graph, bit for bit)."""
        from mapping.fuse import pack_keys, unpack_keys
        from samv3d.segment import kernels as K

        use_kernel = K.HAVE_NUMBA if kernel is None else bool(kernel)
        xyz = np.asarray(xyz, np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"xyz must have shape (M, 3), got {xyz.shape}")
        origin = colmin(xyz) if origin is None else np.asarray(origin, np.float64)
        ijk_p = np.floor((xyz - origin) / size).astype(np.int64)
        keys_p = pack_keys(ijk_p)
        keys, inv = np.unique(keys_p, return_inverse=True)
        inv = inv.reshape(-1)
        V = len(keys)
        ijk = unpack_keys(keys)  # = the coordinates of each voxel's points
        c = xyz - origin  # raw moments about the origin (float64: exact enough at room scale)
        pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
        if use_kernel:
            cnt, Sk = K.voxel_sums(inv, c, lab, sigma, view, V)
            S1, S2, lab_s, sig_s, vdir = Sk[:, 0:3], Sk[:, 3:9], Sk[:, 9:12], Sk[:, 12], Sk[:, 13:16]
            e = K.half_neighbours(keys, HALF_OFFSETS) if V else np.zeros((0, 2), np.int64)
        else:
            cnt = np.bincount(inv, minlength=V).astype(np.int64)

            def vsum(a):
                return np.bincount(inv, weights=a, minlength=V)

            S1 = np.stack([vsum(c[:, k]) for k in range(3)], 1)
            S2 = np.stack([vsum(c[:, a] * c[:, b]) for a, b in pairs], 1)
            lab_s = np.stack([vsum(lab[:, k]) for k in range(3)], 1)
            sig_s = vsum(np.asarray(sigma, np.float64))
            vdir = np.stack([vsum(view[:, k]) for k in range(3)], 1)
            # edges over the 13 half offsets
            rows, cols = [], []
            for off in HALF_OFFSETS:
                j = _lookup(keys, np.arange(V), pack_keys(ijk + off))
                ok = j >= 0
                rows.append(np.nonzero(ok)[0])
                cols.append(j[ok])
            e = np.stack([np.concatenate(rows), np.concatenate(cols)], 1) if V else np.zeros((0, 2), np.int64)
        mean = S1 / cnt[:, None] + origin
        lab_m = lab_s / cnt[:, None]
        sig = sig_s / cnt
        # 3x3x3 patch moments: own + the neighbours' (raw moments simply add)
        W10 = np.concatenate([cnt[:, None], S1, S2], 1).astype(np.float64)
        if use_kernel:
            acc = K.patch_moments(W10, e)
        else:
            acc = W10.copy()
            for a, b in ((e[:, 0], e[:, 1]), (e[:, 1], e[:, 0])):
                for k in range(10):
                    acc[:, k] += np.bincount(a, weights=W10[b, k], minlength=V)
        N, P1, P2 = acc[:, 0], acc[:, 1:4], acc[:, 4:]
        mu = P1 / N[:, None]
        C = np.empty((V, 3, 3))
        for k, (p, q) in enumerate(pairs):
            C[:, p, q] = C[:, q, p] = P2[:, k] / N - mu[:, p] * mu[:, q]
        w, vec = _eigh(C)
        normal = vec[:, :, 0]
        flip = np.einsum("ij,ij->i", normal, vdir) < 0
        normal[flip] *= -1
        residual = np.sqrt(np.maximum(w[:, 0], 0.0))
        return cls(float(size), origin, ijk, keys, cnt, mean, lab_m.astype(np.float32), sig, normal, residual, e, inv)

    def lookup(self, ijk: np.ndarray) -> np.ndarray:
        """Voxel index of each (M, 3) coordinate, -1 where unoccupied."""
        from mapping.fuse import pack_keys

        return _lookup(self.keys, np.arange(len(self.keys)), pack_keys(ijk))


def _eigh(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh`` of the (V, 3, 3) patch covariances, in row blocks on worker threads
    (``samv3d.threads``): LAPACK runs without the GIL, and each matrix is solved on its own, so
    the blocks give the same bits as one call whatever their number (~0.5 s of the segmenter
    for 365 k voxels, on one core otherwise)."""
    from samv3d.threads import n_threads, ordered_map

    k = n_threads()
    if k < 2 or len(C) < 65536:
        return np.linalg.eigh(C)
    parts = list(ordered_map(np.linalg.eigh, np.array_split(C, k)))
    return np.concatenate([w for w, _ in parts]), np.concatenate([v for _, v in parts])


# 13 of the 26 neighbour offsets (the other 13 are their negatives: edges are symmetric)
_HALF_OFFSETS = np.array(
    [o for o in np.ndindex(3, 3, 3) if o > (1, 1, 1)], dtype=np.int64
) - 1


def voxel_components(ijk: np.ndarray) -> tuple[int, np.ndarray]:
    """26-connected components of a set of occupied voxels.

    Parameters
    ----------
    ijk : (M, 3) int64 unique voxel coordinates

    Returns
    -------
    (n_components, labels (M,) int64 in [0, n_components))
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from mapping.fuse import pack_keys  # the fusion's voxel keys (21 bits per axis)

    ijk = np.asarray(ijk, dtype=np.int64)
    if ijk.ndim != 2 or ijk.shape[1] != 3:
        raise ValueError(f"ijk must have shape (M, 3), got {ijk.shape}")
    M = len(ijk)
    if M == 0:
        return 0, np.zeros(0, np.int64)
    keys = pack_keys(ijk)
    order = np.argsort(keys)
    skeys = keys[order]
    from samv3d.segment import kernels as K

    if K.HAVE_NUMBA:  # the same components and numbering (test_segment_kernels)
        lab, n = K.grid_components(skeys, order, _HALF_OFFSETS)
        return n, lab
    rows, cols = [], []
    for off in _HALF_OFFSETS:
        nk = pack_keys(ijk + off)
        pos = np.searchsorted(skeys, nk)
        pos = np.minimum(pos, M - 1)
        hit = skeys[pos] == nk
        rows.append(np.nonzero(hit)[0])
        cols.append(order[pos[hit]])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(M, M))
    n, lab = connected_components(g, directed=False)
    return int(n), lab.astype(np.int64)
