"""Procedural synthetic tabletop scenes with exact ground truth, rendered on the CPU.

``make_scene`` builds a table (and a floor) with K objects of several shapes, sizes and
colours, places N cameras on a ring around it and ray-casts every view with Open3D's
``RaycastingScene``: RGB with simple smooth Lambert shading (and cast shadows), metric z-depth,
per-pixel instance labels that are consistent across views, ``K`` and ``cam_from_world``, plus
the ground-truth object meshes. This is the test bed of ``mapping``, ``viz`` and ``eval``.

Conventions: world frame is z-up, the table top is the plane ``z = 0``; pixel (u, v) = (x, y)
with integer coordinates at pixel *centres* (the ray of pixel ``(u, v)`` goes through
``K^-1 [u, v, 1]``; Open3D's own ``create_rays_pinhole`` uses ``u + 0.5`` and is therefore not
used); ``K`` in pixels; OpenCV camera-from-world extrinsics; depth is z along the optical axis in
metres, 0 where a ray hits nothing. Instance ids are ``1..K`` (0 = table, floor, background).
Image sizes are (H, W) everywhere in this module, as in :mod:`samv3d.scene` (``make_scene(size=
(480, 640))`` renders 640 pixels wide, 480 high); ``intrinsics_from_fov`` and ``look_at`` are
:mod:`samv3d.scene`'s.

Determinism: everything is drawn from one ``numpy.random.Generator(seed)``; the same arguments
give bit-identical images, depth and labels.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from samv3d.camera import pixel_rays
from samv3d.scene import Cameras, Frames, Geometry, Scene, Tracks, check_shape, intrinsics_from_fov, look_at

__all__ = [
    "degrade_masks",
    "SynthObject",
    "SynthScene",
    "make_scene",
    "write_synth",
    "load_gt",
    "look_at",
    "camera_rays",
    "intrinsics_from_fov",
    "sample_surface",
    "SHAPES",
    "THIN_SHAPES",
    "wall_scene",
]

#: Regular object shapes drawn by ``make_scene``.
SHAPES = ("box", "cylinder", "sphere", "cone", "torus")
#: Thin shapes added with ``thin=True``: a standing plate (5 mm thick) and a rod lying flat.
THIN_SHAPES = ("plate", "rod")

_CONTACT_MARGIN = 2e-4  # metres left between touching objects (they touch within ~0.5 mm)
_GAP = 0.015  # minimum clearance between non-touching objects (metres)


def wall_scene(views: int = 2, size: int = 32) -> tuple[Geometry, Tracks]:
    """A toy scene for examples and doctests, numpy only: ``views`` cameras at the origin looking
    at a flat wall 1 m away (``size`` x ``size`` pixels, 60 degree field of view), with two objects
    drawn on it side by side (label 1 left of the optical axis, 2 right of it).

    Returns ``(geometry, tracks)``: metric depth + cameras, and consistent label tracks.

    >>> geometry, tracks = wall_scene()
    >>> geometry.depth.shape, [int(i) for i in tracks.ids]
    ((2, 32, 32), [1, 2])
    """
    K = intrinsics_from_fov((size, size), 60)
    cams = Cameras(np.stack([K] * views), np.stack([np.eye(4)] * views), [(size, size)] * views)
    labels = np.zeros((views, size, size), np.int32)
    a, b = size // 4, 3 * size // 4
    labels[:, a:b, size // 8 : 7 * size // 16] = 1
    labels[:, a:b, 9 * size // 16 : 7 * size // 8] = 2
    return Geometry(np.ones((views, size, size), np.float32), cams), Tracks.from_label_maps(list(labels), consistent=True)


# --------------------------------------------------------------------------------------------
# meshes
# --------------------------------------------------------------------------------------------


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniformly (area-weighted) on a triangle mesh, deterministic for ``rng``.

    Conventions: ``vertices`` (V, 3) float, ``triangles`` (T, 3) int; returns (n, 3) float64.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    check_shape("vertices", V, (None, 3))
    check_shape("triangles", F, (None, 3))
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if len(F) == 0 or area.sum() <= 0:
        raise ValueError("sample_surface: mesh has no area")
    idx = rng.choice(len(F), size=int(n), p=area / area.sum())
    r1 = np.sqrt(rng.random(int(n)))
    r2 = rng.random(int(n))
    w0, w1, w2 = 1.0 - r1, r1 * (1.0 - r2), r1 * r2
    return w0[:, None] * a[idx] + w1[:, None] * b[idx] + w2[:, None] * c[idx]


def _crease_normals(V: np.ndarray, F: np.ndarray, crease_deg: float = 30.0) -> np.ndarray:
    """(T, 3, 3) per-corner normals, smoothed only across edges flatter than ``crease_deg``.

    Each corner of triangle ``t`` at vertex ``v`` gets the area-weighted mean of the normals of
    the triangles around ``v`` that are within ``crease_deg`` of ``t``'s normal (auto-smooth):
    spheres and cylinder sides shade smoothly, box edges and cylinder rims stay sharp.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # length = 2 * area
    fu = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-18)
    T = len(F)
    cv = F.reshape(-1)  # corner -> vertex
    cf = np.repeat(np.arange(T), 3)  # corner -> face
    order = np.argsort(cv, kind="stable")
    sv = cv[order]
    starts = np.searchsorted(sv, sv, side="left")
    counts = np.searchsorted(sv, sv, side="right") - starts
    # all (corner, other corner at the same vertex) pairs, in sorted order
    rep = np.repeat(np.arange(len(sv)), counts)
    within = np.arange(len(rep)) - np.repeat(np.cumsum(counts) - counts, counts)
    other = starts[rep] + within
    fa, fb = cf[order[rep]], cf[order[other]]
    keep = np.sum(fu[fa] * fu[fb], axis=1) >= math.cos(math.radians(crease_deg))
    acc = np.zeros((len(sv), 3))
    np.add.at(acc, rep[keep], fn[fb[keep]])
    acc /= np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-18)
    out = np.empty((3 * T, 3))
    out[order] = acc
    return out.reshape(T, 3, 3)


