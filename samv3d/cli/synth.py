"""``samv3d synth OUT``: write a procedural synthetic tabletop scene with ground truth."""

from __future__ import annotations

import logging
import time

from samv3d.cli._args import image_size

log = logging.getLogger("samv3d")


def add_parser(subparsers, common) -> None:
    p = subparsers.add_parser(
        "synth",
        parents=[common],
        help="write a synthetic tabletop scene (RGB, depth, labels, cameras, GT meshes)",
        description=(
            "Render a procedural tabletop scene (table, floor and objects of several shapes) from "
            "cameras on a ring around it, on the CPU with Open3D ray casting, and write it in the "
            "samv3d layout plus gt/ (objects.json, meshes/<id>.ply, depth_clean.npz)."
        ),
    )
    p.add_argument("out", metavar="OUT", help="output scene folder")
    p.add_argument("--views", type=int, default=8, help="number of cameras (default 8)")
    p.add_argument("--objects", type=int, default=6, help="number of objects (default 6)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--size", type=image_size, default=(480, 640), metavar="WxH", help="image size WxH (default 640x480)")
    p.add_argument("--fov", type=float, default=60.0, help="horizontal field of view, degrees (default 60)")
    p.add_argument("--depth-noise", type=float, default=0.0, metavar="M", help="Gaussian depth noise std in metres")
    p.add_argument(
        "--depth-noise-model", choices=("constant", "quadratic"), default="constant",
        help="constant std, or std growing as depth^2 (--depth-noise is then the std at 1 m)",
    )
    p.add_argument("--depth-dropout", type=float, default=0.0, metavar="F", help="fraction of depth pixels set invalid")
    p.add_argument("--color-noise", type=float, default=0.0, metavar="S", help="Gaussian RGB noise std in 8-bit levels")
    p.add_argument("--touching", action="store_true", help="place some objects in contact")
    p.add_argument("--thin", action="store_true", help="include a thin standing plate and a thin rod")
    p.add_argument("--stacked", action="store_true", help="rest one object on top of another")
    p.add_argument("--occlusion", action="store_true", help="low cameras and a tight layout (objects occlude each other)")
    p.add_argument("--no-floor", action="store_true", help="no floor under the table (background depth invalid)")
    p.add_argument("--no-shadows", action="store_true", help="no cast shadows")
    p.add_argument("--depth-format", choices=("png", "npy"), default="png", help="depth files: uint16 mm PNG or float32 npy")
    p.set_defaults(func=run)


def run(args) -> int:
    from samv3d.errors import InputError
    from samv3d.synth import make_scene, write_synth

    if args.views < 1:
        raise InputError(f"--views must be >= 1, got {args.views}")
    if args.objects < 0:
        raise InputError(f"--objects must be >= 0, got {args.objects}")
    if args.depth_noise < 0 or args.color_noise < 0:
        raise InputError("--depth-noise and --color-noise must be >= 0")
    if not 0.0 <= args.depth_dropout < 1.0:
        raise InputError(f"--depth-dropout must be in [0, 1), got {args.depth_dropout}")
    if not 1.0 <= args.fov <= 170.0:
        raise InputError(f"--fov must be in [1, 170] degrees, got {args.fov}")
    options = dict(
        views=args.views,
        objects=args.objects,
        seed=args.seed,
        size=args.size,  # image_size parses WxH into (H, W), make_scene's order
        depth_noise=args.depth_noise,
        color_noise=args.color_noise,
        touching=args.touching,
        thin=args.thin,
        occlusion=args.occlusion,
        stacked=args.stacked,
        depth_dropout=args.depth_dropout,
        depth_noise_model=args.depth_noise_model,
        fov=args.fov,
        floor=not args.no_floor,
        shadows=not args.no_shadows,
        progress=not args.quiet,
    )
    t0 = time.perf_counter()
    try:
        synth = make_scene(**options)
    except ValueError as e:  # inconsistent options (e.g. --stacked with only thin objects)
        raise InputError(str(e)) from e
    out = write_synth(synth, args.out, depth_format=args.depth_format, progress=False if args.quiet else None)
    H, W = args.size
    log.info(
        "wrote %s: %d views %dx%d, %d objects (%s) in %.1f s",
        out, args.views, W, H, len(synth.objects), ", ".join(f"{o.id}:{o.shape}" for o in synth.objects), time.perf_counter() - t0,
    )
    return 0
