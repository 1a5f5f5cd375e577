"""Reading and writing the per-frame files of scene folders: RGB images, depth maps, label maps.

Every reader raises :class:`samv3d.errors.InputError` naming the file and the problem (missing,
unreadable / corrupt, wrong channel count or dtype), so loaders never have to wrap them.

Conventions: images are returned as (H, W, 3) uint8 **RGB** (OpenCV's BGR is converted);
depth as (H, W) float32 metres with ``0`` meaning invalid (sentinels and non-finite values are
mapped to 0); label maps as (H, W) int32 instance ids with ``0`` = none (negative ids map to 0).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from samv3d.atomic import guard_path
from samv3d.errors import InputError

__all__ = [
    "IMAGE_EXTENSIONS",
    "is_image_file",
    "read_rgb",
    "read_depth_png",
    "read_depth_npy",
    "read_labels_png",
    "read_labels_npy",
    "read_array_npy",
    "write_rgb",
    "write_depth_png",
    "write_labels_png",
    "write_npy",
    "resize_labels_nearest",
    "export_frame_images",
]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def is_image_file(path: Path) -> bool:
    """True for a visible regular file with an image extension (case-insensitive)."""
    return path.suffix.lower() in IMAGE_EXTENSIONS and not path.name.startswith(".") and path.is_file()


def _read_bytes(path: Path, what: str) -> np.ndarray:
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except FileNotFoundError:
        raise InputError(f"{path}: {what} file does not exist") from None
    except IsADirectoryError:
        raise InputError(f"{path}: expected a {what} file, found a folder") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read {what} file ({e.strerror or e})") from None
    if data.size == 0:
        raise InputError(f"{path}: {what} file is empty")
    return data


def _decode(path: Path, flags: int, what: str) -> np.ndarray:
    data = _read_bytes(path, what)
    try:
        img = cv2.imdecode(data, flags)
    except cv2.error:
        img = None
    if img is None:
        raise InputError(f"{path}: cannot decode {what} (not an image, or corrupt/truncated)")
    return img


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB.

    Grey images are expanded to 3 channels, alpha is dropped, 16-bit images are scaled to 8 bit
    (OpenCV's ``IMREAD_COLOR``). EXIF orientation is applied (as an image viewer shows it).
    """
    path = Path(path)
    img = _decode(path, cv2.IMREAD_COLOR, "image")
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:  # pragma: no cover - cv2 guarantees it
        raise InputError(f"{path}: unsupported image format (shape {img.shape}, dtype {img.dtype})")
    return np.ascontiguousarray(img[:, :, ::-1])


def _read_single_channel_u16(path: Path, what: str, allow_u8: bool) -> np.ndarray:
    img = _decode(path, cv2.IMREAD_UNCHANGED, what)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            raise InputError(
                f"{path}: {what} PNG must have one channel, got {img.shape[2]} "
                f"(was an RGB visualisation saved instead of the raw map?)"
            )
    if img.dtype == np.uint16 or (allow_u8 and img.dtype == np.uint8):
        return img
    raise InputError(f"{path}: {what} PNG must be 16-bit unsigned (uint16), got {img.dtype}")


def read_depth_png(path: str | Path, depth_scale: float, invalid: Iterable[int] = (0,)) -> np.ndarray:
    """Read a 16-bit depth PNG as (H, W) float32 metres = value / ``depth_scale``.

    ``invalid`` raw values (e.g. ``0``, ``65535``) become ``0`` (invalid depth).
    """
    path = Path(path)
    if not (depth_scale > 0 and np.isfinite(depth_scale)):
        raise InputError(f"{path}: depth_scale must be a positive number, got {depth_scale}")
    raw = _read_single_channel_u16(path, "depth", allow_u8=False)
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    inv = [int(v) for v in invalid]
    if inv:
        bad = raw == np.uint16(inv[0])  # (one comparison per value: np.isin sorts)
        for v in inv[1:]:
            bad |= raw == np.uint16(v)
        depth[bad] = 0.0
    return depth


