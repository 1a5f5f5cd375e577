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