def _primitive(shape: str, dims: dict):
    """Legacy Open3D mesh of a shape in its canonical frame: base centred at the origin on z=0."""
    import open3d as o3d

    M = o3d.geometry.TriangleMesh
    if shape in ("box", "plate"):
        m = M.create_box(dims["x"], dims["y"], dims["z"])
    elif shape == "cylinder":
        m = M.create_cylinder(dims["radius"], dims["height"], resolution=48, split=1)
    elif shape == "sphere":
        m = M.create_sphere(dims["radius"], resolution=24)
    elif shape == "cone":
        m = M.create_cone(dims["radius"], dims["height"], resolution=48, split=1)
    elif shape == "torus":
        m = M.create_torus(dims["radius"], dims["tube"], radial_resolution=48, tubular_resolution=20)
    elif shape == "rod":
        m = M.create_cylinder(dims["radius"], dims["length"], resolution=16, split=1)
        R = m.get_rotation_matrix_from_xyz((0.0, math.pi / 2.0, 0.0))  # lie along x
        m.rotate(R, center=(0.0, 0.0, 0.0))
    else:  # pragma: no cover - guarded by callers
        raise ValueError(f"unknown shape {shape!r}")
    V = np.asarray(m.vertices)
    lo, hi = V.min(axis=0), V.max(axis=0)
    m.translate((-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]))
    return m


def _draw_dims(shape: str, rng: np.random.Generator) -> dict:
    u = rng.uniform
    if shape == "box":
        return {"x": u(0.05, 0.15), "y": u(0.05, 0.15), "z": u(0.04, 0.16)}
    if shape == "cylinder":
        return {"radius": u(0.03, 0.065), "height": u(0.05, 0.20)}
    if shape == "sphere":
        return {"radius": u(0.035, 0.07)}
    if shape == "cone":
        return {"radius": u(0.04, 0.07), "height": u(0.08, 0.18)}
    if shape == "torus":
        return {"radius": u(0.05, 0.08), "tube": u(0.015, 0.03)}
    if shape == "plate":  # standing thin plate (a card / book cover)
        return {"x": u(0.10, 0.16), "y": u(0.004, 0.007), "z": u(0.08, 0.14)}
    if shape == "rod":  # thin rod lying on the table (a pencil)
        return {"radius": u(0.004, 0.007), "length": u(0.15, 0.25)}
    raise ValueError(f"unknown shape {shape!r}")  # pragma: no cover


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6.0) % 6
    f = h * 6.0 - math.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


# --------------------------------------------------------------------------------------------
# data classes
# --------------------------------------------------------------------------------------------


@dataclass
class SynthObject:
    """One ground-truth object.

    Attributes
    ----------
    id : int
        Instance id (>= 1) used in the label maps.
    shape : str
        One of :data:`SHAPES` or :data:`THIN_SHAPES`.
    dims : dict
        Shape parameters in metres (box/plate: ``x, y, z``; cylinder/cone: ``radius, height``;
        sphere: ``radius``; torus: ``radius, tube``; rod: ``radius, length``).
    color : (3,) float64
        Albedo in [0, 1] RGB.
    world_from_object : (4, 4) float64
        Pose of the object's canonical frame (base centre on the table, z up) in the world.
    thin : bool
        True for the thin shapes.
    touches : list of int
        Ids of objects this one was placed in contact with.
    """

    id: int
    shape: str
    dims: dict
    color: np.ndarray
    world_from_object: np.ndarray
    thin: bool = False
    touches: list[int] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "id": int(self.id),
            "shape": self.shape,
            "dims": {k: float(v) for k, v in self.dims.items()},
            "color": [float(c) for c in self.color],
            "color_uint8": [int(round(255 * c)) for c in self.color],
            "world_from_object": np.asarray(self.world_from_object).tolist(),
            "thin": bool(self.thin),
            "touches": [int(t) for t in self.touches],
        }


