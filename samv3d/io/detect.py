"""Detect which scene folder layout a path holds (see :func:`detect_layout`)."""

from __future__ import annotations

import re
from pathlib import Path

from samv3d.errors import InputError
from samv3d.io.images import is_image_file

__all__ = ["LAYOUTS", "detect_layout", "iggt_images_dir"]

#: layout names, in detection order
LAYOUTS = ("samv3d", "tum", "scannet", "7scenes", "iggt", "images")

_IGGT_STEM = re.compile(r"^(frame_\d+|\d+)$")


def iggt_images_dir(path: Path) -> Path | None:
    """The IGGT benchmark ``images/`` folder at or under ``path`` (a ``<stem>.jpg`` with a
    ``<stem>_label.npy`` beside it, stem ``frame_<digits>`` or ``<digits>``), else None."""
    for d in (path / "images", path):
        if not d.is_dir():
            continue
        for lab in d.glob("*_label.npy"):
            stem = lab.name[: -len("_label.npy")]
            if _IGGT_STEM.match(stem) and (d / f"{stem}.jpg").is_file():
                return d
    return None


def _has_images(d: Path) -> bool:
    return d.is_dir() and any(is_image_file(p) for p in d.iterdir())


def detect_layout(path: str | Path) -> str:
    """Name the layout of scene folder ``path``.

    Checked in this order:

    - ``"samv3d"``: ``cameras.json`` in the folder;
    - ``"tum"``: TUM RGB-D sequence (``rgb.txt`` with ``depth.txt``);
    - ``"scannet"``: ScanNet exported frames (``color/``, ``depth/`` and ``pose/`` folders);
    - ``"7scenes"``: 7-Scenes / tsdf-fusion (``frame-XXXXXX.color.{png,jpg}`` files, also in
      ``seq-XX/`` sub-folders);
    - ``"iggt"``: IGGT 3D-tracking benchmark (``images/frame_XXXXXX.jpg`` +
      ``frame_XXXXXX_label.npy``);
    - ``"images"``: a plain folder of images (or one with an ``images/`` sub-folder).

    Raises :class:`InputError` for a missing path, a file, or a folder with none of these.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: scene folder does not exist")
    if not p.is_dir():
        raise InputError(f"{p}: expected a scene folder, got a file")
    if (p / "cameras.json").is_file():
        return "samv3d"
    if (p / "rgb.txt").is_file() and (p / "depth.txt").is_file():
        return "tum"
    if all((p / s).is_dir() for s in ("color", "depth", "pose")):
        return "scannet"
    if any(p.glob("frame-*.color.*")) or any(q.is_dir() and any(q.glob("frame-*.color.*")) for q in p.glob("seq-*")):
        return "7scenes"
    if iggt_images_dir(p) is not None:
        return "iggt"
    if _has_images(p) or _has_images(p / "images"):
        return "images"
    entries = sorted(x.name for x in p.iterdir())[:8]
    what = "it is empty" if not entries else "found " + ", ".join(entries) + (", ..." if len(entries) == 8 else "")
    raise InputError(
        f"{p}: not a scene folder: no images and no known layout "
        f"(samv3d cameras.json, TUM rgb.txt, ScanNet color/, 7-Scenes frame-*.color.*, IGGT images/*_label.npy); {what}"
    )
