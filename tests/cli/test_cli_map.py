"""`samv3d map`: the whole job end to end, outputs, the weight-free default, bad-input gallery."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import samv3d
from samv3d.cli import main

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "tabletop"


def _gt_points(scene_dir: Path) -> dict[int, np.ndarray]:
    """Ground-truth visible points per object: labelled pixels lifted with the scene's depth."""
    sc = samv3d.load_scene(scene_dir)
    out: dict[int, list] = {}
    for f, lab in enumerate(sc.labels):
        pw = sc.geometry.cameras.unproject_depth(sc.geometry.depth[f], f)
        for i in np.unique(lab):
            if i > 0:
                p = pw[lab == i]
                out.setdefault(int(i), []).append(p[np.isfinite(p[:, 0])])
    return {k: np.concatenate(v) for k, v in out.items()}


def _matched_ious(m, gt: dict[int, np.ndarray]) -> dict[int, float]:
    from scipy.optimize import linear_sum_assignment

    from mapping.instance_map import voxel_iou

    ids = [o.id for o in m.objects]
    M = np.array([[voxel_iou(m.object(i).points, g, m.voxel_size) for i in ids] for g in gt.values()])
    r, c = linear_sum_assignment(-M)
    res = {k: 0.0 for k in gt}
    for i, j in zip(r, c):
        res[list(gt)[i]] = float(M[i, j])
    return res


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    from samv3d.synth import make_scene, write_synth

    s = make_scene(views=4, objects=3, seed=5, size=(120, 160))
    return write_synth(s, tmp_path_factory.mktemp("map") / "scene", progress=False)


def test_example_weight_free_default_meets_the_bar(tmp_path):
    out = tmp_path / "x" / "scene.ply"
    assert main(["map", str(EXAMPLE), "-o", str(out), "--no-mesh", "--no-render", "-q"]) == 0
    m = samv3d.load_map(out)
    meta = json.loads((out.with_suffix(".map") / "meta.json").read_text())
    assert meta["backends"]["masks"]["choice"] == "geometric"
    assert meta["backends"]["geometry"]["choice"] == "rgbd"
    ious = _matched_ious(m, _gt_points(EXAMPLE))
    assert min(ious.values()) >= 0.8, ious


