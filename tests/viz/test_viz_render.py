"""Software splatter and ray-cast renders: exact pixels on hand-made scenes."""

import numpy as np
import pytest

from samv3d.scene import Cameras
from viz.camera import OrthoCamera, intrinsics_from_fov, look_at
from viz.colors import BACKGROUND, ids_from_colors
from viz.render import fill_pinholes, render_meshes, render_points, splat

H, W = 48, 64


def _camera():
    K = intrinsics_from_fov((H, W), 60)
    T = look_at([0.3, -0.2, -3.0], [0.3, -0.2, 0.0], up=[0, -1, 0])
    return Cameras(K, T, (H, W))


def _hand_scene():
    """A wall at 3 m with two boxes in front (ids 5 at 2 m, 9 at 1.5 m overlapping it)."""
    cam = _camera()
    depth = np.full((H, W), 3.0)
    lab = np.full((H, W), -1, np.int32)
    depth[10:30, 12:40] = 2.0
    lab[10:30, 12:40] = 5
    depth[20:40, 30:50] = 1.5
    lab[20:40, 30:50] = 9
    depth[0:3, :] = 0  # invalid rows: nothing there
    pts = cam.unproject_depth(depth, 0)
    ok = np.isfinite(pts[..., 0])
    return cam, depth, lab, pts[ok], lab[ok]


def test_same_camera_one_pixel_splats_reproduce_labels_and_depth_exactly():
    cam, depth, lab, xyz, ids = _hand_scene()
    # shuffle: the z-buffer, not the point order, must decide
    perm = np.random.default_rng(0).permutation(len(xyz))
    r = render_points(xyz[perm], cam, 0, ids=ids[perm], point_size=1)
    expect_ids = np.where(depth > 0, lab, 0)
    np.testing.assert_array_equal(r.ids, expect_ids)
    np.testing.assert_allclose(r.depth, depth, atol=1e-6)
    # flat render decodes back to the id image
    np.testing.assert_array_equal(ids_from_colors(r.rgb), expect_ids)
    assert np.all(r.rgb[:3] == BACKGROUND)


def test_zbuffer_nearest_wins_whatever_the_order():
    # two points on the same pixel ray: the nearer one wins, in both orders
    cam = _camera()
    far = cam.unproject(np.array([[20.0, 30.0]]), np.array([4.0]), 0)
    near = cam.unproject(np.array([[20.0, 30.0]]), np.array([2.0]), 0)
    for xyz, ids in ((np.r_[far, near], [1, 2]), (np.r_[near, far], [2, 1])):
        r = render_points(xyz, cam, 0, ids=np.array(ids), point_size=3)
        assert r.ids[30, 20] == 2 and r.depth[30, 20] == pytest.approx(2.0)
        # a 3x3 square around (20, 30) and nothing else
        assert set(map(tuple, np.argwhere(r.ids > 0))) == {(y, x) for y in (29, 30, 31) for x in (19, 20, 21)}
        assert np.all(r.ids[29:32, 19:22] == 2)


def test_splat_conventions_even_size_and_footprint():
    uv = np.array([[10.0, 5.0], [3.4, 7.6]])
    z = np.array([1.0, 1.0])
    idx = splat(uv, z, (12, 16), k=2)
    # k=2 covers i-1..i (and rows alike); 3.4 rounds to 3, 7.6 to 8
    assert set(map(tuple, np.argwhere(idx == 0))) == {(4, 9), (4, 10), (5, 9), (5, 10)}
    assert set(map(tuple, np.argwhere(idx == 1))) == {(7, 2), (7, 3), (8, 2), (8, 3)}
    # footprint 2.0 at u=10.0: pixel centres in [9, 11] -> 3 columns; at u=10.5: [9.5, 11.5] -> 10, 11
    idx = splat(np.array([[10.0, 5.0], [10.5, 9.5]]), z, (12, 16), footprint=2.0)
    assert sorted(set(np.argwhere(idx == 0)[:, 1])) == [9, 10, 11]
    assert sorted(set(np.argwhere(idx == 1)[:, 1])) == [10, 11]
    assert sorted(set(np.argwhere(idx == 1)[:, 0])) == [9, 10]
    # tiny footprints still draw their own pixel; points behind the camera draw nothing
    idx = splat(np.array([[2.2, 3.9], [5.0, 5.0]]), np.array([1.0, -1.0]), (12, 16), footprint=0.1)
    assert list(map(tuple, np.argwhere(idx >= 0))) == [(4, 2)]


