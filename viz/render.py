"""Offscreen pictures of instance maps, with no display and no GPU: the facade over the three
renderers and the colour policy.

- :func:`render_instance_map` / :func:`render_views`: an instance map from one / several camera
  entries, through one of three renderers that draw the same picture conventions (pinhole
  camera model, integer pixel centres, palette colours, black background):

  - ``"points"`` (default): :func:`viz.splat.render_points`, the z-buffered numpy splatter;
  - ``"mesh"``: :func:`viz.raycast.render_meshes`, ray casting with Open3D's
    ``RaycastingScene`` (CPU, no GL);
  - ``"open3d"``: :func:`viz.offscreen.render_points_open3d`, Open3D's ``OffscreenRenderer`` in a
    time-limited subprocess (optional: :class:`RendererUnavailable` where it cannot start).

- :func:`point_colors`: the colour of each point for a ``color`` mode (:data:`COLOR_MODES`).

The renderers' own functions are re-exported here. Conventions: OpenCV camera-from-world,
``K`` in pixels, integer pixel centres, sizes (H, W), depth = z along the optical axis (0 in the
depth image = nothing rendered).
"""

from __future__ import annotations

from typing import Mapping, Protocol, Sequence

import numpy as np

from samv3d.scene import Cameras
from viz.camera import OrthoCamera
from viz.colors import UNASSIGNED, id_colors, scalar_colors
from viz.offscreen import render_points_open3d, render_points_open3d_views
from viz.raycast import render_meshes
from viz.render_common import Render, RendererUnavailable
from viz.splat import (EDGE_VOXELS, MIN_FOOTPRINT_PX, SEE_THROUGH_VOXELS, close_holes, fill_pinholes, render_points, shade,
                       splat, trim_edges)

__all__ = [
    "Render",
    "RendererUnavailable",
    "splat",
    "fill_pinholes",
    "close_holes",
    "trim_edges",
    "render_points",
    "render_meshes",
    "render_points_open3d",
    "render_points_open3d_views",
    "shade",
    "point_colors",
    "render_instance_map",
    "render_views",
    "RenderableMap",
    "ScoredObject",
    "COLOR_MODES",
    "SEE_THROUGH_VOXELS",
    "EDGE_VOXELS",
    "MIN_FOOTPRINT_PX",
]

COLOR_MODES = ("instance", "rgb", "consistency", "confidence")


# ------------------------------------------------------------------------------------------------
# instance maps
# ------------------------------------------------------------------------------------------------


class ScoredObject(Protocol):
    """What :func:`point_colors` reads of an object (``mapping.instance_map.ObjectInstance``)."""

    id: int
    score: float


class RenderableMap(Protocol):
    """What the facade reads of an instance map (``mapping.instance_map.InstanceMap`` is one).

    ``xyz`` (M, 3) float, ``rgb`` (M, 3) uint8, ``instance`` (M,) int (-1 unassigned), ``score``
    (M,) float, ``objects``, ``voxel_size`` (None: no voxel footprints), ``cameras`` (the input
    cameras or None) and ``point_attrs`` (``{"conf": (M,) float}`` when it has depth confidence).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    instance: np.ndarray
    score: np.ndarray
    objects: Sequence[ScoredObject]
    voxel_size: float | None
    cameras: Cameras | None
    point_attrs: dict


def fusion_scores(imap: RenderableMap) -> dict[int, float]:
    """``{id: score}`` of each object's own (fusion) score, where finite."""
    return {int(o.id): float(o.score) for o in imap.objects if o.score is not None and np.isfinite(float(o.score))}


def point_colors(imap: RenderableMap, color: str = "instance", scores: Mapping[int, float] | None = None) -> np.ndarray:
    """(M, 3) uint8 colours of an instance map's points.

    ``color``: "instance" (palette, grey unassigned), "rgb" (the points' own colours),
    "consistency" (viridis of each object's score in [0, 1] from ``scores``, ``{id: score}``
    prepared by the caller, e.g. from the consistency report; default :func:`fusion_scores`;
    grey unassigned or unscored) or "confidence" (viridis, min..max, of the per-point depth
    confidence ``point_attrs["conf"]`` when the map has it, else of the per-point ``score``).
    """
    inst = np.asarray(imap.instance)
    if color == "instance":
        return id_colors(inst)
    if color == "rgb":
        rgb = np.asarray(imap.rgb)
        if rgb.dtype != np.uint8:
            raise ValueError(f"instance map rgb must be uint8, got {rgb.dtype}")
        return rgb
    if color == "consistency":
        scores = fusion_scores(imap) if scores is None else {int(k): float(v) for k, v in scores.items()}
        vals = np.full(len(inst), np.nan)
        if scores:
            keys = np.array(sorted(scores), dtype=np.int64)
            sv = np.array([scores[k] for k in keys])
            pos = np.clip(np.searchsorted(keys, inst), 0, len(keys) - 1)
            hit = keys[pos] == inst
            vals[hit] = sv[pos[hit]]
        return scalar_colors(vals, 0.0, 1.0)
    if color == "confidence":
        conf = (getattr(imap, "point_attrs", None) or {}).get("conf")
        vals = np.asarray(imap.score if conf is None else conf, dtype=np.float64)
        return scalar_colors(vals)
    raise ValueError(f"color must be one of {COLOR_MODES}, got {color!r}")