@dataclass
class SynthScene:
    """A rendered synthetic scene and its ground truth (returned by :func:`make_scene`).

    Attributes
    ----------
    scene : Scene
        Frames, ``Geometry`` (metric depth float32 with the requested noise, confidence ones,
        cameras, ``source="synthetic"``), labels ((H, W) int32 per frame, consistent ids,
        0 = none), ``layout="synthetic"``.
    meshes : dict int -> open3d.geometry.TriangleMesh
        Ground-truth object meshes (legacy Open3D, world coordinates, vertex normals computed).
    objects : list of SynthObject
    table : dict
        ``{"top_z": 0.0, "half_extent": [hx, hy], "thickness", "floor_z" (or None), "color"}``.
    depth_clean : (N, H, W) float32
        Noise-free depth (0 = no hit), the exact render.
    params : dict
        The arguments ``make_scene`` was called with.
    """

    scene: Scene
    meshes: dict
    objects: list[SynthObject]
    table: dict
    depth_clean: np.ndarray
    params: dict

    @property
    def object_ids(self) -> list[int]:
        return [o.id for o in self.objects]

    @property
    def cameras(self) -> Cameras:
        return self.scene.geometry.cameras

    @property
    def labels(self) -> list[np.ndarray]:
        return self.scene.labels

    def object(self, obj_id: int) -> SynthObject:
        for o in self.objects:
            if o.id == int(obj_id):
                return o
        raise KeyError(f"no object with id {obj_id}; ids are {self.object_ids}")

    def visible_ids(self, frame: int) -> list[int]:
        """Object ids with at least one labelled pixel in ``frame``."""
        ids = np.unique(self.scene.labels[frame])
        return [int(i) for i in ids if i > 0]

    def amodal_mask(self, obj_id: int, frame: int) -> np.ndarray:
        """(H, W) bool: the pixels object ``obj_id`` would cover in ``frame`` if nothing else
        were there (its full silhouette, occluded parts included). Cached per (id, frame)."""
        import open3d as o3d

        obj = self.object(obj_id)
        cache = self.__dict__.setdefault("_amodal", {})
        key = (obj.id, int(frame))
        if key not in cache:
            H, W = (int(x) for x in self.cameras.sizes[frame])
            rs = o3d.t.geometry.RaycastingScene()
            rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(self.meshes[obj.id]))
            origin, dirs = camera_rays(self.cameras.K[frame], self.cameras.cam_from_world[frame], (H, W))
            rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=-1).astype(np.float32)
            t = rs.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))["t_hit"].numpy()
            cache[key] = np.isfinite(t).reshape(H, W)
        return cache[key]

    def visible_fraction(self) -> np.ndarray:
        """(K, N) float64: visible pixels / amodal pixels of each object (rows in
        ``object_ids`` order) in each frame; NaN where the object is outside the view."""
        out = np.full((len(self.objects), len(self.cameras)), np.nan)
        for k, o in enumerate(self.objects):
            for f in range(len(self.cameras)):
                n = int(self.amodal_mask(o.id, f).sum())
                if n:
                    out[k, f] = float(np.sum(self.scene.labels[f] == o.id)) / n
        return out

    def gt_points(
        self,
        obj_id: int,
        source: str = "visible",
        voxel_size: float | None = None,
        n: int = 20000,
        frames: Sequence[int] | None = None,
    ) -> np.ndarray:
        """Ground-truth points of object ``obj_id`` in world coordinates, (M, 3) float64.

        ``source="visible"``: the union over ``frames`` (default all) of the clean GT depth pixels
        labelled ``obj_id``, lifted with the cameras (what a perfect mapper could see).
        ``source="surface"``: ``n`` area-uniform samples of the whole GT mesh (deterministic).
        With ``voxel_size`` the points are reduced to the unique voxel centres
        ``(floor(p / voxel_size) + 0.5) * voxel_size``.

        Conventions: metres, world frame; integer pixel centres.
        """
        obj = self.object(obj_id)
        if source == "visible":
            cams = self.cameras
            fr = range(len(cams)) if frames is None else frames
            pts = []
            for f in fr:
                sel = self.scene.labels[f] == obj.id
                if not sel.any():
                    continue
                v, u = np.nonzero(sel)
                pts.append(cams.unproject(np.stack([u, v], 1).astype(np.float64), self.depth_clean[f][sel], f))
            P = np.concatenate(pts) if pts else np.zeros((0, 3))
        elif source == "surface":
            m = self.meshes[obj.id]
            P = sample_surface(np.asarray(m.vertices), np.asarray(m.triangles), n, np.random.default_rng(obj.id))
        else:
            raise ValueError(f"gt_points: source must be 'visible' or 'surface', got {source!r}")
        if voxel_size is not None:
            if voxel_size <= 0:
                raise ValueError(f"voxel_size must be positive, got {voxel_size}")
            keys = np.unique(np.floor(P / voxel_size).astype(np.int64), axis=0)
            P = (keys + 0.5) * voxel_size
        return P

    def gt_point_sets(self, source: str = "visible", voxel_size: float | None = None) -> dict[int, np.ndarray]:
        """``{id: gt_points(id, source, voxel_size)}`` for every object."""
        return {i: self.gt_points(i, source, voxel_size) for i in self.object_ids}

    def render(self, K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int]) -> dict:
        """Render a new view of the same scene: ``{"rgb", "depth", "labels"}`` (no noise).

        ``size`` is (H, W), as everywhere in samv3d; the outputs are (H, W, 3) / (H, W).
        Conventions as in :func:`make_scene`.
        """
        H, W = _check_size(size)
        r = _Renderer(self.meshes, self.objects, self.table, self.params.get("shadows", True))
        return r.render(np.asarray(K, np.float64), np.asarray(cam_from_world, np.float64), (H, W))


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------


