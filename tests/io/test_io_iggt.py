"""IGGT benchmark layout: canonical listing, consistent labels, label resize, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from io_fixtures import write_color
from samv3d.errors import InputError
from samv3d.io import detect_layout, load_scene

H, W = 24, 32


def make(scene, stems=("frame_000000", "frame_000002", "frame_000010"), seed=0):
    rng = np.random.default_rng(seed)
    d = scene / "images"
    labs = []
    for i, s in enumerate(stems):
        write_color(d / f"{s}.jpg", H, W, i)
        lab = rng.integers(-1, 5, (H, W)).astype(np.int64)
        np.save(d / f"{s}_label.npy", lab)
        labs.append(lab)
    # files the benchmark ignores
    (d / f"{stems[0]}.json").write_text("{}")
    write_color(d / f"{stems[0]}_label_vis.jpg", H, W, 0)
    return labs


def test_iggt_loader(tmp_path):
    scene = tmp_path / "scannetpp" / "0a76e06478"
    labs = make(scene)
    assert detect_layout(scene) == "iggt"
    sc = load_scene(scene)
    assert sc.layout == "iggt" and sc.geometry is None and sc.labels_consistent
    # plain lexicographic order, _label_vis ignored
    assert sc.frames.names == ["frame_000000", "frame_000002", "frame_000010"]
    for a, b in zip(labs, sc.labels):
        expect = np.where(a < 0, 0, a)
        np.testing.assert_array_equal(b, expect)
        assert b.dtype == np.int32
    assert sc.meta["scene_id"] == "0a76e06478"
    assert load_scene(scene / "images").frames.names == sc.frames.names
    tr = sc.label_tracks()
    assert set(tr.ids.tolist()) <= {1, 2, 3, 4} and tr.consistent


def test_iggt_label_resize_nearest(tmp_path):
    scene = tmp_path / "s"
    make(scene, stems=("000000",))
    lab = np.arange(12 * 16).reshape(12, 16)  # half resolution, same aspect
    np.save(scene / "images" / "000000_label.npy", lab)
    sc = load_scene(scene)
    out = sc.labels[0]
    assert out.shape == (H, W)
    # legacy nearest: output (r, c) takes source (floor(r * 12 / 24), floor(c * 16 / 32))
    assert out[5, 7] == lab[2, 3] and out[23, 31] == lab[11, 15]
    np.save(scene / "images" / "000000_label.npy", np.zeros((24, 24), np.int64))
    with pytest.raises(InputError, match=r"000000_label\.npy: label map is 24x24 but its image 000000\.jpg is 32x24"):
        load_scene(scene)


def test_iggt_bad_input(tmp_path):
    scene = tmp_path / "s"
    make(scene)
    (scene / "images" / "frame_000002_label.npy").unlink()
    # no longer detected as ... still iggt because other frames have labels
    assert detect_layout(scene) == "iggt"
    with pytest.raises(InputError, match=r"frame_000002_label\.npy: label file of frame frame_000002\.jpg does not exist"):
        load_scene(scene)
    np.save(scene / "images" / "frame_000002_label.npy", np.zeros((H, W, 3), np.int64))
    with pytest.raises(InputError, match=r"frame_000002_label\.npy: label map must be 2-D"):
        load_scene(scene)
    (scene / "images" / "frame_000002_label.npy").write_bytes(b"not numpy")
    with pytest.raises(InputError, match=r"frame_000002_label\.npy: cannot read label \.npy file"):
        load_scene(scene)
    np.save(scene / "images" / "frame_000002_label.npy", np.full((H, W), 0.5))
    with pytest.raises(InputError, match=r"frame_000002_label\.npy: label map has non-integer values"):
        load_scene(scene)