def test_voxel_footprint_splats_cover_a_wall_without_holes_or_growth():
    # a fronto-parallel square of points on a 1 cm grid at 2 m; f*voxel/z = footprint
    cam = _camera()
    f = cam.K[0, 0, 0]
    g = np.arange(-0.2, 0.2001, 0.01)
    X, Y = np.meshgrid(g, g)
    c = cam.centers[0]
    xyz = np.c_[X.ravel() + c[0], Y.ravel() + c[1], np.full(X.size, 2.0 + c[2])]
    r = render_points(xyz, cam, 0, ids=np.full(len(xyz), 3), voxel_size=0.01)
    mask = r.ids == 3
    # the square spans 0.41 m (41 cells of 1 cm) -> 0.41 * f / 2 px on each axis
    expect = 0.41 * f / 2.0
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    assert abs(len(cols) - expect) <= 1.0 and abs(len(rows) - expect) <= 1.0
    inner = mask[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
    assert inner.all()  # no holes


def test_rescaled_render_and_orthographic_camera():
    cam, depth, lab, xyz, ids = _hand_scene()
    # half resolution: the camera is rescaled, the boxes land on the downsampled label map
    r = render_points(xyz, cam, 0, ids=ids, size=(H // 2, W // 2), point_size=1)
    small = np.where(depth > 0, lab, 0)[::2, ::2]
    for i in (5, 9):
        a, b = r.ids == i, small == i
        assert (a & b).sum() / (a | b).sum() > 0.8
    # orthographic: a point at camera-frame (x, y) lands at scale * (x, y) + (cx, cy)
    T = look_at([0, 0, 5], [0, 0, 0], up=[0, 1, 0])
    ortho = OrthoCamera(T, scale=10.0, cx=20.0, cy=15.0, size=(31, 41))
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0]])
    pc = pts @ T[:3, :3].T + T[:3, 3]
    r = render_points(pts, ortho, ids=np.array([1, 2]), point_size=1)
    assert r.ids[15, 20] == 1
    v, u = int(round(10 * pc[1, 1] + 15)), int(round(10 * pc[1, 0] + 20))
    assert r.ids[v, u] == 2 and (r.ids > 0).sum() == 2
    np.testing.assert_allclose(r.depth[15, 20], 5.0)


def test_fill_pinholes_closes_gaps_not_edges():
    idx = np.full((7, 7), -1, np.int64)
    idx[1:6, 1:6] = 0
    idx[3, 3] = -1  # a one-pixel hole
    z = np.array([1.0])
    out = fill_pinholes(idx, z)
    assert out[3, 3] == 0
    assert (out >= 0).sum() == 25  # the silhouette did not grow


def test_shaded_mode_keeps_ids_and_varies_brightness():
    cam, depth, lab, xyz, ids = _hand_scene()
    flat = render_points(xyz, cam, 0, ids=ids, point_size=1)
    sh = render_points(xyz, cam, 0, ids=ids, point_size=1, mode="shaded")
    np.testing.assert_array_equal(sh.ids, flat.ids)
    np.testing.assert_array_equal(sh.depth, flat.depth)
    m = flat.ids == 5
    ratio = sh.rgb[m].astype(float).sum(1) / np.maximum(flat.rgb[m].astype(float).sum(1), 1)
    assert ratio.max() <= 1.0 + 1e-6 and ratio.min() < 0.8  # lit interior, darkened outline
    assert np.median(ratio) > 0.6


def test_bad_inputs():
    cam = _camera()
    with pytest.raises(ValueError, match="xyz must have shape"):
        render_points(np.zeros((4, 2)), cam)
    with pytest.raises(ValueError, match="mode"):
        render_points(np.zeros((4, 3)), cam, mode="pretty")
    with pytest.raises(ValueError, match="colors must be uint8"):
        render_points(np.zeros((4, 3)), cam, colors=np.zeros((4, 3)))
    with pytest.raises(IndexError):
        render_points(np.zeros((4, 3)), cam, frame=3)