def _check_size(size) -> tuple[int, int]:
    """``size`` as two positive ints (H, W), or ``ValueError``."""
    try:
        H, W = (int(x) for x in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (H, W), got {size!r}") from None
    if H < 1 or W < 1:
        raise ValueError(f"size must be positive (H, W), got {size!r}")
    return H, W


def camera_rays(K: np.ndarray, cam_from_world: np.ndarray, size: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """World-space rays of every pixel of an image of ``size`` (H, W): origin (3,) and (H, W, 3)
    directions.

    Directions are ``R_wc K^-1 [u, v, 1]`` (not normalised: their camera-frame z is 1), so a
    ray parameter ``t`` is the z-depth of the hit. Conventions: ``size`` is (H, W); integer
    (u, v) are pixel centres (unlike Open3D's ``create_rays_pinhole``, which shoots through
    ``u + 0.5``); OpenCV camera-from-world.
    """
    H, W = _check_size(size)
    K = np.asarray(K, dtype=np.float64)
    check_shape("K", K, (3, 3))
    check_shape("cam_from_world", np.asarray(cam_from_world), (4, 4))
    return pixel_rays(K, np.asarray(cam_from_world, dtype=np.float64), (H, W))


class _Renderer:
    """Ray caster over table + floor + objects (one Open3D RaycastingScene)."""

    def __init__(self, meshes: dict, objects: list[SynthObject], table: dict, shadows: bool = True) -> None:
        import open3d as o3d

        self.o3d = o3d
        self.rs = o3d.t.geometry.RaycastingScene()
        self.shadows = shadows
        geoms = []  # (instance id, albedo, vertices, triangles, vertex normals, kind)
        hx, hy = table["half_extent"]
        th = table["thickness"]
        tab = o3d.geometry.TriangleMesh.create_box(2 * hx, 2 * hy, th)
        tab.translate((-hx, -hy, -th))
        geoms.append((0, np.asarray(table["color"]), tab, "table"))
        if table.get("floor_z") is not None:
            fz = table["floor_z"]
            fl = o3d.geometry.TriangleMesh.create_box(20.0, 20.0, 0.01)
            fl.translate((-10.0, -10.0, fz - 0.01))
            geoms.append((0, np.asarray(table["floor_color"]), fl, "floor"))
        for o in objects:
            geoms.append((o.id, o.color, meshes[o.id], "object"))
        n_g = len(geoms)
        self.label_of = np.zeros(n_g, dtype=np.int32)
        self.albedo = np.zeros((n_g, 3), dtype=np.float32)
        kind_code = {"object": 0, "table": 1, "floor": 2}
        self.kind = np.zeros(n_g, dtype=np.int8)
        t_off = [0]
        Ns = []
        for g, (lab, col, m, kind) in enumerate(geoms):
            m = o3d.geometry.TriangleMesh(m)
            m.compute_vertex_normals()
            gid = self.rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
            if gid != g:  # pragma: no cover - Open3D assigns ids 0, 1, 2, ...
                raise RuntimeError(f"unexpected RaycastingScene geometry id {gid} (wanted {g})")
            self.label_of[g] = lab
            self.albedo[g] = col
            self.kind[g] = kind_code[kind]
            F = np.asarray(m.triangles)
            Ns.append(_crease_normals(np.asarray(m.vertices), F))
            t_off.append(t_off[-1] + len(F))
        self.tri_offset = np.asarray(t_off[:-1], dtype=np.int64)
        self.corner_normals = np.concatenate(Ns).astype(np.float32)  # (T_total, 3, 3)
        self.light = (np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])).astype(np.float32)

    def render(self, K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int]) -> dict:
        """``{"rgb", "depth", "labels"}`` of one view; ``size`` is (H, W)."""
        o3d = self.o3d
        H, W = size
        origin, dirs = camera_rays(K, cam_from_world, (H, W))
        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=-1).astype(np.float32)
        ans = self.rs.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t) & (gid != o3d.t.geometry.RaycastingScene.INVALID_ID)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        g = np.where(hit, gid, 0)
        labels = np.where(hit, self.label_of[g], 0).astype(np.int32)

        # --- shading (vectorised over hit pixels, float32)
        dflat = dirs.reshape(-1, 3).astype(np.float32)
        dn = dflat / np.sqrt(np.einsum("ij,ij->i", dflat, dflat))[:, None]
        # background: soft vertical gradient by ray elevation
        sky = np.clip(0.5 + 0.5 * dn[:, 2], 0.0, 1.0)[:, None]
        rgb = (1 - sky) * np.float32([0.62, 0.64, 0.68]) + sky * np.float32([0.80, 0.86, 0.95])
        hi = np.nonzero(hit)[0]
        if len(hi):
            gh = g[hi]
            prim = ans["primitive_ids"].numpy()[hi].astype(np.int64) + self.tri_offset[gh]
            bary = ans["primitive_uvs"].numpy()[hi]
            cn = self.corner_normals[prim]
            w1, w2 = bary[:, 0:1], bary[:, 1:2]
            n = (1 - w1 - w2) * cn[:, 0] + w1 * cn[:, 1] + w2 * cn[:, 2]
            n /= np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-12)[:, None]
            view = dn[hi]
            nv = np.einsum("ij,ij->i", n, view)
            n[nv > 0] *= -1  # two-sided: face the camera
            nv = -np.abs(nv)
            P = origin.astype(np.float32)[None] + dflat[hi] * t[hi, None].astype(np.float32)
            alb = self.albedo[gh]
            kinds = self.kind[gh]
            for code, cell, lo in ((1, 0.05, 0.82), (2, 0.4, 0.75)):  # checker on table / floor
                sel = kinds == code
                if sel.any():
                    c = (np.floor(P[sel, 0] / cell) + np.floor(P[sel, 1] / cell)) % 2
                    alb[sel] *= (lo + (1 - lo) * c)[:, None]
            lam = np.clip(n @ self.light, 0.0, None)
            if self.shadows:
                lit = np.nonzero(lam > 0)[0]
                so = P[lit] + n[lit] * np.float32(1e-4)
                srays = np.concatenate([so, np.broadcast_to(self.light, so.shape)], axis=1)
                occ = np.isfinite(self.rs.cast_rays(o3d.core.Tensor(np.ascontiguousarray(srays)))["t_hit"].numpy())
                lam[lit[occ]] = 0.0
            inten = 0.22 + 0.62 * lam + 0.22 * (-nv)  # ambient + key light + weak headlight fill
            rgb[hi] = alb * inten[:, None]
        rgb = np.clip(rgb, 0.0, 1.0).reshape(H, W, 3)
        return {"rgb": rgb, "depth": depth.reshape(H, W), "labels": labels.reshape(H, W)}


