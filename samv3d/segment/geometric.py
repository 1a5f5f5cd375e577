"""The geometric segmenter: weight-free, multi-view consistent object masks from RGB-D alone.

The default segmenter for RGB-D input when no SAM-V weights are present. Built for real sensor
depth (Kinect, RealSense, iPhone LiDAR), where depth noise grows with z^2:

1. **Lift** a strided subset of every frame's valid pixels to world points through the one
   shared lifting path (``mapping.lift``), with their colour; measure each frame's depth noise
   (``sigma = a_f z^2``, ``a_f`` from the median second difference of that frame's depth).
2. **Voxel graph** (``samv3d.segment.voxel_graph``): per voxel the mean point, Lab colour, noise,
   a 3x3x3-patch PCA normal, and the 26-neighbour edges.
3. **Structure** (``samv3d.segment.structure``): normal-guided RANSAC followed by connected
   inliers gives *bounded* planar segments (floor, walls, ceiling, table tops, shelves); the
   inlier distance of each voxel comes from its measured noise, so flat things 1-4 cm tall on a
   support stay objects. Each segment gets a role (``floor``, ``wall``, ``ceiling``,
   ``horizontal_surface``, ``surface``) from its orientation and height; thin vertical parts
   reaching from the floor to a horizontal surface (table legs) become structure ``leg``.
4. **Objects** (``samv3d.segment.objects``): the rest is over-segmented into atoms (edges cut at
   concave creases and colour changes) and atoms are merged across convex or smooth,
   same-coloured joins, so touching objects come apart along the concave crease or colour
   boundary between them.
5. **Masks**: every frame's own full-resolution pixels are looked up in the voxels, so each mask
   respects that frame's depth (occluded parts never reach a mask). The result is a ``Tracks``
   with consistent ids: objects first (largest first), then structure segments;
   ``tracks.meta["kinds"]`` maps each id to ``{"kind": "object"|"structure", "role": ...}`` and
   the pipeline records it on the fused map (``ObjectInstance.kind``).

Caps are never silent: when ``max_objects`` drops objects it is logged as a warning and recorded
in ``tracks.meta["capped"]``.

Conventions: world coordinates of the input ``Geometry`` (OpenCV camera-from-world); metres when
``Geometry.metric``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from samv3d.scene import Cameras, Geometry, Tracks
from samv3d.segment.voxel_graph import voxel_components  # noqa: F401  (public here too)

log = logging.getLogger(__name__)

__all__ = ["GeometricConfig", "GeometricSegmenter", "segment_geometric", "voxel_components", "frame_noise"]

@dataclass(frozen=True)
class GeometricConfig:
    """Parameters of the geometric segmenter (config-file ``[segment]`` keys have these names).

    Attributes
    ----------
    voxel_size : float or None
        Voxel edge (scene units). None: 1 cm for metric geometry, else the scene's bounding-box
        diagonal / 300.
    noise_k : float
        Inlier distance of a support plane = ``noise_k * sigma / sqrt(n) + plane_slack``, with
        ``sigma`` the measured depth-noise std of a voxel's ``n`` points.
    plane_slack : float or None
        Added to every inlier distance (pose misregistration between frames, surface waviness).
        None: 0.4 voxel.
    min_noise : float
        Lower bound of the per-frame noise coefficient ``a_f`` (metres at 1 m; sigma = a_f z^2).
    plane_normal_deg : float
        Normal agreement required of plane inliers (sign-agnostic).
    max_planes : int
        At most this many structure segments.
    min_support_extent : float
        A planar patch is structure when its second in-plane std is at least this (metres;
        0.15 m: a patch about half a metre wide) ...
    min_support_area : float
        ... and its area at least this (m^2). Smaller flat patches (box tops, books) stay objects.
    near_share : float
        Voxels within ``near_share`` x their inlier distance of a plane are inliers whatever their
        normal; farther ones (up to the inlier distance) need a normal within
        ``plane_normal_deg`` of the plane's.
    grow_steps : int
        Rings of voxels joined to an accepted support across convex edges (a rounded table rim; 0: off,
        as at Kinect noise they also take the bottom band of objects standing on it).
    color_release : float
        Parts of a structure segment whose colour differs from the segment's median by more than
        this (CIE Lab, lightness half-weighted) and that form patches of at least
        ``min_cluster_voxels`` are given back to the objects (a magazine on a table). 0: off.
    rim_rings : int
        Rings of structure voxels at an object's foot that go to the object when their colour is
        the object's (within ``color_merge``) and not the structure's (beyond ``color_release``):
        a box's bottom centimetre inside a table's noise band (``structure.release_rims``). 0: off.
    support_band : float
        Atoms of the over-segmentation that continue a support (at least 60 % of their voxels
        within ``support_band`` x the local rms of the support's *local* surface, fitted over
        about half a metre, with the support's orientation and colour) join it: a real desk bends
        and is registered to a centimetre, so its far parts leave the global plane's band.
        0: off.
    concave_tol, color_tol : float
        Over-segmentation: an edge is cut at a concave join beyond ``concave_tol`` (convexity of
        unit normals along the unit edge direction) or a colour change beyond ``color_tol``
        (CIE Lab, lightness half-weighted).
    fh_k, color_scale : float
        Over-segmentation by Felzenszwalb-Huttenlocher over the voxel edges: edge weight
        ``1 - n_i . n_j`` (squared on convex joins) ``+ colour distance / color_scale``; ``fh_k``
        is the scale of the components (larger: fewer, bigger atoms).
    convex_merge, concave_share, color_merge : float
        Atoms merge across a boundary whose mean convexity exceeds ``convex_merge``, or whose
        concave share is below ``concave_share`` when their mean colours agree within
        ``color_merge``.
    use_color : bool
        Use the frames' colours (when given). False: geometry only.
    min_cluster_voxels : int
        Objects with fewer voxels are dropped.
    min_object_voxels : int
        Fragments (objects of fewer voxels) touching a larger object join the neighbour they
        share most boundary with (colour-weighted), so a cupboard or a far shelf is not confetti of
        hundreds of ids; small objects touching no larger one (a mug on a table) stay. 0: off.
    dust_radius : float
        Islands of 4 to ``min_cluster_voxels`` - 1 voxels join the nearest object of their colour
        (within ``color_merge``) whose voxels come within this many voxels, instead of being
        dropped: a face one view sees at a grazing angle scatters off the rest of its object
        (``objects.adopt_dust``; with colour only: without it nothing says whose island it is). 0: off.
    max_objects : int
        Keep at most this many objects (largest first); when it bites it is logged and recorded
        in ``meta["capped"]``. 0: no limit.
    stride : int or None
        Lift every ``stride``-th pixel (per axis) for the voxel graph; masks are still produced
        at full resolution. None: the smallest stride that lifts at most ``max_points`` pixels.
    max_points : int
        Budget of lifted pixels when ``stride`` is None.
    structure : bool
        Find and keep structure (floor, walls, tables) as ``kind="structure"`` tracks. False:
        no structure is removed; everything is segmented as objects.
    keep_structure : bool
        Emit the structure segments as tracks (else they are only removed).
    seed : int
        RANSAC seed (results are deterministic for a seed).
    """

    voxel_size: float | None = None
    noise_k: float = 2.5
    plane_slack: float | None = None
    min_noise: float = 5e-4
    plane_normal_deg: float = 25.0
    max_planes: int = 12
    min_support_extent: float = 0.15
    min_support_area: float = 0.08
    near_share: float = 0.5
    grow_steps: int = 0
    color_release: float = 22.0
    rim_rings: int = 2
    dust_radius: float = 8.0
    support_band: float = 3.0
    concave_tol: float = 0.2
    color_tol: float = 18.0
    fh_k: float = 0.5
    color_scale: float = 40.0
    convex_merge: float = 0.15
    concave_share: float = 0.25
    color_merge: float = 12.0
    use_color: bool = True
    min_cluster_voxels: int = 30
    min_object_voxels: int = 200
    max_objects: int = 1000
    stride: int | None = None
    max_points: int = 1_200_000
    structure: bool = True
    keep_structure: bool = True
    seed: int = 0

    @classmethod
    def from_dict(cls, d: Mapping) -> "GeometricConfig":
        """Build from a dict; unknown keys raise ``ValueError`` naming them."""
        from samv3d.config import config_from_dict

        return config_from_dict(cls, d, "geometric-segmenter options")


def frame_noise(depth: np.ndarray, floor: float = 0.0) -> float:
    """Depth-noise coefficient ``a`` of one depth map (``sigma(z) = a z^2``, metres at 1 m).

    Robust: the median of ``|d[u-1] - 2 d[u] + d[u+1]| / z^2`` over valid triples of every 2nd
    row, divided by ``0.6745 sqrt(6)`` (the second difference of independent noise has std
    ``sqrt(6) sigma``); smooth surfaces and depth steps barely move the median. At least ``floor``.
    """
    d = np.asarray(depth, np.float32)[::2]
    v = np.isfinite(d) & (d > 0)
    ok = v[:, :-2] & v[:, 1:-1] & v[:, 2:]
    if not ok.any():
        return float(floor)
    z = d[:, 1:-1][ok]
    lap = np.abs(d[:, :-2] - 2 * d[:, 1:-1] + d[:, 2:])[ok] / (z * z)
    return max(float(np.median(lap) / (0.6745 * np.sqrt(6.0))), float(floor))


def _up_and_heights(cameras: Cameras) -> tuple[np.ndarray, np.ndarray]:
    """The world up direction (unit) and the cameras' heights along it.

    A hand-held or robot camera keeps its image x axis roughly horizontal while it pans, so up is
    the direction most orthogonal to all camera x axes (least eigenvector of their scatter), signed
    like the mean image-up; when the x axes barely vary (a pure pitch, one view) or that direction
    is far from the mean image-up (the camera rolls), the mean image-up itself.
    """
    R = cameras.cam_from_world[:, :3, :3]
    up_y = -R[:, 1, :].mean(0)
    up_y /= max(np.linalg.norm(up_y), 1e-12)
    X = R[:, 0, :]
    w, v = np.linalg.eigh(X.T @ X / len(X))
    up = v[:, 0] * (1.0 if v[:, 0] @ up_y >= 0 else -1.0)
    if w[1] < 0.05 or up @ up_y < np.cos(np.radians(50.0)):
        up = up_y
    return up, cameras.centers @ up


def _legs(graph, obj: np.ndarray, seg: np.ndarray, segments: list[dict], up: np.ndarray) -> list[int]:
    """Objects that are furniture legs: thin (horizontal std < 5 cm), taller than 4x that std,
    below a horizontal surface (their top at most 8 cm above it) and within its footprint (a voxel
    of the surface within 10 cm horizontally of their axis), and reaching down to within 8 cm of
    the floor or up to within 10 cm of the surface (a leg seen only in part)."""
    floors = [s["height"] for s in segments if s.get("role") == "floor"]
    tops = [k for k, s in enumerate(segments) if s.get("role") == "horizontal_surface"]
    if not floors or not tops or obj.max(initial=-1) < 0:
        return []
    from scipy.spatial import cKDTree

    h = graph.mean @ up
    K = int(obj.max()) + 1
    sel = obj >= 0
    o = obj[sel]
    hmin = np.full(K, np.inf)
    hmax = np.full(K, -np.inf)
    np.minimum.at(hmin, o, h[sel])
    np.maximum.at(hmax, o, h[sel])
    Pp = graph.mean[sel] - np.outer(h[sel], up)  # projected on the plane orthogonal to up
    cnt = np.bincount(o, minlength=K).astype(np.float64)
    m = np.stack([np.bincount(o, weights=Pp[:, k], minlength=K) for k in range(3)], 1) / np.maximum(cnt, 1)[:, None]
    hstd = np.sqrt(np.bincount(o, weights=((Pp - m[o]) ** 2).sum(1), minlength=K) / np.maximum(cnt, 1))
    f = min(floors)
    cand = np.nonzero((cnt > 0) & (hstd < 0.05) & (hmax - hmin > 4 * hstd) & (hmax - hmin > 0.05))[0]
    legs = []
    for t in tops:
        sv = seg == t
        th = segments[t]["height"]
        Q = graph.mean[sv] - np.outer(h[sv], up)
        if len(Q) == 0 or len(cand) == 0:
            continue
        dist, _ = cKDTree(Q).query(m[cand], k=1, distance_upper_bound=0.1)
        ok = np.isfinite(dist) & (hmax[cand] < th + 0.08) & ((hmin[cand] < f + 0.08) | (hmax[cand] > th - 0.1))
        legs += [int(k) for k in cand[ok] if int(k) not in legs]
    return sorted(legs)


def _floor_from_objects(graph, obj: np.ndarray, seg: np.ndarray, segments: list[dict], up: np.ndarray, cam_h: np.ndarray,
                        min_area: float, stats: dict, level_deg: float = 20.0, band: float = 0.05) -> None:
    """Objects that are mostly floor: at least 70 % of their voxels within ``band`` (metres) of the
    median height of their level voxels (normal within ``level_deg`` of up), that band 5 x
    ``min_area`` or more, at least 0.9 m below the cameras' median height and not above a floor
    already found. The band becomes a structure ``floor`` (RANSAC can spend ``max_planes`` on a
    table seen in several layers before it gets to the floor); the rest stays an object (chair
    feet on it). ``obj``, ``seg`` and ``segments`` change in place."""
    sel = obj >= 0
    if not sel.any() or len(cam_h) == 0:
        return
    K = int(obj.max()) + 1
    o = obj[sel]
    h = graph.mean[sel] @ up
    lev = np.abs(graph.normal[sel] @ up) > np.cos(np.radians(level_deg))
    cnt = np.bincount(o, minlength=K)
    floors = [sg["height"] for sg in segments if sg.get("role") == "floor"]
    top = min(floors) + 0.1 if floors else float(np.median(cam_h)) - 0.9
    moved = 0
    vox = np.nonzero(sel)[0]
    for k in np.nonzero(cnt * graph.size**2 >= 5 * min_area)[0]:
        mk = o == k
        if not (mk & lev).any():
            continue
        med = float(np.median(h[mk & lev]))
        inb = mk & (np.abs(h - med) < band)
        if med > top or inb.sum() < 0.7 * cnt[k] or inb.sum() * graph.size**2 < 5 * min_area:
            continue
        m = vox[inb]
        seg[m] = len(segments)
        segments.append({"normal": up.tolist(), "offset": -med, "n_voxels": int(len(m)), "area": float(len(m) * graph.size**2),
                         "extent": [0.0, 0.0], "height": med, "orientation": "horizontal", "role": "floor",
                         "from_objects": True})
        obj[m] = -1
        moved += 1
    if moved:
        stats["floor_from_objects"] = moved
        sel = obj >= 0
        obj[sel] = np.unique(obj[sel], return_inverse=True)[1].reshape(-1)


def segment_geometric(
    geometry: Geometry,
    config: GeometricConfig = GeometricConfig(),
    progress: bool = False,
    lift_config=None,
    images: Sequence[np.ndarray] | None = None,
) -> Tracks:
    """Segment objects and structure from depth, cameras and (optionally) colour; see the module
    docstring.

    Parameters
    ----------
    geometry : Geometry (N depth maps with cameras)
    config : GeometricConfig
    images : N (H, W, 3) uint8 RGB images, optional (colour evidence; ``scene.frames.images``)

    Returns
    -------
    Tracks with ids 1..K objects (largest first) then K+1.. structure segments, consistent
    across views; ``meta`` holds ``kinds`` (id -> {"kind", "role"}), the structure segments,
    the per-frame noise coefficients, voxel size, object sizes and any cap that bit.

    Conventions: world frame of ``geometry``; integer pixel centres.
    """
    import time

    t0 = time.perf_counter()
    n, H, W = geometry.depth.shape
    if not geometry.valid().any():
        raise ValueError("geometric segmenter: geometry has no valid depth")
    if images is not None and (len(images) != n or any(np.asarray(im).shape[:2] != (H, W) for im in images)):
        images = None  # colour at another resolution than the depth: geometry only
    use_color = config.use_color and images is not None
    graph, noise, s, lo, vs = _voxel_graph(geometry, config, images if use_color else None, lift_config)  # 1.-2.
    t_graph = time.perf_counter()
    seg, segments, up = _structure(graph, geometry, config, use_color, vs)  # 3.
    t_struct = time.perf_counter()
    stats: dict = {}
    obj = _objects(graph, seg, segments, up, config, use_color, vs, stats)  # 4.
    _floor_from_objects(graph, obj, seg, segments, up, geometry.cameras.centers @ up, config.min_support_area, stats)
    ids = _assign_ids(obj, seg, segments, config)
    t_obj = time.perf_counter()
    tracks = _frame_masks(geometry, graph, ids, noise, s, lo, vs, progress)  # 5.
    t_end = time.perf_counter()
    tracks.meta.update(
        {
            "segmenter": "geometric",
            "voxel_size": float(vs),
            "stride": int(s),
            "n_voxels": int(len(graph)),
            "frame_noise": [float(a) for a in noise],
            "kinds": {str(k): v for k, v in ids.kinds.items()},
            "structure": segments,
            "planes": segments,
            "objects": int(ids.n_objects),
            "cluster_voxels": ids.cluster_voxels,
            "dropped_small_clusters": ids.dropped_small,
            "capped": ids.capped,
            "fragments": stats,
            "seconds": {"graph": t_graph - t0, "structure": t_struct - t_graph, "objects": t_obj - t_struct,
                        "masks": t_end - t_obj},
        }
    )
    roles = {}
    for sgm in segments:
        roles[sgm["role"]] = roles.get(sgm["role"], 0) + 1
    log.info("geometric segmenter: %d objects, %d structure segments (%s), %d fragments merged into neighbours and %d "
             "dropped as clutter (min_object_voxels = %d), clustering voxel %.4g m (not the map's), "
             "depth noise %.2g-%.2g mm at 1 m", ids.n_objects, len(segments),
             ", ".join(f"{v} {k}" for k, v in sorted(roles.items())) or "none", stats.get("fragments_merged", 0),
             stats.get("fragments_dropped", 0), config.min_object_voxels, vs, 1e3 * noise.min(), 1e3 * noise.max())
    return tracks


def _voxel_graph(geometry: Geometry, config: GeometricConfig, images, lift_config):
    """Steps 1-2: a strided subset of pixels lifted through the shared lifting code, with each
    point's depth noise (sigma = a z^2, ``a`` per frame), view direction and Lab colour, into the
    voxel graph. Returns (graph, per-frame noise coefficients, stride, grid origin, voxel size)."""
    from mapping.lift import LiftConfig, lift
    from samv3d.scene import Frames
    from samv3d.segment.voxel_graph import VoxelGraph, colmax, colmin, rgb_to_lab

    n, H, W = geometry.depth.shape
    s = int(config.stride) if config.stride else max(1, int(np.ceil(np.sqrt(n * H * W / config.max_points))))
    K = geometry.cameras.K.copy()
    K[:, :2, :] /= s  # pixel (u', v') of the strided map is pixel (s u', s v') of the full map
    d_sub = geometry.depth[:, ::s, ::s]
    cams = Cameras(K, geometry.cameras.cam_from_world, np.tile(d_sub.shape[1:], (n, 1)))
    sub = Geometry(d_sub, cams, None, None, geometry.metric, geometry.source)
    fr = Frames([np.ascontiguousarray(np.asarray(im)[::s, ::s]) for im in images]) if images is not None else None
    pts = lift(sub, None, fr, config=lift_config or LiftConfig())
    xyz = np.asarray(pts.xyz, dtype=np.float64)
    if len(xyz) == 0:
        raise ValueError("geometric segmenter: no points survived lifting")
    noise = np.array([frame_noise(geometry.depth[f], config.min_noise if geometry.metric else 0.0) for f in range(n)])
    z = np.asarray(pts.depth, np.float64)
    sigma = noise[pts.frame] * z * z
    if not geometry.metric:
        sigma = np.maximum(sigma, 1e-3 * z)
    view = geometry.cameras.centers[pts.frame] - xyz
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    lab = rgb_to_lab(pts.rgb) if images is not None else np.zeros((len(xyz), 3), np.float32)
    lo, hi = colmin(xyz), colmax(xyz)
    vs = config.voxel_size or (0.01 if geometry.metric else float(np.linalg.norm(hi - lo)) / 300.0)
    return VoxelGraph.build(xyz, lab, sigma, view, vs, origin=lo), noise, s, lo, vs


def _slack(config: GeometricConfig, vs: float) -> float:
    return config.plane_slack if config.plane_slack is not None else 0.4 * vs


def _structure(graph, geometry: Geometry, config: GeometricConfig, use_color: bool, vs: float):
    """Step 3: bounded planar structure segments with roles. Returns (per-voxel segment index or
    -1, segments, up direction)."""
    from samv3d.segment.structure import find_structure, guess_roles, release_by_color, snap_up

    up, cam_h = _up_and_heights(geometry.cameras)
    if not config.structure:
        return np.full(len(graph), -1, np.int64), [], up
    scale = 1.0 if geometry.metric else vs / 0.01
    rng = np.random.default_rng(config.seed)
    seg, segments = find_structure(
        graph, rng, max_planes=config.max_planes, k_sigma=config.noise_k, slack=_slack(config, vs),
        normal_deg=config.plane_normal_deg, min_extent=config.min_support_extent * scale,
        min_area=config.min_support_area * scale**2, grow_steps=config.grow_steps, near_share=config.near_share,
    )
    if use_color and config.color_release > 0:
        release_by_color(graph, seg, segments, config.min_cluster_voxels, config.color_release)
    up = snap_up(segments, up)  # the largest near-horizontal segment's normal
    guess_roles(segments, graph, seg, up, geometry.cameras.centers @ up)
    return seg, segments, up


def _objects(graph, seg, segments, up, config: GeometricConfig, use_color: bool, vs: float, stats: dict) -> np.ndarray:
    """Step 4: objects over the non-structure voxels (FH + convexity / colour merging), loose
    fragments of structure given back to it, legs under horizontal surfaces moved to structure
    (``seg`` and ``segments`` are updated in place). Returns per-voxel object index or -1."""
    from samv3d.segment.objects import segment_objects
    from samv3d.segment.structure import absorb_atoms, absorb_fragments, inlier_threshold, local_support

    color = {"color_tol": config.color_tol, "color_merge": config.color_merge} if use_color else \
        {"color_tol": np.inf, "color_merge": np.inf}
    scale = 1.0 if vs == 0.01 else vs / 0.01
    supports = [(k, *local_support(graph, seg, k, sg, cell=0.08 * scale, floor=0.002 * scale))
                for k, sg in enumerate(segments) if config.support_band > 0 and "offset" in sg]

    def absorb(voxels, atom):
        gone = absorb_atoms(graph, seg, segments, voxels, atom, supports, band=config.support_band,
                            color_delta=config.color_release if use_color else np.inf)
        stats["atoms_to_structure"] = int(gone.sum())
        return gone

    obj = segment_objects(
        graph, seg < 0, concave_tol=config.concave_tol, convex_merge=config.convex_merge,
        concave_share=config.concave_share, fh_k=config.fh_k, color_scale=config.color_scale, **color,
        atom_filter=absorb if supports else None,
    )
    if segments:
        thr = inlier_threshold(graph, config.noise_k, _slack(config, vs))
        absorb_fragments(graph, seg, segments, obj, thr, color_delta=config.color_release if use_color else np.inf)
    for k in _legs(graph, obj, seg, segments, up):
        m = obj == k
        seg[m] = len(segments)
        segments.append({"normal": up.tolist(), "offset": 0.0, "n_voxels": int(m.sum()), "area": 0.0,
                         "extent": [0.0, 0.0], "height": float(np.median(graph.mean[m] @ up)), "orientation": "vertical",
                         "role": "leg"})
        obj[m] = -1
    if config.min_object_voxels > 0:
        from samv3d.segment.objects import merge_small

        n_before = int(obj.max()) + 1
        raised = None
        if supports:  # standing on a support: above its local surface beyond its noise band
            raised = np.full(len(graph), np.nan)
            for _, e, sd in supports:
                r = np.where(np.isfinite(e), (e > config.support_band * np.nan_to_num(sd)).astype(np.float64), np.nan)
                raised = np.fmax(raised, r)
        obj, dropped = merge_small(graph, obj, config.min_object_voxels, raised=raised)
        stats["fragments_dropped"] = dropped
        stats["fragments_merged"] = n_before - dropped - (int(obj.max()) + 1)
    if config.dust_radius > 0 and use_color and config.min_cluster_voxels > 1:  # colour is the evidence
        from samv3d.segment.objects import adopt_dust

        stats["dust_adopted"] = adopt_dust(graph, obj, config.min_cluster_voxels, config.dust_radius,
                                           color_delta=config.color_merge)
    if segments and use_color and config.rim_rings > 0:
        from samv3d.segment.structure import release_rims

        stats["rim_voxels_to_objects"] = release_rims(graph, seg, segments, obj, rings=config.rim_rings,
                                                      object_delta=config.color_merge, structure_delta=config.color_release)
    return obj


@dataclass
class _Ids:
    """Map ids of the voxels: objects 1..n_objects (largest first), then structure segments."""

    voxel_id: np.ndarray  # (V,) int64, 0 = none
    kinds: dict
    n_objects: int
    n_structure: int
    cluster_voxels: list
    dropped_small: int
    capped: dict | None


def _assign_ids(obj: np.ndarray, seg: np.ndarray, segments: list, config: GeometricConfig) -> _Ids:
    """Objects ordered by size, those under ``min_cluster_voxels`` dropped and the ``max_objects``
    cap applied (printed when it bites); structure segments numbered after them (``segments``
    get their ``id``)."""
    K_all = int(obj.max()) + 1 if (obj >= 0).any() else 0
    sizes = np.bincount(obj[obj >= 0], minlength=K_all) if K_all else np.zeros(0, np.int64)
    order = np.argsort(-sizes, kind="stable")
    order = order[sizes[order] >= config.min_cluster_voxels]
    capped = None
    if config.max_objects and len(order) > config.max_objects:
        capped = {"max_objects": int(config.max_objects), "found": int(len(order)),
                  "dropped_voxels": int(sizes[order[config.max_objects:]].sum())}
        log.warning("geometric segmenter: %d objects found, keeping the largest %d (max_objects; raise it with "
                    "[segment] max_objects = N, 0 = no limit)", len(order), config.max_objects)
        order = order[: config.max_objects]
    n_obj = len(order)
    voxel_id = np.zeros(len(obj), np.int64)
    comp_to_id = np.zeros(max(K_all, 1), np.int64)
    comp_to_id[order] = np.arange(1, n_obj + 1)
    has = obj >= 0
    voxel_id[has] = comp_to_id[obj[has]]
    kinds = {int(i): {"kind": "object", "role": None} for i in range(1, n_obj + 1)}
    n_struct = 0
    if config.keep_structure:
        for k, sgm in enumerate(segments):
            tid = n_obj + 1 + k
            voxel_id[seg == k] = tid
            kinds[tid] = {"kind": "structure", "role": sgm["role"]}
            sgm["id"] = tid
            n_struct += 1
    dropped = int((sizes >= 1).sum() - len(order) - (capped["found"] - n_obj if capped else 0))
    return _Ids(voxel_id, kinds, n_obj, n_struct, sizes[order].astype(int).tolist(), dropped, capped)


def _frame_masks(geometry: Geometry, graph, ids: _Ids, noise, s: int, lo, vs: float, progress: bool,
                 kernel: bool | None = None) -> Tracks:
    """Step 5: every frame's own full-resolution pixels looked up in the voxels (its depth is the
    z-buffer); with a stride, unlifted pixels take their cell's label where the depths agree.

    ``kernel``: the compiled per-pixel look-up (``segment.kernels.frame_labels``, default where
    numba imports) or the numpy reference (same masks, bit for bit)."""
    from samv3d.scene import _Crop
    from samv3d.segment import kernels as K

    n, H, W = geometry.depth.shape
    n_obj = ids.n_objects
    all_ids = np.arange(1, n_obj + 1 + ids.n_structure)
    score = np.r_[np.ones(n_obj), np.full(ids.n_structure, 0.5)].astype(np.float32)
    tracks = Tracks(np.tile([H, W], (n, 1)), all_ids, score)
    use_kernel = K.HAVE_NUMBA if kernel is None else bool(kernel)
    h = K.voxel_hash(graph.keys) if use_kernel else None
    from samv3d.camera import RayTables
    from samv3d.threads import ordered_map

    tables = RayTables()
    cams = geometry.cameras
    rays = {}  # per frame, made on the calling thread (RayTables caches per intrinsics)
    for f in range(n):
        rays[f] = tables.rays(cams.K[f], H, W) if use_kernel and tuple(cams.sizes[f]) == (H, W) else None

    def crops(f: int) -> list:
        # frame f's (track index, crop) pairs in id order; the frames run on worker threads (the
        # kernel releases the GIL) and come back in frame order, so the masks are the same whatever
        # the number of threads
        if rays[f] is None:
            labels = _frame_labels_numpy(geometry, graph, ids, noise, s, lo, vs, f)
            present = np.unique(labels)
            return [(int(o) - 1, labels == o) for o in present[present > 0]]
        labels, box = K.frame_labels(geometry.depth[f], rays[f][0], rays[f][1], cams.world_from_cam[f], lo, vs, h,
                                     ids.voxel_id, s, noise[f], len(all_ids))
        out = []
        for o in np.nonzero(box[:, 1] >= 0)[0]:  # the tight crop Tracks.set_mask would store
            v0, v1, u0, u1 = (int(x) for x in box[o])
            out.append((int(o) - 1, _Crop(v0, u0, labels[v0 : v1 + 1, u0 : u1 + 1] == o)))
        return out

    done = ordered_map(crops, range(n))
    if progress:
        from tqdm import tqdm

        done = tqdm(done, total=n, desc="geometric masks", unit="frame")
    for f, pairs in enumerate(done):
        for k, c in pairs:
            if isinstance(c, _Crop):
                tracks._crops[(k, f)] = c
            else:
                tracks.set_mask(k, f, c)
    return tracks


def _frame_labels_numpy(geometry: Geometry, graph, ids: _Ids, noise, s: int, lo, vs: float, f: int) -> np.ndarray:
    """The numpy reference of ``segment.kernels.frame_labels``: frame ``f``'s (H, W) labels."""
    n, H, W = geometry.depth.shape
    pw = geometry.cameras.unproject_depth(geometry.depth[f], f).reshape(-1, 3)
    ok = np.nonzero(np.isfinite(pw[:, 0]))[0]
    fi = np.floor((pw[ok] - lo) / vs).astype(np.int64)
    inb = np.all((fi >= 0) & (fi < (1 << 20)), axis=1)
    vid = graph.lookup(np.where(inb[:, None], fi, 0))
    vid[~inb] = -1
    lab_px = np.zeros(H * W, np.int64)
    hit = vid >= 0
    lab_px[ok[hit]] = ids.voxel_id[vid[hit]]
    _ray_fill(geometry, graph, ids, f, ok[inb & ~hit], lab_px, 3 * np.float64(noise[f]), lo, vs)
    labels = lab_px.reshape(H, W)
    if s > 1:
        # pixels whose own voxel holds no lifted point (noise scatters a ray's depth over
        # several voxels): the label of the lifted pixel of their s x s cell, when its depth
        # agrees within 3 sigma (or one voxel)
        d = geometry.depth[f]
        up_l = np.repeat(np.repeat(labels[::s, ::s], s, 0), s, 1)[:H, :W]
        up_z = np.repeat(np.repeat(d[::s, ::s], s, 0), s, 1)[:H, :W]
        tol = np.maximum(3 * noise[f] * d * d, vs)
        fill = (labels == 0) & (up_l > 0) & np.isfinite(d) & (d > 0) & (np.abs(d - up_z) < tol)
        labels = np.where(fill, up_l, labels)
    return labels


