"""The mapping pipeline: scene -> geometry -> masks -> fused instance map -> checks -> files.

``run_map`` is the whole ``samv3d map`` job; ``map_scene`` is its fusion + write core (also used
on its own by code that already has geometry and masks).

Stages (each timed, with the peak memory so far, in ``scene.map/meta.json``):

1. ``load``: read the scene folder (any layout ``samv3d.io.load_scene`` reads);
2. ``geometry``: the folder's depth + poses (``rgbd``) or VGGT (``vggt``); ``auto`` takes the
   folder's when present, else VGGT when its weights are found;
3. ``segment``: masks from a backend of ``samv3d.segment.backends`` (``labels``, ``geometric``,
   ``pointsam``, ``samv``); ``auto`` takes SAM-V when its weights are found, else the geometric
   segmenter when there is geometry;
4. ``fuse``: ``mapping.fuse`` (one lifting code path for every backend);
5. ``consistency``: ``mapping.consistency`` checks (and with ``repair`` the flagged masks are
   repaired and fused again);
6. ``mesh`` (optional): TSDF scene mesh, object meshes, ``scene.glb``;
7. ``render`` (optional): orbit, top-down and per-frame renders, reprojection overlays (drawn
   on a worker thread beside the ``consistency`` stage unless ``repair`` may replace the map);
8. ``write``: ``scene.ply`` and ``scene.map/`` (with ``masks/``, ``consistency.json``,
   ``meshes/``, ``renders/``, ``meta.json``), all in one atomic step: an interrupted run leaves
   no output that looks complete.

>>> from samv3d.pipeline import MapOptions, run_map
>>> result = run_map("examples/tabletop", "out/scene.ply", MapOptions())   # doctest: +SKIP
>>> result.map.objects[0].obb                                               # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import platform
import resource
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Mapping

from samv3d.device import resolve_device
from samv3d.errors import InputError, MissingWeightsError
from samv3d.scene import Geometry, Scene, Tracks
from samv3d.segment.backends import BACKENDS

__all__ = ["MapOptions", "MapResult", "run_map", "map_scene", "choose_geometry", "choose_masks", "options_from_config", "Stages"]

log = logging.getLogger("samv3d")

GEOMETRY_CHOICES = ("auto", "rgbd", "vggt")
MASK_CHOICES = ("auto",) + tuple(BACKENDS)  # --masks: auto or a backend of samv3d.segment.backends


# --------------------------------------------------------------------------------------------
# options
# --------------------------------------------------------------------------------------------


@dataclass
class MapOptions:
    """Every parameter of ``samv3d map`` (flags and config-file keys have these names).

    Attributes
    ----------
    geometry : "auto" | "rgbd" | "vggt"
    masks : "auto" or a name of ``samv3d.segment.backends.BACKENDS``
    prompts : list of (u, v, frame, label)
        ``--prompt X,Y@FRAME``: segment one object in prompted mode (SAM-V).
    prompts_from : None | "labels"
        Sample each object's prompt group from the scene's labels (prompt-conditioned protocol).
    ids : None | "consistent" | "per-view"
        For ``masks="labels"``: whether label ids are one object across views.
    mesh : bool or None
        Export meshes (None: on when the input is small enough to mesh in a few seconds).
    render : bool or None
        Write renders (None: on when the map is small enough to render in a few seconds).
    consistency : bool
        Run the 3D consistency checks and write ``consistency.json``.
    repair : bool
        Repair the flagged (object, frame) masks and fuse again.
    device : "cpu" | "cuda" | "cuda:N" | "auto"
        Where the models run; ``auto``: CUDA when torch sees a GPU, else the CPU.
    force : bool
        Replace an existing ``scene.ply`` / ``scene.map`` even when samv3d did not write it
        (``--force``; without it such outputs are refused with exit 2).
    stride, max_frames : frame sub-sampling of the input.
    weights : dict name -> path
        Explicit checkpoints: ``sam``, ``vggt``, ``samv``.
    render_views : int
        Orbit views rendered with ``render``.
    render_frames : int or "all"
        Input frames rendered (``renders/frames/``, ``overlays/`` and their sheets) with
        ``render``: an evenly spaced sample of at most this many (default 12), or "all".
    lift, fuse, consistency_options, meshing, segment : dict
        Fields of ``mapping.config.LiftConfig``, ``FuseConfig``,
        ``mapping.consistency.ConsistencyConfig``, ``mapping.mesh.MeshConfig`` and the
        segmentation backend's own options.
    scene : dict
        Options of the folder's layout loader (``samv3d.io.load_scene``), e.g. ``metric = true``
        for a COLMAP model in metres, ``register = false`` for 7-Scenes, ``axis_align = true``
        for ScanNet (``--scene-option KEY=VALUE``, a ``[scene]`` table).
    """

    geometry: str = "auto"
    masks: str = "auto"
    prompts: list = field(default_factory=list)
    prompts_from: str | None = None
    ids: str | None = None
    mesh: bool | None = None
    render: bool | None = None
    consistency: bool = True
    repair: bool = False
    device: str = "cpu"
    force: bool = False
    stride: int = 1
    max_frames: int | None = None
    weights: dict = field(default_factory=dict)
    render_views: int = 8
    render_frames: int | Literal["all"] = 12
    lift: dict = field(default_factory=dict)
    fuse: dict = field(default_factory=dict)
    consistency_options: dict = field(default_factory=dict)
    meshing: dict = field(default_factory=dict)
    segment: dict = field(default_factory=dict)
    scene: dict = field(default_factory=dict)

    def validate(self) -> None:
        """``InputError`` on a value of the wrong type (a bool is not a number, a string is not
        a bool, 1.5 is not an integer: nothing is coerced) or out of range."""
        from samv3d.config import check_field_types

        try:
            check_field_types(MapOptions, {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}, "options")
        except TypeError as e:
            raise InputError(str(e).removeprefix("options: ")) from None
        for p in self.prompts:
            if (not isinstance(p, (list, tuple)) or len(p) != 4
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p)):
                raise InputError(f"prompts: each prompt is [x, y, frame, label] (numbers), got {p!r}")
        for k, v in self.weights.items():
            if not isinstance(v, str) or not v:
                raise InputError(f"weights: {k} must be a checkpoint path (a string), got {v!r}")
        if self.render_views < 0:
            raise InputError(f"render_views must be >= 0, got {self.render_views}")
        if self.render_frames != "all" and self.render_frames < 0:
            raise InputError(f"render_frames must be >= 0 or 'all', got {self.render_frames}")
        if self.geometry not in GEOMETRY_CHOICES:
            raise InputError(f"geometry must be one of {', '.join(GEOMETRY_CHOICES)}, got {self.geometry!r}")
        if self.masks != "auto" and self.masks not in BACKENDS:
            raise InputError(f"masks must be one of auto, {', '.join(BACKENDS)}, got {self.masks!r}")
        if self.ids not in (None, "consistent", "per-view"):
            raise InputError(f"ids must be consistent or per-view, got {self.ids!r}")
        if self.prompts_from not in (None, "labels"):
            raise InputError(f"prompts_from must be 'labels', got {self.prompts_from!r}")
        if self.prompts and self.prompts_from:
            raise InputError("--prompt and --prompts-from are exclusive: give clicks or sample prompts from labels, not both")
        from samv3d.device import check_device

        try:
            check_device(self.device)
        except ValueError as e:
            raise InputError(str(e)) from None
        if self.stride < 1:
            raise InputError(f"stride must be >= 1, got {self.stride}")
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError(f"max_frames must be >= 1, got {self.max_frames}")
        keys = sorted({k for b in BACKENDS.values() for _, k in b.checkpoints} | {"vggt"})
        unknown = set(self.weights) - set(keys)
        if unknown:
            raise InputError(f"weights: unknown checkpoint name(s) {sorted(unknown)}; known: {', '.join(keys)}")


_SECTIONS = {"lift", "fuse", "consistency_options", "meshing", "segment", "weights", "scene"}


def options_from_config(path: str | Path, base: MapOptions | None = None) -> MapOptions:
    """Read a TOML, JSON or YAML config file into ``MapOptions`` (unknown keys are errors).

    Top-level keys are the ``MapOptions`` fields (``masks = "geometric"``, ``voxel_size`` goes
    in ``[fuse]``); tables ``[lift]``, ``[fuse]``, ``[consistency_options]``, ``[meshing]``,
    ``[segment]`` and ``[weights]`` hold the stage options.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: config file does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read config ({e})") from None
    suf = path.suffix.lower()
    try:
        if suf == ".toml":
            import tomllib

            doc = tomllib.loads(text)
        elif suf in (".yaml", ".yml"):
            try:
                import yaml
            except ImportError:
                raise InputError(f"{path}: YAML configs need PyYAML (pip install pyyaml); TOML and JSON work as they are") from None
            doc = yaml.safe_load(text) or {}
        elif suf == ".json":
            doc = json.loads(text)
        else:
            raise InputError(f"{path}: config must be .toml, .json or .yaml")
    except InputError:
        raise
    except Exception as e:  # parse errors of any of the three formats
        raise InputError(f"{path}: cannot parse config ({e})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: config must be a table/object at the top level")
    opts = dataclasses.replace(base) if base is not None else MapOptions()
    names = {f.name for f in dataclasses.fields(MapOptions)}
    # compatibility: a "consistency" table configures the checks, a boolean switches them
    if isinstance(doc.get("consistency"), dict):
        doc = dict(doc)
        doc["consistency_options"] = doc.pop("consistency")
    unknown = sorted(set(doc) - names)
    if unknown:
        raise InputError(f"{path}: unknown config key(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    for k, v in doc.items():
        if k in _SECTIONS:
            if not isinstance(v, dict):
                raise InputError(f"{path}: [{k}] must be a table")
            setattr(opts, k, {**getattr(opts, k), **v})
        elif k == "prompts":
            if not isinstance(v, list):
                raise InputError(f"{path}: prompts must be a list of [x, y, frame, label], got {v!r}")
            setattr(opts, k, [tuple(p) if isinstance(p, list) else p for p in v])
        else:
            setattr(opts, k, v)
    for k, v in opts.segment.items():
        if isinstance(v, dict) and k not in BACKENDS:
            raise InputError(f"{path}: [segment.{k}]: unknown mask backend {k!r}; known: {', '.join(sorted(BACKENDS))}")
    try:  # the options and stage tables are checked here, where the message can name the file
        opts.validate()
        _stage_configs(opts)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    opts.config_file = path  # not a field: names the file in later messages ([segment] keys)
    return opts


def _stage_configs(opts: MapOptions):
    from mapping.config import FuseConfig, LiftConfig
    from mapping.consistency import ConsistencyConfig
    from mapping.mesh import MeshConfig

    out = []
    for name, cls, d in (
        ("lift", LiftConfig, opts.lift),
        ("fuse", FuseConfig, opts.fuse),
        ("consistency_options", ConsistencyConfig, opts.consistency_options),
        ("meshing", MeshConfig, opts.meshing),
    ):
        try:
            out.append(cls.from_dict(d))
        except (TypeError, ValueError) as e:
            raise InputError(f"[{name}]: {e}") from None
    return out


# --------------------------------------------------------------------------------------------
# stage bookkeeping
# --------------------------------------------------------------------------------------------


def _peak_rss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / (1024.0 * 1024.0)


class Stages:
    """Wall time and peak memory of each named stage, in the order they ran (``meta.json``'s
    ``stages``).

    >>> stages = Stages()
    >>> with stages.timed("load"):
    ...     pass
    >>> list(stages.records), sorted(stages.records["load"])
    (['load'], ['peak_rss_mb', 'seconds'])
    """

    def __init__(self) -> None:
        self.records: dict[str, dict] = {}

    @contextlib.contextmanager
    def timed(self, name: str) -> Iterator[None]:
        """Time the ``with`` block as stage ``name`` (recorded when the block completes)."""
        t0 = time.perf_counter()
        yield
        self.records[name] = {"seconds": time.perf_counter() - t0, "peak_rss_mb": _peak_rss_mb()}
        log.debug("stage %s: %.2f s", name, self.records[name]["seconds"])


# --------------------------------------------------------------------------------------------
# choices
# --------------------------------------------------------------------------------------------


def _weights_found(checkpoints, opts: MapOptions) -> tuple[dict, list[str]]:
    """Paths of the ``(checkpoint name, weights key)`` checkpoints that can be found (by weights
    key), and messages for the missing ones."""
    from samv3d.weights import find_weights

    found, missing = {}, []
    for n, key in checkpoints:
        try:
            found[key] = find_weights(n, opts.weights.get(key))
        except MissingWeightsError as e:
            missing.append(str(e).splitlines()[0])
        except KeyError:
            missing.append(f"unknown checkpoint {n}")
    return found, missing


def choose_geometry(scene: Scene, opts: MapOptions) -> tuple[str, str]:
    """Which geometry source ``opts.geometry`` resolves to, and why (one line)."""
    if opts.geometry == "rgbd":
        if scene.geometry is None:
            raise InputError(
                f"{scene.path}: --geometry rgbd needs depth and poses in the folder (samv3d layout depth/ + "
                "cameras.json, ScanNet, TUM RGB-D or 7-Scenes)"
            )
        return "rgbd", "requested (--geometry rgbd)"
    if opts.geometry == "vggt":
        _, missing = _weights_found([("vggt_1b", "vggt")], opts)
        if missing:
            raise MissingWeightsError(missing[0])
        return "vggt", "requested (--geometry vggt)"
    if scene.geometry is not None:
        return "rgbd", f"the {scene.layout} folder has depth and camera poses"
    found, missing = _weights_found([("vggt_1b", "vggt")], opts)
    if found:
        return "vggt", f"the folder has no depth; VGGT weights found at {found['vggt']}"
    raise MissingWeightsError(
        f"{scene.path}: RGB only and no VGGT weights, so there is no geometry to lift masks with: "
        f"{missing[0]}; or give a folder with depth + poses (samv3d layout depth/ + cameras.json, ScanNet, TUM, 7-Scenes)"
    )


def choose_masks(scene: Scene, has_geometry: bool, opts: MapOptions) -> tuple[str, str]:
    """Which mask backend ``opts.masks`` resolves to, and why (one line).

    ``auto`` takes the first backend of ``samv3d.segment.backends.auto_order()`` whose
    checkpoints are found (and that has the geometry it needs); with ``--prompt``, only a
    backend that takes prompts.
    """
    from samv3d.segment.backends import auto_order, get_backend

    if opts.masks != "auto":
        b = get_backend(opts.masks)
        if b.checkpoints:  # every missing file named, with the one command that fetches them
            from samv3d.weights import require

            require([n for n, _ in b.checkpoints], {n: opts.weights.get(k) for n, k in b.checkpoints},
                    what=f"--masks {b.name}")
        return b.name, f"requested (--masks {b.name})"
    passed = []  # (backend, first missing checkpoint) of the backends that could not be taken
    for b in auto_order():
        found, missing = _weights_found(b.checkpoints, opts)
        if missing:
            if opts.prompts and b.prompted:
                raise MissingWeightsError(f"--prompt needs {b.title}: {missing[0]}")
            passed.append((b, missing[0]))
            continue
        if b.needs_geometry and not has_geometry:
            continue
        if found:
            dirs = sorted({str(Path(f).parent) for f in found.values()})
            return b.name, f"{b.title} weights found ({', '.join(n for n, _ in b.checkpoints)}) in {', '.join(dirs)}"
        why = f"using {b.summary}"
        if passed:
            why = f"{' and '.join(p.title for p, _ in passed)} weights not found, {why} (run `samv3d weights` to see where they go)"
        return b.name, why
    lacking = "; ".join(f"{p.title} weights missing ({m})" for p, m in passed)
    raise MissingWeightsError(f"no mask source: {lacking or 'no backend applies'} and no geometry for the weight-free backends")


# --------------------------------------------------------------------------------------------
# fusion core
# --------------------------------------------------------------------------------------------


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
    lift_cfg, fuse_cfg : mapping.config.LiftConfig / FuseConfig, optional
    geometry : Geometry, optional
        Overrides ``scene.geometry`` (e.g. from a VGGT backend).
    progress : bool
    extra_files : dict relpath -> writer(path), optional
        Extra files written inside ``scene.map/`` in the same atomic step.
    meta : dict, optional
        Merged into ``InstanceMap.meta``.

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
    if tracks is not None and tracks.meta.get("kinds"):
        m.set_kinds(tracks.meta["kinds"])  # structure / object, from the segmenter (by source id)
    timing = dict((meta or {}).get("timing", {}))
    timing["fuse_s"] = time.perf_counter() - t0
    m.meta.update({k: v for k, v in (meta or {}).items() if k != "timing"})
    m.meta["timing"] = timing
    m.meta["scene"] = {"path": None if scene.path is None else str(scene.path), "layout": scene.layout, "frames": len(scene.frames)}
    if out_path is not None:
        t1 = time.perf_counter()
        save_map(m, out_path, extra_files=extra_files)
        m.meta["timing"]["write_s"] = time.perf_counter() - t1
    log.debug("%s: %d objects, %d points (%d unassigned), voxel %.4g", out_path or "map", m.n_objects, m.n_points, m.n_unassigned, m.voxel_size)
    return m


# --------------------------------------------------------------------------------------------
# the whole job
# --------------------------------------------------------------------------------------------


@dataclass
class MapResult:
    """What ``run_map`` returns: the map, the masks, the reports and where everything went."""

    map: Any
    tracks: Tracks
    geometry: Geometry
    scene: Scene
    output: Path
    map_dir: Path | None
    consistency: Any | None
    meta: dict


def _input_files(scene: Scene, limit: int = 5000) -> list[dict]:
    paths = [p for p in scene.frames.paths if p is not None]
    root = scene.path
    out = []
    for p in paths[:limit]:
        try:
            h = hashlib.sha256()
            with open(p, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
            rel = os.path.relpath(p, root) if root is not None else str(p)
            out.append({"path": rel, "bytes": p.stat().st_size, "sha256": h.hexdigest()})
        except OSError:
            continue
    return out


def _outside(scene: Scene) -> list[str]:
    """Input files outside the scene folder (cameras.json may point at ``../shared/x.png`` or an
    absolute path: allowed, and listed here so a copy of the folder is known to be incomplete)."""
    if scene.path is None:
        return []
    root = Path(os.path.abspath(scene.path))
    out = []
    for p in scene.frames.paths:
        if p is None:
            continue
        a = Path(os.path.abspath(p))
        if root not in a.parents:
            out.append(os.path.relpath(a, root))
    if out:
        log.warning("%s: %d input file(s) outside the folder (e.g. %s); listed in meta.json", scene.path, len(out), out[0])
    return out


def _versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("samv3d", "numpy", "scipy", "torch", "open3d-cpu", "open3d", "trimesh", "opencv-python-headless", "pillow"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def _git_commit() -> str | None:
    here = Path(__file__).resolve().parent.parent
    try:
        r = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


#: automatic limits above which ``--mesh`` / ``--render`` are off unless asked for
AUTO_MESH_MAX_PX = 3_000_000
AUTO_RENDER_MAX_POINTS = 3_000_000


def _auto_mesh(geo: Geometry) -> bool:
    # TSDF meshing costs about 1 s per 2 Mpx of depth on 2 cores
    n, H, W = geo.depth.shape
    return n * H * W <= AUTO_MESH_MAX_PX


def _auto_render(m) -> bool:
    return m.n_points <= AUTO_RENDER_MAX_POINTS


def _skip(skipped: list[dict], what: str, why: str, override: str | None) -> None:
    """Record (for ``meta.json`` ``skipped``) and print an automatic decision that drops output."""
    skipped.append({"what": what, "why": why, "override": override})
    log.warning("%s skipped: %s%s", what, why, f"; {override} makes them" if override else "")


def _write_masks(tracks: Tracks, names: list[str]) -> Callable[[Path], None]:
    def writer(path: Path) -> None:
        from samv3d.atomic import safe_join
        from samv3d.io.images import write_labels_png

        path.mkdir(parents=True, exist_ok=True)
        for f, lab in enumerate(tracks.label_maps()):
            write_labels_png(safe_join(path, names[f], ".png"), lab)
        tracks.save(path / "tracks.npz")

    return writer


def _write_json(doc: dict) -> Callable[[Path], None]:
    from samv3d.atomic import json_default

    def writer(path: Path) -> None:
        path.write_text(json.dumps(doc, indent=1, default=json_default))

    return writer


def _move_tree(src: Path) -> Callable[[Path], None]:
    def writer(path: Path) -> None:
        os.replace(src, path)  # both inside the bundle's stage

    return writer


@dataclass
class _Configs:
    """The stage configurations of one run, parsed once from ``MapOptions``."""

    lift: Any
    fuse: Any
    consistency: Any
    mesh: Any


@dataclass
class _Masks:
    """What the segment stage hands on: the geometry, the masks and which backends made them."""

    geometry: Geometry
    tracks: Tracks
    backends: dict


def run_map(input_path: str | Path, output: str | Path, opts: MapOptions | None = None, progress: bool = True) -> MapResult:
    """Run the whole ``samv3d map`` job; see the module docstring for the stages.

    Parameters
    ----------
    input_path : scene folder (any layout ``load_scene`` reads)
    output : ``scene.ply`` (the cloud; the bundle goes to ``scene.map/`` next to it) or
        ``scene.map`` (the bundle only)
    opts : MapOptions
    progress : bool

    Returns
    -------
    MapResult

    Raises
    ------
    InputError / MissingWeightsError
        Bad input, missing weights, unwritable output: nothing is written.
    """
    from mapping.io import map_dir_for
    from samv3d.bundle import OutputBundle
    from samv3d.io import load_scene

    opts = opts or MapOptions()
    opts.validate()
    out = Path(output)
    bundle = OutputBundle(out, force=opts.force).check()  # refuses what samv3d did not write; writes nothing
    cfg = _Configs(*_stage_configs(opts))
    stages = Stages()
    t_start = time.perf_counter()

    with _kernels_preloaded(_KERNEL_MODULES):
        with stages.timed("load"):
            scene = load_scene(input_path, stride=opts.stride, max_frames=opts.max_frames, progress=progress or None, **opts.scene)
        scene = _drop_frames_without_depth(scene)
        scene, origin = _to_local_frame(scene)
        masks = _segment_stage(scene, opts, stages, progress, voxel_size=cfg.fuse.voxel_size)
        with stages.timed("fuse"):
            m = map_scene(scene, masks.tracks, None, lift_cfg=cfg.lift, fuse_cfg=cfg.fuse, geometry=masks.geometry, progress=progress)
        with bundle:  # the output folders and the stage appear only now; any failure removes them
            # renders that do not depend on the checks are drawn on a worker thread beside them
            with _renders_beside(m, scene, opts, bundle.work, stages) as early:
                m, tracks, report = _check_stage(m, scene, masks, cfg, opts, stages, progress)
            if masks.geometry is scene.geometry:  # the input's depth + poses (VGGT has a frame of its own)
                m.origin = origin  # the files are written in the input's frame (mapping.io)
            meta = _write_stage(m, scene, masks.geometry, tracks, report, masks.backends, cfg, opts, stages, bundle,
                                input_path, out, t_start, progress, early)
    mdir = map_dir_for(out) if out.suffix.lower() == ".ply" else out
    return MapResult(m, tracks, masks.geometry, scene, out, mdir, report, meta)


#: modules whose numba kernels the stages after ``load`` call, in the order they need them: the
#: geometric segmenter, fusion, the consistency checks (and their nearest-point queries), renders
_KERNEL_MODULES = ("samv3d.segment.kernels", "mapping.kernels", "mapping.consistency_kernels", "mapping.neighbors",
                   "viz.splat_kernels")


@contextlib.contextmanager
def _kernels_preloaded(modules) -> Iterator[None]:
    """Load the kernels of ``modules`` from numba's on-disk cache on a worker thread while the
    block runs (``samv3d.jit.preload``): a fresh process otherwise loads each kernel at its first
    call, on the stage's own thread (about 1 s of CPU on the kitchen capture, numba's start
    included), while the segment stage leaves the second core idle. The machine code is the
    cache's either way, so no result depends on it; with ``SAMV3D_THREADS=1`` (or without numba)
    nothing runs beside the stages. The thread is stopped and joined when the block ends, an
    interrupt included."""
    from samv3d.jit import HAVE_NUMBA, preload
    from samv3d.threads import n_threads

    if not HAVE_NUMBA or n_threads() < 2:
        yield
        return
    import threading

    stop = threading.Event()
    worker = threading.Thread(target=preload, args=(modules, stop), name="samv3d-preload", daemon=True)
    worker.start()
    try:
        yield
    finally:
        stop.set()
        worker.join()


def _segment_stage(scene: Scene, opts: MapOptions, stages: Stages, progress: bool,
                   voxel_size: float | None = None) -> _Masks:
    """Choose the geometry and mask backends, run them, and check that masks and depth agree.
    The geometry's scale and ``voxel_size`` are checked as soon as the geometry exists.

    VGGT runs first unless the folder has depth or the mask backend makes its own geometry
    (``provides_geometry``: SAM-V's VGGT pass serves its features and the geometry); a backend
    that was given no geometry and made none gets VGGT's after all.
    """
    from samv3d.segment.backends import SegmentOptions, backend_options, get_backend, run_backend

    geo_src, geo_why = choose_geometry(scene, opts)
    mask_src, mask_why = choose_masks(scene, geo_src is not None, opts)
    backend = get_backend(mask_src)
    if opts.prompts and not backend.prompted:
        takes = " or ".join(f"--masks {b.name}" for b in BACKENDS.values() if b.prompted)
        raise InputError(f"--prompt needs {takes} (or auto with its weights), not {mask_src}")
    log.info("geometry: %s (%s)", geo_src, geo_why)
    log.info("masks: %s (%s)", mask_src, mask_why)
    seg_opts = SegmentOptions(
        device=resolve_device(opts.device), weights=dict(opts.weights), prompts=list(opts.prompts), prompts_from=opts.prompts_from,
        ids=opts.ids, progress=progress, extra=backend_options(opts.segment, mask_src),
    )
    try:  # checked before any work, with the config file named
        backend.check_options(seg_opts.extra)
    except (TypeError, ValueError) as e:
        src = getattr(opts, "config_file", None)
        raise InputError(f"{src}: [segment]: {e}" if src else f"[segment]: {e}") from None

    voxel_from = getattr(opts, "voxel_size_from", None) or "[fuse] voxel_size"
    geometry: Geometry | None = None
    if geo_src == "rgbd":
        geometry = scene.geometry
    elif not backend.provides_geometry:
        with stages.timed("geometry"):
            geometry = _vggt_geometry(scene, opts, progress)
    checked = geometry is not None
    if checked:  # before any work on it
        _check_geometry_scale(scene, geometry)
        _check_voxel_size(geometry, voxel_size, voxel_from)
    with stages.timed("segment"):
        tracks, own_geometry = run_backend(mask_src, scene, geometry, seg_opts)
    if geometry is None:
        geometry = own_geometry
        if geometry is None:
            with stages.timed("geometry"):
                geometry = _vggt_geometry(scene, opts, progress)
    if not checked:  # geometry from the backend's own VGGT pass: checked once it exists
        _check_geometry_scale(scene, geometry)
        _check_voxel_size(geometry, voxel_size, voxel_from)
    if tracks.n_frames != len(geometry) or not (tracks.frame_sizes == geometry.size).all():
        raise InputError(
            f"{scene.path}: the {mask_src} masks are {tracks.frame_sizes[0][1]}x{tracks.frame_sizes[0][0]} x{tracks.n_frames} "
            f"but the depth is {geometry.size[1]}x{geometry.size[0]} x{len(geometry)}"
        )
    backends = {"geometry": {"choice": geo_src, "why": geo_why}, "masks": {"choice": mask_src, "why": mask_why}}
    return _Masks(geometry, tracks, backends)


def _track_scores(report) -> dict[int, float]:
    """track index -> score (the mean over the track's map objects; a track fusion split in two
    has two) of a consistency report."""
    acc: dict[int, list[float]] = {}
    for o in report.objects:
        if o.get("track") is not None and o.get("score") is not None:
            acc.setdefault(int(o["track"]), []).append(float(o["score"]))
    return {k: sum(v) / len(v) for k, v in acc.items()}


def _worse_tracks(before, after, tol: float = 1e-9) -> set[int]:
    """Tracks whose score is lower in ``after`` than in ``before`` (a track whose object is gone
    counts as score 0)."""
    b, a = _track_scores(before), _track_scores(after)
    return {k for k, s in b.items() if a.get(k, 0.0) < s - tol}


def _with_swap_partners(tracks_: set[int], report, done: dict) -> set[int]:
    """``tracks_`` plus the tracks re-assigned in the same frame's swap repair as one of them
    (putting back one side of a swap alone would leave two objects on the same pixels)."""
    o2t = {int(o["id"]): o.get("track") for o in report.objects}
    by_frame: dict[int, set[int]] = {}
    for oid, f, why in done.get("reprojected", []):
        if why == "swap" and o2t.get(int(oid)) is not None:
            by_frame.setdefault(int(f), set()).add(int(o2t[int(oid)]))
    out = set(tracks_)
    for members in by_frame.values():
        if members & out:
            out |= members
    return out


def _mean_score(summary: dict) -> float:
    v = summary.get("mean_score")
    return float("nan") if v is None else float(v)


def _check_stage(m, scene: Scene, masks: _Masks, cfg: _Configs, opts: MapOptions, stages: Stages, progress: bool):
    """The consistency checks and, with ``opts.repair``, the repair of the flagged masks and a
    second fusion. Returns ``(map, tracks, report or None)``; each object's
    ``meta["consistency_score"]`` is set from the report."""
    from mapping.consistency import check_consistency, repair_tracks

    geometry, tracks = masks.geometry, masks.tracks
    if not (opts.consistency or opts.repair):
        return m, tracks, None
    names = scene.frames.names
    with stages.timed("consistency"):
        report = check_consistency(m, geometry, tracks, config=cfg.consistency, frame_names=names, progress=progress)
    if opts.repair and report.flagged():
        with stages.timed("repair"):
            fixed, done = repair_tracks(tracks, report, m, geometry, config=cfg.consistency, frames=scene.frames)
        log.info("repair: %d masks re-projected, %d trimmed; fusing again", len(done["reprojected"]), len(done["trimmed"]))

        def refuse(tr):
            with stages.timed("fuse_repaired"):
                m2 = map_scene(scene, tr, None, lift_cfg=cfg.lift, fuse_cfg=cfg.fuse, geometry=geometry, progress=progress)
            with stages.timed("consistency_repaired"):
                return m2, check_consistency(m2, geometry, tr, config=cfg.consistency, frame_names=names)

        before_objects = report.objects
        m2, report2 = refuse(fixed)
        worse = _worse_tracks(report, report2)
        reverted: list[int] = []
        if worse:
            # an object the repair made worse gets its own masks back (with the objects it swapped
            # masks with), and the map is fused once more
            revert = _with_swap_partners(worse, report, done)
            reverted = sorted(int(tracks.ids[k]) for k in revert)
            for k in revert:
                for f in range(tracks.n_frames):
                    fixed.set_mask(k, f, tracks.mask(k, f))
            log.info("repair: lowered the score of %d object(s); their masks put back (track ids %s); fusing again",
                     len(worse), ", ".join(map(str, reverted)))
            m2, report2 = refuse(fixed)
        still = _worse_tracks(report, report2)
        done["reverted_track_ids"] = reverted
        if still:
            # never keep a repair that lowers an object's score: the map before the repair stays
            log.warning("repair rejected: it still lowers the score of %d object(s) (track ids %s); keeping the map "
                        "before the repair", len(still), ", ".join(str(int(tracks.ids[k])) for k in sorted(still)))
            report.summary["repair"] = {**done, "accepted": False}
        else:
            before = report.summary
            m, tracks, report = m2, fixed, report2
            report.summary["before_repair"] = before
            report.summary["before_repair_objects"] = [
                {k: o.get(k) for k in ("id", "source_id", "track", "score")} for o in before_objects]
            report.summary["repair"] = {**done, "accepted": True}
            log.info("repair: mean object score %.3f -> %.3f", _mean_score(before), _mean_score(report.summary))
    for o in report.objects:
        try:
            m.object(o["id"]).meta["consistency_score"] = o["score"]
        except (KeyError, AttributeError):
            pass
    return m, tracks, report


def _do_render(m, opts: MapOptions) -> bool:
    return _auto_render(m) if opts.render is None else bool(opts.render)


@contextlib.contextmanager
def _renders_beside(m, scene: Scene, opts: MapOptions, staging: Path, stages: Stages) -> Iterator[dict]:
    """Render ``m`` into ``staging`` on a worker thread while the block runs (the consistency
    checks): the renders colour points by instance, so they need nothing of the checks, which
    only read the map. Yields a dict that holds the bundle writers of the renders once the block
    has ended (the thread joined; its failure raised here), empty when nothing was rendered
    beside: with ``repair`` (the checks may replace the map), without checks (nothing to run
    beside), without renders, with ``SAMV3D_THREADS=1``. On a failure or interrupt in the block the renders are stopped at the
    next finished view and joined before it propagates (the bundle then removes the stage).
    The renders' progress bar is off (the checks show theirs)."""
    from samv3d.threads import n_threads

    early: dict = {}
    if opts.repair or not opts.consistency or not _do_render(m, opts) or n_threads() < 2:
        yield early
        return
    import contextvars
    import threading

    stop = threading.Event()
    done: dict = {}

    def work() -> None:
        try:
            done["files"] = _render_files(m, scene, None, opts, staging, stages, False, stop)
        except BaseException as e:  # raised on the caller's thread below
            done["error"] = e

    ctx = contextvars.copy_context()  # the bundle's output root guards the renders' writes too
    worker = threading.Thread(target=ctx.run, args=(work,), name="samv3d-render", daemon=True)
    worker.start()
    try:
        yield early
    except BaseException:
        stop.set()
        worker.join()
        raise
    worker.join()
    if "error" in done:
        raise done["error"]
    early.update(done["files"])


def _write_stage(m, scene: Scene, geometry: Geometry, tracks: Tracks, report, backends: dict, cfg: _Configs,
                 opts: MapOptions, stages: Stages, bundle, input_path, out: Path, t_start: float, progress: bool,
                 early: dict | None = None) -> dict:
    """Meshes, renders, ``meta.json`` and the map itself, all written in one atomic step inside
    ``bundle`` (entered by the caller): meshes and renders are made in the bundle's stage, and any
    failure removes it. ``early``: the writers of renders already made (:func:`_renders_beside`).
    Returns the meta."""
    from mapping.io import save_map

    do_mesh = _auto_mesh(geometry) if opts.mesh is None else bool(opts.mesh)
    do_render = _do_render(m, opts)
    skipped: list[dict] = []
    if scene.meta.get("skipped_frames"):
        sf = list(scene.meta["skipped_frames"])
        skipped.append({"what": "frames", "why": f"{len(sf)} frame(s) without valid depth", "frames": sf, "override": None})
    if opts.mesh is None and not do_mesh:
        n, H, W = geometry.depth.shape
        _skip(skipped, "meshes", f"{n * H * W / 1e6:.1f} Mpx of depth ({n} frames of {W}x{H}) is above the automatic "
              f"limit of {AUTO_MESH_MAX_PX / 1e6:g} Mpx (TSDF meshing takes about 1 s per 2 Mpx)", "--mesh")
    if opts.render is None and not do_render:
        _skip(skipped, "renders", f"the map has {m.n_points / 1e6:.1f} M points, above the automatic limit of "
              f"{AUTO_RENDER_MAX_POINTS / 1e6:g} M", "--render")
    n_frames = len(scene.frames)
    if do_render and opts.render_frames != "all" and 0 < int(opts.render_frames) < n_frames:
        _skip(skipped, "frame renders", f"{n_frames - int(opts.render_frames)} of {n_frames} frames (frames/ and overlays/ "
              f"hold an evenly spaced sample of {int(opts.render_frames)})", "--render-frames all")
    staging = bundle.work
    extra: dict[str, Callable[[Path], None]] = {"masks": _write_masks(tracks, scene.frames.names)}
    if report is not None:
        extra["consistency.json"] = _write_json(report.to_json())
    if do_mesh:
        extra.update(_mesh_files(m, geometry, scene, cfg.mesh, staging, stages, progress))
    if early:
        extra.update(early)
    elif do_render:
        extra.update(_render_files(m, scene, report, opts, staging, stages, progress))
    meta = _run_meta(m, scene, geometry, tracks, report, backends, cfg, opts, stages, input_path, out)
    meta["skipped"] = skipped
    meta["total_seconds_before_write"] = time.perf_counter() - t_start
    meta["run"] = {"map_meta": _split_run_specific(m.meta)[1] or {}}  # wall times kept out of map.json
    extra["meta.json"] = _write_json(meta)
    m.meta["backends"] = meta["backends"]
    with stages.timed("write"):
        save_map(m, out, extra_files=extra, bundle=bundle)
    meta["stages"] = stages.records
    return meta


def _mesh_files(m, geometry: Geometry, scene: Scene, mesh_cfg, staging: Path, stages: Stages, progress: bool) -> dict:
    """Export the meshes into ``staging``; the bundle writers that move them in, and the map's
    ``meta["meshes"]`` / per-object ``meta["mesh"]`` records."""
    from mapping.mesh import export_meshes

    with stages.timed("mesh"):
        mesh_meta = export_meshes(m, geometry, scene.frames, staging / "mesh", config=mesh_cfg, progress=progress)
    log.info("meshes: %d objects, TSDF voxel %.4g (the mesh's; the map's voxel is %.4g)", len(mesh_meta["objects"]),
             mesh_meta["voxel_size"], m.voxel_size)
    m.meta["meshes"] = {k: v for k, v in mesh_meta.items() if k not in ("objects", "seconds")}
    for oid, rec in mesh_meta["objects"].items():
        try:
            m.object(int(oid)).meta["mesh"] = rec
        except KeyError:
            pass
    return {
        "meshes": _move_tree(staging / "mesh" / "meshes"),
        "scene.glb": lambda p: os.replace(staging / "mesh" / "scene.glb", p),
    }


def _render_files(m, scene: Scene, report, opts: MapOptions, staging: Path, stages: Stages, progress: bool,
                  stop=None) -> dict:
    """Render into ``staging``; the bundle writer that moves the renders in. ``stop``: see
    :func:`viz.views.write_renders`."""
    from viz.views import write_renders

    index = {n: i for i, n in enumerate(scene.frames.names)}

    def photo(name: str):
        i = index.get(name)
        return None if i is None else scene.frames.images[i]

    frames = "all" if opts.render_frames == "all" else int(opts.render_frames)
    scores = None if report is None else {int(o["id"]): float(o["score"]) for o in report.objects if o.get("score") is not None}
    with stages.timed("render"):
        write_renders(m, staging / "renders", views=opts.render_views, frames=frames, topdown=True,
                      progress=progress, photos=photo, scores=scores, stop=stop)
    return {"renders": _move_tree(staging / "renders")}


def _run_meta(m, scene: Scene, geometry: Geometry, tracks: Tracks, report, backends: dict, cfg: _Configs,
              opts: MapOptions, stages: Stages, input_path, out: Path) -> dict:
    """``meta.json``: the backends and why, every parameter, stage times, versions, inputs."""
    return {
        "samv3d": _versions().get("samv3d"),
        "command": "samv3d map",
        "input": str(input_path),
        "output": str(out),
        "backends": backends,
        "options": dataclasses.asdict(opts),
        "configs": {
            "lift": dataclasses.asdict(cfg.lift), "fuse": dataclasses.asdict(cfg.fuse),
            "consistency": dataclasses.asdict(cfg.consistency), "mesh": dataclasses.asdict(cfg.mesh),
        },
        "scene": {"layout": scene.layout, "frames": len(scene.frames), "size_hw": list(geometry.size), "metric": geometry.metric},
        "masks": {"objects": tracks.n_objects, "consistent": tracks.consistent, "backend_meta": tracks.meta},
        "map": {"objects": len(m.only_objects()), "structure": len(m.structure()), "points": m.n_points, "unassigned": m.n_unassigned, "voxel_size": m.voxel_size},
        "consistency": None if report is None else report.summary,
        "stages": stages.records,
        "versions": _versions(),
        "git_commit": _git_commit(),
        "platform": platform.platform(),
        "inputs": _input_files(scene),
        "inputs_outside_folder": _outside(scene),
    }


def _split_run_specific(meta):
    from mapping.io import split_run_specific

    return split_run_specific(meta)


def _drop_frames_without_depth(scene: Scene) -> Scene:
    """Frames whose depth has no valid pixel (all zero, negative or non-finite) are skipped with a
    warning; ``InputError`` when no frame is left."""
    geo = scene.geometry
    if geo is None:
        return scene
    import numpy as np

    has = np.array([bool(geo.valid(i).any()) for i in range(len(geo))])
    if has.all():
        return scene
    names = [scene.frames.names[i] for i in np.flatnonzero(~has)]
    if not has.any():
        raise InputError(f"{scene.path}: no frame has valid depth (every depth map is zero, negative or non-finite)")
    log.warning("%s: %d frame(s) without valid depth skipped: %s%s", scene.path, len(names), ", ".join(names[:5]),
                " ..." if len(names) > 5 else "")
    keep = [int(i) for i in np.flatnonzero(has)]
    labels = None if scene.labels is None else [scene.labels[i] for i in keep]
    g2 = geo.subset(keep)
    return scene.replace(frames=scene.frames.subset(keep), geometry=g2, labels=labels, cameras=g2.cameras,
                         meta={**scene.meta, "skipped_frames": names})


def _to_local_frame(scene: Scene) -> tuple[Scene, "np.ndarray"]:
    """``(scene, origin)``: georeferenced poses (a camera centre beyond
    ``mapping.io.LOCAL_FRAME_BEYOND``, 1 km, from the origin: UTM-like robotics poses) are moved
    into a local frame whose origin is the median camera centre rounded to whole metres (exact in
    float32 and float64); ``origin`` is zero, and the scene returned as is, otherwise (and without
    input depth). The map is built in the local frame and ``mapping.io`` writes it in the input's
    frame (``map.json`` ``"origin"``), so float32 points and the 2^20-voxel grid keep their
    precision. A map built on VGGT geometry is in VGGT's frame: ``run_map`` sets no origin then."""
    import numpy as np

    from mapping.io import LOCAL_FRAME_BEYOND

    if scene.geometry is None or not len(scene.geometry):  # no input depth: VGGT's frame, near its origin
        return scene, np.zeros(3)
    c = scene.geometry.cameras.centers
    if not np.all(np.isfinite(c)) or np.abs(c).max() <= LOCAL_FRAME_BEYOND:
        return scene, np.zeros(3)
    origin = np.round(np.median(c, axis=0))
    geo = scene.geometry.shifted(origin)
    cameras = scene.cameras.shifted(origin) if scene.cameras is not None else None
    log.info("%s: camera poses are far from the origin (up to %.4g m): mapping in a local frame at %s, "
             "outputs in the input's frame", scene.path, float(np.abs(c).max()), [float(x) for x in origin])
    return scene.replace(geometry=geo, cameras=cameras, meta={**scene.meta, "origin": [float(x) for x in origin]}), origin


def _check_geometry_scale(scene: Scene, geo: Geometry) -> None:
    """``InputError`` naming the folder when the depth or the intrinsics are implausible (a wrong
    ``depth_scale`` or focal length): metric depth beyond 100 km, or a field of view wider than a
    pinhole camera can have (image width over focal length above 20, i.e. > 168 degrees)."""
    import numpy as np

    n, H, W = geo.depth.shape
    zmax = max((float(np.max(geo.depth[i][geo.valid(i)])) for i in range(n) if geo.valid(i).any()), default=0.0)
    if geo.metric and zmax > 1e5:
        raise InputError(f"{scene.path}: depth reaches {zmax:.3g} m, which no sensor measures: check the depth units "
                         f"(depth_scale in cameras.json, the layout's depth factor)")
    K = geo.cameras.K
    ratio = np.maximum(W / np.abs(K[:, 0, 0]), H / np.abs(K[:, 1, 1]))
    if not np.all(np.isfinite(ratio)) or ratio.max() > 20:
        f = int(np.argmax(np.where(np.isfinite(ratio), ratio, np.inf)))
        raise InputError(f"{scene.path}: frame {scene.frames.names[f]}: K has focal length {K[f, 0, 0]:.3g} px for a "
                         f"{W}x{H} image (a field of view near 180 degrees): check K / the intrinsics file")


#: the voxel map packs coordinates in 21 bits per axis (``mapping.fuse``)
_MAX_VOXELS_PER_AXIS = 1 << 20


def _check_voxel_size(geo: Geometry, voxel_size: float | None, where: str) -> None:
    """``InputError`` before any work when the voxel grid cannot hold the scene: a voxel larger
    than the deepest valid depth (``--voxel-size 1000`` on a room), or a scene wider than 2^20
    voxels per axis (absurd ``depth_scale`` or focal length, georeferenced coordinates at a fine
    voxel). The extent is bounded from the cameras and the depth, without lifting any pixel."""
    import numpy as np

    n, H, W = geo.depth.shape
    zmax = 0.0
    for i in range(n):
        v = geo.valid(i)
        if v.any():
            zmax = max(zmax, float(np.max(geo.depth[i][v])))
    if voxel_size is None:
        from mapping.fuse import auto_voxel_size

        voxel_size, where = float(auto_voxel_size(geo)), "the automatic voxel size"
    if voxel_size > zmax:
        raise InputError(
            f"{where} = {voxel_size:g} is larger than the deepest valid depth ({zmax:.4g}): the map would hold "
            f"no structure; give a voxel size well below the scene's size"
        )
    K = geo.cameras.K
    spread = float(np.max(np.hypot(W / np.abs(K[:, 0, 0]), H / np.abs(K[:, 1, 1]))))
    reach = float(np.max(np.abs(geo.cameras.centers))) + zmax * float(np.sqrt(1.0 + spread ** 2))
    if not np.isfinite(reach) or reach / voxel_size >= _MAX_VOXELS_PER_AXIS:
        src = f"{geo.source} geometry" if getattr(geo, "source", None) else "the geometry"
        raise InputError(
            f"{src}: points reach {reach:.4g} from the origin, more than 2^20 voxels of {voxel_size:.4g} per axis "
            f"(depth up to {zmax:.4g}, focal length down to {float(np.min(np.abs(K[:, 0, 0]))):.4g} px): check "
            f"depth_scale and K in the input, or raise {where if where.startswith(('--', '[')) else '--voxel-size'}"
        )


def _vggt_geometry(scene: Scene, opts: MapOptions, progress: bool) -> Geometry:
    """VGGT geometry for the scene's frames (non-metric unless the folder has sensor depth)."""
    from samv3d.geometry.vggt import VGGTGeometry

    from samv3d.models import cache

    path = opts.weights.get("vggt")
    device = resolve_device(opts.device)
    key = cache.weights_key("vggt", {"vggt": path}, device)  # loaded once per map-batch worker
    backend = cache.cached(key, lambda: VGGTGeometry.from_checkpoint(path, device=device))
    sensor = scene.geometry.depth if scene.geometry is not None else None
    geometry, _tokens = backend.run(scene.frames, sensor_depth=sensor)
    return geometry
