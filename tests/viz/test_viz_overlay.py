"""2D overlays: blended masks, contours, labels, sheets, side-by-side, reprojection overlay."""

import numpy as np
import pytest

from viz.colors import id_colors
from viz.overlay import add_title, contact_sheet, overlay_labels, reprojection_overlay, side_by_side


def _frame():
    img = np.full((60, 80, 3), 200, np.uint8)
    lab = np.zeros((60, 80), np.int32)
    lab[10:40, 10:40] = 3
    lab[30:55, 45:75] = 12
    return img, lab


def test_overlay_blends_fill_and_draws_contours():
    img, lab = _frame()
    out = overlay_labels(img, lab, alpha=0.5, contours=False, ids=False)
    expect = np.round(0.5 * 200 + 0.5 * id_colors(3).astype(float)).astype(np.uint8)
    np.testing.assert_array_equal(out[20, 20], expect)
    np.testing.assert_array_equal(out[0, 0], [200, 200, 200])  # label 0 untouched
    out = overlay_labels(img, lab, alpha=0.5, contours=True, ids=False)
    np.testing.assert_array_equal(out[10, 25], id_colors(3))  # the outline is the pure id colour
    np.testing.assert_array_equal(out[54, 60], id_colors(12))
    np.testing.assert_array_equal(out[25, 25], expect)  # the interior stays blended
    labelled = overlay_labels(img, lab, alpha=0.5)
    # id text (white on a black outline) appears inside each mask, and only there
    for sl in ((slice(10, 40), slice(10, 40)), (slice(30, 55), slice(45, 75))):
        inside = labelled[sl].astype(int)
        # (OpenCV 5 anti-aliases all text; fill and outline alone have no such pixels)
        assert np.any(np.all(inside >= 235, axis=-1)) and np.any(np.all(inside <= 105, axis=-1))
    assert np.array_equal(labelled[:8], out[:8])


def test_overlay_rejects_bad_shapes():
    img, lab = _frame()
    with pytest.raises(ValueError, match="labels must have shape"):
        overlay_labels(img, lab[:10])
    with pytest.raises(ValueError, match="alpha"):
        overlay_labels(img, lab, alpha=2)


def test_contact_sheet_and_side_by_side_layout():
    img, lab = _frame()
    sheet = contact_sheet([img] * 5, names=[f"f{i}" for i in range(5)], thumb_width=40, gap=2)
    th = 30 + add_title(np.zeros((30, 40, 3), np.uint8), "x").shape[0] - 30  # thumb height with title
    assert sheet.shape == (2 * th + 2, 3 * 40 + 2 * 2, 3)
    assert sheet[:th, -40:].max() > 0 and sheet[th + 2 :, -40:].max() == 0  # 3rd cell drawn, 6th cell empty
    sbs = side_by_side(img, lab, np.zeros_like(lab), titles=("SAM-V", "baseline"))
    assert sbs.shape[1] == 2 * 80 + 4
    h = sbs.shape[0] - 60
    left, right = sbs[h:, :80], sbs[h:, 84:]
    assert not np.array_equal(left, right)
    np.testing.assert_array_equal(right, img)  # no masks on the right


def test_reprojection_overlay_draws_map_from_frame_camera():
    from types import SimpleNamespace

    from samv3d.scene import Cameras
    from viz.camera import intrinsics_from_fov, look_at

    H, W = 40, 50
    cams = Cameras(intrinsics_from_fov((H, W), 60), look_at([0, 0, -2], [0, 0, 0], [0, -1, 0]), (H, W))
    depth = np.full((H, W), 2.0)
    lab = np.full((H, W), -1, np.int32)
    lab[10:30, 10:25] = 7
    P = cams.unproject_depth(depth, 0).reshape(-1, 3)
    imap = SimpleNamespace(xyz=P, rgb=None, instance=lab.ravel(), score=None, objects=[], voxel_size=None, cameras=cams)
    photo = np.full((2 * H, 2 * W, 3), 90, np.uint8)  # the photo at twice the camera's resolution
    out, ids = reprojection_overlay(imap, 0, photo, point_size=2)
    assert out.shape == photo.shape and ids.shape == (2 * H, 2 * W)
    m = ids == 7
    assert abs(m.sum() - 4 * 20 * 15) <= 2 * (2 * 20 + 2 * 15) * 2  # the box, scaled 2x (edges +-)
    assert np.all(np.isin(ids[~m], [-1, 0])) and (ids == -1).mean() > 0.8  # the wall (borders may miss a row)


def _overlay_whole_image(img, lab, alpha=0.5, min_label_area=30):
    """overlay_labels as it was written before the per-box version: every label's contours and
    interior point found in the whole image (the reference the box version must equal)."""
    import cv2

    draw = lab > 0
    out = img.astype(np.float32)
    out[draw] = (1 - alpha) * out[draw] + alpha * id_colors(lab)[draw].astype(np.float32)
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)
    thick = 1 if max(lab.shape) < 400 else 2
    pos, txt = [], []
    for i in [int(i) for i in np.unique(lab) if i > 0]:
        m = (lab == i).astype(np.uint8)
        cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, cs, -1, tuple(int(x) for x in id_colors(i)), thick)
        if m.sum() >= min_label_area:
            dist = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
            v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
            pos.append((u, v))
            txt.append(str(i))
    from viz.overlay import draw_labels

    return draw_labels(out, np.array(pos, dtype=np.float64), txt) if pos else out


@pytest.mark.parametrize("shape", [(90, 130), (420, 500)])
def test_overlay_in_label_boxes_equals_the_whole_image_version(shape):
    """Contours and id positions are found in each label's box: the same pixels as in the whole
    image, for masks at the image border, in several pieces, with holes, one pixel wide, and blobs
    whose interior maximum is a plateau of ties."""
    import cv2

    rng = np.random.default_rng(3)
    H, W = shape
    lab = np.zeros((H, W), np.int32)
    for k in range(1, 40):  # rectangles (ties along their ridge) and discs anywhere, some clipped
        y, x = rng.integers(-10, H), rng.integers(-10, W)
        h, w = rng.integers(1, H // 3), rng.integers(1, W // 3)
        if k % 3:
            lab[max(y, 0):y + h, max(x, 0):x + w] = 10 * k
        else:
            cv2.circle(lab, (int(x), int(y)), int(min(h, w)), int(10 * k), -1)
    noise = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 4)
    blobs = np.digitize(noise, np.quantile(noise, np.linspace(0, 1, 12)[1:-1])) * 100 + 1000
    lab = np.where((lab == 0) & (noise > np.quantile(noise, 0.3)), blobs, lab)  # irregular blobs
    lab[H // 2, :] = 7  # one pixel wide, across the whole image
    lab[:, 0] = 9       # the left border column
    lab[rng.random((H, W)) < 0.02] = 5  # scattered pixels: one label in many pieces
    lab[lab == 40] = -1  # unassigned
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    np.testing.assert_array_equal(overlay_labels(img, lab, 0.5), _overlay_whole_image(img, lab, 0.5))
