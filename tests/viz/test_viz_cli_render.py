"""``samv3d render``: PNGs on disk, at the right sizes, that are real pictures."""

import numpy as np
import pytest
from PIL import Image

from samv3d.cli import main
from viz.colors import BACKGROUND, ids_from_colors


@pytest.fixture(scope="module")
def saved_map(synth_small, tmp_path_factory):
    from mapping.config import FuseConfig
    from mapping.fuse import fuse
    from mapping.io import save_map

    sc = synth_small.scene
    m = fuse(sc.geometry, sc.label_tracks(), sc.frames, fuse_config=FuseConfig(voxel_size=0.008))
    path = tmp_path_factory.mktemp("map") / "scene.ply"
    save_map(m, path)
    return path.with_suffix(".map"), m


def _real_picture(img, min_ids):
    drawn = ~np.all(img == BACKGROUND, axis=-1)
    assert drawn.mean() > 0.05
    ids, counts = np.unique(ids_from_colors(img), return_counts=True)
    objects = ids[(ids > 0) & (counts >= 5)]
    assert len(objects) >= min_ids, (objects, min_ids)
    return set(objects.tolist())


def test_render_writes_orbit_topdown_and_frames(saved_map, synth_small, tmp_path):
    mdir, m = saved_map
    out = tmp_path / "renders"
    rc = main(["render", str(mdir), "-o", str(out), "--views", "3", "--frames", "--topdown", "--size", "160x120", "-q"])
    assert rc == 0
    for i in range(3):
        img = np.asarray(Image.open(out / f"orbit_{i:03d}.png"))
        assert img.shape == (120, 160, 3)
        _real_picture(img, min_ids=3)
    top = np.asarray(Image.open(out / "topdown.png"))
    assert max(top.shape[:2]) == 160
    assert (~np.all(top == BACKGROUND, axis=-1)).mean() > 0.05
    sizes = synth_small.scene.frames.sizes
    for f, name in enumerate(synth_small.scene.frames.names):
        img = np.asarray(Image.open(out / "frames" / f"{name}.png"))
        assert img.shape[:2] == tuple(sizes[f])
        got = _real_picture(img, min_ids=len(synth_small.visible_ids(f)) - 1)
        assert got <= set(m.ids.tolist())
    # nothing half-written left behind
    assert not list(out.rglob(".*partial"))


def test_render_shaded_rgb_and_gif(saved_map, tmp_path):
    mdir, _ = saved_map
    out = tmp_path / "r2"
    assert main(["render", str(mdir), "-o", str(out), "--views", "2", "--color", "rgb", "--shaded", "--gif", "--size", "96x72", "-q"]) == 0
    gif = Image.open(out / "orbit.gif")
    assert gif.n_frames == 2 and gif.size == (96, 72)
    img = np.asarray(Image.open(out / "orbit_000.png"))
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # shaded photo colours, not a flat palette


def test_render_bad_input(tmp_path, saved_map, capsys):
    mdir, _ = saved_map
    assert main(["render", str(tmp_path / "missing.map"), "-o", str(tmp_path / "o")]) == 2
    assert "missing.map" in capsys.readouterr().err
    assert main(["render", str(mdir), "-o", str(tmp_path / "o"), "--views", "0"]) == 2
    assert "nothing to render" in capsys.readouterr().err
    assert main(["render", str(mdir), "-o", str(tmp_path / "o"), "--backend", "mesh"]) == 2
    assert "meshes" in capsys.readouterr().err


def test_render_consistency_colours_from_report(saved_map, tmp_path):
    import json
    import shutil

    from viz.colors import scalar_colors

    mdir, m = saved_map
    local = tmp_path / "scene.map"
    shutil.copytree(mdir, local)
    ids = [int(i) for i in m.ids]
    scores = {i: (0.0 if k % 2 == 0 else 1.0) for k, i in enumerate(ids)}
    (local / "consistency.json").write_text(json.dumps({"objects": [{"id": i, "score": s} for i, s in scores.items()]}))
    out = tmp_path / "rc"
    assert main(["render", str(local), "-o", str(out), "--views", "0", "--frames", "--color", "consistency", "-q"]) == 0
    img = np.asarray(Image.open(out / "frames" / f"{m.frame_names[0]}.png")).reshape(-1, 3)
    lo, hi = scalar_colors(np.array([0.0, 1.0]), 0, 1)
    assert np.all(img == lo, axis=1).sum() > 50 and np.all(img == hi, axis=1).sum() > 50
    (local / "consistency.json").write_text("{not json")
    assert main(["render", str(local), "-o", str(out), "--views", "0", "--frames", "--color", "consistency", "-q"]) == 2


def test_render_overlay_on_input_photos(saved_map, synth_small, synth_scene_dir, tmp_path):
    from viz.colors import id_colors

    mdir, m = saved_map
    out = tmp_path / "ov"
    assert main(["render", str(mdir), "-o", str(out), "--views", "0", "--frames", "--overlay", str(synth_scene_dir), "-q"]) == 0
    assert (out / "overlays_sheet.png").is_file() and (out / "frames_sheet.png").is_file()
    for f, name in enumerate(synth_small.scene.frames.names):
        photo = synth_small.scene.frames.images[f]
        ov = np.asarray(Image.open(out / "overlays" / f"{name}.png"))
        assert ov.shape == photo.shape
        changed = np.any(ov != photo, axis=-1)
        gt_obj = synth_small.labels[f] > 0
        # the overlay tints the objects and leaves the rest of the photo alone
        assert changed[gt_obj].mean() > 0.8 and changed[~gt_obj].mean() < 0.1
        for i in synth_small.visible_ids(f):
            if (synth_small.labels[f] == i).sum() >= 200:  # each object's outline in its own colour
                assert np.all(ov == id_colors(i), axis=-1).sum() >= 10, (f, i)
    assert main(["render", str(mdir), "-o", str(out), "--views", "0", "--overlay", str(tmp_path)]) == 2
