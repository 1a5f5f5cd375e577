"""Segmentation backends by name: the one table ``samv3d map --masks`` and ``samv3d compare`` use.

A backend is ``callable(scene, geometry, options) -> Tracks``:

- ``scene`` : ``samv3d.scene.Scene`` (frames, labels, path, ...);
- ``geometry`` : ``samv3d.scene.Geometry`` or None (the geometry the masks will be lifted with;
  backends that work in 3D need it);
- ``options`` : ``SegmentOptions`` (device, weights paths, prompt source, prompts, progress).

It returns ``Tracks`` whose frame sizes equal the geometry's depth size when a geometry is given
(else the frames' sizes). Adding a backend is one entry in :data:`BACKENDS` (``"module:function"``,
imported lazily so that ``samv3d --help`` never imports torch).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Callable

from samv3d.errors import InputError
from samv3d.scene import Geometry, Scene, Tracks

__all__ = ["SegmentOptions", "BACKENDS", "backend_options", "get_backend", "run_backend", "labels_backend", "geometric_backend"]


@dataclass
class SegmentOptions:
    """Options shared by the segmentation backends.

    Attributes
    ----------
    device : str
        "cpu" or "cuda" (model backends).
    weights : dict name -> path
        Explicit checkpoint paths (``sam``, ``vggt``, ``samv``); others are looked up by
        ``samv3d.weights.find_weights``.
    prompts : list of (u, v, frame, label)
        User prompts (``--prompt X,Y@FRAME``): one object, prompted mode.
    prompts_from : str or None
        "labels": sample each object's prompt group from the scene's label maps (the paper's
        prompt-conditioned protocol); None: every-object mode / the backend's own default.
    ids : str or None
        For ``labels``: "consistent" or "per-view" (default: the scene's own flag).
    progress : bool
    extra : dict
        Backend-specific options (the config file's ``[segment]`` keys plus its
        ``[segment.<backend>]`` table, see :func:`backend_options`).
    """

    device: str = "cpu"
    weights: dict = field(default_factory=dict)
    prompts: list = field(default_factory=list)
    prompts_from: str | None = None
    ids: str | None = None
    progress: bool = False
    extra: dict = field(default_factory=dict)


def labels_backend(scene: Scene, geometry: Geometry | None, options: SegmentOptions) -> Tracks:
    """The scene folder's own label maps as masks (``--masks labels``)."""
    if scene.labels is None:
        raise InputError(f"{scene.path}: --masks labels needs a labels/ folder (one label map per frame)")
    consistent = scene.labels_consistent if options.ids is None else options.ids == "consistent"
    tracks = Tracks.from_label_maps(scene.labels, consistent=consistent)
    if geometry is not None and not (tracks.frame_sizes == geometry.size).all():
        raise InputError(
            f"{scene.path}: label maps are {tracks.frame_sizes[0][1]}x{tracks.frame_sizes[0][0]} but the depth is "
            f"{geometry.size[1]}x{geometry.size[0]} (W x H)"
        )
    return tracks


def geometric_backend(scene: Scene, geometry: Geometry | None, options: SegmentOptions) -> Tracks:
    """The weight-free geometric segmenter (``--masks geometric``); needs geometry."""
    from samv3d.segment.geometric import GeometricConfig, segment_geometric

    if geometry is None:
        raise InputError(f"{scene.path}: --masks geometric needs depth and cameras (an RGB-D layout or VGGT)")
    try:
        cfg = GeometricConfig.from_dict(options.extra)
    except (TypeError, ValueError) as e:
        raise InputError(f"geometric segmenter options: {e}") from None
    return segment_geometric(geometry, cfg, progress=options.progress)


#: name -> "module:function" (or a callable)
BACKENDS: dict[str, str | Callable] = {
    "labels": labels_backend,
    "geometric": geometric_backend,
    "pointsam": "samv3d.baselines.pointsam:pointsam_backend",
    "samv": "samv3d.segment.every_object:samv_backend",
}


def backend_options(table: dict | None, name: str) -> dict:
    """The options of backend ``name`` from a config file's ``[segment]`` table: its plain keys
    (shared by every backend) overridden by its own ``[segment.<name>]`` sub-table; the other
    backends' sub-tables are dropped.

    >>> backend_options({"min_cluster_voxels": 30, "pointsam": {"k": 8}}, "pointsam")
    {'min_cluster_voxels': 30, 'k': 8}
    """
    table = dict(table or {})
    shared = {k: v for k, v in table.items() if not (k in BACKENDS and isinstance(v, dict))}
    own = table.get(name)
    return {**shared, **own} if isinstance(own, dict) else shared


def get_backend(name: str) -> Callable[[Scene, Geometry | None, SegmentOptions], Tracks]:
    """The backend callable for ``name`` (``InputError`` listing the known names otherwise)."""
    spec = BACKENDS.get(name)
    if spec is None:
        raise InputError(f"unknown mask source {name!r}; known: {', '.join(sorted(BACKENDS))}")
    if callable(spec):
        return spec
    mod, _, fn = spec.partition(":")
    return getattr(importlib.import_module(mod), fn)


def run_backend(name: str, scene: Scene, geometry: Geometry | None, options: SegmentOptions | None = None) -> Tracks:
    """Run backend ``name``; returns its Tracks with ``meta["backend"] = name``."""
    tracks = get_backend(name)(scene, geometry, options or SegmentOptions())
    tracks.meta.setdefault("backend", name)
    return tracks