def test_mesh_raycast_matches_plane_depth_and_point_render():
    cam, depth, lab, xyz, ids = _hand_scene()

    def quad(z, x0, x1, y0, y1):
        # world = camera-frame offset by the centre (camera axes = world axes here, up to signs)
        T = cam.cam_from_world[0]
        corners_cam = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
        Rt = T[:3, :3].T
        V = (corners_cam - T[:3, 3]) @ Rt.T
        return V.astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.uint32)

    wall = quad(3.0, -5, 5, -5, 5)
    r = render_meshes([wall], cam, 0, ids=[4])
    np.testing.assert_allclose(r.depth, 3.0, atol=1e-5)  # t_hit is z-depth: rays have camera z = 1
    assert np.all(r.ids == 4)
    np.testing.assert_array_equal(ids_from_colors(r.rgb), r.ids)
    # a box face whose pixel-centre footprint matches columns 12..39 / rows 10..29 at z = 2
    K = cam.K[0]
    x0, x1 = (11.5 - K[0, 2]) / K[0, 0] * 2, (39.5 - K[0, 2]) / K[0, 0] * 2
    y0, y1 = (9.5 - K[1, 2]) / K[1, 1] * 2, (29.5 - K[1, 2]) / K[1, 1] * 2
    r = render_meshes([wall, quad(2.0, x0, x1, y0, y1)], cam, 0, ids=[-1, 5])
    expect = np.full((H, W), -1)
    expect[10:30, 12:40] = 5
    np.testing.assert_array_equal(r.ids, expect)
    sh = render_meshes([wall], cam, 0, mode="shaded")
    assert sh.rgb.mean() > 0 and not np.array_equal(sh.rgb, r.rgb)


