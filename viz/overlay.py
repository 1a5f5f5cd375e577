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
    "draw_labels",
    "place_labels",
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

    img = _check_image(image)
    lab = np.asarray(labels)
    check_shape("labels", lab, img.shape[:2])
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be integer, got {lab.dtype}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    draw = (lab > 0) | (show_unassigned & (lab < 0))
    out = img.copy()  # the blend, on the drawn pixels only (the others keep their exact values)
    blend = (1 - alpha) * img[draw].astype(np.float32) + alpha * id_colors(lab[draw]).astype(np.float32)
    out[draw] = np.clip(np.round(blend), 0, 255).astype(np.uint8)
    H, W = lab.shape
    thick = 1 if max(H, W) < 400 else 2
    pos, txt = [], []
    rank, boxes = _label_boxes(lab)
    palette = id_colors(np.array([b[0] for b in boxes], dtype=np.int64)).tolist()
    for (i, r, (y0, y1, x0, x1), area), c in zip(boxes, palette):
        if contours:
            # traced in the label's bounding box grown by one pixel (the same contours as in the
            # whole image: nothing else is non-zero there), shifted back by ``offset``
            m = (rank[y0:y1, x0:x1] == r).astype(np.uint8)
            cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
            cv2.drawContours(out, cs, -1, tuple(c), thick)
        if ids and area >= min_label_area:
            # the distance to the nearest pixel off the mask (the image border counts as off it)
            # is the same in the grown box as in the whole image (the box's ring is off the mask
            # wherever it lies inside the image), and so is the first maximum in raster order.
            # The box starts at a column that is a multiple of 16: OpenCV's (IPP) transform
            # rounds by column phase, and so gives the whole image's float values bit for bit
            xa = x0 - x0 % 16
            m = np.zeros((y1 - y0 + 2, x1 - xa + 2), np.uint8)  # the box, padded by one pixel
            m[1:-1, 1:-1] = rank[y0:y1, xa:x1] == r
            dist = cv2.distanceTransform(m, cv2.DIST_L2, 3)[1:-1, 1:-1]
            v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
            pos.append((xa + u, y0 + v))
            txt.append(str(i))
    if pos:
        out = draw_labels(out, np.array(pos, dtype=np.float64), txt)
    return out


def _label_boxes(lab: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int, tuple[int, int, int, int], int]]]:
    """``(rank, boxes)``: ``rank`` (H, W) int32 is 0 off the labels and ``r`` on the ``r``-th
    id > 0 of ``lab`` (ascending); ``boxes`` lists ``(id, r, (y0, y1, x0, x1), area)`` per id:
    its bounding box grown by one pixel on each side within the image (rows ``y0:y1``, columns
    ``x0:x1``) and its pixel count."""
    fg = lab > 0
    present = np.unique(lab[fg])
    rank = np.zeros(lab.shape, dtype=np.int32)
    if len(present) == 0:
        return rank, []
    ys, xs = np.nonzero(fg)
    r = (np.searchsorted(present, lab[ys, xs]) + 1).astype(np.int32)
    rank[ys, xs] = r
    n = len(present) + 1
    H, W = lab.shape
    lo_y, lo_x = np.full(n, H, np.int64), np.full(n, W, np.int64)
    hi_y, hi_x = np.zeros(n, np.int64), np.zeros(n, np.int64)
    np.minimum.at(lo_y, r, ys)
    np.minimum.at(lo_x, r, xs)
    np.maximum.at(hi_y, r, ys)
    np.maximum.at(hi_x, r, xs)
    area = np.bincount(r, minlength=n)
    boxes = []
    for k in range(1, n):
        box = (max(int(lo_y[k]) - 1, 0), min(int(hi_y[k]) + 2, H), max(int(lo_x[k]) - 1, 0), min(int(hi_x[k]) + 2, W))
        boxes.append((int(present[k - 1]), k, box, int(area[k])))
    return rank, boxes