def read_array_npy(path: str | Path, what: str) -> np.ndarray:
    """``np.load`` a ``.npy`` file (no pickles) with an :class:`InputError` on failure."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {what} file does not exist")
    try:
        return np.load(path, allow_pickle=False)
    except Exception as e:  # ValueError, OSError, EOFError, UnpicklingError...
        raise InputError(f"{path}: cannot read {what} .npy file ({e})") from None


def read_depth_npy(path: str | Path, scale: float = 1.0) -> np.ndarray:
    """Read an (H, W) float ``.npy`` depth map as float32 metres (``value * scale``).

    Non-finite and negative values become ``0`` (invalid).
    """
    path = Path(path)
    d = read_array_npy(path, "depth")
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise InputError(f"{path}: depth array must be 2-D (H, W), got shape {d.shape}")
    if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
        raise InputError(f"{path}: depth array must be numeric, got {d.dtype}")
    d = d.astype(np.float32) * np.float32(scale)
    d[~(np.isfinite(d) & (d > 0))] = 0.0
    return d


def _labels_to_int32(lab: np.ndarray, path: Path) -> np.ndarray:
    if lab.ndim == 3 and lab.shape[-1] == 1:
        lab = lab[..., 0]
    if lab.ndim != 2:
        raise InputError(f"{path}: label map must be 2-D (H, W), got shape {lab.shape}")
    if np.issubdtype(lab.dtype, np.floating):
        if not np.all(np.isfinite(lab)) or np.any(lab != np.round(lab)):
            raise InputError(f"{path}: label map has non-integer values (dtype {lab.dtype})")
    elif not (np.issubdtype(lab.dtype, np.integer) or lab.dtype == np.bool_):
        raise InputError(f"{path}: label map must be integer, got {lab.dtype}")
    if lab.size and lab.max() > np.iinfo(np.int32).max:
        raise InputError(f"{path}: label id {lab.max()} does not fit in int32")
    out = lab.astype(np.int32)
    out[out < 0] = 0
    return out


def read_labels_png(path: str | Path) -> np.ndarray:
    """Read a single-channel 16-bit (or 8-bit) instance-id PNG as (H, W) int32 (0 = none)."""
    path = Path(path)
    return _labels_to_int32(_read_single_channel_u16(path, "label", allow_u8=True), path)


def read_labels_npy(path: str | Path) -> np.ndarray:
    """Read an (H, W) integer ``.npy`` instance-id map as int32 (0 and negative = none)."""
    path = Path(path)
    return _labels_to_int32(read_array_npy(path, "label"), path)


def resize_labels_nearest(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an (H, W) id map to ``size`` = (H', W') by legacy nearest sampling.

    Output pixel ``i`` takes source index ``floor(i * in / out)`` on each axis (PyTorch's
    legacy ``nearest``, the IGGT benchmark's rule); ids are never blended.
    """
    H, W = labels.shape
    Ho, Wo = (int(s) for s in size)
    if (H, W) == (Ho, Wo):
        return labels
    rows = np.minimum((np.arange(Ho) * H) // Ho, H - 1)
    cols = np.minimum((np.arange(Wo) * W) // Wo, W - 1)
    return labels[rows[:, None], cols[None, :]]


# --------------------------------------------------------------------------------------------
# writers (callers write into a temporary folder, see samv3d.atomic)
# --------------------------------------------------------------------------------------------


def _write_encoded(path: Path, ext: str, img: np.ndarray, params: list[int] | None = None) -> None:
    ok, buf = cv2.imencode(ext, img, params or [])
    if not ok:  # pragma: no cover
        raise OSError(f"{path}: OpenCV could not encode {ext}")
    guard_path(path)  # inside the active output root (samv3d.atomic)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf.tofile(str(path))


def write_rgb(path: str | Path, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an (H, W, 3) uint8 RGB image; the format follows the suffix (.png lossless, .jpg)."""
    path = Path(path)
    im = np.asarray(image)
    if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
        raise ValueError(f"{path}: image must be (H, W, 3) uint8, got shape {im.shape} dtype {im.dtype}")
    ext = path.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if ext in (".jpg", ".jpeg") else None
    _write_encoded(path, ext, np.ascontiguousarray(im[:, :, ::-1]), params)


def write_depth_png(path: str | Path, depth: np.ndarray, depth_scale: float) -> None:
    """Write (H, W) metres as a uint16 PNG of ``round(depth * depth_scale)``; invalid -> 0.

    Raises ``ValueError`` when a valid depth does not fit in 16 bits (use ``.npy`` depth or a
    smaller ``depth_scale``) or rounds to the invalid value 0.
    """
    path = Path(path)
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"{path}: depth must be 2-D (H, W), got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    q = np.zeros(d.shape, dtype=np.float64)
    q[valid] = np.rint(d[valid] * depth_scale)
    if valid.any() and q[valid].max() > 65535:
        raise ValueError(
            f"{path}: depth {d[valid].max():.3f} m does not fit a uint16 PNG at depth_scale "
            f"{depth_scale} (max {65535 / depth_scale:.3f} m); save depth as .npy or lower depth_scale"
        )
    q[valid & (q < 1)] = 1  # keep tiny valid depths valid
    _write_encoded(path, ".png", q.astype(np.uint16))


def write_labels_png(path: str | Path, labels: np.ndarray) -> None:
    """Write an (H, W) integer id map (0 = none) as a uint16 PNG (ids must be in 0..65535)."""
    path = Path(path)
    lab = np.asarray(labels)
    if lab.ndim != 2 or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"{path}: labels must be a 2-D integer array, got shape {lab.shape} dtype {lab.dtype}")
    if lab.size and (lab.min() < 0 or lab.max() > 65535):
        raise ValueError(f"{path}: label ids must be in 0..65535 for a uint16 PNG, got {lab.min()}..{lab.max()}")
    _write_encoded(path, ".png", lab.astype(np.uint16))


def write_npy(path: str | Path, array: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.asarray(array), allow_pickle=False)


def export_frame_images(source, folder: Path, names: Sequence[str]) -> list[str | None]:
    """Put each frame's photo of an exported map into ``folder`` as ``<name><ext>``.

    ``source`` is a :class:`samv3d.export.source.MapSource` (``image_path(i)``, ``image(i)``,
    ``map.cameras``). The original file is copied byte for byte when its size is the camera's;
    otherwise the photo resized to the camera's size is written as PNG. Returns the file names
    relative to ``folder`` (None for a frame whose photo is no longer on disk).
    """
    import shutil

    folder = Path(folder)
    out: list[str | None] = []
    sizes = source.map.cameras.sizes
    for i, name in enumerate(names):
        src = source.image_path(i)
        if src is None:
            out.append(None)
            continue
        H, W = (int(x) for x in sizes[i])
        same = False
        try:
            from PIL import Image

            with Image.open(src) as im:
                same = im.size == (W, H) and src.suffix.lower() in (".png", ".jpg", ".jpeg")
        except OSError:
            same = False
        rel = f"{name}{src.suffix.lower()}" if same else f"{name}.png"
        dst = folder / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if same:
            shutil.copyfile(src, dst)
        else:
            img = source.image(i)
            if img is None:
                out.append(None)
                continue
            write_rgb(dst, img)
        out.append(rel)
    return out
