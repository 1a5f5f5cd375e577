"""``samv3d map SCENE -o scene.ply``: lift a scene's multi-view masks into a fused instance map.

Sources are pluggable tables so later backends add a choice without touching the rest:
``MASK_SOURCES`` (``--masks``: now ``labels`` = the scene folder's ``labels/``) and
``GEOMETRY_SOURCES`` (``--geometry``: now ``auto``/``rgbd`` = the scene folder's depth + cameras).
Each entry is ``name -> callable(scene, args) -> Tracks | Geometry``.

Config precedence: defaults < ``--config FILE`` (JSON with ``"lift"`` / ``"fuse"`` sections, the
fields of ``mapping.config.LiftConfig`` / ``FuseConfig``; unknown keys are errors) < flags.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger("samv3d")


def _labels_tracks(scene, args):
    from samv3d.errors import InputError
    from samv3d.scene import Tracks

    if scene.labels is None:
        raise InputError(f"{scene.path}: --masks labels needs a labels/ folder with one label map per frame")
    consistent = scene.labels_consistent if args.ids is None else args.ids == "consistent"
    return Tracks.from_label_maps(scene.labels, consistent=consistent)


def _scene_geometry(scene, args):
    from samv3d.errors import InputError

    if scene.geometry is None:
        raise InputError(
            f"{scene.path}: the scene has no depth + cameras; --geometry {args.geometry} needs them "
            "(a depth/ folder and cameras.json, or an RGB-D layout)"
        )
    return scene.geometry


#: ``--masks`` choices: name -> callable(scene, args) -> Tracks
MASK_SOURCES = {"labels": _labels_tracks}
#: ``--geometry`` choices: name -> callable(scene, args) -> Geometry
GEOMETRY_SOURCES = {"auto": _scene_geometry, "rgbd": _scene_geometry}


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def add_parser(subparsers, common) -> None:
    p = subparsers.add_parser(
        "map",
        parents=[common],
        help="lift multi-view masks into a labelled point cloud and a fused instance map",
        description=(
            "Lift every frame's masks through depth and cameras into 3D, fuse the views in a voxel "
            "map with confidence-weighted votes, and write SCENE.ply (x y z, rgb, int32 instance, "
            "float32 score) plus the scene.map/ bundle (map.json, objects/<id>.ply, scene.npz, "
            "cameras.json) next to it."
        ),
    )
    p.add_argument("scene", metavar="SCENE", help="scene folder (samv3d layout, RGB-D layouts, ...)")
    p.add_argument("-o", "--output", default="scene.ply", metavar="OUT.ply",
                   help="output scene cloud; the bundle goes to OUT.map/ (default scene.ply)")
    p.add_argument("--masks", choices=sorted(MASK_SOURCES), default="labels",
                   help="where the masks come from (labels: the scene's labels/ folder)")
    p.add_argument("--ids", choices=("consistent", "per-view"), default=None,
                   help="label ids denote one object across views (consistent) or only within a view "
                        "(per-view: masks are associated across views by 3D overlap); default: the scene's own flag")
    p.add_argument("--geometry", choices=sorted(GEOMETRY_SOURCES), default="auto",
                   help="where depth and cameras come from (auto/rgbd: the scene folder's)")
    p.add_argument("--voxel-size", type=_positive, default=None, metavar="M",
                   help="voxel edge in scene units (metres for metric depth); default derived from the scene")
    p.add_argument("--vote-threshold", type=float, default=None, metavar="F",
                   help="minimum vote share for a voxel to take an instance (default 0.5)")
    p.add_argument("--depth-min", type=float, default=None, metavar="M", help="drop points closer than this")
    p.add_argument("--depth-max", type=float, default=None, metavar="M", help="drop points farther than this")
    p.add_argument("--conf-min", type=float, default=None, metavar="C",
                   help="absolute depth-confidence threshold (VGGT depth_conf >= 1)")
    p.add_argument("--conf-percentile", type=float, default=None, metavar="P",
                   help="drop the lowest P%% of each frame's depth confidences")
    p.add_argument("--erode", type=int, default=None, metavar="PX",
                   help="ignore mask evidence within PX pixels of mask boundaries")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame (default 1)")
    p.add_argument("--max-frames", type=int, default=None, help="use at most this many frames")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help='JSON config {"lift": {...}, "fuse": {...}} (fields of LiftConfig / FuseConfig)')
    p.set_defaults(func=run)


def _configs(args):
    from mapping.config import FuseConfig, LiftConfig
    from samv3d.errors import InputError

    lift, fuse = {}, {}
    if args.config is not None:
        try:
            doc = json.loads(Path(args.config).read_text())
        except FileNotFoundError:
            raise InputError(f"{args.config}: config file does not exist") from None
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"{args.config}: cannot read config ({e})") from None
        if not isinstance(doc, dict) or set(doc) - {"lift", "fuse"}:
            raise InputError(f"{args.config}: config must be a JSON object with 'lift' and/or 'fuse' sections")
        lift, fuse = dict(doc.get("lift", {})), dict(doc.get("fuse", {}))
    for flag, key in (("depth_min", "depth_min"), ("depth_max", "depth_max"), ("conf_min", "conf_min"),
                      ("conf_percentile", "conf_drop_percentile"), ("erode", "boundary_erosion_px")):
        v = getattr(args, flag)
        if v is not None:
            lift[key] = v
    for flag, key in (("voxel_size", "voxel_size"), ("vote_threshold", "vote_threshold")):
        v = getattr(args, flag)
        if v is not None:
            fuse[key] = v
    try:
        return LiftConfig.from_dict(lift), FuseConfig.from_dict(fuse)
    except (TypeError, ValueError) as e:
        raise InputError(f"{args.config or 'flags'}: {e}") from None


def run(args) -> int:
    from samv3d.errors import InputError
    from samv3d.io import load_scene
    from samv3d.io.atomic import check_writable
    from samv3d.pipeline import map_scene

    out = Path(args.output)
    if out.suffix.lower() not in (".ply", ".map"):
        raise InputError(f"{out}: -o must end in .ply (scene cloud + bundle) or .map (bundle only)")
    check_writable(out)
    lift_cfg, fuse_cfg = _configs(args)
    if args.stride < 1:
        raise InputError(f"--stride must be >= 1, got {args.stride}")
    progress = not args.quiet
    scene = load_scene(args.scene, stride=args.stride, max_frames=args.max_frames, progress=progress or None)
    geometry = GEOMETRY_SOURCES[args.geometry](scene, args)
    tracks = MASK_SOURCES[args.masks](scene, args)
    m = map_scene(scene, tracks, out, lift_cfg, fuse_cfg, geometry=geometry, progress=progress,
                  meta={"command": {"masks": args.masks, "ids": "consistent" if tracks.consistent else "per-view",
                                    "geometry": args.geometry}})
    fr = m.meta["fuse"]
    log.info(
        "wrote %s (+ %s/): %d objects, %d points, %d unassigned; voxel %.4g%s; %.1f%% of masked points unassigned",
        out, out.with_suffix(".map").name if out.suffix.lower() == ".ply" else out.name, m.n_objects, m.n_points,
        m.n_unassigned, m.voxel_size, " (auto)" if fuse_cfg.voxel_size is None else "",
        100 * fr["unassigned_masked_fraction"],
    )
    return 0
