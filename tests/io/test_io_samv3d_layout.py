"""samv3d layout: save_scene -> load_scene round trip, cameras.json parsing, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from samv3d.errors import InputError
from samv3d.io import detect_layout, load_scene, save_scene
from samv3d.scene import Cameras, Frames, Geometry, Scene

H, W = 24, 32


def _rot(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def make_scene(n=3, seed=0, labels=True, confidence=True, metric=True):
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    depth = rng.uniform(0.3, 6.0, (n, H, W)).astype(np.float32)
    depth[:, 0, :5] = 0.0  # invalid pixels stay invalid
    K = np.tile(np.array([[30.0, 0.0, 15.5], [0.0, 31.0, 11.5], [0.0, 0.0, 1.0]]), (n, 1, 1))
    K[:, 0, 0] += np.arange(n)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = _rot(0.1 * i, -0.2 * i, 0.3)
        T[i, :3, 3] = [0.5 * i, -0.1, 2.0]
    cams = Cameras(K, T, (H, W))
    conf = rng.uniform(1, 5, (n, H, W)).astype(np.float32) if confidence else None
    geom = Geometry(depth, cams, confidence=conf, metric=metric, source="synthetic")
    labs = [rng.integers(0, 7, (H, W)).astype(np.int32) * 1000 for _ in range(n)] if labels else None
    names = [f"view_{i}" for i in range(n)]
    return Scene(Frames(images, names), geometry=geom, labels=labs, labels_consistent=True, meta={"seed": seed})


def test_round_trip_png_depth(tmp_path):
    sc = make_scene()
    out = save_scene(sc, tmp_path / "s")
    assert detect_layout(out) == "samv3d"
    back = load_scene(out)
    assert back.layout == "samv3d" and len(back) == 3
    assert back.frames.names == ["view_0", "view_1", "view_2"]
    for a, b in zip(sc.frames.images, back.frames.images):
        np.testing.assert_array_equal(a, b)  # PNG is lossless
    g, gb = sc.geometry, back.geometry
    np.testing.assert_allclose(gb.cameras.K, g.cameras.K, atol=1e-12)
    np.testing.assert_allclose(gb.cameras.cam_from_world, g.cameras.cam_from_world, atol=1e-12)
    # quantised at 1/depth_scale = 1 mm
    assert np.abs(gb.depth - g.depth).max() <= 0.5e-3 + 1e-6
    np.testing.assert_array_equal(gb.depth == 0, g.depth == 0)
    np.testing.assert_array_equal(gb.confidence, g.confidence)
    assert gb.metric is True and gb.source == "synthetic"
    for a, b in zip(sc.labels, back.labels):
        np.testing.assert_array_equal(a, b)
    assert back.labels_consistent is True
    assert back.meta == {"seed": 0}
    assert back.cameras is back.geometry.cameras


def test_round_trip_npy_depth_exact_and_depth_scale(tmp_path):
    sc = make_scene(labels=False, confidence=False, metric=False)
    back = load_scene(save_scene(sc, tmp_path / "s", depth_format="npy"))
    np.testing.assert_array_equal(back.geometry.depth, sc.geometry.depth)
    assert back.labels is None and back.geometry.confidence is None and back.geometry.metric is False
    # PNG with depth_scale 5000 (TUM-like): quantisation 0.2 mm
    back2 = load_scene(save_scene(sc, tmp_path / "s2", depth_scale=5000.0))
    assert np.abs(back2.geometry.depth - sc.geometry.depth).max() <= 0.5 / 5000 + 1e-6
    assert json.loads((tmp_path / "s2" / "cameras.json").read_text())["depth_scale"] == 5000.0


def test_png_depth_overflow_is_refused_and_nothing_half_written(tmp_path):
    sc = make_scene(n=2)
    sc.geometry.depth[1, 3, 3] = 70.0  # > 65.535 m at depth_scale 1000
    with pytest.raises(ValueError, match="does not fit a uint16 PNG"):
        save_scene(sc, tmp_path / "s")
    assert not (tmp_path / "s").exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # temporary folder cleaned up


def test_cameras_only_and_mixed_sizes_without_depth(tmp_path):
    rng = np.random.default_rng(1)
    imgs = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8), rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)]
    K = np.array([[[30.0, 0, 16], [0, 30, 12], [0, 0, 1]], [[25.0, 0, 15], [0, 25, 10], [0, 0, 1]]])
    cams = Cameras(K, np.tile(np.eye(4), (2, 1, 1)), [[H, W], [20, 30]])
    sc = Scene(Frames(imgs), cameras=cams)
    back = load_scene(save_scene(sc, tmp_path / "s", image_format="jpg"))
    assert back.geometry is None
    np.testing.assert_array_equal(back.cameras.sizes, [[H, W], [20, 30]])
    np.testing.assert_allclose(back.cameras.K, K)
    assert back.frames.images[1].shape == (20, 30, 3)


def test_save_refuses_foreign_folder(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "thesis.tex").write_text("x")
    with pytest.raises(InputError, match="not a samv3d scene"):
        save_scene(make_scene(n=1), tmp_path / "s")
    assert (tmp_path / "s" / "thesis.tex").read_text() == "x"
    # an existing samv3d scene is replaced whole
    save_scene(make_scene(n=2), tmp_path / "t")
    save_scene(make_scene(n=1), tmp_path / "t")
    assert len(load_scene(tmp_path / "t")) == 1
    assert not (tmp_path / "t" / "images" / "000001.png").exists()


def test_stride_and_max_frames(tmp_path):
    out = save_scene(make_scene(n=5), tmp_path / "s")
    sc = load_scene(out, stride=2)
    assert sc.frames.names == ["view_0", "view_2", "view_4"]
    sc = load_scene(out, stride=2, max_frames=2)
    assert sc.frames.names == ["view_0", "view_2"]
    assert sc.geometry.depth.shape == (2, H, W)
    with pytest.raises(InputError, match="stride"):
        load_scene(out, stride=0)


def test_near_rigid_pose_is_orthonormalised(tmp_path):
    out = save_scene(make_scene(n=2, labels=False, confidence=False), tmp_path / "s")
    data = json.loads((out / "cameras.json").read_text())
    T = np.array(data["frames"][1]["cam_from_world"])
    T[:3, :3] *= 1.0 + 1e-4  # KinectFusion-style sloppiness
    data["frames"][1]["cam_from_world"] = T.tolist()
    (out / "cameras.json").write_text(json.dumps(data))
    R = load_scene(out).cameras.cam_from_world[1, :3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R, T[:3, :3] / (1 + 1e-4), atol=1e-9)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


@pytest.fixture
def scene_dir(tmp_path):
    return save_scene(make_scene(n=2, confidence=False), tmp_path / "s")


def _edit(scene_dir, fn):
    data = json.loads((scene_dir / "cameras.json").read_text())
    fn(data)
    (scene_dir / "cameras.json").write_text(json.dumps(data))


def test_missing_referenced_frame(scene_dir):
    (scene_dir / "depth" / "000001.png").unlink()
    with pytest.raises(InputError, match=r"cameras\.json: frames\[1\]\.depth references depth/000001\.png, which does not exist"):
        load_scene(scene_dir)


def test_missing_image_referenced(scene_dir):
    (scene_dir / "images" / "000000.png").unlink()
    with pytest.raises(InputError, match=r"frames\[0\]\.image references images/000000\.png"):
        load_scene(scene_dir)


def test_corrupt_image(scene_dir):
    (scene_dir / "images" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(InputError, match=r"000001\.png: cannot decode image"):
        load_scene(scene_dir)


def test_depth_image_size_mismatch(scene_dir):
    import cv2

    cv2.imwrite(str(scene_dir / "depth" / "000001.png"), np.ones((12, 16), np.uint16))
    with pytest.raises(InputError, match=r"depth/000001\.png: depth is 16x12 but its image 000001\.png is 32x24"):
        load_scene(scene_dir)


def test_depth_png_must_be_16bit(scene_dir):
    import cv2

    cv2.imwrite(str(scene_dir / "depth" / "000000.png"), np.ones((H, W), np.uint8))
    with pytest.raises(InputError, match=r"000000\.png: depth PNG must be 16-bit"):
        load_scene(scene_dir)


def test_non_finite_pose(scene_dir):
    def f(d):
        d["frames"][1]["cam_from_world"][0][3] = float("nan")

    _edit(scene_dir, f)
    with pytest.raises(InputError, match=r"cameras\.json: frames\[1\]\.cam_from_world: pose has non-finite entries"):
        load_scene(scene_dir)


def test_non_rigid_pose(scene_dir):
    def f(d):
        d["frames"][0]["cam_from_world"][0][0] *= 1.5

    _edit(scene_dir, f)
    with pytest.raises(InputError, match=r"cameras\.json: frames\[0\]\.cam_from_world: rotation block is not orthonormal"):
        load_scene(scene_dir)


def test_bad_json_and_bad_matrix(scene_dir):
    _edit(scene_dir, lambda d: d["frames"][0].__setitem__("K", [[1, 2], [3, 4]]))
    with pytest.raises(InputError, match=r"cameras\.json: frames\[0\]\.K must be 3x3"):
        load_scene(scene_dir)
    (scene_dir / "cameras.json").write_text("{not json")
    with pytest.raises(InputError, match=r"cameras\.json: invalid JSON"):
        load_scene(scene_dir)


def test_depth_on_some_frames_only(scene_dir):
    _edit(scene_dir, lambda d: d["frames"][1].pop("depth"))
    with pytest.raises(InputError, match="frame view_1 has no depth but other frames do"):
        load_scene(scene_dir)


def test_mixed_image_sizes_with_depth(scene_dir):
    import cv2

    cv2.imwrite(str(scene_dir / "images" / "000001.png"), np.zeros((20, 30, 3), np.uint8))
    cv2.imwrite(str(scene_dir / "depth" / "000001.png"), np.ones((20, 30), np.uint16))
    cv2.imwrite(str(scene_dir / "labels" / "000001.png"), np.ones((20, 30), np.uint16))
    _edit(scene_dir, lambda d: d["frames"][1].pop("size"))
    with pytest.raises(InputError, match=r"depth/000001\.png: depth is 30x20 but 000000\.png is 32x24; frames with depth must all have one size"):
        load_scene(scene_dir)


def test_empty_and_missing_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"empty: not a scene folder.*it is empty"):
        load_scene(tmp_path / "empty")
    with pytest.raises(InputError, match="does not exist"):
        load_scene(tmp_path / "nope")
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "cameras.json").write_text(json.dumps({"frames": []}))
    with pytest.raises(InputError, match=r"cameras\.json: \"frames\" is empty"):
        load_scene(tmp_path / "s")


def test_meta_numpy_values_are_saved(tmp_path):
    sc = make_scene(n=1, labels=False, confidence=False)
    sc.meta = {"ids": np.array([3, 4]), "scale": np.float32(0.5), "obj": object()}
    back = load_scene(save_scene(sc, tmp_path / "s"))
    assert back.meta == {"ids": [3, 4], "scale": 0.5}


def test_check_scene_target(tmp_path):
    from samv3d.io import check_scene_target

    assert check_scene_target(tmp_path / "new") == tmp_path / "new"
    save_scene(make_scene(n=1), tmp_path / "s")
    check_scene_target(tmp_path / "s")
    with pytest.raises(InputError, match="pass overwrite=True"):
        check_scene_target(tmp_path / "s", overwrite=False)
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="f: exists and is not a folder"):
        save_scene(make_scene(n=1), tmp_path / "f")
