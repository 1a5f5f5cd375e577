"""Prediction IO (tracks.json RLE, tracks .npz, label folders) and the ``samv3d eval`` /
``samv3d eval-benchmark`` commands on tiny IGGT-layout scenes."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from samv3d.cli import main
from samv3d.eval.io import decode_rle, encode_rle, read_predictions
from samv3d.eval.resize import resize_labels_benchmark
from samv3d.io.images import write_labels_png
from samv3d.scene import Tracks

H, W = 12, 16  # native label size; images are twice as large (same aspect ratio)


def gt_maps():
    a = np.zeros((H, W), np.int32)
    a[1:6, 2:9] = 1
    a[7:11, 10:15] = 2
    b = np.zeros((H, W), np.int32)
    b[2:7, 3:10] = 1
    b[6:10, 9:14] = 2
    return [a, b]


def write_iggt_scene(d, labels):
    img = d / "images"
    img.mkdir(parents=True)
    for i, lab in enumerate(labels):
        stem = f"frame_{i:06d}"
        cv2.imwrite(str(img / f"{stem}.jpg"), np.full((2 * H, 2 * W, 3), 90 + 40 * i, np.uint8))
        np.save(img / f"{stem}_label.npy", lab.astype(np.int64))
        (img / f"{stem}.json").write_text("{}")  # ISAT annotation: ignored
    return d


def tracks_json(maps, frame_names, drop=()):
    """A benchmark tracks.json with one track per GT id, masks at 1024 (the legacy resize)."""
    big = [resize_labels_benchmark(m) for m in maps]
    ids = sorted(set(np.unique(np.concatenate([m.ravel() for m in maps]))) - {0} - set(drop))
    tracks = []
    for i in ids:
        tracks.append({"score": 0.5 + 0.1 * i, "per_view_masks": {str(f): encode_rle(b == i) for f, b in enumerate(big) if (b == i).any()}})
    return {"scene_id": "x", "frame_names": frame_names, "target_size": [1024, 1024], "method": "oracle",
            "infer_seconds": {"prepare": 1.0, "infer": 2.0}, "tracks": tracks}


def test_rle_round_trip_and_layout():
    m = np.array([[1, 0, 0], [1, 1, 0]], bool)
    # column-major: 1 1 | 0 1 | 0 0 -> runs start with a 0-run
    assert encode_rle(m) == {"size": [2, 3], "counts": [0, 2, 1, 1, 2]}
    assert np.array_equal(decode_rle(encode_rle(m)), m)
    rng = np.random.default_rng(0)
    r = rng.random((7, 5)) < 0.4
    assert np.array_equal(decode_rle(encode_rle(r)), r)
    with pytest.raises(ValueError, match="sum to"):
        decode_rle({"size": [2, 2], "counts": [1, 1]})


def test_read_predictions_formats(tmp_path):
    maps = gt_maps()
    tr = Tracks.from_label_maps(maps)
    tr.save(tmp_path / "t.npz")
    p = read_predictions(tmp_path / "t.npz")
    assert p.kind == "tracks" and p.data.n_objects == 2
    (tmp_path / "j").mkdir()
    (tmp_path / "j" / "tracks.json").write_text(json.dumps(tracks_json(maps, ["a.jpg", "b.jpg"])))
    p = read_predictions(tmp_path / "j")
    assert p.kind == "tracks.json" and p.frame_names == ["a.jpg", "b.jpg"] and p.meta["method"] == "oracle"
    assert p.data.frame_sizes.tolist() == [[1024, 1024]] * 2
    assert np.allclose(p.data.scores, [0.6, 0.7])
    assert np.array_equal(p.data.mask(1, 0), resize_labels_benchmark(maps[0]) == 2)
    # a SAM-V run's annotations list: no frame names; the scene's frame count sizes it
    ann = tracks_json(maps, ["a.jpg", "b.jpg"])["tracks"]
    for a in ann:
        a["predicted_iou"] = a.pop("score")
        a["per_view_masks"].pop("1", None)  # nothing in the last frame
    (tmp_path / "r" / "best_run").mkdir(parents=True)
    (tmp_path / "r" / "best_run" / "annotations_with_masks.json").write_text(json.dumps(ann))
    p = read_predictions(tmp_path / "r", ["a", "b"])
    assert p.data.n_frames == 2 and np.allclose(p.data.scores, [0.6, 0.7]) and not p.data.has_mask(0, 1)
    lab = tmp_path / "scene.map" / "masks"
    lab.mkdir(parents=True)
    for n, m in zip(["a", "b"], maps):
        write_labels_png(lab / f"{n}.png", m)
    p = read_predictions(tmp_path / "scene.map", ["a", "b"])
    assert p.kind == "labels" and all(np.array_equal(x, y) for x, y in zip(p.data, maps))
    with pytest.raises(ValueError, match="no label map for frame"):
        read_predictions(tmp_path / "scene.map", ["a", "c"])


def test_samv3d_eval_command(tmp_path, capsys):
    maps = gt_maps()
    scene = write_iggt_scene(tmp_path / "scene0", maps)
    names = ["frame_000000.jpg", "frame_000001.jpg"]
    pred = tmp_path / "pred"
    pred.mkdir()
    (pred / "tracks.json").write_text(json.dumps(tracks_json(maps, names, drop=[2])))
    out = tmp_path / "m.json"
    assert main(["eval", str(pred), "--gt", str(scene), "--resize", "1024", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    # object 1 perfect in both frames, object 2 not predicted
    assert r["t_miou"] == 0.5 and r["o_iou"] == 0.5 and r["num_gt"] == 2 and r["num_pred"] == 1
    assert r["precision"]["0.9"] == 1.0 and r["recall"]["0.5"] == 0.5
    assert set(r["precision"]) == {f"0.{i}" for i in range(1, 10)}
    assert r["target_size"] == [1024, 1024]
    assert "T-mIoU  50.00" in capsys.readouterr().out
    # label maps at the image size (2x the native label files): scored at the scene's label size,
    # which the IGGT loader brings to the image size
    lab = tmp_path / "labels"
    lab.mkdir()
    for i, m in enumerate(maps):
        write_labels_png(lab / f"frame_{i:06d}.png", np.kron(m, np.ones((2, 2), np.int32)))
    assert main(["eval", str(lab), "--gt", str(scene), "--json", str(out), "-q"]) == 0
    r = json.loads(out.read_text())
    assert r["t_miou"] == 1.0 and r["target_size"] == [2 * H, 2 * W]
    # bad inputs: exit 2 with a one-line message
    (pred / "tracks.json").write_text(json.dumps(tracks_json(maps, ["x.jpg", "y.jpg"])))
    assert main(["eval", str(pred), "--gt", str(scene)]) == 2
    assert "frame_names do not match" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nope"), "--gt", str(scene)]) == 2
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe")  # not UTF-8: an input error, not an internal one
    assert main(["eval", str(tmp_path / "binary.json"), "--gt", str(scene)]) == 2
    assert "binary.json: cannot read JSON" in capsys.readouterr().err


def test_eval_benchmark_command(tmp_path, capsys):
    root = tmp_path / "bench"
    maps = gt_maps()
    names = ["frame_000000.jpg", "frame_000001.jpg"]
    write_iggt_scene(root / "scannetpp" / "s1", maps)
    write_iggt_scene(root / "scannetpp" / "s2", maps)
    write_iggt_scene(root / "scannetpp" / "s3", maps)  # no predictions: skipped
    preds = root / "preds" / "scannetpp" / "oracle"
    (preds / "s1").mkdir(parents=True)
    (preds / "s1" / "tracks.json").write_text(json.dumps(tracks_json(maps, names)))
    (preds / "s2").mkdir()
    for i, m in enumerate(maps):  # label maps at native size with object 2 missing
        write_labels_png(preds / "s2" / f"frame_{i:06d}.png", np.where(m == 1, 7, 0))
    out = tmp_path / "out"
    rc = main(["eval-benchmark", str(root), "--split", "scannetpp", "--method", "oracle", "-o", str(out), "-q"])
    assert rc == 0
    s1 = json.loads((out / "s1" / "summary.json").read_text())
    s2 = json.loads((out / "s2" / "summary.json").read_text())
    assert s1["best_t_miou"] == 1.0 and s2["best_t_miou"] == 0.5 and not (out / "s3").exists()
    assert s1["total_infer_seconds"] == 3.0 and s1["method"] == "oracle"
    assert s1["gt_paths"][0].endswith("frame_000000_label.npy")
    assert s1["frame_names"] == names and s1["target_size"] == [1024, 1024]
    ds = json.loads((out / "dataset_summary.json").read_text())
    assert ds["num_scenes"] == 2 and ds["missing_scenes"] == ["s3"]
    # micro over objects: (1 + 1 + 1 + 0) / 4; pooled: TP 6 (2 + 2 + 2), FN 2 (s2 object 2)
    assert ds["mean_best_t_miou"] == 0.75 and ds["mean_pooled_iou"] == 0.75
    pr = ds["mean_precision_recall_by_threshold"]["0.5"]
    assert (pr["total_tp"], pr["total_fp"], pr["total_fn"]) == (6, 0, 2)
    assert pr["mean_precision"] == 1.0 and pr["mean_recall"] == 0.75
    with open(out / "precision_recall_summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["iou_threshold"] for r in rows] == [f"0.{i}" for i in range(1, 10)]
    assert float(rows[4]["mean_recall"]) == 0.75
    png = (out / "precision_recall.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # no predictions folder: a clear error
    assert main(["eval-benchmark", str(root), "--split", "scannetpp", "--method", "none", "-o", str(out)]) == 2
