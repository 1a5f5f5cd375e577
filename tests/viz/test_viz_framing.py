"""Framing of the standard views on room-like scenes: objects, not structure; the captured side;
views filled; walls in front clipped; top-down labels that never overlap."""

import numpy as np

from mapping.instance_map import InstanceMap
from samv3d.scene import Cameras
from viz.camera import intrinsics_from_fov, look_at
from viz.views import _near_clipped, fit_view, framing_bounds, orbit_azimuths, orbit_for_map, place_labels


def _room(cameras=None):
    """A 6 x 4 m floor (an object spanning the room: structure), a back wall (unassigned) and two
    small boxes (objects 2 and 3) near the middle."""
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-3, 3, 4000), rng.uniform(-2, 2, 4000), np.zeros(4000)]
    wall = np.c_[rng.uniform(-3, 3, 3000), np.full(3000, 2.0), rng.uniform(0, 2.5, 3000)]
    b2 = rng.uniform([-0.6, -0.2, 0.0], [-0.2, 0.2, 0.4], (800, 3))
    b3 = rng.uniform([0.3, -0.3, 0.0], [0.7, 0.1, 0.3], (800, 3))
    xyz = np.concatenate([floor, wall, b2, b3])
    inst = np.concatenate([np.full(4000, 1), np.full(3000, -1), np.full(800, 2), np.full(800, 3)])
    rgb = np.full((len(xyz), 3), 128, np.uint8)
    return InstanceMap.from_points(xyz, rgb, inst, voxel_size=0.02, cameras=cameras)


def _cams_looking(dirs, size=(48, 64)):
    K = intrinsics_from_fov(size, 60)
    Ts = [look_at(-2.5 * np.asarray(d, float) + [0, 0, 1.2], [0, 0, 0.2], up=[0, 0, 1]) for d in dirs]
    return Cameras(np.repeat(K[None], len(Ts), 0), np.stack(Ts), size)


def test_framing_is_on_the_objects_not_the_structure():
    lo, hi = framing_bounds(_room())
    # the two boxes span x in [-0.6, 0.7], y in [-0.3, 0.2]: the room-wide floor is left out
    assert lo[0] > -1.0 and hi[0] < 1.1 and lo[1] > -0.6 and hi[1] < 0.5, (lo, hi)


def test_fit_view_fills_the_image_centred():
    size = (48, 64)
    K = intrinsics_from_fov(size, 60)
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1, -0.5, -0.5], [1, 0.5, 0.5], (5000, 3)) + [3.0, 0.0, 0.0]
    T0 = look_at([-20.0, 1.0, 0.0], [3.0, 0.0, 0.0], up=[0, 0, 1])  # far away and off-centre
    T = fit_view(T0, K, size, pts, margin=0.04, quantile=0.0)
    np.testing.assert_allclose(T[:3, :3], T0[:3, :3])  # orientation kept
    pc = pts @ T[:3, :3].T + T[:3, 3]
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    H, W = size
    fill = max((u.max() - u.min()) / (W - 1 - 2 * 0.04 * W), (v.max() - v.min()) / (H - 1 - 2 * 0.04 * H))
    assert 0.93 < fill <= 1.01, fill
    assert abs(0.5 * (u.max() + u.min()) - K[0, 2]) < 1.0 and abs(0.5 * (v.max() + v.min()) - K[1, 2]) < 1.0


def test_orbit_on_the_captured_side_and_full_turntable_around_objects():
    # cameras all looking towards +y (a room scanned from one side)
    one_side = _cams_looking([[np.sin(a), np.cos(a), 0.0] for a in np.radians([-30, -10, 0, 15, 30])])
    az = orbit_azimuths(one_side, np.array([0, 0, 1.0]), 5)
    assert az is not None and len(az) == 5
    # in orbit_cameras' basis for up = z (a = x, b = y) the cameras sit towards -y: azimuth -90
    assert abs(np.mean(az) + 90) < 3 and 2 * 45 <= az[-1] - az[0] <= 2 * 70, az
    around = _cams_looking([[np.cos(a), np.sin(a), 0.0] for a in np.radians(np.arange(0, 360, 45))])
    assert orbit_azimuths(around, np.array([0, 0, 1.0]), 8) is None
    # the orbit cameras of the one-sided room all stand on the cameras' side (y < object centre)
    cams = orbit_for_map(_room(one_side), n_views=5, size=(48, 64))
    assert np.all(cams.centers[:, 1] < 0), cams.centers


