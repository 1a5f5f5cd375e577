"""Assemble a :class:`~samv3d.scene.Scene` from per-frame file records (shared by every loader).

A loader parses its layout into :class:`FrameRecord` s (which files, which K and pose), then
:func:`assemble_scene` reads the files, checks sizes, and builds ``Frames``/``Cameras``/
``Geometry``. Pose helpers turn camera-to-world matrices (ScanNet, TUM, 7-Scenes) into
camera-from-world ones, re-orthonormalising near-rigid poses and rejecting the rest.
"""

from __future__ import annotations

import functools
import logging
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from tqdm.auto import tqdm

from samv3d.errors import InputError
from samv3d.io.images import read_rgb, resize_labels_nearest
from samv3d.scene import Cameras, DepthSensor, Frames, Geometry, Scene, invert_pose, orthonormalize_pose

__all__ = [
    "FrameRecord",
    "assemble_scene",
    "natural_key",
    "select_frames",
    "read_matrix_txt",
    "check_K",
    "check_cam_from_world",
    "cam_from_world_from_c2w",
    "POSE_TOL",
]

log = logging.getLogger("samv3d.io")

#: tolerance of pose re-orthonormalisation: max |R^T R - I| of the stored rotation block.
POSE_TOL = 1e-2


def natural_key(s: str) -> list:
    """Sort key: ``frame2`` < ``frame10`` (digit runs compare as numbers)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def select_frames(items: Sequence, stride: int = 1, max_frames: int | None = None) -> list:
    """Every ``stride``-th item, then the first ``max_frames`` of those."""
    if int(stride) < 1:
        raise InputError(f"stride must be >= 1, got {stride}")
    if max_frames is not None and int(max_frames) < 1:
        raise InputError(f"max_frames must be >= 1, got {max_frames}")
    out = list(items)[:: int(stride)]
    return out if max_frames is None else out[: int(max_frames)]


def read_matrix_txt(path: str | Path, shape: tuple[int, int], what: str) -> np.ndarray:
    """Read a whitespace-separated matrix text file of ``shape`` (extra all-zero/blank lines ok).

    ``inf``/``nan`` entries are parsed (callers decide what they mean).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} file does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read {what} file ({e})") from None
    try:
        vals = np.array([float(t) for t in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError as e:
        raise InputError(f"{path}: {what} file is not a numeric matrix ({e})") from None
    n = shape[0] * shape[1]
    if vals.size != n:
        raise InputError(f"{path}: {what} must be a {shape[0]}x{shape[1]} matrix ({n} numbers), found {vals.size} numbers")
    return vals.reshape(shape)


def check_K(K: np.ndarray, what: str) -> np.ndarray:
    """Validate a 3x3 intrinsics matrix (finite, positive focal lengths, last row [0, 0, 1]).

    Conventions: K in pixels, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (skew allowed).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"{what}: K must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError(f"{what}: K has non-finite entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{what}: K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-6) or abs(K[1, 0]) > 1e-9:
        raise InputError(f"{what}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    return K


def check_cam_from_world(T: np.ndarray, what: str, tol: float = POSE_TOL) -> np.ndarray:
    """Validate and re-orthonormalise a camera-from-world 4x4 (``InputError`` naming ``what``).

    Conventions: OpenCV camera-from-world ``[R | t]``; rotation blocks within ``tol`` of
    orthonormal (max ``|R^T R - I|``) are snapped to the nearest rotation (SVD); non-finite
    entries, a bad last row, larger deviations or reflections raise.
    """
    T = np.asarray(T, dtype=np.float64)
    try:
        return orthonormalize_pose(T, tol=tol, what=what)
    except ValueError as e:
        raise InputError(str(e)) from None


def cam_from_world_from_c2w(T: np.ndarray, what: str, tol: float = POSE_TOL) -> np.ndarray:
    """Camera-to-world 4x4 -> camera-from-world 4x4 (re-orthonormalised, then inverted).

    Conventions: input is the pose of the camera in the world (ScanNet, TUM, 7-Scenes files),
    output the OpenCV camera-from-world extrinsics ``x_cam = R x_world + t``.
    """
    return invert_pose(check_cam_from_world(T, what, tol))


@dataclass
class FrameRecord:
    """Files and camera of one frame, as a loader parsed them."""

    name: str
    image: Path
    depth: Path | None = None
    labels: Path | None = None
    confidence: Path | None = None
    K: np.ndarray | None = None
    cam_from_world: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def _size_str(shape) -> str:
    return f"{shape[1]}x{shape[0]}"


def _check_frame_names(records: Sequence[FrameRecord], root: Path) -> None:
    """Frame names become output file names (``masks/<name>.png``): each must be a relative
    path of plain names (``samv3d.atomic.check_relpath``: ``seq-01/frame-000000`` is fine,
    ``..``, absolute paths, NUL and over-long names are not) and unique."""
    from samv3d.atomic import check_relpath

    seen: dict[str, int] = {}
    for i, r in enumerate(records):
        check_relpath(r.name, f"{root}: frame {i} name")
        if r.name in seen:
            raise InputError(f"{root}: frames {seen[r.name]} and {i} are both named {r.name!r} (frame names must be unique)")
        seen[r.name] = i


def _check_all_or_none(records: Sequence[FrameRecord], root: Path) -> None:
    """Depth, K, poses and labels are given for every record or for none; depth needs K and
    poses; K and poses come together."""
    has_depth = [r.depth is not None for r in records]
    has_K = [r.K is not None for r in records]
    has_pose = [r.cam_from_world is not None for r in records]
    has_lab = [r.labels is not None for r in records]
    for flags, what in ((has_depth, "depth"), (has_K, "K"), (has_pose, "cam_from_world"), (has_lab, "labels")):
        if any(flags) and not all(flags):
            i = flags.index(False)
            raise InputError(f"{root}: frame {records[i].name} has no {what} but other frames do (all or none)")
    if any(has_depth) and not all(has_K):
        raise InputError(f"{root}: depth needs intrinsics K and poses for every frame")
    if any(has_K) != any(has_pose):
        raise InputError(f"{root}: frames need both K and cam_from_world, or neither")


def _read_frame(r: FrameRecord, *, read_depth, read_labels, read_confidence, resize_color_to_depth: bool,
                resize_labels_to_image: bool, depth_sensor: DepthSensor | None):
    """``(image, depth or None, confidence or None, labels or None)`` of one record, checked
    and resized as :func:`assemble_scene` describes."""
    img = read_rgb(r.image)
    d = c = lab = None
    if r.depth is not None:
        d = read_depth(r.depth)  # type: ignore[misc]
        if depth_sensor is not None:
            from samv3d.io.register import register_depth

            if d.shape != depth_sensor.size:
                raise InputError(
                    f"{r.depth}: depth is {_size_str(d.shape)} but the depth camera's calibration is for "
                    f"{_size_str(depth_sensor.size)}"
                )
            d = register_depth(d, depth_sensor.K, r.K, depth_sensor.color_from_depth, img.shape[:2])  # type: ignore[arg-type]
        if d.shape != img.shape[:2]:
            if resize_color_to_depth:
                img = cv2.resize(img, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_AREA)
            else:
                raise InputError(
                    f"{r.depth}: depth is {_size_str(d.shape)} but its image {r.image.name} is "
                    f"{_size_str(img.shape)} (W x H); depth and image must have the same size"
                )
        if r.confidence is not None:
            c = read_confidence(r.confidence)  # type: ignore[misc]
            if c.shape != d.shape:
                raise InputError(f"{r.confidence}: confidence is {_size_str(c.shape)} but depth is {_size_str(d.shape)}")
    if r.labels is not None:
        lab = read_labels(r.labels)  # type: ignore[misc]
        if lab.shape != img.shape[:2]:
            Hl, Wl = lab.shape
            Hi, Wi = img.shape[:2]
            ar_l, ar_i = Wl / Hl, Wi / Hi
            if resize_labels_to_image and abs(ar_l - ar_i) <= 1e-2 * max(1.0, ar_i):
                lab = resize_labels_nearest(lab, (Hi, Wi))
            else:
                raise InputError(
                    f"{r.labels}: label map is {_size_str(lab.shape)} but its image {r.image.name} is "
                    f"{_size_str(img.shape)} (W x H); labels and image must have the same size"
                )
    return img, d, c, lab


def assemble_scene(
    records: Sequence[FrameRecord],
    *,
    root: Path,
    layout: str,
    read_depth: Callable[[Path], np.ndarray] | None = None,
    read_labels: Callable[[Path], np.ndarray] | None = None,
    read_confidence: Callable[[Path], np.ndarray] | None = None,
    resize_color_to_depth: bool = False,
    resize_labels_to_image: bool = False,
    labels_consistent: bool = True,
    metric: bool = True,
    source: str = "rgbd",
    meta: dict | None = None,
    K_size: Sequence[tuple[int, int]] | None = None,
    depth_sensor: DepthSensor | None = None,
    progress: bool | None = None,
) -> Scene:
    """Read the files of ``records`` and build a :class:`Scene`.

    - Depth, when any record has it, must exist for all records and match its image size
      (or the image is resized to it with ``resize_color_to_depth``, INTER_AREA); all depth
      maps must share one size.
    - Labels must match their image size, or are resized by legacy nearest with
      ``resize_labels_to_image`` when the aspect ratios agree within 1e-2.
    - K and cam_from_world must be given for all records or none; K refers to the final image
      size unless ``K_size`` gives the (H, W) it refers to (then it is rescaled).
    - ``depth_sensor``: depth maps come from that camera (``depth_sensor.size``) and are
      registered into each colour image (:func:`samv3d.io.register.register_depth`); the
      records' K and cam_from_world are the colour camera's, at the image's own size.
    """
    if not records:
        raise InputError(f"{root}: no frames found")
    _check_frame_names(records, root)
    n = len(records)
    _check_all_or_none(records, root)
    has_K = [r.K is not None for r in records]

    read_one = functools.partial(
        _read_frame, read_depth=read_depth, read_labels=read_labels, read_confidence=read_confidence,
        resize_color_to_depth=resize_color_to_depth, resize_labels_to_image=resize_labels_to_image,
        depth_sensor=depth_sensor,
    )
    images, depths, labels, confs = [], [], [], []
    disable = (not progress) if progress is not None else (n < 64 or None)
    # decoding (cv2, numpy IO) releases the GIL: a few threads read frames in parallel; results
    # come back in order, and the first bad frame in order raises
    from samv3d.threads import n_threads

    workers = max(1, min(n_threads(), n))
    pool = ThreadPoolExecutor(max_workers=workers) if workers > 1 else None
    try:
        results = pool.map(read_one, records) if pool is not None else map(read_one, records)
        for r, (img, d, c, lab) in zip(records, tqdm(results, total=n, desc=f"reading {layout} scene", unit="frame", disable=disable, leave=False)):
            if d is not None:
                if depths and d.shape != depths[0].shape:
                    raise InputError(
                        f"{r.depth}: depth is {_size_str(d.shape)} but {records[0].depth.name} is "  # type: ignore[union-attr]
                        f"{_size_str(depths[0].shape)}; frames with depth must all have one size"
                    )
                depths.append(d)
                if c is not None:
                    confs.append(c)
            if lab is not None:
                labels.append(lab)
            images.append(img)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)  # on an error: drop frames not started yet
    if confs and len(confs) != len(depths):
        raise InputError(f"{root}: some frames have a confidence map and others do not (all or none)")

    frames = Frames(images, [r.name for r in records], [r.image for r in records])
    cameras = None
    if all(has_K):
        K = np.stack([r.K for r in records]).astype(np.float64)
        T = np.stack([r.cam_from_world for r in records]).astype(np.float64)
        sizes = frames.sizes
        if K_size is not None:
            cams = Cameras(K, T, np.asarray(K_size, dtype=np.int64).reshape(-1, 2) * np.ones((n, 1), np.int64))
            cameras = cams.rescaled(sizes) if not np.array_equal(cams.sizes, sizes) else cams
        else:
            cameras = Cameras(K, T, sizes)
    geometry = None
    if depths:
        geometry = Geometry(
            np.stack(depths),
            cameras,  # type: ignore[arg-type]
            confidence=np.stack(confs) if confs else None,
            metric=metric,
            source=source,
        )
    return Scene(
        frames=frames,
        geometry=geometry,
        labels=labels or None,
        labels_consistent=labels_consistent,
        cameras=cameras,
        path=Path(root),
        layout=layout,
        meta=dict(meta or {}),
        depth_sensor=depth_sensor,
    )
