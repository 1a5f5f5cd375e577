"""The mapping pipeline: scene -> (geometry, tracks) -> fused instance map -> files.

``map_scene`` is what ``samv3d map`` runs once the geometry and the masks are chosen; later
stages (geometry backends, segmentation backends, meshes, renders) plug in around it.

>>> from samv3d.pipeline import map_scene
>>> m = map_scene(scene, scene.label_tracks(), "out/scene.ply")          # doctest: +SKIP
>>> m.meta["timing"]                                                     # doctest: +SKIP
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable, Mapping

from samv3d.errors import InputError
from samv3d.scene import Geometry, Scene, Tracks

__all__ = ["map_scene"]

log = logging.getLogger("samv3d")


def map_scene(
    scene: Scene,
    tracks: Tracks | None,
    out_path: str | Path | None,
    lift_cfg=None,
    fuse_cfg=None,
    geometry: Geometry | None = None,
    progress: bool = False,
    extra_files: Mapping[str, Callable[[Path], None]] | None = None,
    meta: dict | None = None,
):
    """Fuse ``tracks`` over ``scene``'s (or the given) geometry into an ``InstanceMap``.

    Parameters
    ----------
    scene : Scene
        Frames (colours, names) and, unless ``geometry`` is given, its depth + cameras.
    tracks : Tracks or None
        Multi-view masks; ``tracks.consistent`` picks the consistent-id path or per-view
        association. None maps geometry only.
    out_path : path or None
        ``scene.ply`` (writes it and ``scene.map/``) or ``scene.map``; None writes nothing.
    lift_cfg : mapping.config.LiftConfig, optional
    fuse_cfg : mapping.config.FuseConfig, optional
    geometry : Geometry, optional
        Overrides ``scene.geometry`` (e.g. from a VGGT backend).
    progress : bool
        tqdm bars.
    extra_files : dict relpath -> writer(path), optional
        Extra files written inside ``scene.map/`` in the same atomic step.
    meta : dict, optional
        Merged into ``InstanceMap.meta`` (stage timings of earlier stages, provenance).

    Returns
    -------
    mapping.instance_map.InstanceMap
    """
    from mapping.config import FuseConfig, LiftConfig
    from mapping.fuse import fuse
    from mapping.io import save_map

    geo = geometry if geometry is not None else scene.geometry
    if geo is None:
        raise InputError(f"{scene.path or 'scene'}: no depth/cameras to lift masks with (the folder has no depth; a geometry backend is needed)")
    if len(geo) != len(scene.frames):
        raise InputError(f"{scene.path or 'scene'}: geometry has {len(geo)} frames but the scene has {len(scene.frames)}")
    if tracks is not None and tracks.n_frames != len(geo):
        raise InputError(f"{scene.path or 'scene'}: masks cover {tracks.n_frames} frames but the scene has {len(geo)}")
    lift_cfg = lift_cfg or LiftConfig()
    fuse_cfg = fuse_cfg or FuseConfig()
    t0 = time.perf_counter()
    m = fuse(geo, tracks, scene.frames, lift_cfg, fuse_cfg, progress=progress)
    t_fuse = time.perf_counter() - t0
    timing = dict((meta or {}).get("timing", {}))
    timing["fuse_s"] = t_fuse
    m.meta.update({k: v for k, v in (meta or {}).items() if k != "timing"})
    m.meta["timing"] = timing
    m.meta["scene"] = {"path": None if scene.path is None else str(scene.path), "layout": scene.layout,
                       "frames": len(scene.frames)}
    if out_path is not None:
        t1 = time.perf_counter()
        save_map(m, out_path, extra_files=extra_files)
        m.meta["timing"]["write_s"] = time.perf_counter() - t1
    log.info("%s: %d objects, %d points (%d unassigned), voxel %.4g", out_path or "map", m.n_objects, m.n_points,
             m.n_unassigned, m.voxel_size)
    return m
