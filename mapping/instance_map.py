"""The fused instance map: one packed, labelled scene point cloud plus per-object records.

Layout (pytorch3d-style packed arrays): the scene points are sorted so that every object's
points are one contiguous slice ``[offsets[i], offsets[i + 1])`` of ``xyz`` / ``rgb`` /
``instance`` / ``score``, objects in the order of ``objects``; unassigned points (``instance ==
-1``) follow the last object. ``ObjectInstance.points`` / ``.colors`` are views into the packed
arrays, never copies.

>>> import numpy as np
>>> from samv3d.synth import wall_scene
>>> geometry, tracks = wall_scene()      # two views of a wall 1 m away, two objects on it
>>> from mapping.fuse import fuse
>>> m = fuse(geometry, tracks)                  # or samv3d.load_map("out/scene.ply")
>>> obj = m.nearest_object([0.1, 0.0, 1.0])    # the object right of the optical axis
>>> obj.id, obj.points.shape[1], obj.frames    # frames: pixels seen per frame
(2, 3, {0: 160, 1: 160})
>>> bool(np.shares_memory(obj.points, m.xyz))  # a view into the packed arrays
True

``obj.to_open3d()`` gives a legacy Open3D ``PointCloud``.

Conventions: world frame = the input's world (OpenCV camera-from-world cameras; for VGGT, the
first camera); units are metres when ``meta["metric"]`` is True, else the reconstruction's
arbitrary unit; object ids are positive, -1 = unassigned / background.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from samv3d.scene import Cameras, check_shape

__all__ = ["InstanceMap", "ObjectInstance", "OrientedBox", "oriented_box", "voxel_keys", "voxel_iou"]


# --------------------------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OrientedBox:
    """An oriented bounding box: ``x_world = center + R @ x_box`` with ``|x_box| <= extent / 2``.

    Attributes
    ----------
    center : (3,) float64
    R : (3, 3) float64
        Rotation (columns = box axes in world coordinates, ``det(R) = +1``), sorted by
        decreasing extent.
    extent : (3,) float64
        Full side lengths along the box axes (Open3D's ``OrientedBoundingBox.extent``).
    """

    center: np.ndarray
    R: np.ndarray
    extent: np.ndarray

    @property
    def volume(self) -> float:
        return float(np.prod(self.extent))

    def corners(self) -> np.ndarray:
        """(8, 3) world corners."""
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return self.center + (s * (self.extent / 2)) @ self.R.T

    def quaternion_xyzw(self) -> np.ndarray:
        """The rotation as a unit quaternion (x, y, z, w) (ROS ``geometry_msgs/Quaternion``).

        Conventions: scalar last; ``R``'s columns are the box axes in world coordinates, so the
        quaternion rotates box-frame vectors into the world frame.
        """
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self.R).as_quat()

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(M,) bool: world points ``(M, 3)`` inside the box (inclusive).

        Conventions: world coordinates, the map's units; box-frame coordinates are
        ``R^T (p - center)``.
        """
        P = np.asarray(points, dtype=np.float64)
        check_shape("points", P, (None, 3))
        p = (P - self.center) @ self.R
        return np.all(np.abs(p) <= self.extent / 2 + 1e-12, axis=1)

    def to_open3d(self):
        """``open3d.geometry.OrientedBoundingBox``."""
        import open3d as o3d

        return o3d.geometry.OrientedBoundingBox(self.center.copy(), self.R.copy(), self.extent.copy())

    def to_json(self) -> dict:
        return {
            "center": [float(x) for x in self.center],
            "R": [[float(x) for x in row] for row in self.R],
            "extent": [float(x) for x in self.extent],
            "quaternion_xyzw": [float(x) for x in self.quaternion_xyzw()],
        }

    @classmethod
    def from_json(cls, d: dict) -> "OrientedBox":
        return cls(np.array(d["center"], np.float64), np.array(d["R"], np.float64), np.array(d["extent"], np.float64))


def oriented_box(points: np.ndarray) -> OrientedBox:
    """PCA oriented bounding box of (M, 3) points (axes = principal directions, right-handed).

    Conventions: extent = full side lengths; for M < 3 or degenerate spreads the axes fall back
    to the world axes where PCA is undetermined (zero extent is allowed).
    """
    P = np.asarray(points, dtype=np.float64)
    check_shape("points", P, (None, 3))
    if len(P) == 0:
        return OrientedBox(np.zeros(3), np.eye(3), np.zeros(3))
    return _box(P, P.mean(axis=0))


#: rows per piece of an (N, 3) @ (3, 3) product: OpenBLAS runs a product of up to 2^18
#: multiply-adds on the calling thread; a larger one on its worker threads, which on these skinny
#: products cost far more than they save (a 230 k-point box: 1.9 ms on one thread, 60 ms on two
#: of a loaded 2-core machine). A multiple of OpenBLAS's row blocks, so every row is computed by
#: the same kernel as in one product (OpenBLAS splits the rows, not the sums: the same bits).
_PRODUCT_ROWS = 1 << 13


def _rows_product(Q: np.ndarray, V: np.ndarray) -> np.ndarray:
    """``Q @ V`` for (N, 3) ``Q`` and (3, 3) ``V``, in pieces of :data:`_PRODUCT_ROWS` rows (the
    last one takes the remainder: a product of a few rows is not a matrix product to numpy)."""
    n, P = len(Q), _PRODUCT_ROWS
    if n < 2 * P:
        return Q @ V
    out = np.empty((n, V.shape[1]), np.result_type(Q, V))
    starts = list(range(0, n - P + 1, P))
    for a, b in zip(starts, starts[1:] + [n]):
        np.matmul(Q[a:b], V, out=out[a:b])
    return out


def _box(P: np.ndarray, mu: np.ndarray, minmax: Callable | None = None) -> OrientedBox:
    """:func:`oriented_box` of the non-empty points ``P`` (float32 or float64: float64 arithmetic
    either way) with their mean ``mu``; ``minmax(L)``: the column minima and maxima of ``L``
    (default numpy's)."""
    Q = P - mu
    if len(P) >= 3:
        C = Q.T @ Q / len(P)
        w, V = np.linalg.eigh(C)
        V = V[:, ::-1]  # decreasing variance
    else:
        V = np.eye(3)
    # deterministic signs: largest |component| of each axis positive, then right-handed
    for j in range(3):
        if V[np.argmax(np.abs(V[:, j])), j] < 0:
            V[:, j] = -V[:, j]
    if np.linalg.det(V) < 0:
        V[:, 2] = -V[:, 2]
    L = _rows_product(Q, V)
    lo, hi = (L.min(axis=0), L.max(axis=0)) if minmax is None else minmax(L)
    center = mu + V @ ((lo + hi) / 2)
    return OrientedBox(center, V, hi - lo)


def stable_order(key: np.ndarray) -> np.ndarray:
    """``np.argsort(key, kind="stable")`` of a 1-D int array (the same permutation: a stable
    sort's is unique), by numpy's 16-bit radix sort when the keys fit after clamping: keys at
    or above 2^16 - 1 are only allowed as one shared largest value (``np.iinfo(int64).max``-style
    "last" markers), which maps to 2^16 - 1."""
    key = np.asarray(key)
    if len(key) and key.dtype.kind in "iu":
        lo = key.min()
        big = key >= 0xFFFF
        if lo >= 0 and (not big.any() or (key[big] == key.max()).all()):
            k16 = np.where(big, 0xFFFF, key).astype(np.uint16)
            return np.argsort(k16, kind="stable")
    return np.argsort(key, kind="stable")


def _is_packed(inst: np.ndarray) -> bool:
    """Whether instance ids ``inst`` (ids > 0 or -1) are in the packed order: the ids > 0 first,
    non-decreasing, then the unassigned ones."""
    n = int(np.count_nonzero(inst > 0))
    return bool((inst[n:] <= 0).all() and (inst[1:n] >= inst[: n - 1]).all()) if n else True


def _sorted_runs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(x, return_index=True, return_counts=True)`` of a sorted 1-D array (no sort)."""
    if not len(x):
        return x.copy(), np.zeros(0, np.intp), np.zeros(0, np.intp)
    st = np.flatnonzero(np.r_[True, x[1:] != x[:-1]])
    return x[st], st, np.diff(np.r_[st, len(x)])


def _run_stats(xyz: np.ndarray, offsets: np.ndarray):
    """``stats(i, P)`` -> the float64 mean, minima and maxima of object ``i``'s points ``P`` (run
    ``i`` of ``offsets``), and a column ``minmax`` for :func:`_box`: with numba all runs in one
    compiled pass (``mapping.kernels.run_stats``, numpy's bits), else numpy's axis-0 reductions."""
    from mapping import kernels

    if not kernels.available() or len(offsets) < 2:
        def stats(i, P):
            P64 = P.astype(np.float64)
            return P64.mean(axis=0), P64.min(axis=0), P64.max(axis=0)

        return stats, None
    csum, lo, hi = kernels.run_stats(xyz, offsets)
    n = np.diff(offsets)

    def stats(i, P):
        return csum[i] / n[i], lo[i].copy(), hi[i].copy()

    def minmax(L):
        _s, a, b = kernels.run_stats(L, np.array([0, len(L)]))
        return a[0], b[0]

    return stats, minmax


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Unique int64 voxel keys ``floor(p / voxel_size)`` of (M, 3) points, packed 21 bits/axis.

    Conventions: the voxel grid has its origin at the world origin (the same grid as
    ``SynthScene.gt_points(voxel_size=...)`` and ``mapping.fuse``); coordinates must stay within
    +-2^20 voxels.
    """
    P = np.asarray(points, dtype=np.float64)
    check_shape("points", P, (None, 3))
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    g = np.floor(P / voxel_size).astype(np.int64) + (1 << 20)
    if len(g) and (g.min() < 0 or g.max() >= (1 << 21)):
        raise ValueError("voxel_keys: points span more than 2^21 voxels per axis; use a larger voxel_size")
    return np.unique((g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2])


def voxel_iou(a: np.ndarray, b: np.ndarray, voxel_size: float) -> float:
    """3D IoU of two point sets voxelised at ``voxel_size``: ``|Va & Vb| / |Va | Vb|``.

    Both sets are reduced to the voxels ``floor(p / voxel_size)`` they occupy (world-origin
    grid), so IoU compares occupied voxels, not points. Two empty sets give 1.0.
    """
    ka, kb = voxel_keys(a, voxel_size), voxel_keys(b, voxel_size)
    union = len(np.union1d(ka, kb))
    if union == 0:
        return 1.0
    return float(len(np.intersect1d(ka, kb, assume_unique=True)) / union)


# --------------------------------------------------------------------------------------------
# objects
# --------------------------------------------------------------------------------------------


@dataclass
class ObjectInstance:
    """One fused object: a slice of the map's packed arrays plus its derived boxes.

    Attributes
    ----------
    id : int
        Positive object id (the value of ``InstanceMap.instance`` on its points).
    points : (n, 3) float32
        View into ``InstanceMap.xyz``.
    colors : (n, 3) uint8
        View into ``InstanceMap.rgb``.
    centroid : (3,) float64
    aabb : tuple of (3,) float64
        ``(min, max)`` corners of the axis-aligned box.
    obb : OrientedBox
        PCA oriented box.
    n_points : int
    frames : dict int -> int
        Frame index -> number of that frame's lifted pixels whose mask went to this object.
    score : float
        Evidence agreement in [0, 1]: the object's vote weight / all vote weight over its voxels.
    source_id : int or None
        The input mask/track id when the masks came with consistent ids (the largest member when
        several were merged), None for per-view masks (associated).
    offset : int
        Start of the object's slice in the packed arrays.
    meta : dict
        Provenance, e.g. ``{"merged_ids": [...], "dropped_parts": n, "dropped_voxels": n}``.
    kind : "object" | "structure"
        ``structure`` for floor, walls, ceiling, table tops and shelves (the geometric
        segmenter's support segments), ``object`` otherwise.
    role : str or None
        For structure: ``floor``, ``wall``, ``ceiling``, ``horizontal_surface``, ``surface`` or
        ``leg`` (guessed from orientation and height); None for objects.
    """

    id: int
    points: np.ndarray
    colors: np.ndarray
    centroid: np.ndarray
    aabb: tuple
    obb: OrientedBox
    n_points: int
    frames: dict
    score: float
    source_id: int | None
    offset: int = 0
    meta: dict = field(default_factory=dict)
    kind: str = "object"
    role: str | None = None

    def __repr__(self) -> str:
        c = ", ".join(f"{x:.3g}" for x in self.centroid)
        k = "" if self.kind == "object" else f", kind={self.kind!r}, role={self.role!r}"
        return f"ObjectInstance(id={self.id}, n_points={self.n_points}, centroid=[{c}], score={self.score:.3f}, source_id={self.source_id}{k})"

    @property
    def n_views(self) -> int:
        return len(self.frames)

    @property
    def extent(self) -> np.ndarray:
        return self.aabb[1] - self.aabb[0]

    def to_open3d(self, tensor: bool = False):
        """The object's points as Open3D point cloud (legacy ``o3d.geometry.PointCloud``, or the
        tensor ``o3d.t.geometry.PointCloud`` with ``tensor=True``), colours in [0, 1]."""
        import open3d as o3d

        if tensor:
            pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(self.points, np.float32)))
            pc.point.colors = o3d.core.Tensor(np.ascontiguousarray(self.colors, np.float32) / 255.0)
            return pc
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points.astype(np.float64)))
        pc.colors = o3d.utility.Vector3dVector(self.colors.astype(np.float64) / 255.0)
        return pc

    def to_trimesh(self):
        """``trimesh.PointCloud`` with uint8 RGBA colours."""
        import trimesh

        rgba = np.concatenate([self.colors, np.full((len(self.colors), 1), 255, np.uint8)], axis=1)
        return trimesh.PointCloud(self.points.astype(np.float64), colors=rgba)

    def to_json(self, frame_names: Sequence[str] | None = None) -> dict:
        """All fields as JSON (floats unrounded; ``frames`` as a list of records)."""
        fr = []
        for f in sorted(self.frames):
            name = frame_names[f] if frame_names is not None and 0 <= f < len(frame_names) else None
            fr.append({"frame": int(f), "name": name, "pixels": int(self.frames[f])})
        return {
            "id": int(self.id),
            "source_id": None if self.source_id is None else int(self.source_id),
            "n_points": int(self.n_points),
            "score": float(self.score),
            "centroid": [float(x) for x in self.centroid],
            "aabb": {"min": [float(x) for x in self.aabb[0]], "max": [float(x) for x in self.aabb[1]]},
            "obb": self.obb.to_json(),
            "n_views": len(self.frames),
            "kind": self.kind,
            "role": self.role,
            "frames": fr,
            "meta": _jsonable(self.meta),
        }


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if np.isfinite(x) else str(x)  # JSON has no inf/nan: "inf", "-inf", "nan"
    return x