def test_map_writes_everything(small_scene, tmp_path):
    out = tmp_path / "o" / "scene.ply"
    assert main(["map", str(small_scene), "-o", str(out), "--mesh", "--render", "-q"]) == 0
    d = out.with_suffix(".map")
    for rel in ("map.json", "scene.npz", "cameras.json", "consistency.json", "meta.json", "scene.glb",
                "masks/tracks.npz", "meshes/scene.ply", "renders/topdown.png", "renders/orbit_000.png"):
        assert (d / rel).is_file(), rel
    names = samv3d.load_scene(small_scene).frames.names
    for n in names:
        assert (d / "masks" / f"{n}.png").is_file()
        assert (d / "renders" / "frames" / f"{n}.png").is_file()
    meta = json.loads((d / "meta.json").read_text())
    for k in ("load", "segment", "fuse", "consistency", "mesh", "render"):
        assert meta["stages"][k]["seconds"] >= 0 and meta["stages"][k]["peak_rss_mb"] > 0
    assert meta["inputs"] and all(len(f["sha256"]) == 64 for f in meta["inputs"])
    assert meta["versions"]["numpy"] and "options" in meta and "configs" in meta
    cons = json.loads((d / "consistency.json").read_text())
    m = samv3d.load_map(out)
    # objects are checked; structure (floor, table top) is listed apart, unchecked
    assert {o["id"] for o in cons["objects"]} == {o.id for o in m.only_objects()}
    assert {o["id"] for o in cons.get("structure", [])} == {o.id for o in m.structure()}
    mj = json.loads((d / "map.json").read_text())
    assert all("mesh" in o["meta"] for o in mj["objects"])
    # masks/ round-trips as Tracks
    tr = samv3d.scene.Tracks.load(d / "masks" / "tracks.npz")
    assert tr.n_frames == len(names) and tr.n_objects >= 1
    # no temporary leftovers next to the outputs
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_automatic_skips_are_printed_and_recorded(small_scene, tmp_path, monkeypatch, caplog):
    """Meshes above the automatic depth limit and renders above the point limit are skipped with
    a warning naming the overriding flag, and listed in meta.json ``skipped``; flags given win."""
    import samv3d.pipeline as pipeline

    monkeypatch.setattr(pipeline, "AUTO_MESH_MAX_PX", 1000)  # the scene has 4 x 160x120 = 76800 px
    monkeypatch.setattr(pipeline, "AUTO_RENDER_MAX_POINTS", 10)
    out = tmp_path / "s" / "scene.ply"
    with caplog.at_level("INFO", logger="samv3d"):
        assert main(["map", str(small_scene), "-o", str(out), "--masks", "labels"]) == 0
    err = caplog.text
    d = out.with_suffix(".map")
    assert not (d / "meshes").exists() and not (d / "renders").exists()
    skipped = json.loads((d / "meta.json").read_text())["skipped"]
    assert [(s["what"], s["override"]) for s in skipped] == [("meshes", "--mesh"), ("renders", "--render")]
    assert "0.1 Mpx of depth (4 frames of 160x120)" in skipped[0]["why"]
    assert "meshes skipped: 0.1 Mpx" in err and "--mesh makes them" in err and "renders skipped" in err and "--render makes them" in err
    out2 = tmp_path / "s2" / "scene.ply"
    assert main(["map", str(small_scene), "-o", str(out2), "--masks", "labels", "--mesh", "--no-render", "-q"]) == 0
    assert json.loads((out2.with_suffix(".map") / "meta.json").read_text())["skipped"] == []
    assert (out2.with_suffix(".map") / "meshes" / "scene.ply").is_file()
    # a sample of the frames rendered: said, with the flag that renders them all
    out3 = tmp_path / "s3" / "scene.ply"
    assert main(["map", str(small_scene), "-o", str(out3), "--masks", "labels", "--no-mesh", "--render",
                 "--render-frames", "2", "-q"]) == 0
    sk = json.loads((out3.with_suffix(".map") / "meta.json").read_text())["skipped"]
    assert [(s["what"], s["override"]) for s in sk] == [("frame renders", "--render-frames all")]
    assert sk[0]["why"].startswith("2 of 4 frames")


def test_config_file_and_flags(small_scene, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('masks = "labels"\nmesh = false\nrender = false\n[fuse]\nvoxel_size = 0.02\n')
    out = tmp_path / "c" / "scene.ply"
    assert main(["map", str(small_scene), "-o", str(out), "--config", str(cfg), "-q"]) == 0
    m = samv3d.load_map(out)
    assert m.voxel_size == pytest.approx(0.02)
    meta = json.loads((out.with_suffix(".map") / "meta.json").read_text())
    assert meta["backends"]["masks"]["choice"] == "labels"
    # a flag overrides the file
    out2 = tmp_path / "c2" / "scene.ply"
    assert main(["map", str(small_scene), "-o", str(out2), "--config", str(cfg), "--voxel-size", "0.03", "-q"]) == 0
    assert samv3d.load_map(out2).voxel_size == pytest.approx(0.03)


def test_repair_flag_fixes_an_injected_swap(small_scene, tmp_path):
    import cv2

    from samv3d.io.images import write_labels_png

    scene = _copy(small_scene, tmp_path / "swapped")
    f = scene / "labels" / "000001.png"
    lab = cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.int32)
    ids = [i for i in np.unique(lab) if i > 0][:2]
    assert len(ids) == 2
    swapped = lab.copy()
    swapped[lab == ids[0]], swapped[lab == ids[1]] = ids[1], ids[0]  # two objects' ids swapped in one view
    write_labels_png(f, swapped)
    out = tmp_path / "r" / "scene.ply"
    assert main(["map", str(scene), "-o", str(out), "--masks", "labels", "--repair", "--no-mesh", "--no-render", "-q"]) == 0
    summary = json.loads((out.with_suffix(".map") / "consistency.json").read_text())["summary"]
    before = summary["before_repair"]
    assert before["counts"]["swap"] >= 1 and summary["counts"]["swap"] == 0
    assert summary["counts"]["ok"] > before["counts"]["ok"]
    assert any(r[1] == 1 and r[2] == "swap" for r in summary["repair"]["reprojected"])  # frame 1 re-assigned