def test_mesh_raycast_orthographic_topdown():
    from viz.camera import topdown_camera

    # a 1 m x 0.5 m table top at z = 0.2 with a 0.2 m box (id 2) on it, seen from above
    table = (np.array([[-0.5, -0.25, 0.2], [0.5, -0.25, 0.2], [0.5, 0.25, 0.2], [-0.5, 0.25, 0.2]], np.float32),
             np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
    import trimesh

    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    box.apply_translation([0.1, 0.0, 0.3])
    cam = topdown_camera([-0.5, -0.25, 0.2], [0.5, 0.25, 0.4], up=[0, 0, 1], size=101, margin=0.0)
    r = render_meshes([table, box], cam, ids=[1, 2])
    H, W = cam.size
    assert (H, W) == (51, 101)
    # box top 0.2 m nearer than the table: depth difference exactly 0.2 along the view axis
    d_table = np.median(r.depth[r.ids == 1])
    d_box = np.median(r.depth[r.ids == 2])
    np.testing.assert_allclose(d_table - d_box, 0.2, atol=1e-5)
    # the box covers 0.2 m x 0.2 m = 20 x 20 px at 100 px/m (101 px for 1 m: 100 px/m)
    assert abs(int((r.ids == 2).sum()) - 20 * 20) <= 2 * 21
    assert (r.ids[1:-1, 1:-1] > 0).all()  # the table fills the frame (its edges lie exactly on border pixel centres)


def test_fill_pinholes_with_tol_closes_see_through_pixels():
    # a near surface (z = 1) with one pixel showing a far point (z = 5) and one empty pixel
    idx = np.full((7, 7), 0, np.int64)
    idx[2, 2] = 1  # far point seen through a pinhole
    idx[4, 4] = -1
    idx[:, 6] = 1  # a far column along the right edge: an edge, not a pinhole
    z = np.array([1.0, 5.0])
    out = fill_pinholes(idx, z, tol=0.5)
    assert out[2, 2] == 0 and out[4, 4] == 0
    assert np.all(out[:, 6] == 1)
    # without tol only the empty pixel is a gap
    out = fill_pinholes(idx, z)
    assert out[2, 2] == 1 and out[4, 4] == 0


def test_trim_edges_takes_back_the_halo_rim_only():
    from viz.render import trim_edges

    H, W = 12, 14
    # a far wall point covering everything (index 0, z 5) and a near 5 x 5 square of 1-px points
    # (z 1) whose halo makes it 7 x 7; one lone near point with a 3 x 3 halo over background
    idx = np.full((H, W), 0, np.int64)
    uv = [[-10.0, -10.0]]
    z = [5.0]
    for y in range(3, 8):
        for x in range(3, 8):
            uv.append([x, y])
            z.append(1.0)
    idx[2:9, 2:9] = 1 + 5 * 2 + 2  # halo pixels: the nearest point (centre of the square)
    for k, (x, y) in enumerate(uv[1:], start=1):
        idx[int(y), int(x)] = k
    idx[0:3, 11:14] = -1
    uv.append([12.4, 0.6])  # lands in pixel (1, 12)
    z.append(1.0)
    lone = len(z) - 1
    idx[0:3, 11:14] = lone
    uv, z = np.array(uv), np.array(z)
    out = trim_edges(idx, uv, z, tol=0.5)
    near = (out >= 1) & (out <= 25)
    # the halo ring goes back to the wall; every pixel a point lands in stays
    assert set(map(tuple, np.argwhere(near))) == {(y, x) for y in range(3, 8) for x in range(3, 8)}
    assert np.all(out[2, 2:9] == 0) and np.all(out[8, 2:9] == 0)
    # the lone splat keeps its own pixel; its halo over the image border (empty) and the wall
    # (farther) goes
    assert out[1, 12] == lone and (out == lone).sum() == 1
    # one-pixel holes are no edges: a surface around a hole keeps its halo there
    idx2 = np.full((9, 9), 1, np.int64)
    idx2[4, 4] = -1
    out2 = trim_edges(idx2, np.array([[0.0, 0.0], [4.0, 3.0]]), np.array([5.0, 1.0]), tol=0.5)
    assert (out2 == 1)[1:-1, 1:-1].sum() == 7 * 7 - 1


def test_voxel_render_silhouette_does_not_grow_over_a_far_wall():
    # a near 0.5 m square (5 cm voxels, ~1.4 px footprints at 2 m) in front of a far wall: the
    # near region matches the square's projected extent, without holes; untrimmed footprints
    # stick out by a pixel
    cam = _camera()
    f = cam.K[0, 0, 0]
    c = cam.centers[0]
    g = np.arange(-0.25, 0.2501, 0.05)
    X, Y = np.meshgrid(g, g)
    near = np.c_[X.ravel() + c[0], Y.ravel() + c[1], np.full(X.size, 2.0 + c[2])]
    gw = np.arange(-3.5, 3.5001, 0.05)
    Xw, Yw = np.meshgrid(gw, gw)
    wall = np.c_[Xw.ravel() + c[0], Yw.ravel() + c[1], np.full(Xw.size, 4.0 + c[2])]
    xyz = np.concatenate([near, wall])
    ids = np.r_[np.full(len(near), 3), np.full(len(wall), 1)]
    r = render_points(xyz, cam, 0, ids=ids, voxel_size=0.05)
    r0 = render_points(xyz, cam, 0, ids=ids, voxel_size=0.05, edge_trim=False)
    np.testing.assert_array_equal(ids_from_colors(r.rgb), r.ids)
    # 0.5 m between the outer point centres: 0.5 * f / 2 px, plus the pixel each lands in
    expect = 0.5 * f / 2.0 + 1
    m = r.ids == 3
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    assert abs(len(cols) - expect) <= 1.0 and abs(len(rows) - expect) <= 1.0, (len(rows), len(cols), expect)
    assert m[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1].all()  # no holes
    assert (r.ids[~m] == 1).all()  # the wall shows everywhere else, no gaps
    m0 = r0.ids == 3
    assert m0.sum() > m.sum() and (m0 | m).sum() == m0.sum()  # only the rim went
    w0 = len(np.flatnonzero(m0.any(axis=0)))
    assert w0 >= len(cols) + 1


def test_close_holes_fills_enclosed_gaps_only():
    from viz.render import close_holes

    H, W = 20, 24
    idx = np.full((H, W), 1, np.int64)  # a far wall (point 1, z 5)
    idx[2:17, 2:14] = 0  # a near surface (point 0, z 1)
    idx[5:8, 5:8] = 1  # a 3x3 pinhole showing the wall
    idx[10:12, 5:7] = -1  # a 2x2 empty gap
    idx[4:14, 11:13] = 1  # a 10x2 slot: larger than max_area
    z = np.array([1.0, 5.0])
    out = close_holes(idx, z, tol=0.5, max_area=9)
    assert (out[5:8, 5:8] == 0).all() and (out[10:12, 5:7] == 0).all()
    assert (out[4:14, 11:13] == 1).all()  # a real opening stays open
    # the wall around the near surface is not enclosed by it: silhouettes do not grow
    assert (out[:2] == 1).all() and (out[:, 14:] == 1).all() and (out[17:] == 1).all()
    assert ((out == 0).sum() - (idx == 0).sum()) == 9 + 4
    # a gap touching the image border is not a hole
    idx2 = np.zeros((8, 8), np.int64)
    idx2[0:2, 3:5] = -1
    assert (close_holes(idx2, z, tol=0.5, max_area=9)[0:2, 3:5] == -1).all()
    # an empty gap on the edge between a near and a far surface is shared by nearest pixel: the
    # near surface does not grow over the far one
    idx3 = np.zeros((8, 8), np.int64)
    idx3[:, 4:] = 1
    idx3[3:5, 3:5] = -1
    out3 = close_holes(idx3, z, tol=0.5, max_area=9)
    np.testing.assert_array_equal(out3, np.where(np.arange(8)[None, :] >= 4, 1, 0) * np.ones((8, 1), np.int64))
    # far pixels seen through a notch in the near surface's edge are not enclosed by it: kept
    idx4 = np.zeros((8, 8), np.int64)
    idx4[:, 5:] = 1
    idx4[3:5, 4] = 1
    assert (close_holes(idx4, z, tol=0.5, max_area=9)[3:5, 4] == 1).all()


def test_close_holes_on_a_steep_surface():
    # a surface receding 0.3 per pixel (every pixel lies > tol behind one 2 px away, so the
    # see-through test flags nearly all of it) with a 2x2 empty gap: the gap still closes
    from viz.render import close_holes

    H, W = 12, 12
    idx = np.arange(H * W, dtype=np.int64).reshape(H, W)
    z = 1.0 + 0.3 * np.tile(np.arange(W, dtype=np.float64), H)
    idx[5:7, 5:7] = -1
    out = close_holes(idx, z, tol=0.5, max_area=9)
    assert (out[5:7, 5:7] >= 0).all()
    # the gap took the points around it, nothing else changed
    keep = np.ones((H, W), bool)
    keep[5:7, 5:7] = False
    np.testing.assert_array_equal(out[keep], idx[keep])
    assert set(out[5:7, 5:7].ravel() % W) <= {4, 5, 6, 7}


def test_open3d_clean_up_in_image_space():
    # the Open3D path's clean-up on a rendered depth/colour pair (no Open3D needed): a near
    # surface at 0.1 m (5 mm voxels: a 30 px footprint, drawn at most 15 px wide) over a wall
    from viz.colors import BACKGROUND
    from viz.offscreen import _clean_open3d

    H, W, f = 240, 320, 600.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    cam = Cameras(K[None], np.eye(4)[None], np.array([[H, W]]))
    depth = np.full((H, W), 1.0, np.float32)
    depth[40:200, 60:260] = 0.1
    depth[100:140, 140:180] = 1.0  # a real 40 x 40 px opening showing the wall
    depth[60:62, 80:82] = 0.0  # a 2 x 2 px gap in the near surface
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[...] = 100
    rgb[depth == 0.1] = 200
    rgb[depth == 0] = BACKGROUND
    o_rgb, o_d = _clean_open3d(rgb, depth, cam, np.zeros((0, 3)), 0.005, 1.0)
    assert (o_d[100:140, 140:180] == 1.0).all()  # the opening stays (capped footprint)
    assert (o_d[60:62, 80:82] == np.float32(0.1)).all() and (o_rgb[60:62, 80:82] == 200).all()


def test_splat_with_every_depth_equal_is_valid(recwarn):
    # one depth for all points: z-buffer keys must stay finite (ties go to the lower index)
    uv = np.array([[3.0, 3.0], [4.6, 3.0], [6.0, 6.0]])
    idx = splat(uv, np.full(3, 2.0), (10, 10), footprint=3.0)
    assert not [w for w in recwarn.list if issubclass(w.category, RuntimeWarning)]
    assert idx[3, 3] == 0 and idx[3, 4] == 0 and idx[3, 5] == 1 and idx[6, 6] == 2


def test_consistency_colours_come_from_the_callers_scores():
    """``color="consistency"``: viridis of ``{id: score}`` from the caller, each object's own
    score without it, grey for unscored or unassigned points."""
    from types import SimpleNamespace

    from viz.colors import UNASSIGNED, scalar_colors
    from viz.render import fusion_scores, point_colors, render_instance_map

    objs = [SimpleNamespace(id=1, score=0.25), SimpleNamespace(id=2, score=float("nan")), SimpleNamespace(id=5, score=1.0)]
    m = SimpleNamespace(xyz=np.zeros((5, 3)), rgb=np.zeros((5, 3), np.uint8), instance=np.array([1, 2, 5, -1, 7]),
                        score=np.ones(5), objects=objs, voxel_size=None, cameras=None, point_attrs={})
    assert fusion_scores(m) == {1: 0.25, 5: 1.0}
    own = point_colors(m, "consistency")
    np.testing.assert_array_equal(own, scalar_colors(np.array([0.25, np.nan, 1.0, np.nan, np.nan]), 0.0, 1.0))
    given = point_colors(m, "consistency", {2: 0.5, 7: 0.0})
    np.testing.assert_array_equal(given, scalar_colors(np.array([np.nan, 0.5, np.nan, np.nan, 0.0]), 0.0, 1.0))
    assert tuple(given[0]) == tuple(UNASSIGNED)  # unscored: grey
    with pytest.raises(TypeError, match="render_views"):
        render_instance_map(m, _camera(), [0, 1])


def test_render_points_culls_without_changing_the_picture():
    """render_points splats only the points that can reach the image (in front of the camera,
    near the frame), with the whole cloud's index bits: the picture is the one splatting and
    cleaning every point gives, including depth ties decided by point order."""
    from viz.render_common import camera_at, project_view
    from viz.colors import id_colors
    from viz.splat import _clean_footprints, _splat_sizes

    rng = np.random.default_rng(5)
    n = 40_000
    xyz = np.c_[rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-2, 6, n)]
    xyz[:500, 2] = 2.0  # a slab of equal depths: ties go to the lower point index
    xyz[500:1000] = xyz[:500]  # duplicated points (exact ties) ...
    xyz[1000:1500] = xyz[:500]
    xyz[1000:1500, 2] -= np.geomspace(1e-15, 1e-11, 500)  # ... and nearer by less than a depth quantum or so
    ids = rng.integers(-1, 30, n).astype(np.int32)
    colors = id_colors(ids)
    K = np.array([[60.0, 0, 40], [0, 60, 30], [0, 0, 1]])
    cams = Cameras(K[None], np.eye(4)[None], np.array([[60, 80]]))
    for vs in (0.05, 0.2):
        r = render_points(xyz, cams, 0, colors=colors, ids=ids, voxel_size=vs)
        cam, (H, W) = camera_at(cams, 0, None)
        uv, z = project_view(cam, xyz)
        _, fp = _splat_sizes(cam, z, None, vs, 1.0)
        index = splat(uv, z, (H, W), footprint=fp)
        s_px = np.minimum(np.broadcast_to(fp, z.shape)[index[index >= 0]], 15)
        index = _clean_footprints(index, uv, z, s_px, vs)
        hit = index >= 0
        assert 0.2 < hit.mean() < 1 and (z <= 0).sum() > 1000 and np.any((z > 0) & ~(np.abs(uv[:, 0] - 40) < 60))
        np.testing.assert_array_equal(r.ids[hit], ids[index[hit]])
        np.testing.assert_array_equal(r.ids[~hit], 0)
        np.testing.assert_array_equal(r.depth[hit], z[index[hit]].astype(np.float32))