# --------------------------------------------------------------------------------------------
# the map
# --------------------------------------------------------------------------------------------


class InstanceMap:
    """A labelled scene point cloud in packed layout with per-object records and queries.

    Attributes
    ----------
    xyz : (M, 3) float32
    rgb : (M, 3) uint8
    instance : (M,) int32
        Object id (positive) or -1 (unassigned / background).
    score : (M,) float32
        Vote share of the point's label (for -1 points: the share of the winning evidence,
        background included; 0 where no evidence).
    offsets : (K + 1,) int64
        ``objects[i]`` owns ``[offsets[i], offsets[i + 1])``; ``offsets[-1]`` starts the
        unassigned points.
    objects : list of ObjectInstance
        Sorted by id.
    voxel_size : float
    cameras : Cameras or None
        The cameras the map was built from.
    frame_names : list of str
    point_attrs : dict str -> (M,) array
        Extra per-point arrays in the packed order (from fusion: ``n_obs``, the lifted points
        merged into this map point; ``conf``, the mean depth confidence of its voxel; ``voxel``,
        the voxel id: a voxel holding two surfaces, e.g. an object on the table, gives one map
        point per surface).
    meta : dict
        ``metric``, ``units``, stage reports (``lift``, ``fuse``), configs, timing.
    origin : (3,) float64
        Where the map's local frame sits in the input's world frame: ``world = origin + xyz``,
        and ``cameras``, object centroids and boxes are local too. Zero unless the input's poses
        are far from its origin (georeferenced, e.g. UTM: ``samv3d.pipeline`` works in a local
        frame there so that float32 points and the voxel grid keep their precision).
        ``mapping.io`` writes files in the input's frame and reads them back to local.

    Build one with :meth:`from_points` (any point order); it sorts into the packed layout.
    """

    def __init__(
        self,
        xyz: np.ndarray,
        rgb: np.ndarray,
        instance: np.ndarray,
        score: np.ndarray,
        offsets: np.ndarray,
        objects: list[ObjectInstance],
        voxel_size: float,
        cameras: Cameras | None = None,
        frame_names: Sequence[str] | None = None,
        point_attrs: dict | None = None,
        meta: dict | None = None,
    ) -> None:
        self.xyz = xyz
        self.rgb = rgb
        self.instance = instance
        self.score = score
        self.offsets = offsets
        self.objects = objects
        self.voxel_size = float(voxel_size)
        self.cameras = cameras
        self.frame_names = list(frame_names) if frame_names is not None else []
        self.point_attrs = dict(point_attrs or {})
        self.meta = dict(meta or {})
        self.origin = np.zeros(3)
        self._by_id = {o.id: i for i, o in enumerate(objects)}
        self._tree = None
        self._label_cache: dict[int, np.ndarray] = {}

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_points(
        cls,
        xyz: np.ndarray,
        rgb: np.ndarray,
        instance: np.ndarray,
        score: np.ndarray | None = None,
        voxel_size: float = 0.0,
        cameras: Cameras | None = None,
        frame_names: Sequence[str] | None = None,
        object_frames: dict | None = None,
        object_scores: dict | None = None,
        source_ids: dict | None = None,
        object_meta: dict | None = None,
        point_attrs: dict | None = None,
        meta: dict | None = None,
        packed: bool = False,
    ) -> "InstanceMap":
        """Build the packed map from points in any order.

        Parameters
        ----------
        xyz : (M, 3) float, rgb : (M, 3) uint8, instance : (M,) int (ids > 0, or -1)
        score : (M,) float, optional (default 1 on objects, 0 elsewhere)
        voxel_size : float
        object_frames, object_scores, source_ids, object_meta : dict id -> value, optional
            Per-object ``frames`` dicts, scores (default: mean point score), source ids, meta.
        point_attrs : dict name -> (M,) array, optional
        packed : bool
            The points may already be in the packed order (objects by id, unassigned last):
            checked, and then kept as they are (the map holds the given arrays where their
            dtypes match, no copies); else sorted as always.
        """
        xyz = np.ascontiguousarray(xyz, dtype=np.float32)
        check_shape("xyz", xyz, (None, 3))
        M = len(xyz)
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        check_shape("rgb", rgb, (M, 3))
        inst = np.asarray(instance).astype(np.int64)
        check_shape("instance", inst, (M,))
        if np.any((inst == 0) | (inst < -1)):
            raise ValueError("instance ids must be positive or -1 (unassigned)")
        if np.any(inst > np.iinfo(np.int32).max):
            raise ValueError("instance ids must fit in int32")
        if score is None:
            score = (inst > 0).astype(np.float32)
        score = np.asarray(score, dtype=np.float32)
        check_shape("score", score, (M,))
        # packed order: objects by id, unassigned last (stable inside each group); points that
        # are in it already keep it (a stable sort of sorted keys is the identity)
        order = None if packed and _is_packed(inst) else stable_order(np.where(inst > 0, inst, np.iinfo(np.int64).max))
        if order is not None:
            # (N, 3) rows gathered with np.take: fancy indexing of 2-D arrays is ~3x slower
            xyz, rgb, inst, score = np.take(xyz, order, axis=0), np.take(rgb, order, axis=0), inst[order], score[order]
        attrs = {}
        for k, a in (point_attrs or {}).items():
            a = np.asarray(a)
            if len(a) != M:
                raise ValueError(f"point_attrs[{k!r}] has {len(a)} entries, expected {M}")
            attrs[k] = a if order is None else a[order]
        ids, starts, counts = _sorted_runs(inst[: int(np.count_nonzero(inst > 0))])  # objects first, sorted
        offsets = np.concatenate([starts, [int(counts.sum())]]).astype(np.int64) if len(ids) else np.zeros(1, np.int64)
        objects = []
        stats, minmax = _run_stats(xyz, offsets)
        for i, oid in enumerate(ids.tolist()):
            s, e = int(offsets[i]), int(offsets[i + 1])
            P = xyz[s:e]
            fr = {} if object_frames is None else {int(k): int(v) for k, v in object_frames.get(oid, {}).items()}
            sc = float(score[s:e].mean()) if object_scores is None or oid not in object_scores else float(object_scores[oid])
            src = None if source_ids is None else source_ids.get(oid)
            mu, lo, hi = stats(i, P)
            objects.append(
                ObjectInstance(
                    id=int(oid),
                    points=P,
                    colors=rgb[s:e],
                    centroid=mu,
                    aabb=(lo, hi),
                    obb=_box(P, mu, minmax),
                    n_points=e - s,
                    frames=fr,
                    score=sc,
                    source_id=None if src is None else int(src),
                    offset=s,
                    meta=dict((object_meta or {}).get(oid, {})),
                )
            )
        return cls(xyz, rgb, inst.astype(np.int32), score, offsets, objects, voxel_size, cameras, frame_names, attrs, meta)

    # -- basic -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.xyz)

    def __repr__(self) -> str:
        return (
            f"InstanceMap(points={len(self.xyz)}, objects={len(self.objects)}, "
            f"unassigned={self.n_unassigned}, voxel_size={self.voxel_size:.4g})"
        )

    @property
    def n_points(self) -> int:
        return len(self.xyz)

    def world_xyz(self, points: np.ndarray | None = None) -> np.ndarray:
        """``points`` (default ``xyz``) in the input's world frame: ``origin + points``, float64
        when ``origin`` is non-zero (float32 cannot hold georeferenced coordinates), else as is."""
        p = self.xyz if points is None else np.asarray(points)
        return p.astype(np.float64) + self.origin if np.any(self.origin) else p

    @property
    def n_objects(self) -> int:
        return len(self.objects)

    @property
    def n_unassigned(self) -> int:
        return int(len(self.xyz) - self.offsets[-1])

    @property
    def ids(self) -> np.ndarray:
        """(K,) int64 object ids in packed order."""
        return np.array([o.id for o in self.objects], dtype=np.int64)

    @property
    def metric(self) -> bool:
        return bool(self.meta.get("metric", True))

    def only_objects(self) -> list[ObjectInstance]:
        """The entries of ``kind == "object"`` (``objects`` also holds the structure: floor,
        walls, table tops)."""
        return [o for o in self.objects if o.kind == "object"]

    def structure(self) -> list[ObjectInstance]:
        """The entries of ``kind == "structure"`` (floor, walls, ceiling, table tops, ...)."""
        return [o for o in self.objects if o.kind == "structure"]

    def set_kinds(self, kinds: dict) -> None:
        """Set ``kind`` / ``role`` of every entry from ``{source id: {"kind", "role"}}`` (keys int
        or str); entries whose source id is not listed stay objects."""
        kk = {int(k): v for k, v in kinds.items()}
        for o in self.objects:
            rec = kk.get(o.source_id) if o.source_id is not None else None
            if rec:
                o.kind = str(rec.get("kind", "object"))
                o.role = rec.get("role")

    def object(self, obj_id: int) -> ObjectInstance:
        """The object with id ``obj_id`` (``KeyError`` listing the ids if absent)."""
        try:
            return self.objects[self._by_id[int(obj_id)]]
        except KeyError:
            raise KeyError(f"no object with id {obj_id}; ids are {self.ids.tolist()}") from None

    def __iter__(self):
        return iter(self.objects)

    def __contains__(self, obj_id) -> bool:
        return int(obj_id) in self._by_id

    # -- spatial queries ---------------------------------------------------------------------
    def objects_in_box(self, lo: Sequence[float], hi: Sequence[float], mode: str = "intersects") -> list[ObjectInstance]:
        """Objects relative to the axis-aligned box ``[lo, hi]`` (world coordinates).

        ``mode``: ``"intersects"`` (some point inside the box), ``"contains"`` (all points
        inside), ``"centroid"`` (centroid inside).
        """
        lo = np.asarray(lo, dtype=np.float64).reshape(3)
        hi = np.asarray(hi, dtype=np.float64).reshape(3)
        if np.any(hi < lo):
            raise ValueError(f"objects_in_box: hi {hi.tolist()} must be >= lo {lo.tolist()}")
        out = []
        for o in self.objects:
            if mode == "centroid":
                ok = np.all((o.centroid >= lo) & (o.centroid <= hi))
            elif mode == "contains":
                ok = np.all(o.aabb[0] >= lo) and np.all(o.aabb[1] <= hi)
            elif mode == "intersects":
                ok = np.all(o.aabb[1] >= lo) and np.all(o.aabb[0] <= hi)
                if ok:
                    P = o.points
                    ok = bool(np.any(np.all((P >= lo) & (P <= hi), axis=1)))
            else:
                raise ValueError(f"objects_in_box: mode must be 'intersects', 'contains' or 'centroid', got {mode!r}")
            if ok:
                out.append(o)
        return out

    def _kdtree(self):
        if self._tree is None:
            from scipy.spatial import cKDTree

            n = int(self.offsets[-1])
            self._tree = cKDTree(self.xyz[:n].astype(np.float64)) if n else None
        return self._tree

    def _point_object(self, idx: np.ndarray) -> np.ndarray:
        """Object list index of packed point indices (all < offsets[-1])."""
        return np.searchsorted(self.offsets, idx, side="right") - 1

    def objects_within(self, point: Sequence[float], radius: float) -> list[ObjectInstance]:
        """Objects with at least one point within ``radius`` of ``point``, nearest first."""
        p = np.asarray(point, dtype=np.float64).reshape(3)
        tree = self._kdtree()
        if tree is None:
            return []
        idx = np.asarray(tree.query_ball_point(p, float(radius)), dtype=np.int64)
        if len(idx) == 0:
            return []
        d = np.linalg.norm(self.xyz[idx].astype(np.float64) - p, axis=1)
        obj = self._point_object(idx)
        order = np.lexsort((d, obj))
        first = np.ones(len(order), dtype=bool)
        first[1:] = obj[order][1:] != obj[order][:-1]
        sel = order[first]
        sel = sel[np.argsort(d[sel], kind="stable")]
        return [self.objects[int(obj[i])] for i in sel]

    def nearest_object(self, point: Sequence[float], return_distance: bool = False):
        """The object whose closest point is nearest to ``point`` (None if the map has no objects).

        With ``return_distance=True`` returns ``(object, distance)``.
        """
        p = np.asarray(point, dtype=np.float64).reshape(3)
        tree = self._kdtree()
        if tree is None:
            return (None, float("inf")) if return_distance else None
        d, i = tree.query(p)
        o = self.objects[int(self._point_object(np.array([i]))[0])]
        return (o, float(d)) if return_distance else o

    # -- image queries -----------------------------------------------------------------------
    def _frame_index(self, frame) -> int:
        if isinstance(frame, str):
            try:
                return self.frame_names.index(frame)
            except ValueError:
                raise KeyError(f"no frame named {frame!r}") from None
        f = int(frame)
        if self.cameras is None:
            raise ValueError("this InstanceMap has no cameras; object_at_pixel needs them")
        if not 0 <= f < len(self.cameras):
            raise IndexError(f"frame {f} out of range [0, {len(self.cameras)})")
        return f

    def render_labels(self, frame, splat_px: int | None = None) -> np.ndarray:
        """(H, W) int32 instance id seen at each pixel of ``frame`` (-1 = unassigned point,
        0 = no map point projects there), by z-buffered projection of the map's points.

        Each point is splatted as a square of ``splat_px`` pixels radius (default: the voxel's
        projected half-size, at least 1 px) so the voxel-sampled cloud covers the image; the
        nearest point wins. Cached per frame.

        Conventions: OpenCV camera-from-world; integer (u, v) pixel centres; indexed [v, u].
        """
        f = self._frame_index(frame)
        key = f if splat_px is None else (f, splat_px)
        if key in self._label_cache:
            return self._label_cache[key]
        cams = self.cameras
        H, W = (int(x) for x in cams.sizes[f])
        uv, z = cams.project(self.xyz.astype(np.float64), f)
        ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
        uv, z = uv[ok], z[ok]
        lab = self.instance[ok]
        u = np.rint(uv[:, 0]).astype(np.int64)
        v = np.rint(uv[:, 1]).astype(np.int64)
        if splat_px is None:
            fx = cams.K[f, 0, 0]
            r = np.clip(np.ceil(0.5 * self.voxel_size * fx / np.maximum(z, 1e-9)), 1, 4).astype(np.int64) if self.voxel_size > 0 else np.ones(len(z), np.int64)
        else:
            r = np.full(len(z), int(splat_px), np.int64)
        zbuf = np.full(H * W, np.inf)
        out = np.zeros(H * W, dtype=np.int32)
        rmax = int(r.max()) if len(r) else 0
        # nearest point wins: process far-to-near so nearer writes come last
        order = np.argsort(-z, kind="stable")
        u, v, z, lab, r = u[order], v[order], z[order], lab[order], r[order]
        for dv in range(-rmax, rmax + 1):
            for du in range(-rmax, rmax + 1):
                sel = (r >= max(abs(du), abs(dv)))
                uu = u[sel] + du
                vv = v[sel] + dv
                inb = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
                pix = vv[inb] * W + uu[inb]
                zz = z[sel][inb]
                ll = lab[sel][inb]
                # per pixel keep the minimum depth among this batch and the buffer
                o = np.lexsort((zz, pix))
                pix, zz, ll = pix[o], zz[o], ll[o]
                first = np.ones(len(pix), dtype=bool)
                first[1:] = pix[1:] != pix[:-1]
                pix, zz, ll = pix[first], zz[first], ll[first]
                better = zz < zbuf[pix]
                zbuf[pix[better]] = zz[better]
                out[pix[better]] = ll[better]
        out = out.reshape(H, W)
        self._label_cache[key] = out
        return out

    def object_at_pixel(self, frame, u: float, v: float) -> ObjectInstance | None:
        """The object seen at pixel ``(u, v)`` of ``frame`` (index or name), or None.

        Uses :meth:`render_labels` (projection of the map into the frame's camera).
        Conventions: integer (u, v) pixel centres, OpenCV cameras.
        """
        lab = self.render_labels(frame)
        H, W = lab.shape
        ui, vi = int(round(float(u))), int(round(float(v)))
        if not (0 <= ui < W and 0 <= vi < H):
            raise IndexError(f"pixel ({u}, {v}) outside the {W}x{H} frame")
        i = int(lab[vi, ui])
        return self.object(i) if i > 0 else None

    # -- conversion --------------------------------------------------------------------------
    def to_open3d(self, tensor: bool = True):
        """The whole map as Open3D point cloud.

        ``tensor=True`` (default): ``o3d.t.geometry.PointCloud`` with ``positions`` (float32),
        ``colors`` (float32 in [0, 1]), ``instance`` (N, 1) int32 and ``score`` (N, 1) float32.
        ``tensor=False``: legacy ``o3d.geometry.PointCloud`` (points + colours only).
        """
        import open3d as o3d

        if not tensor:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz.astype(np.float64)))
            pc.colors = o3d.utility.Vector3dVector(self.rgb.astype(np.float64) / 255.0)
            return pc
        T = o3d.core.Tensor
        pc = o3d.t.geometry.PointCloud(T(np.ascontiguousarray(self.xyz, np.float32)))
        pc.point.colors = T(np.ascontiguousarray(self.rgb, np.float32) / 255.0)
        pc.point["instance"] = T(np.ascontiguousarray(self.instance.reshape(-1, 1), np.int32))
        pc.point["score"] = T(np.ascontiguousarray(self.score.reshape(-1, 1), np.float32))
        return pc

    def to_trimesh(self):
        """The whole map as ``trimesh.PointCloud`` (uint8 RGBA colours)."""
        import trimesh

        rgba = np.concatenate([self.rgb, np.full((len(self.rgb), 1), 255, np.uint8)], axis=1)
        return trimesh.PointCloud(self.xyz.astype(np.float64), colors=rgba)

    def object_point_sets(self) -> dict[int, np.ndarray]:
        """``{id: (n, 3) float32 points}`` (views), e.g. for :func:`voxel_iou`."""
        return {o.id: o.points for o in self.objects}