def test_repair_that_lowers_an_object_score_is_not_kept(small_scene, tmp_path, monkeypatch):
    """A repair that damages one object (here: a sabotaged repair shifting its masks by 25 px)
    is undone for that object: every object's score after --repair is at least its score before,
    and consistency.json names the object whose masks were put back."""
    import mapping.consistency as mc

    real = mc.repair_tracks

    def sabotaged(tracks, report, *a, **kw):
        fixed, done = real(tracks, report, *a, **kw)
        for f in fixed.frames_of(0):
            fixed.set_mask(0, f, np.roll(fixed.mask(0, f), 25, axis=1))
        return fixed, done

    monkeypatch.setattr(mc, "repair_tracks", sabotaged)
    monkeypatch.setattr(mc.ConsistencyReport, "flagged", lambda self: [(1, 0, "leak")])  # always repair
    out = tmp_path / "rv" / "scene.ply"
    assert main(["map", str(small_scene), "-o", str(out), "--masks", "labels", "--repair", "--no-mesh", "--no-render", "-q"]) == 0
    cons = json.loads((out.with_suffix(".map") / "consistency.json").read_text())
    rep = cons["summary"]["repair"]
    tracks = samv3d.scene.Tracks.load(out.with_suffix(".map") / "masks" / "tracks.npz")
    assert int(tracks.ids[0]) in rep["reverted_track_ids"]
    before = {o["source_id"]: o["score"] for o in cons["summary"]["before_repair_objects"]}
    after = {o["source_id"]: o["score"] for o in cons["objects"]}
    assert before and all(after.get(k, 0.0) >= v - 1e-9 for k, v in before.items()), (before, after)


# ----------------------------------------------------------------------------------------------
# bad-input gallery: exit 2, one line naming the problem, nothing written
# ----------------------------------------------------------------------------------------------