def test_points_in_front_of_the_framed_box_are_clipped():
    m = _room()
    box = framing_bounds(m)
    # from behind the wall (y > 2, looking at the boxes) the wall is in front: clipped
    T = look_at([0.0, 6.0, 1.5], [0.0, 0.0, 0.2], up=[0, 0, 1])
    sub = _near_clipped(m, T, box)
    assert not np.any(np.asarray(sub.instance) == -1)  # the wall (unassigned) is gone
    assert np.sum(np.asarray(sub.instance) == 2) == 800 and np.sum(np.asarray(sub.instance) == 3) == 800
    # from the open side nothing is in front
    T2 = look_at([0.0, -6.0, 1.5], [0.0, 0.0, 0.2], up=[0, 0, 1])
    assert np.sum(np.asarray(_near_clipped(m, T2, box).instance) == -1) == 3000


def test_place_labels_never_overlap_and_keep_the_important_ones():
    rng = np.random.default_rng(2)
    uv = np.concatenate([np.full((12, 2), 50.0) + rng.normal(0, 2, (12, 2)), [[150.0, 80.0]]])
    sizes = np.full((13, 2), [16, 10])
    prio = np.r_[np.arange(12), 100.0]
    placed = place_labels(uv, sizes, (120, 200), priority=prio)
    boxes = {i: b for i, b, _ in placed}
    # the isolated, most important label first, on its point; then the crowd's biggest, on its point
    assert placed[0][0] == 12 and not placed[0][2] and placed[1][0] == 11 and not placed[1][2]
    assert 2 <= len(placed) < 13  # some of the 12 crowded labels give way
    for i, (a0, b0, a1, b1) in boxes.items():
        assert 0 <= a0 and a1 <= 200 and 0 <= b0 and b1 <= 120
        for j, (c0, d0, c1, d1) in boxes.items():
            if i < j:
                assert a1 <= c0 or c1 <= a0 or b1 <= d0 or d1 <= b0, (i, j)  # disjoint
    # a moved label sits next to its point (within one box size and a half)
    for i, (x0, y0, x1, y1), moved in placed:
        if moved:
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            assert abs(cx - uv[i, 0]) <= 16 + 10 + 1 and abs(cy - uv[i, 1]) <= 1.5 * 10 + 1


def test_shaded_meshes_of_dark_objects_stay_visible():
    """A near-black object (a real capture's median colour) shaded on the black background: lit
    enough to see (mean channel >= 60), brightness still following the surface's slant."""
    from viz.render import render_meshes

    size = (40, 50)
    K = intrinsics_from_fov(size, 60)
    cam = Cameras(K[None], look_at([0.0, -3.0, 1.0], [0.0, 0.0, 0.0], up=[0, 0, 1])[None], size)
    V = np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1], [-1, 1, -1], [1, 1, -1]], np.float32)
    F = np.array([[0, 1, 2], [0, 2, 3], [0, 1, 5], [0, 5, 4]], np.uint32)  # a wall and a floor
    r = render_meshes([(V, F)], cam, 0, colors=np.array([[20, 20, 20]], np.uint8), mode="shaded")
    hit = r.ids > 0
    assert hit.mean() > 0.3
    lum = r.rgb[hit].astype(float).mean(axis=1)
    assert lum.mean() >= 60 and lum.max() <= 255
    assert lum.max() - lum.min() >= 5  # wall and floor are lit differently


def test_clipped_views_render_as_the_clipped_map():
    """The orbit's clipped views render the map with a mask (``only=``): the same picture as
    rendering the clipped map itself (:func:`_near_clipped`), colours given or not."""
    from viz.render import point_colors, render_instance_map
    from viz.views import _views

    m = _room()
    box = framing_bounds(m)
    T = look_at([0.0, 6.0, 1.5], [0.0, 0.0, 0.2], up=[0, 0, 1])
    K = np.array([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
    cams = Cameras(np.stack([K, K]), np.stack([T, look_at([0.0, -6.0, 1.5], [0.0, 0.0, 0.2], up=[0, 0, 1])]),
                   np.array([[48, 64], [48, 64]]))
    want = [render_instance_map(_near_clipped(m, cams.cam_from_world[f], box), cams, f) for f in range(2)]
    assert np.sum(want[0].ids == -1) == 0 and np.sum(want[1].ids == -1) > 50  # the wall: clipped in view 0 only
    for kw in ({}, {"colors": point_colors(m)}):
        got = list(_views(m, cams, range(2), clip_box=box, **kw))
        for g, w in zip(got, want):
            for x, y in zip(g, w):
                np.testing.assert_array_equal(x, y)