# --------------------------------------------------------------------------------------------
# scene generation
# --------------------------------------------------------------------------------------------


def _place_touching(canon, anchor, rng, others, R_place):
    """xy position putting object ``canon`` (yawed, centred mesh data) in contact with the
    placed ``anchor``, clear of ``others``, or None after 24 random directions.

    Along a random direction, bisection finds the smallest centre distance at which no surface
    sample of either object lies inside the other (Open3D occupancy); the object is then put
    ``_CONTACT_MARGIN`` further out, so the two touch within about half a millimetre.
    """
    a_xy, a_r, a_rs, a_samples = anchor["xy"], anchor["r"], anchor["rs"], anchor["samples"]
    b_r, b_rs, b_samples = canon["r"], canon["rs"], canon["samples"]
    import open3d as o3d

    for _ in range(24):
        th = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(th), math.sin(th)])

        def separated(s: float) -> bool:
            off = np.array([*(a_xy + s * d), 0.0])
            # B samples in A's frame (A sits at a_xy) / A samples in B's frame
            pb = (b_samples + off - np.array([*a_xy, 0.0])).astype(np.float32)
            pa = (a_samples + np.array([*a_xy, 0.0]) - off).astype(np.float32)
            occ_a = a_rs.compute_occupancy(o3d.core.Tensor(pb)).numpy()
            occ_b = b_rs.compute_occupancy(o3d.core.Tensor(pa)).numpy()
            return not (occ_a.any() or occ_b.any())

        lo, hi = 0.0, a_r + b_r
        if separated(lo):  # should not happen (coincident centres overlap)
            continue
        for _ in range(22):
            mid = 0.5 * (lo + hi)
            if separated(mid):
                hi = mid
            else:
                lo = mid
        xy = a_xy + (hi + _CONTACT_MARGIN) * d
        if np.linalg.norm(xy) + b_r > R_place + 0.08:
            continue
        if all(np.linalg.norm(xy - o["xy"]) >= o["r"] + b_r + _GAP for o in others):
            return xy
    return None