def render_views(imap: RenderableMap, camera: Cameras | OrthoCamera, frames: Sequence[int] | None = None, **kw) -> list[Render]:
    """:func:`render_instance_map` for several camera entries (default all); the "open3d"
    backend renders them in one child process with one renderer."""
    if frames is None:
        frames = range(len(camera)) if isinstance(camera, Cameras) else [0]
    frames = [int(f) for f in frames]
    if kw.get("backend") == "open3d":
        return _open3d_views(imap, camera, frames, **{k: v for k, v in kw.items() if k != "backend"}) if frames else []
    return [render_instance_map(imap, camera, f, **kw) for f in frames]


def _open3d_views(imap: RenderableMap, camera, frames: list[int], color: str = "instance", size=None, mode: str = "flat",
                  point_size: int | None = None, meshes=None, scores=None, timeout: float = 120.0,
                  splat_scale: float = 1.0, edge_trim: bool = True) -> list[Render]:
    """The "open3d" backend of :func:`render_views` (``mode``, ``meshes`` and ``edge_trim`` do not
    apply to it)."""
    vs = None if point_size else getattr(imap, "voxel_size", None)
    o3d_kw = dict(size=size, point_size=point_size or 3, timeout=timeout, voxel_size=vs, splat_scale=splat_scale)
    if color != "instance":
        # colours other than the palette do not decode to ids: ``ids`` is then -1/0 only
        return render_points_open3d_views(imap.xyz, camera, frames, colors=point_colors(imap, color, scores), **o3d_kw)
    inst = np.asarray(imap.instance).astype(np.int32)
    return render_points_open3d_views(imap.xyz, camera, frames, ids=inst, **o3d_kw)


def render_instance_map(
    imap: RenderableMap,
    camera: Cameras | OrthoCamera | None = None,
    frame: int = 0,
    color: str = "instance",
    size: tuple[int, int] | None = None,
    mode: str = "flat",
    point_size: int | None = None,
    backend: str = "points",
    meshes: dict | None = None,
    scores: Mapping[int, float] | None = None,
    timeout: float = 120.0,
    splat_scale: float = 1.0,
    edge_trim: bool = True,
    colors: np.ndarray | None = None,
    only: np.ndarray | None = None,
) -> Render:
    """Render an instance map (:class:`RenderableMap`) from one camera entry.

    Parameters
    ----------
    camera : Cameras / OrthoCamera; default the map's own input cameras (``imap.cameras``)
    frame : camera entry (several: :func:`render_views`)
    color : "instance" | "rgb" | "consistency" | "confidence" (see :func:`point_colors`)
    mode : "flat" (default; instance renders decode back to ids) or "shaded"
    point_size : fixed splat size in pixels (default: each point covers its voxel's projected
        square, ``imap.voxel_size``; ``splat_scale`` enlarges it)
    edge_trim : points backend with voxel footprints: trim the footprints' halo at silhouettes
        (see :func:`viz.splat.render_points`)
    backend : "points" (numpy splatter), "mesh" (RaycastingScene over ``meshes``, a dict
        id -> mesh; unassigned points are not drawn) or "open3d" (OffscreenRenderer subprocess)
    scores : ``{id: score}`` for ``color="consistency"`` (see :func:`point_colors`)
    colors : points backend: the (M, 3) uint8 ``point_colors(imap, color, scores)``, when the
        caller computed them once for many views
    only : points backend: (M,) bool, render only these points (as the map of just those
        points would render with ``colors[only]``, bit for bit; see :func:`viz.splat.render_points`)

    Returns
    -------
    :class:`Render`; ``ids`` is the instance id image whatever ``color`` is (except on the
    "open3d" backend, which decodes ids from the palette and so has them only for "instance").
    """
    if camera is None:
        camera = getattr(imap, "cameras", None)
        if camera is None:
            raise ValueError("render_instance_map: the map has no cameras; pass camera=")
    if np.ndim(frame) != 0:
        raise TypeError("render_instance_map renders one camera entry; use render_views for several")
    inst = np.asarray(imap.instance).astype(np.int32)
    if backend == "points":
        cols = point_colors(imap, color, scores) if colors is None else colors
        return render_points(
            imap.xyz, camera, frame, colors=cols, ids=inst, size=size, point_size=point_size,
            voxel_size=None if point_size else getattr(imap, "voxel_size", None), mode=mode,
            splat_scale=splat_scale, edge_trim=edge_trim, only=only,
        )
    if only is not None:
        raise ValueError(f"render_instance_map: only= is for the points backend, not {backend!r}")
    if backend == "mesh":
        if not meshes:
            raise ValueError("render_instance_map(backend='mesh') needs meshes={id: mesh}")
        mids = np.array(sorted(int(k) for k in meshes), dtype=np.int64)
        if color == "instance":
            cols = id_colors(mids)
        else:
            # each mesh takes the median colour of its object's points
            pc = point_colors(imap, color, scores)
            cols = np.array([np.median(pc[inst == i], axis=0) if np.any(inst == i) else UNASSIGNED for i in mids]).astype(np.uint8)
        return render_meshes([meshes[int(i)] for i in mids], camera, frame, ids=mids, colors=cols, size=size, mode=mode)
    if backend == "open3d":
        return _open3d_views(imap, camera, [int(frame)], color=color, size=size, point_size=point_size, scores=scores,
                             timeout=timeout, splat_scale=splat_scale)[0]
    raise ValueError(f"backend must be 'points', 'mesh' or 'open3d', got {backend!r}")