def _run_bad(args, capsys, out: Path, expect: str):
    rc = main(args + ["-o", str(out), "--no-mesh", "--no-render"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert err and expect.lower() in err[-1].lower(), err
    assert len([ln for ln in err if "error" in ln]) == 1
    assert not out.exists() and not out.with_suffix(".map").exists()


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_bad_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _run_bad(["map", str(tmp_path / "empty")], capsys, tmp_path / "o.ply", "empty")


def test_bad_mixed_sizes_rgb_only(tmp_path, capsys):
    import cv2

    d = tmp_path / "imgs"
    d.mkdir()
    cv2.imwrite(str(d / "a.png"), np.zeros((20, 30, 3), np.uint8))
    cv2.imwrite(str(d / "b.png"), np.zeros((24, 30, 3), np.uint8))
    # RGB only: no geometry and no VGGT weights -> missing weights, named
    os.environ["SAMV3D_HOME"] = str(tmp_path / "nohome")
    try:
        _run_bad(["map", str(d)], capsys, tmp_path / "o.ply", "vggt")
    finally:
        os.environ.pop("SAMV3D_HOME")


def test_bad_depth_of_wrong_size(small_scene, tmp_path, capsys):
    import cv2

    d = _copy(small_scene, tmp_path / "s")
    dp = sorted((d / "depth").glob("*.png"))[0]
    cv2.imwrite(str(dp), np.zeros((10, 10), np.uint16))
    _run_bad(["map", str(d)], capsys, tmp_path / "o.ply", dp.name)


def test_bad_nan_pose(small_scene, tmp_path, capsys):
    d = _copy(small_scene, tmp_path / "s")
    cj = json.loads((d / "cameras.json").read_text())
    cj["frames"][1]["cam_from_world"][0][3] = float("nan")
    (d / "cameras.json").write_text(json.dumps(cj).replace("NaN", "NaN"))
    _run_bad(["map", str(d)], capsys, tmp_path / "o.ply", "finite")


def test_bad_corrupt_png(small_scene, tmp_path, capsys):
    d = _copy(small_scene, tmp_path / "s")
    im = sorted((d / "images").glob("*.png"))[2]
    im.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    _run_bad(["map", str(d)], capsys, tmp_path / "o.ply", im.name)


def test_bad_unwritable_output(small_scene, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _run_bad(["map", str(small_scene)], capsys, blocker / "sub" / "o.ply", "cannot create")


def test_bad_missing_weights_for_samv(small_scene, tmp_path, capsys):
    os.environ["SAMV3D_HOME"] = str(tmp_path / "nohome")
    try:
        _run_bad(["map", str(small_scene), "--masks", "samv"], capsys, tmp_path / "o.ply", ".pth")
    finally:
        os.environ.pop("SAMV3D_HOME")


def test_bad_unknown_config_key(small_scene, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("mask = 'labels'\n")
    _run_bad(["map", str(small_scene), "--config", str(cfg)], capsys, tmp_path / "o.ply", "unknown config key")
    cfg.write_text("[fuse]\nvoxel = 0.1\n")
    _run_bad(["map", str(small_scene), "--config", str(cfg)], capsys, tmp_path / "o.ply", "c.toml: [fuse]: ")
    cfg.write_bytes(b"\xff\xfe masks = 1\n")  # not UTF-8: an input error naming the file, not an internal error
    _run_bad(["map", str(small_scene), "--config", str(cfg)], capsys, tmp_path / "o.ply", "c.toml: cannot read config")


def test_render_frames_sample(small_scene, tmp_path, capsys):
    # an evenly spaced sample: of the 4 frames, 2 means the first and the last, with their overlays
    out = tmp_path / "r" / "scene.ply"
    assert main(["map", str(small_scene), "-o", str(out), "--no-mesh", "--no-consistency", "--render",
                 "--render-frames", "2", "-q"]) == 0
    names = samv3d.load_scene(small_scene).frames.names
    r = out.with_suffix(".map") / "renders"
    assert sorted(p.stem for p in (r / "frames").glob("*.png")) == sorted([names[0], names[-1]])
    assert sorted(p.stem for p in (r / "overlays").glob("*.png")) == sorted([names[0], names[-1]])
    assert (r / "frames_sheet.png").is_file() and (r / "overlays_sheet.png").is_file()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["map", str(small_scene), "-o", str(tmp_path / "b" / "s.ply"), "--render-frames", "some", "-q"])
    assert e.value.code == 2
    assert "--render-frames" in capsys.readouterr().err
    cfg = tmp_path / "c.toml"
    cfg.write_text('render_frames = "some"\n')
    assert main(["map", str(small_scene), "-o", str(tmp_path / "c" / "s.ply"), "--config", str(cfg), "-q"]) == 2
    assert "render_frames" in capsys.readouterr().err
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_failure_beside_renders_stops_them_and_leaves_nothing(small_scene, tmp_path, monkeypatch):
    """Renders drawn on a worker thread beside the consistency checks (samv3d.pipeline
    ._renders_beside): a failure of the checks stops and joins them, no output or stage is left,
    and the error is the checks'."""
    import threading

    import mapping.consistency as mc
    import viz.views as vv

    monkeypatch.setenv("SAMV3D_THREADS", "2")
    started = threading.Event()
    real = vv.write_renders

    def write_renders(*a, **kw):
        started.set()
        return real(*a, **kw)

    def failing_check(*a, **kw):
        assert started.wait(30)
        raise RuntimeError("check failed")

    monkeypatch.setattr(vv, "write_renders", write_renders)
    monkeypatch.setattr(mc, "check_consistency", failing_check)
    out = tmp_path / "o" / "scene.ply"
    from samv3d.pipeline import MapOptions, run_map

    with pytest.raises(RuntimeError, match="check failed"):
        run_map(small_scene, out, MapOptions(mesh=False), progress=False)
    assert not [t for t in threading.enumerate() if t.name == "samv3d-render"]
    assert not out.parent.exists() or not any(out.parent.iterdir())