def place_labels(points_uv: np.ndarray, box_sizes: np.ndarray, image_size: tuple[int, int],
                 priority: Sequence[float] | None = None, pad: int = 2) -> list[tuple[int, tuple[int, int, int, int], bool]]:
    """Decluttered label boxes: greedy, in ``priority`` order (highest first; default input order),
    each label goes centred on its point, else at one of 8 positions around it (one box height or
    width away: drawn with a leader line), else is skipped. No two placed boxes (grown by ``pad``)
    overlap, and every box lies inside the image.

    Parameters: ``points_uv`` (n, 2) pixel anchors (u, v) = (x, y); ``box_sizes`` (n, 2) text box
    (width, height) in pixels; ``image_size`` (H, W).

    Returns ``[(index, (x0, y0, x1, y1), moved), ...]`` in placement order (boxes half-open).
    """
    uv = np.asarray(points_uv, dtype=np.float64).reshape(-1, 2)
    bs = np.asarray(box_sizes, dtype=np.int64).reshape(-1, 2)
    check_shape("box_sizes", bs, (len(uv), 2))
    H, W = image_size
    order = np.arange(len(uv)) if priority is None else np.argsort(-np.asarray(priority, dtype=np.float64), kind="stable")
    placed: list[tuple[int, tuple[int, int, int, int], bool]] = []
    taken = np.zeros((H, W), dtype=bool)
    for i in order:
        u, v = uv[i]
        if not (np.isfinite(u) and np.isfinite(v)) or not (0 <= u < W and 0 <= v < H):
            continue
        w, h = (int(x) for x in bs[i])
        offsets = [(0.0, 0.0)] + [(dx * (w / 2 + h), dy * 1.5 * h) for dx, dy in
                                  ((0, -1), (0, 1), (1, 0), (-1, 0), (1, -1), (-1, -1), (1, 1), (-1, 1))]
        for k, (ox, oy) in enumerate(offsets):
            x0, y0 = int(round(u + ox - w / 2)), int(round(v + oy - h / 2))
            x1, y1 = x0 + w, y0 + h
            if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
                continue
            if taken[max(0, y0 - pad):y1 + pad, max(0, x0 - pad):x1 + pad].any():
                continue
            taken[y0:y1, x0:x1] = True
            placed.append((int(i), (x0, y0, x1, y1), k > 0))
            break
    return placed


def draw_labels(image: np.ndarray, points_uv: np.ndarray, texts: Sequence[str], scale: float | None = None,
                priority: Sequence[float] | None = None, declutter: bool = True) -> np.ndarray:
    """Draw ``texts`` at pixel positions ``points_uv`` (white with a black outline).

    With ``declutter`` (default) labels never overlap (:func:`place_labels`, in ``priority``
    order): a label that does not fit on its point goes next to it with a leader line and a dot on
    the point, or is left out when no place around it is free.

    Conventions: (u, v) = (x, y) pixel coordinates; labels outside the image are skipped.
    """
    import cv2

    img = np.ascontiguousarray(image.copy())
    texts = list(texts)
    uv = np.asarray(points_uv, dtype=np.float64)
    if uv.size == 0:
        uv = uv.reshape(0, 2)
    check_shape("points_uv", uv, (len(texts), 2))
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")
    H, W = img.shape[:2]
    fs = scale if scale is not None else max(0.4, min(H, W) / 600.0)
    th = max(1, int(round(fs * 2)))
    line = cv2.LINE_AA
    font = cv2.FONT_HERSHEY_SIMPLEX
    sizes = [cv2.getTextSize(t, font, fs, th) for t in texts]
    # the box of a label: its text plus the outline's width on each side and the baseline
    boxes = np.array([[tw + th + 2, tht + base + th + 2] for (tw, tht), base in sizes], dtype=np.int64).reshape(-1, 2)
    if declutter:
        placed = place_labels(uv, boxes, (H, W), priority)
    else:
        placed = []
        for i, (u, v) in enumerate(uv):
            if np.isfinite(u) and np.isfinite(v) and 0 <= u < W and 0 <= v < H:
                w, h = boxes[i]
                x0, y0 = int(round(u - w / 2)), int(round(v - h / 2))
                placed.append((i, (x0, y0, x0 + int(w), y0 + int(h)), False))
    for i, (x0, y0, x1, y1), moved in placed:  # leader lines first, so no line crosses a label
        if moved:
            u, v = (int(round(c)) for c in uv[i])
            # from the point to the nearest point of the label's box
            tx, ty = min(max(u, x0), x1 - 1), min(max(v, y0), y1 - 1)
            cv2.line(img, (u, v), (tx, ty), (0, 0, 0), th + 2, line)
            cv2.line(img, (u, v), (tx, ty), (255, 255, 255), max(1, th - 1), line)
            cv2.circle(img, (u, v), th + 1, (255, 255, 255), -1, line)
    for i, (x0, y0, x1, y1), moved in placed:
        (tw, tht), base = sizes[i]
        org = (int(round((x0 + x1 - tw) / 2)), int(round((y0 + y1 + tht - base) / 2)))
        cv2.putText(img, texts[i], org, font, fs, (0, 0, 0), th + 2, line)
        cv2.putText(img, texts[i], org, font, fs, (255, 255, 255), th, line)
    return img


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
