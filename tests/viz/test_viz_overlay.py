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
