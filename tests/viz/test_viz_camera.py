"""Virtual cameras: look-at, orbits, top-down orthographic views."""

import numpy as np

from samv3d.scene import Cameras
from viz.camera import estimate_up, fit_radius, intrinsics_from_fov, look_at, orbit_cameras, topdown_camera


def test_look_at_target_at_principal_point_and_up_is_up():
    K = intrinsics_from_fov((48, 64), 60)
    T = look_at([1.0, -2.0, 0.5], [0.2, 0.3, 0.1], up=[0, 0, 1])
    cam = Cameras(K, T, (48, 64))
    uv, z = cam.project(np.array([[0.2, 0.3, 0.1], [0.2, 0.3, 0.3]]), 0)
    np.testing.assert_allclose(uv[0], [31.5, 23.5], atol=1e-9)
    assert z[0] > 0
    assert uv[1, 1] < uv[0, 1] - 1  # a point above the target is higher in the image (smaller v)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) > 0


def test_orbit_views_circle_the_centre():
    c = np.array([0.5, -0.2, 0.3])
    cams = orbit_cameras(c, 2.0, 6, (30, 40), elevation_deg=20, up=[0, 0, 1])
    assert len(cams) == 6
    np.testing.assert_allclose(np.linalg.norm(cams.centers - c, axis=1), 2.0, atol=1e-9)
    # all at the same height: elevation 20 deg
    np.testing.assert_allclose(cams.centers[:, 2] - c[2], 2.0 * np.sin(np.radians(20)), atol=1e-9)
    for i in range(6):
        uv, _ = cams.project(c[None], i)
        np.testing.assert_allclose(uv[0], [19.5, 14.5], atol=1e-9)
    # evenly spaced in azimuth
    az = np.arctan2(cams.centers[:, 1] - c[1], cams.centers[:, 0] - c[0])
    steps = np.mod(np.diff(az), 2 * np.pi)
    np.testing.assert_allclose(steps, np.pi / 3, atol=1e-9)
    # the radius from fit_radius keeps a box's bounding sphere in view
    r = fit_radius([-1, -1, -1], [1, 1, 1], 60, (30, 40))
    assert r > np.sqrt(3) / np.sin(np.radians(60 * 30 / 40 / 2))


def test_estimate_up_from_cameras():
    cams = orbit_cameras([0, 0, 0], 3.0, 8, (30, 40), elevation_deg=35, up=[0, 0, 1])
    up = estimate_up(cams)
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(estimate_up(None), [0, -1, 0])


def test_topdown_camera_frames_box_and_looks_down():
    lo, hi = np.array([-1.0, -0.5, 0.0]), np.array([1.0, 0.5, 0.4])
    cam = topdown_camera(lo, hi, up=[0, 0, 1], size=200, margin=0.0)
    H, W = cam.size
    assert W == 200 and H == 101  # 199 px for 2 m, so 1 m needs 99.5 px + the centre pixel
    corners = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    uv, z = cam.project(corners)
    assert uv[:, 0].min() >= -1e-6 and uv[:, 0].max() <= W - 1 + 1e-6
    assert uv[:, 1].min() >= -1e-6 and uv[:, 1].max() <= H - 1 + 1e-6
    np.testing.assert_allclose(np.ptp(uv[:, 0]), W - 1, atol=1e-6)  # the long side fills the image
    top, bottom = cam.project(np.array([[0, 0, 0.4], [0, 0, 0.0]]))[1]
    assert top < bottom  # higher points are nearer to a top-down camera


def test_shape_errors_name_the_argument():
    import numpy as np
    import pytest

    from viz.render import shade
    from viz.overlay import draw_labels

    with pytest.raises(ValueError, match=r"lo must have shape \(3\)"):
        topdown_camera([0, 0], [1, 1, 1], [0, 0, 1])
    img = np.zeros((8, 10, 3), np.uint8)
    with pytest.raises(ValueError, match=r"points_uv must have shape \(2, 2\)"):
        draw_labels(img, [[1, 2, 3], [4, 5, 6]], ["a", "b"])
    assert np.array_equal(draw_labels(img, [], []), img)  # nothing to draw
    with pytest.raises(ValueError, match=r"rgb must have shape \(8, 10, 3\)"):
        shade(img[:, :5], np.ones((8, 10), np.float32), None)


def test_scene_bounds_converts_only_the_sample():
    """scene_bounds selects the finite points and the 200 k sample before converting them to
    float64: the same bounds as converting every point first (float32 and float64 input,
    non-finite rows, more points than the sample)."""
    from viz.camera import scene_bounds

    def reference(xyz, quantile):
        P = np.asarray(xyz, dtype=np.float64)
        P = P[np.all(np.isfinite(P), axis=1)]
        if len(P) > 200_000:
            P = P[np.random.default_rng(0).choice(len(P), 200_000, replace=False)]
        return np.quantile(P, quantile, axis=0), np.quantile(P, 1 - quantile, axis=0)

    rng = np.random.default_rng(4)
    big = rng.normal(size=(250_000, 3)) * [1.0, 2.0, 0.5] + [0.1, 0.2, 0.3]
    big[::1000, 1] = np.nan
    big[5, 2] = np.inf
    for xyz in (big, big.astype(np.float32), big[:5000], big[:5000].astype(np.float32)):
        for q in (0.002, 0.01):
            got, want = scene_bounds(xyz, q), reference(xyz, q)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
            assert got[0].dtype == np.float64 and np.all(got[1] - got[0] > 0.5)
    # the sample matters: bounds of all points differ from those of the sample
    assert not np.array_equal(scene_bounds(big, 0.002)[0], np.nanquantile(np.where(np.isfinite(big), big, np.nan), 0.002, axis=0))
