"""ScanNet exported frames: K from intrinsic_depth, inverted poses, depth in metres, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from io_fixtures import inv, rigid, write_color, write_depth_u16, write_matrix
from samv3d.errors import InputError
from samv3d.io import detect_layout, load_scene

HC, WC = 30, 40  # colour (ScanNet: 968x1296)
HD, WD = 24, 32  # depth (ScanNet: 480x640)
KC = np.array([[36.6, 0, 20.2, 0], [0, 36.5, 15.1, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
KD = np.array([[28.9, 0, 15.9, 0], [0, 28.8, 11.9, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def make(root, n=3, seed=0, intrinsic_depth=True):
    rng = np.random.default_rng(seed)
    poses, raws = [], []
    for i in range(n):
        write_color(root / "color" / f"{i}.jpg", HC, WC, i)
        raw = rng.integers(300, 8000, (HD, WD)).astype(np.uint16)
        raw[0, :3] = 0
        write_depth_u16(root / "depth" / f"{i}.png", raw)
        T = rigid(rng)
        write_matrix(root / "pose" / f"{i}.txt", T)
        poses.append(T)
        raws.append(raw)
    write_matrix(root / "intrinsic" / "intrinsic_color.txt", KC)
    if intrinsic_depth:
        write_matrix(root / "intrinsic" / "intrinsic_depth.txt", KD)
    return poses, raws


def test_scannet_loader(tmp_path):
    poses, raws = make(tmp_path, n=3)
    # frame 10 sorts after 2 (natural order)
    write_color(tmp_path / "color" / "10.jpg", HC, WC, 9)
    write_depth_u16(tmp_path / "depth" / "10.png", raws[0])
    write_matrix(tmp_path / "pose" / "10.txt", poses[0])
    assert detect_layout(tmp_path) == "scannet"
    sc = load_scene(tmp_path)
    assert sc.layout == "scannet" and sc.frames.names == ["0", "1", "2", "10"]
    g = sc.geometry
    assert g.depth.shape == (4, HD, WD) and sc.frames.images[0].shape == (HD, WD, 3)
    np.testing.assert_allclose(g.cameras.K[1], KD[:3, :3])
    for i in range(3):
        np.testing.assert_allclose(g.cameras.cam_from_world[i], inv(poses[i]), atol=1e-9)
        np.testing.assert_allclose(g.depth[i], raws[i] / 1000.0, rtol=1e-6)
    assert g.depth[0, 0, 0] == 0 and g.metric
    # colour was resized to the depth size: the horizontal ramp stays a ramp
    assert sc.frames.images[0][5, 0, 0] < 20 and sc.frames.images[0][5, -1, 0] > 235


def test_scannet_color_resolution_and_rescaled_K(tmp_path):
    poses, raws = make(tmp_path, n=2, intrinsic_depth=False)
    sc = load_scene(tmp_path)  # K_color rescaled to the depth size, pixel-centre convention
    sx, sy = WD / WC, HD / HC
    K = sc.geometry.cameras.K[0]
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [KC[0, 0] * sx, KC[1, 1] * sy])
    np.testing.assert_allclose([K[0, 2], K[1, 2]], [(KC[0, 2] + 0.5) * sx - 0.5, (KC[1, 2] + 0.5) * sy - 0.5])
    sc = load_scene(tmp_path, resolution="color")
    assert sc.geometry.depth.shape == (2, HC, WC)
    np.testing.assert_allclose(sc.geometry.cameras.K[0], KC[:3, :3])
    # nearest upsampling keeps the raw values
    assert set(np.unique(sc.geometry.depth[1])) <= set(np.unique(raws[1].astype(np.float32) / np.float32(1000.0)))


def test_scannet_inf_pose_is_skipped_with_warning(tmp_path, caplog):
    make(tmp_path, n=3)
    write_matrix(tmp_path / "pose" / "1.txt", np.full((4, 4), -np.inf))
    with caplog.at_level("WARNING", logger="samv3d.io"):
        sc = load_scene(tmp_path)
    assert "skipped 1 ScanNet frame(s) with invalid (non-finite) poses: 1" in caplog.text
    assert sc.frames.names == ["0", "2"] and sc.meta["skipped_frames"] == ["1"]
    for i in (0, 2):
        write_matrix(tmp_path / "pose" / f"{i}.txt", np.full((4, 4), -np.inf))
    with pytest.raises(InputError, match="no frame with a valid pose is left"):
        load_scene(tmp_path)


def test_scannet_bad_input(tmp_path):
    poses, _ = make(tmp_path, n=2)
    T = poses[1].copy()
    T[:3, :3] *= 1.3
    write_matrix(tmp_path / "pose" / "1.txt", T)
    with pytest.raises(InputError, match=r"pose/1\.txt: rotation block is not orthonormal"):
        load_scene(tmp_path)
    write_matrix(tmp_path / "pose" / "1.txt", poses[1][:3])
    with pytest.raises(InputError, match=r"pose/1\.txt: pose must be a 4x4 matrix"):
        load_scene(tmp_path)
    write_matrix(tmp_path / "pose" / "1.txt", poses[1])
    (tmp_path / "depth" / "1.png").unlink()
    with pytest.raises(InputError, match=r"depth/1\.png: depth image of frame 1\.jpg does not exist"):
        load_scene(tmp_path)


def test_scannet_axis_align_matrix(tmp_path):
    poses, _ = make(tmp_path, n=2)
    rng = np.random.default_rng(7)
    A = rigid(rng)
    (tmp_path / "scene0000_00.txt").write_text(
        "colorHeight = 968\ncolorWidth = 1296\naxisAlignment = " + " ".join(f"{v:.17g}" for v in A.ravel()) + "\nsceneType = Kitchen\n"
    )
    sc = load_scene(tmp_path)
    np.testing.assert_allclose(sc.meta["axis_align_matrix"], A)
    np.testing.assert_allclose(sc.cameras.cam_from_world[1], inv(poses[1]), atol=1e-9)  # not applied by default
    al = load_scene(tmp_path, axis_align=True)
    assert al.meta["axis_aligned"]
    # the aligned world is A @ world: a camera centre moves with it
    np.testing.assert_allclose(al.cameras.centers[1], (A @ poses[1][:, 3])[:3], atol=1e-9)
    np.testing.assert_allclose(al.cameras.cam_from_world[1], inv(A @ poses[1]), atol=1e-9)
    (tmp_path / "scene0000_00.txt").unlink()
    with pytest.raises(InputError, match="axis_align needs <scene>.txt"):
        load_scene(tmp_path, axis_align=True)


def test_scannet_native_resolutions_register_depth_into_color(tmp_path):
    """Native ScanNet sizes (colour 1296x968, depth 640x480, different intrinsics): with
    resolution='color' a fronto-parallel step edge seen by the depth camera lands where the
    colour camera sees it (the depth K and the colour K differ in focal length and centre)."""
    import cv2

    Kc = np.array([[1170.2, 0, 647.8], [0, 1170.2, 483.8], [0, 0, 1.0]])
    Kd = np.array([[571.6, 0, 319.5], [0, 571.6, 239.5], [0, 0, 1.0]])
    (tmp_path / "intrinsic").mkdir()
    for name, K in (("intrinsic_color.txt", Kc), ("intrinsic_depth.txt", Kd)):
        M = np.eye(4)
        M[:3, :3] = K
        write_matrix(tmp_path / "intrinsic" / name, M)
    # a wall at 3 m with a box at 1.5 m covering x in [-0.3, 0.2] m, y in [-0.2, 0.25] m
    def render(K, H, W):
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        x = (u - K[0, 2]) / K[0, 0]
        y = (v - K[1, 2]) / K[1, 1]
        z = np.full((H, W), 3.0)
        box = (x * 1.5 >= -0.3) & (x * 1.5 <= 0.2) & (y * 1.5 >= -0.2) & (y * 1.5 <= 0.25)
        z[box] = 1.5
        return z
    dd = render(Kd, 480, 640)
    write_depth_u16(tmp_path / "depth" / "0.png", np.rint(dd * 1000).astype(np.uint16))
    write_color(tmp_path / "color" / "0.jpg", 968, 1296, 0)
    write_matrix(tmp_path / "pose" / "0.txt", np.eye(4))
    sc = load_scene(tmp_path, resolution="color")
    assert sc.frames.images[0].shape == (968, 1296, 3) and sc.geometry.depth.shape == (1, 968, 1296)
    assert sc.depth_sensor is not None and sc.depth_sensor.size == (480, 640)
    np.testing.assert_allclose(sc.cameras.K[0], Kc)
    want = render(Kc, 968, 1296)
    got = sc.geometry.depth[0]
    valid = got > 0
    assert valid.mean() > 0.99  # the 2x upsampling splat leaves no cracks
    wrong = valid & (np.abs(got - want) > 1e-3)
    assert wrong.sum() <= 1500  # at most one pixel along the box outline (~1480 px long); measured 740
    # the old nearest upsampling put the box edge where the depth camera's pixels are
    naive = cv2.resize(dd, (1296, 968), interpolation=cv2.INTER_NEAREST)
    assert (np.abs(naive - want) > 1e-3).sum() > 4 * wrong.sum()  # measured 4410
    sd = load_scene(tmp_path)  # default: colour resized to the depth size, depth as stored
    assert sd.depth_sensor is None and sd.geometry.depth.shape == (1, 480, 640)


@pytest.mark.parametrize("skew", [0.0, 0.7])
def test_register_depth_kernel_equals_numpy(skew):
    """The numba lift + z-buffered splat of register_depth gives the numpy path's bits."""
    from samv3d.io.register import register_depth

    rng = np.random.default_rng(7)
    d = rng.uniform(0.3, 5.0, (48, 64)).astype(np.float32)
    d[rng.random(d.shape) < 0.15] = 0
    d[0, :2] = [np.nan, np.inf]
    Kd = np.array([[58.0, skew, 31.2], [0.0, 57.1, 24.3], [0.0, 0.0, 1.0]])
    for Kc, size in ((np.array([[52.0, 0.0, 35.0], [0.0, 52.5, 27.0], [0.0, 0.0, 1.0]]), (60, 72)),
                     (np.array([[150.0, 0.0, 80.0], [0.0, 149.0, 60.0], [0.0, 0.0, 1.0]]), (120, 160))):
        T = np.eye(4)
        c, s_ = np.cos(0.05), np.sin(0.05)
        T[:3, :3] = [[c, 0, s_], [0, 1, 0], [-s_, 0, c]]
        T[:3, 3] = [0.025, -0.004, 0.01]
        a = register_depth(d, Kd, Kc, T, size)
        b = register_depth(d, Kd, Kc, T, size, kernel=False)
        assert (a > 0).sum() > 100
        np.testing.assert_array_equal(a.view(np.int32), b.view(np.int32))
