"""2D overlays: instance masks over photos, contact sheets, side-by-side method comparisons, and
reprojection overlays (the fused 3D instances rendered from a frame's own camera, laid over it).

Label maps are (H, W) integer arrays, 0 = no object (``-1`` = unassigned point, drawn grey only
when ``show_unassigned``), ids coloured with :func:`viz.colors.id_colors`, the same colours as
every render and PLY.

Conventions: images (H, W, 3) uint8 RGB; (u, v) = (x, y) with integer pixel centres.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from samv3d.scene import check_shape
from viz.colors import id_colors

__all__ = [
    "overlay_labels",
    "contact_sheet",
    "side_by_side",
    "reprojection_overlay",
    "add_title",
]


def _check_image(image: np.ndarray, what: str = "image") -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"{what} must be (H, W, 3) uint8, got shape {img.shape} dtype {img.dtype}")
    return img


def overlay_labels(
    image: np.ndarray,
    labels: np.ndarray,
    alpha: float = 0.5,
    contours: bool = True,
    ids: bool = True,
    show_unassigned: bool = False,
    min_label_area: int = 30,
) -> np.ndarray:
    """Draw a label map over an image: alpha-filled masks, contours and id numbers.

    Parameters
    ----------
    image : (H, W, 3) uint8
    labels : (H, W) int, 0 = none, -1 = unassigned, > 0 instance ids
    alpha : fill opacity in [0, 1]
    contours : draw each mask's outline (``cv2.findContours``) in its colour, 2 px on large images
    ids : write each id at its mask's most interior point (distance-transform maximum)
    min_label_area : masks smaller than this many pixels get no id text

    Returns
    -------
    (H, W, 3) uint8 new image.
    """
    import cv2

    from viz.views import draw_labels

    img = _check_image(image)
    lab = np.asarray(labels)
    check_shape("labels", lab, img.shape[:2])
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be integer, got {lab.dtype}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    draw = (lab > 0) | (show_unassigned & (lab < 0))
    cols = id_colors(lab)
    out = img.astype(np.float32)
    out[draw] = (1 - alpha) * out[draw] + alpha * cols[draw].astype(np.float32)
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)
    present = [int(i) for i in np.unique(lab) if i > 0]
    H, W = lab.shape
    thick = 1 if max(H, W) < 400 else 2
    pos, txt = [], []
    for i in present:
        m = (lab == i).astype(np.uint8)
        if contours:
            cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            c = tuple(int(x) for x in id_colors(i))
            cv2.drawContours(out, cs, -1, c, thick)
        if ids and m.sum() >= min_label_area:
            dist = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
            v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
            pos.append((u, v))
            txt.append(str(i))
    if pos:
        out = draw_labels(out, np.array(pos, dtype=np.float64), txt)
    return out


def add_title(image: np.ndarray, title: str, height: int | None = None) -> np.ndarray:
    """Image with a black title bar of ``title`` above it."""
    import cv2

    img = _check_image(image)
    H, W = img.shape[:2]
    h = height or max(14, min(40, W // 16))
    bar = np.zeros((h, W, 3), dtype=np.uint8)
    fs = h / 36.0
    cv2.putText(bar, title, (4, int(h * 0.75)), cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def contact_sheet(
    images: Sequence[np.ndarray], names: Sequence[str] | None = None, cols: int | None = None, thumb_width: int = 320, gap: int = 4
) -> np.ndarray:
    """Tile images (resized to ``thumb_width``, aspect kept) into one sheet, optionally titled.

    Returns (H, W, 3) uint8 with a black background; ``cols`` defaults to ceil(sqrt(n)).
    """
    import cv2

    if len(images) == 0:
        raise ValueError("contact_sheet needs at least one image")
    if names is not None and len(names) != len(images):
        raise ValueError(f"contact_sheet: {len(images)} images but {len(names)} names")
    thumbs = []
    for i, im in enumerate(images):
        im = _check_image(im, f"images[{i}]")
        h = max(1, int(round(im.shape[0] * thumb_width / im.shape[1])))
        t = cv2.resize(im, (thumb_width, h), interpolation=cv2.INTER_AREA if im.shape[1] > thumb_width else cv2.INTER_NEAREST)
        if names is not None:
            t = add_title(t, str(names[i]))
        thumbs.append(t)
    n = len(thumbs)
    cols = cols or int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    th = max(t.shape[0] for t in thumbs)
    sheet = np.zeros((rows * th + (rows - 1) * gap, cols * thumb_width + (cols - 1) * gap, 3), dtype=np.uint8)
    for i, t in enumerate(thumbs):
        r, c = divmod(i, cols)
        y, x = r * (th + gap), c * (thumb_width + gap)
        sheet[y : y + t.shape[0], x : x + thumb_width] = t
    return sheet


def side_by_side(
    image: np.ndarray, labels_a: np.ndarray, labels_b: np.ndarray, titles: tuple[str, str] = ("A", "B"), alpha: float = 0.5, gap: int = 4
) -> np.ndarray:
    """Two methods' masks on the same frame, next to each other (for ``samv3d compare``)."""
    a = add_title(overlay_labels(image, labels_a, alpha), titles[0])
    b = add_title(overlay_labels(image, labels_b, alpha), titles[1])
    sep = np.zeros((a.shape[0], gap, 3), dtype=np.uint8)
    return np.concatenate([a, sep, b], axis=1)


def reprojection_overlay(imap, frame: int, image: np.ndarray, alpha: float = 0.5, **kw) -> tuple[np.ndarray, np.ndarray]:
    """Render the instance map from input frame ``frame``'s own camera and lay it over ``image``.

    Returns ``(overlay (H, W, 3) uint8, rendered id image (H, W) int32)``. The render is made at
    the photo's size (the camera is rescaled if the photo has another resolution). ``kw`` goes to
    :func:`viz.render.render_instance_map`.

    Conventions: ``image`` (H, W, 3) uint8 is frame ``frame`` of ``imap.cameras`` (OpenCV
    camera-from-world, integer pixel centres).
    """
    from viz.render import render_instance_map

    img = _check_image(image)
    r = render_instance_map(imap, imap.cameras, frame, color="instance", size=img.shape[:2], **kw)
    return overlay_labels(img, r.ids, alpha), r.ids