def make_scene(
    views: int = 8,
    objects: int = 6,
    seed: int = 0,
    size: tuple[int, int] = (480, 640),
    depth_noise: float = 0.0,
    color_noise: float = 0.0,
    touching: bool = False,
    thin: bool = False,
    occlusion: bool = False,
    stacked: bool = False,
    depth_dropout: float = 0.0,
    depth_noise_model: str = "constant",
    fov: float = 60.0,
    elevation: tuple[float, float] | None = None,
    floor: bool = True,
    shadows: bool = True,
    shapes: Sequence[str] | None = None,
    progress: bool = False,
) -> SynthScene:
    """Render a procedural tabletop scene seen by ``views`` cameras on a ring around it.

    Parameters
    ----------
    views : int
        Number of cameras (>= 1), evenly spread in azimuth (with jitter) around the table,
        looking at its centre.
    objects : int
        Number of objects (>= 0), ids ``1..objects``; footprints do not overlap (clearance
        >= 1.5 cm) except for pairs placed in contact with ``touching``.
    seed : int
        Seed of the ``numpy.random.Generator`` that draws everything.
    size : (H, W)
        Image size in pixels, height first as everywhere in samv3d (the default (480, 640) is
        640 wide, 480 high; the CLI's ``--size 640x480`` is the same size written WxH).
    depth_noise : float
        Std (metres) of Gaussian noise added to valid depth pixels (``depth_clean`` keeps the
        exact render); with ``depth_noise_model="quadratic"`` it is the std at 1 m and grows
        as ``z**2`` (structured-light / stereo sensors).
    depth_noise_model : "constant" or "quadratic"
    color_noise : float
        Std of Gaussian noise added to RGB, in 8-bit levels (0..255 scale).
    touching : bool
        Place about a third of the objects in contact with an earlier object (gap < 1 mm).
    thin : bool
        Make two of the objects thin: a standing 4-7 mm plate and a 4-7 mm radius rod lying flat
        (one if ``objects == 1``).
    occlusion : bool
        Low cameras (elevation 8-20 deg) and a tighter layout, so objects occlude each other.
    stacked : bool
        Rest one object (box, cylinder, sphere or cone, shrunk to fit) on top of another (box or
        cylinder); both list each other in ``touches``.
    depth_dropout : float
        Fraction of valid depth pixels set to 0 (invalid) at random.
    fov : float
        Horizontal field of view in degrees.
    elevation : (lo, hi) degrees, optional
        Camera elevation range above the table plane (default (25, 55), or (8, 20) with
        ``occlusion``).
    floor : bool
        Add a floor 0.75 m below the table top (label 0).
    shadows : bool
        Cast shadows from the key light (one extra ray per hit pixel).
    shapes : sequence of str, optional
        Shapes to draw from (default :data:`SHAPES`).

    Returns
    -------
    SynthScene

    Conventions: z-up world with the table top at ``z = 0``; OpenCV camera-from-world; ``K`` in
    pixels with integer pixel centres; metric z-depth (0 = no hit); labels int32, 0 = none.
    """
    import open3d as o3d

    H, W = _check_size(size)
    if W < 8 or H < 8:
        raise ValueError(f"size (H, W) must be at least (8, 8), got {(H, W)}")
    if views < 1:
        raise ValueError(f"views must be >= 1, got {views}")
    if objects < 0:
        raise ValueError(f"objects must be >= 0, got {objects}")
    if depth_noise < 0 or color_noise < 0:
        raise ValueError("depth_noise and color_noise must be >= 0")
    if depth_noise_model not in ("constant", "quadratic"):
        raise ValueError(f"depth_noise_model must be 'constant' or 'quadratic', got {depth_noise_model!r}")
    if not 0.0 <= depth_dropout < 1.0:
        raise ValueError(f"depth_dropout must be in [0, 1), got {depth_dropout}")
    shapes = tuple(SHAPES if shapes is None else shapes)
    for s in shapes:
        if s not in SHAPES + THIN_SHAPES:
            raise ValueError(f"unknown shape {s!r}; choose from {SHAPES + THIN_SHAPES}")
    if not shapes:
        raise ValueError("shapes must not be empty")
    if elevation is None:
        elevation = (8.0, 20.0) if occlusion else (25.0, 55.0)
    if not (0.0 < elevation[0] <= elevation[1] < 90.0):
        raise ValueError(f"elevation must satisfy 0 < lo <= hi < 90 degrees, got {elevation}")
    params = dict(
        views=views, objects=objects, seed=seed, size=[H, W], depth_noise=depth_noise, color_noise=color_noise,
        touching=touching, thin=thin, occlusion=occlusion, stacked=stacked, depth_dropout=depth_dropout,
        depth_noise_model=depth_noise_model, fov=fov,
        elevation=list(elevation), floor=floor, shadows=shadows, shapes=list(shapes),
    )
    rng = np.random.default_rng(seed)

    # --- object shapes, sizes, colours
    # every shape appears once before any repeats (shuffled rounds)
    kinds = []
    while len(kinds) < objects:
        kinds += [shapes[int(j)] for j in rng.permutation(len(shapes))]
    kinds = kinds[:objects]
    if thin and objects > 0:
        slots = rng.permutation(objects)[: min(2, objects)]
        for j, s in zip(slots, THIN_SHAPES):
            kinds[int(j)] = s
    stack = None  # (base index, top index)
    if stacked:
        solid = [i for i in range(objects) if kinds[i] not in THIN_SHAPES]
        if len(solid) < 2:
            raise ValueError(f"stacked=True needs two non-thin objects, got objects={objects}, thin={thin}")
        b, t = (int(x) for x in rng.choice(solid, size=2, replace=False))
        kinds[b] = ("box", "cylinder")[int(rng.integers(2))]
        kinds[t] = ("box", "cylinder", "sphere", "cone")[int(rng.integers(4))]
        stack = (b, t)
    hue0 = rng.random()
    R_place = (0.12 + 0.075 * math.sqrt(max(objects, 1))) * (0.8 if occlusion else 1.0)
    canon = []
    for i, shape in enumerate(kinds):
        dims = _draw_dims(shape, rng)
        yaw = rng.uniform(0, 2 * math.pi)
        hue = (hue0 + i * 0.618034) % 1.0
        color = _hsv_to_rgb(hue, rng.uniform(0.45, 0.9), rng.uniform(0.55, 0.95))
        m = _primitive(shape, dims)
        Rz = m.get_rotation_matrix_from_xyz((0.0, 0.0, yaw))
        m.rotate(Rz, center=(0.0, 0.0, 0.0))
        V = np.asarray(m.vertices)
        r = float(np.linalg.norm(V[:, :2], axis=1).max())
        c = {"shape": shape, "dims": dims, "yaw": yaw, "color": color, "mesh": m, "r": r}
        if touching:
            rs = o3d.t.geometry.RaycastingScene()
            rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
            c["rs"] = rs
            F = np.asarray(m.triangles)
            c["samples"] = np.concatenate([V, sample_surface(V, F, 3000, rng)])
        canon.append(c)

    if stack is not None:  # shrink the top object so it rests inside the base's top face
        cb, ct = canon[stack[0]], canon[stack[1]]
        inscribed = min(cb["dims"]["x"], cb["dims"]["y"]) / 2 if cb["shape"] == "box" else cb["dims"]["radius"]
        f = min(1.0, 0.8 * inscribed / ct["r"])
        if f < 1.0:
            ct["mesh"].scale(f, center=(0.0, 0.0, 0.0))
            ct["dims"] = {k: v * f for k, v in ct["dims"].items()}
            ct["r"] *= f
        ct["z"] = float(np.asarray(cb["mesh"].vertices)[:, 2].max()) + _CONTACT_MARGIN
        room = max(0.8 * inscribed - ct["r"], 0.0)
        ct["offset"] = rng.uniform(-1, 1, size=2) * room / math.sqrt(2)

    # --- placement: rejection sampling of non-overlapping footprints (+ contacts)
    n_touch = max(1, objects // 3) if touching and objects >= 2 else 0
    touch_slots = set()
    if n_touch:
        cand = [i for i in rng.permutation(np.arange(1, objects)) if stack is None or i != stack[1]]
        touch_slots = {int(x) for x in cand[:n_touch]}
    placed = []
    touches: dict[int, list[int]] = {i: [] for i in range(objects)}
    for i, c in enumerate(canon):
        c["index"] = i
        c.setdefault("z", 0.0)
        if stack is not None and i == stack[1]:
            continue  # placed on its base below
        xy = None
        if i in touch_slots and placed:
            anchors = rng.permutation(len(placed))
            for a in anchors:
                others = [p for k, p in enumerate(placed) if k != a]
                xy = _place_touching(c, placed[a], rng, others, R_place)
                if xy is not None:
                    ia = placed[a]["index"]
                    touches[i].append(ia)
                    touches[ia].append(i)
                    break
        tries = 0
        while xy is None:
            tries += 1
            rad = R_place * (1.0 + 0.05 * (tries // 200))
            lim = max(rad - c["r"], 0.0)
            p = rng.uniform(-lim, lim, size=2)
            if np.linalg.norm(p) > lim:
                continue
            if all(np.linalg.norm(p - q["xy"]) >= q["r"] + c["r"] + _GAP for q in placed):
                xy = p
        c["xy"] = np.asarray(xy, dtype=np.float64)
        placed.append(c)
    if stack is not None:
        cb, ct = canon[stack[0]], canon[stack[1]]
        ct["xy"] = cb["xy"] + ct["offset"]
        touches[stack[0]].append(stack[1])
        touches[stack[1]].append(stack[0])
        placed.append(ct)
    placed.sort(key=lambda c: c["index"])

    objs: list[SynthObject] = []
    meshes: dict[int, object] = {}
    for i, c in enumerate(placed):
        T = np.eye(4)
        T[:3, :3] = o3d.geometry.get_rotation_matrix_from_xyz((0.0, 0.0, c["yaw"]))
        T[:3, 3] = [c["xy"][0], c["xy"][1], c["z"]]
        m = o3d.geometry.TriangleMesh(c["mesh"])
        m.translate((c["xy"][0], c["xy"][1], c["z"]))
        m.compute_vertex_normals()
        m.paint_uniform_color(c["color"])
        oid = i + 1
        meshes[oid] = m
        objs.append(
            SynthObject(oid, c["shape"], c["dims"], c["color"], T, c["shape"] in THIN_SHAPES, sorted(t + 1 for t in touches[i]))
        )
    extent = max([np.linalg.norm(c["xy"]) + c["r"] for c in placed], default=0.2)
    hx = hy = float(max(extent + 0.25, 0.45))
    table = {
        "top_z": 0.0,
        "half_extent": [hx, hy],
        "thickness": 0.03,
        "floor_z": -0.75 if floor else None,
        "color": [0.72, 0.58, 0.42],
        "floor_color": [0.55, 0.55, 0.52],
    }

    # --- cameras on a ring
    K = intrinsics_from_fov((H, W), fov)
    vfov = 2 * math.atan((H / 2.0) / K[1, 1])
    hfov = math.radians(fov)
    allv = np.concatenate([np.asarray(m.vertices) for m in meshes.values()]) if meshes else np.zeros((1, 3))
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    target0 = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.4 * max(hi[2], 0.05)])
    dist0 = (extent + 0.05) / math.tan(0.5 * min(hfov, vfov))
    margin = 0.04  # keep every object at least 4% of the image size from the border
    az0 = rng.uniform(0, 2 * math.pi)
    Ks, Ts = [], []
    for k in range(views):
        az = az0 + 2 * math.pi * k / views + rng.uniform(-0.25, 0.25) * (2 * math.pi / views)
        el = math.radians(rng.uniform(*elevation))
        target = target0 + np.array([*rng.uniform(-0.02, 0.02, 2), 0.0])
        back = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])

        def fits(dist: float) -> bool:
            T = look_at(target + dist * back, target)
            pc = allv @ T[:3, :3].T + T[:3, 3]
            if np.any(pc[:, 2] <= 0.05):
                return False
            uv = pc[:, :2] / pc[:, 2:3] * K[0, 0] + K[:2, 2]
            return bool(
                np.all((uv[:, 0] >= margin * W) & (uv[:, 0] <= (1 - margin) * W - 1)
                       & (uv[:, 1] >= margin * H) & (uv[:, 1] <= (1 - margin) * H - 1))
            )

        # tightest distance that frames all objects (bisection), then a random zoom-out
        d_lo, d_hi = 0.05 * dist0, 2.0 * dist0
        while not fits(d_hi) and d_hi < 100 * dist0:
            d_hi *= 1.5
        for _ in range(20):
            mid = 0.5 * (d_lo + d_hi)
            d_lo, d_hi = (d_lo, mid) if fits(mid) else (mid, d_hi)
        dist = d_hi * rng.uniform(1.0, 1.2)
        Ks.append(K.copy())
        Ts.append(look_at(target + dist * back, target))
    cams = Cameras(np.stack(Ks), np.stack(Ts), np.tile([H, W], (views, 1)))

    # --- render
    renderer = _Renderer(meshes, objs, table, shadows)
    it = range(views)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="render", unit="view")
    rgbs, depths, labels = [], [], []
    for k in it:
        out = renderer.render(cams.K[k], cams.cam_from_world[k], (H, W))
        rgbs.append(out["rgb"])
        depths.append(out["depth"])
        labels.append(out["labels"])
    depth_clean = np.stack(depths).astype(np.float32)
    depth = depth_clean.copy()
    valid = depth > 0
    if depth_noise > 0:
        noise = rng.normal(0.0, depth_noise, size=depth.shape).astype(np.float32)
        if depth_noise_model == "quadratic":
            noise *= depth * depth
        depth = np.where(valid, np.maximum(depth + noise, 1e-3), 0.0).astype(np.float32)
    if depth_dropout > 0:
        drop = rng.random(depth.shape) < depth_dropout
        depth[drop & valid] = 0.0
    images = []
    for rgb in rgbs:
        x = rgb * 255.0
        if color_noise > 0:
            x = x + rng.normal(0.0, color_noise, size=x.shape)
        images.append(np.clip(np.round(x), 0, 255).astype(np.uint8))

    geom = Geometry(depth, cams, confidence=np.ones_like(depth), metric=True, source="synthetic")
    frames = Frames(images, [f"{k:06d}" for k in range(views)])
    scene = Scene(frames, geom, labels, labels_consistent=True, layout="synthetic", meta={"synth": params})
    return SynthScene(scene, meshes, objs, table, depth_clean, params)


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------