def _ray_fill(geometry: Geometry, graph, ids: _Ids, f: int, px: np.ndarray, lab_px: np.ndarray, a3, lo, vs) -> None:
    """The numpy reference of ``segment.kernels._ray_probe``: pixels ``px`` (flat) whose voxel holds
    no lifted point take the label of the first voxel along their ray (half-voxel steps nearer then
    farther, within ``max(a3 z^2, vs)``), in place in ``lab_px``."""
    from samv3d import camera as _camera
    from samv3d.segment.kernels import ray_steps

    H, W = geometry.depth.shape[1:]
    z = geometry.depth[f].reshape(-1)[px].astype(np.float64)
    steps = ray_steps(z, a3, vs)
    todo = np.ones(len(px), bool)
    for k in range(1, int(steps.max(initial=0)) + 1):
        for sg in (-1, 1):
            sel = np.nonzero(todo & (steps >= k))[0]
            if not len(sel):
                continue
            zz = z[sel] + np.float64(sg * k) * (0.5 * vs)
            pw = _camera.unproject_pixels(geometry.cameras.K[f], geometry.cameras.world_from_cam[f], (H, W), px[sel], zz,
                                          dtype=np.float64)
            fi = np.floor((pw - lo) / vs)
            inb = np.all((fi >= 0) & (fi < (1 << 20)), axis=1)
            vid = graph.lookup(np.where(inb[:, None], fi, 0).astype(np.int64))
            vid[~inb] = -1
            got = vid >= 0
            lab_px[px[sel[got]]] = ids.voxel_id[vid[got]]
            todo[sel[got]] = False


class GeometricSegmenter:
    """Segmenter backend object: ``GeometricSegmenter(config).segment(geometry) -> Tracks``."""

    name = "geometric"

    def __init__(self, config: GeometricConfig = GeometricConfig()) -> None:
        self.config = config

    def segment(self, geometry: Geometry, progress: bool = False, images=None) -> Tracks:
        return segment_geometric(geometry, self.config, progress=progress, images=images)
