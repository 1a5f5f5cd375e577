"""Open3D OffscreenRenderer path (optional): same camera model and colours as the splatter.

Skipped where the renderer cannot start (Open3D 0.20 on a CPU machine without Debian's
``libvulkan1 mesa-vulkan-drivers``); the subprocess time-out keeps a hung renderer from
hanging the suite.
"""

import numpy as np
import pytest

from samv3d.scene import Cameras
from viz.camera import intrinsics_from_fov, look_at
from viz.colors import ids_from_colors
from viz.render import RendererUnavailable, render_points, render_points_open3d


def test_open3d_render_agrees_with_splatter():
    H, W = 72, 96
    cam = Cameras(intrinsics_from_fov((H, W), 60), look_at([0, 0, -2], [0, 0, 0], [0, -1, 0]), (H, W))
    depth = np.full((H, W), 2.0)
    lab = np.full((H, W), -1, np.int32)
    depth[15:50, 20:60] = 1.6
    lab[15:50, 20:60] = 4
    depth[30:65, 50:85] = 1.2
    lab[30:65, 50:85] = 11
    P = cam.unproject_depth(depth, 0).reshape(-1, 3)
    ids = lab.ravel()
    try:
        r = render_points_open3d(P, cam, 0, ids=ids, point_size=2, timeout=90)
    except RendererUnavailable as e:
        pytest.skip(str(e))
    ref = render_points(P, cam, 0, ids=ids, point_size=2)
    np.testing.assert_array_equal(ids_from_colors(r.rgb), r.ids)  # exact palette colours came back
    for i in (4, 11):
        a, b = r.ids == i, ref.ids == i
        assert (a & b).sum() / (a | b).sum() > 0.95, i
    both = (r.depth > 0) & (ref.depth > 0)
    assert np.median(np.abs(r.depth[both] - ref.depth[both])) < 0.05


def test_open3d_pixel_centre_convention():
    # single points land in the same pixel as in the splatter: integer (u, v) = pixel centres
    H, W = 60, 80
    cam = Cameras(intrinsics_from_fov((H, W), 60), look_at([0, 0, -2], [0, 0, 0], [0, -1, 0]), (H, W))
    uv = np.array([[40.0, 30.0], [10.0, 50.0], [70.3, 5.6], [20.45, 40.55]])
    P = cam.unproject(uv, np.full(4, 2.0), 0)
    try:
        r = render_points_open3d(P, cam, 0, ids=np.arange(1, 5), point_size=1, timeout=90)
    except RendererUnavailable as e:
        pytest.skip(str(e))
    for i, (y, x) in enumerate([(30, 40), (50, 10), (6, 70), (41, 20)], start=1):
        assert np.argwhere(r.ids == i).tolist() == [[y, x]], i