def degrade_masks(labels: Sequence[np.ndarray], seed: int, drop: float = 0.1, radius: int = 3) -> Tracks:
    """Imperfect masks from label maps, as a segmenter makes them: consistent ``Tracks`` where
    each (object, view) mask is dropped with probability ``drop``, else dilated or eroded by
    1..``radius`` px (uniform over the sign and the radius, square kernel), each mask on its own
    (dilated masks may overlap). Deterministic in ``seed`` (two draws per object-view)."""
    import cv2

    rng = np.random.default_rng(seed * 1000 + 7)
    ids = np.unique(np.concatenate([np.unique(m) for m in labels]))
    ids = ids[ids > 0]
    tr = Tracks([m.shape for m in labels], ids, None, consistent=True)
    radii = np.r_[-radius:0, 1:radius + 1]
    for f, lab in enumerate(labels):
        for k, i in enumerate(ids.tolist()):
            m = (lab == i).astype(np.uint8)
            if not m.any():
                continue
            d, r = rng.random(), int(rng.choice(radii))
            if d < drop:
                continue
            ker = np.ones((2 * abs(r) + 1, 2 * abs(r) + 1), np.uint8)
            m = cv2.dilate(m, ker) if r > 0 else cv2.erode(m, ker)
            tr.set_mask(k, f, m > 0)
    return tr


