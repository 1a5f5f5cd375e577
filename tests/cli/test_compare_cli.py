"""``samv3d compare``: several methods on one synthetic scene, one table, per-view renders."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from samv3d.cli import main


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    from samv3d.synth import make_scene, write_synth

    s = make_scene(views=4, objects=5, seed=4, size=(120, 160))
    return write_synth(s, tmp_path_factory.mktemp("compare") / "scene")


@pytest.fixture(autouse=True)
def no_weights(tmp_path, monkeypatch):
    monkeypatch.setenv("SAMV3D_HOME", str(tmp_path / "empty_home"))


def test_compare_pointsam_geometric_labels(scene_dir, tmp_path, capsys):
    out = tmp_path / "cmp"
    rc = main(["compare", str(scene_dir), "--methods", "pointsam,geometric,labels,samv", "-o", str(out), "-q",
               "--min-region-size", "10"])
    assert rc == 0
    with open(out / "comparison.csv") as fh:
        rows = {r["method"]: r for r in csv.DictReader(fh)}
    assert list(rows) == ["pointsam", "geometric", "labels"]
    lab = rows["labels"]
    for key in ("t_miou", "o_iou", "p50", "r50", "t_sr", "ap", "ap50", "mean_iou_3d"):
        assert float(lab[key]) == pytest.approx(1.0), key
    assert int(lab["num_gt"]) == 5 and int(lab["num_pred"]) == 5
    ps = rows["pointsam"]
    assert float(ps["t_miou"]) >= 0.9 and int(ps["num_matches"]) == 5 and float(ps["mean_iou_3d"]) >= 0.85
    # per-stage timings: the baseline's own stages, one "segment" stage for the others, fusion for all
    for stage in ("lift", "encode", "prompts", "predict", "masks", "nms", "fuse"):
        assert float(ps[f"seconds_{stage}"]) >= 0
    assert float(rows["geometric"]["seconds_segment"]) > 0 and rows["geometric"]["seconds_encode"] == ""
    total = sum(float(v) for k, v in ps.items() if k.startswith("seconds_") and v != "")
    assert float(ps["seconds"]) == pytest.approx(total)
    js = json.loads((out / "comparison.json").read_text())
    assert "samv" in js["skipped"] and js["gt_objects_3d"] == 5
    assert js["methods"]["labels"]["metrics_3d"]["per_object"][0]["iou"] == 1.0
    # 3D consistency verdicts: one per (object, view where the labels show it)
    from samv3d.io import load_scene

    labels = load_scene(scene_dir).labels
    pairs = sum(len(np.setdiff1d(np.unique(m), [0])) for m in labels)
    assert sum(js["consistency"]["labels"].values()) == pairs
    assert sum(js["consistency"]["pointsam"].values()) == pairs  # the baseline found every object in every view
    md = (out / "comparison.md").read_text()
    assert "| labels | 100.0 | 100.0 | 100.0 | 100.0 |" in md and "Skipped:" in md and "- samv:" in md
    assert md in capsys.readouterr().out
    # one side-by-side image per view: GT + 3 methods, titles above
    from PIL import Image

    views = sorted(p.name for p in (out / "views").iterdir())
    assert views == ["000000.png", "000001.png", "000002.png", "000003.png"]
    im = np.asarray(Image.open(out / "views" / "000000.png"))
    assert im.shape[1] == 4 * 160 + 3 * 4 and im.shape[0] > 120
    # the labels panel equals the GT panel pixel for pixel (matched ids keep the GT colours)
    assert np.array_equal(im[20:, :160], im[20:, 3 * 164 : 3 * 164 + 160])  # below the titles
    from samv3d.scene import Tracks

    tr = Tracks.load(out / "tracks" / "pointsam.npz")
    assert tr.n_objects == 5 and tr.consistent


def test_compare_resize_and_errors(scene_dir, tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["compare", str(scene_dir), "--methods", "labels", "-o", str(out), "-q", "--resize", "256", "--no-views"]) == 0
    js = json.loads((out / "comparison.json").read_text())
    assert js["resize"] == 256 and js["rows"][0]["t_miou"] == 1.0
    assert not (out / "views").exists()
    capsys.readouterr()
    # the only method unavailable: an error, not a table
    assert main(["compare", str(scene_dir), "--methods", "samv", "-o", str(tmp_path / "s"), "-q"]) == 2
    assert capsys.readouterr().err.startswith("samv3d compare: error: ")
    assert not (tmp_path / "s" / "comparison.md").exists()
    assert main(["compare", str(scene_dir), "--methods", "labels,nope", "-o", str(tmp_path / "n"), "-q"]) == 2
    assert "unknown method" in capsys.readouterr().err


def test_compare_config(scene_dir, tmp_path, capsys):
    """``--config``: [segment] keys for every method, [segment.<method>] for one, [fuse]/[lift] shared;
    flags win; keys only ``samv3d map`` uses are ignored; bad keys exit 2 naming the file."""
    cfg = tmp_path / "cmp.toml"
    cfg.write_text('mesh = true\n[fuse]\nvoxel_size = 0.01\n[lift]\ndepth_max = 5.0\n'
                   '[segment.geometric]\nmax_objects = 2\n[segment.pointsam]\nk = 8\n')
    out = tmp_path / "c"
    args = ["compare", str(scene_dir), "--methods", "geometric,labels", "-o", str(out), "-q", "--no-views",
            "--config", str(cfg), "--min-region-size", "10"]
    assert main(args) == 0
    js = json.loads((out / "comparison.json").read_text())
    rows = {r["method"]: r for r in js["rows"]}
    assert rows["geometric"]["num_pred"] == 2 and rows["labels"]["num_pred"] == 5  # max_objects reached geometric only
    assert js["geometry"]["voxel_size"] == 0.01 and not js["geometry"]["voxel_size_auto"]
    assert main(args + ["--voxel-size", "0.02"]) == 0  # the flag wins over [fuse]
    assert json.loads((out / "comparison.json").read_text())["geometry"]["voxel_size"] == 0.02
    capsys.readouterr()
    cfg.write_text("[segment]\nmax_objects = 2\n")  # a geometric-only key shared with labels is fine ...
    assert main(args) == 0
    assert main(args[:3] + ["geometric,pointsam"] + args[4:]) == 2  # ... but pointsam refuses it: say where it goes
    assert "[segment.<method>]" in capsys.readouterr().err
    cfg.write_text("[lift]\nno_such_knob = 1\n")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("samv3d compare: error: ") and "cmp.toml" in err and "no_such_knob" in err


def test_backend_options():
    from samv3d.segment.backends import backend_options

    table = {"seed": 3, "geometric": {"max_objects": 2, "seed": 4}, "pointsam": {"k": 8}}
    assert backend_options(table, "geometric") == {"seed": 4, "max_objects": 2}
    assert backend_options(table, "pointsam") == {"seed": 3, "k": 8}
    assert backend_options(table, "labels") == {"seed": 3}
    assert backend_options(None, "samv") == {}