def write_synth(
    synth: SynthScene,
    out_dir: str | Path,
    depth_format: str = "png",
    *,
    overwrite: bool = True,
    progress: bool | None = None,
) -> Path:
    """Write a synthetic scene in the samv3d layout plus its ground truth, atomically.

    Layout: what ``samv3d.io.save_scene`` writes (``images/``, ``depth/`` (uint16 PNG mm, or
    float32 ``.npy`` with ``depth_format="npy"``), ``labels/`` (uint16 PNG), ``cameras.json``;
    no ``conf/``: the synthetic confidence is all ones) plus
    - ``gt/objects.json``: ids, shapes, dims, colours, poses, contacts, table, parameters;
    - ``gt/meshes/<id:03d>.ply``: the object meshes in world coordinates, metres;
    - ``gt/depth_clean.npz`` (key ``depth``): noise-free depth, (N, H, W) float32 metres.
    Everything appears at ``out_dir`` only when complete. An existing non-empty folder that is
    not a samv3d scene is never replaced (``InputError``); an existing scene is replaced when
    ``overwrite``. Returns ``out_dir``.
    """
    import open3d as o3d

    from samv3d.errors import InputError
    from samv3d.atomic import atomic_dir, check_writable
    from samv3d.io.samv3d_layout import CAMERAS_FILE, write_samv3d_layout

    out_dir = Path(out_dir)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError(f"{out_dir}: exists and is not a folder; refusing to replace it with a scene")
        if any(out_dir.iterdir()):
            if not (out_dir / CAMERAS_FILE).is_file():
                raise InputError(f"{out_dir}: folder exists, is not empty and is not a samv3d scene; refusing to replace it")
            if not overwrite:
                raise InputError(f"{out_dir}: scene folder exists (pass overwrite=True to replace it)")
    check_writable(out_dir)
    with atomic_dir(out_dir) as tmp:
        # the synthetic confidence is all ones: not worth a conf/ file per frame
        geom = synth.scene.geometry
        lean = synth.scene.replace(geometry=Geometry(geom.depth, geom.cameras, None, geom.points, geom.metric, geom.source))
        write_samv3d_layout(lean, tmp, depth_format=depth_format, progress=progress)
        gt = tmp / "gt"
        (gt / "meshes").mkdir(parents=True, exist_ok=True)
        for oid, m in synth.meshes.items():
            fn = gt / "meshes" / f"{oid:03d}.ply"
            if not o3d.io.write_triangle_mesh(str(fn), m, write_ascii=False):
                raise OSError(f"could not write {fn}")
        with open(gt / "depth_clean.npz", "wb") as fh:
            np.savez_compressed(fh, depth=synth.depth_clean)
        doc = {
            "generator": "samv3d.synth.make_scene",
            "params": synth.params,
            "conventions": "world z-up, table top z=0, metres; OpenCV camera-from-world; label 0 = table/floor/background",
            "object_ids": [int(i) for i in synth.object_ids],
            "table": synth.table,
            "objects": [dict(o.to_json(), mesh=f"gt/meshes/{o.id:03d}.ply") for o in synth.objects],
        }
        (gt / "objects.json").write_text(json.dumps(doc, indent=1))
    return out_dir


def load_gt(scene_dir: str | Path) -> dict:
    """Read ``gt/objects.json`` and the GT meshes of a folder written by :func:`write_synth`.

    Returns ``{"objects": [...json dicts...], "table": {...}, "params": {...},
    "meshes": {id: open3d.geometry.TriangleMesh}, "depth_clean": (N, H, W) float32 or None}``.
    """
    import open3d as o3d

    from samv3d.errors import InputError

    root = Path(scene_dir)
    fn = root / "gt" / "objects.json"
    if not fn.is_file():
        raise InputError(f"{fn}: no ground truth (not written by samv3d synth)")
    try:
        doc = json.loads(fn.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{fn}: cannot read ground truth ({e})") from e
    meshes = {}
    for o in doc.get("objects", []):
        mf = root / o["mesh"]
        m = o3d.io.read_triangle_mesh(str(mf))
        if len(m.triangles) == 0:
            raise InputError(f"{mf}: missing or empty ground-truth mesh")
        meshes[int(o["id"])] = m
    dc = root / "gt" / "depth_clean.npz"
    doc["meshes"] = meshes
    doc["depth_clean"] = None
    if dc.is_file():
        with np.load(dc) as z:
            doc["depth_clean"] = z["depth"]
    return doc
