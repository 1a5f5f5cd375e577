"""A real TUM RGB-D excerpt (6 frames of fr1/rpy, CC BY 4.0, see tests/data/tum_fr1_rpy_mini/ATTRIBUTION.md)
through the loader, the shared lifting / fusion path and the scorer, against our hand-made
annotation of it. Every figure here comes from the real sensor data: a wrong depth scale,
intrinsics, quaternion order or pose inversion moves the desk and smears the objects."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from samv3d import load_scene
from samv3d.eval.annotated import INVALID, load_annotation, score_annotated
from samv3d.scene import Tracks

ROOT = Path(__file__).resolve().parents[1] / "data" / "tum_fr1_rpy_mini"
SCENE = ROOT / "rgbd_dataset_freiburg1_rpy_mini"
BOXES = Path(__file__).resolve().parents[2] / "benchmarks" / "annotations" / "tum_fr1_rpy.json"


@pytest.fixture(scope="module")
def scene():
    return load_scene(SCENE)


@pytest.fixture(scope="module")
def annotation():
    return load_annotation(ROOT / "annotation")


def _world_points(geom, i):
    pw = geom.cameras.unproject_depth(geom.depth[i], i)
    return pw, np.isfinite(pw[..., 0])


def test_loader_reads_the_excerpt(scene, annotation):
    meta, gt = annotation
    assert scene.layout == "tum" and len(scene) == 6
    assert scene.frames.names == meta["frames"]
    g = scene.geometry
    assert g.depth.shape == (6, 480, 640) and g.metric
    np.testing.assert_allclose(g.cameras.K[0], [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    valid = (g.depth > 0) & np.isfinite(g.depth)
    # real Kinect depth: 60-90 % valid per frame, a desk scene at 0.5-4 m (depth / 5000)
    assert np.all((valid.mean(axis=(1, 2)) > 0.55) & (valid.mean(axis=(1, 2)) < 0.95))
    med = np.median(g.depth[valid])
    assert 0.8 < med < 2.5
    # fr1/rpy turns on the spot: the camera centres stay within ~10 cm while the views turn by tens of degrees
    c = g.cameras.centers
    assert np.linalg.norm(c - c.mean(0), axis=1).max() < 0.12
    R = g.cameras.cam_from_world[:, :3, :3]
    ang = [np.degrees(np.arccos(np.clip((np.trace(R[0] @ R[i].T) - 1) / 2, -1, 1))) for i in range(6)]
    assert max(ang) > 40
    # the annotation's no-depth value marks exactly the loader's invalid pixels
    for i, n in enumerate(scene.frames.names):
        assert np.array_equal(gt[n] == INVALID, ~valid[i])


def test_desk_is_level_at_its_height_in_every_view(scene):
    """The mocap world is z-up and the desk top stands at z = 0.763 m (plane fitted in
    benchmarks/annotations/tum_fr1_rpy.json): each frame's own depth, lifted through its own pose,
    must put the desk there. A depth scale, K or pose error moves or tilts it."""
    spec = json.loads(BOXES.read_text())
    n = np.asarray(spec["align"]["up"], float)
    d0 = float(n @ np.asarray(spec["align"]["origin"], float))
    heights = []
    for i in range(len(scene)):
        pw, ok = _world_points(scene.geometry, i)
        h = pw[ok] @ n - d0
        near = h[np.abs(h) < 0.05]
        if len(near) < 5000:  # views of the person / shelves see little desk
            continue
        heights.append(np.median(near))
        # the desk is a plane: fit it in this frame alone, normal within 6 deg of the mocap up
        P = pw[ok][np.abs(h) < 0.02]
        A = np.c_[P[:, :2], np.ones(len(P))]
        a, b, _ = np.linalg.lstsq(A, P[:, 2], rcond=None)[0]
        tilt = np.degrees(np.arctan(np.hypot(a, b)))
        assert tilt < 6.0, (i, tilt)  # measured 1.3-4.0 deg (two desk tops 2-3 cm apart)
    assert len(heights) >= 4
    assert np.all(np.abs(heights) < 0.015), heights


def test_annotated_objects_fuse_into_compact_consistent_objects(scene, annotation):
    """Our labels as masks through the shared lift + fuse path: each object fuses into one compact
    3D object of its real size, and the per-frame pixels of an object seen from several views
    lift to the same place (a pose / intrinsics error scatters them by decimetres)."""
    from mapping.fuse import fuse

    meta, gt = annotation
    maps = [np.where(gt[n] == INVALID, 0, gt[n]).astype(np.int32) for n in scene.frames.names]
    tracks = Tracks.from_label_maps(maps)
    imap = fuse(scene.geometry, tracks, scene.frames)
    obs = {ob.id: ob for ob in imap.objects}
    names = {o["id"]: o["name"] for o in meta["objects"]}
    assert set(obs) == {k for k in names if any((m == k).any() for m in maps)}
    ext = {k: np.sort(obs[k].obb.extent)[::-1] for k in obs}
    assert 0.4 < ext[3][0] < 0.62  # keyboard: about 45 cm long (measured 0.575 with its cable end)
    assert 0.45 < ext[1][0] < 0.70  # monitor (near): a 20-22" screen (measured 0.587)
    assert 0.08 < ext[10][0] < 0.2  # mug (measured 0.122)
    # the same object seen from different frames lands on the same surface: each frame's pixels of
    # a desk object lie within 2 cm of that object's pixels from the other frames (measured: median
    # 2.6-9.6 mm, 92-100 % within 2 cm; the person moves and is left out)
    from scipy.spatial import cKDTree

    P = [_world_points(scene.geometry, i)[0] for i in range(len(scene))]
    checked = 0
    for k in (1, 3, 4):
        for i in range(len(scene)):
            m = maps[i] == k
            other = np.concatenate([P[j][maps[j] == k] for j in range(len(scene)) if j != i])
            if m.sum() < 3000 or len(other) < 3000:
                continue
            d, _ = cKDTree(other[::3]).query(P[i][m][::5])
            assert np.median(d) < 0.015 and (d < 0.02).mean() > 0.85, (names[k], i, np.median(d))
            checked += 1
    assert checked >= 12


def test_scorer_on_the_annotation_itself_and_on_a_merge(annotation):
    meta, gt = annotation
    perfect = {n: np.where(g == INVALID, 0, g) for n, g in gt.items()}
    r = score_annotated(meta, gt, perfect)
    assert r["recovered_frac"] == 1.0 and r["mean_iou"] == 1.0
    # keyboard (3) and mug (10) predicted as one id: the mug's pooled IoU collapses, the keyboard's
    # stays high, and only one of the two counts under one-to-one matching
    merged = {n: np.where(g == 10, 3, g) for n, g in perfect.items()}
    r = score_annotated(meta, gt, merged)
    rows = {o["id"]: o for o in r["objects"]}
    assert rows[10]["best_pred_id"] == 3 and rows[10]["iou"] < 0.15 and rows[10]["merged_with"] == [3]
    assert rows[3]["iou"] > 0.85 and rows[10]["iou_unique"] == 0.0
    assert r["recovered"] == 11


@pytest.fixture(scope="module")
def default_rows(scene, annotation):
    """Per annotated object, the score of the weight-free default segmenter's masks."""
    from samv3d.segment.geometric import segment_geometric

    meta, gt = annotation
    lm = segment_geometric(scene.geometry).label_maps()
    pred = {n: lm[i] for i, n in enumerate(scene.frames.names)}
    return {o["id"]: o for o in score_annotated(meta, gt, pred)["objects"]}


def test_default_segmenter_separates_the_desk_objects(default_rows):
    """The weight-free default on real data: the objects standing on the desk come out each on its
    own, apart from the desk and from each other. Measured on these 6 frames: monitors 0.91 /
    1.00 / 0.99, keyboard 0.65, milk carton 0.92, red toy 0.78, gamepad 0.84, pen cup 0.80 (the
    segmenter of 4df57f8 merged the desk and everything on it into one object: 0.01-0.11)."""
    for oid in (1, 2, 3, 4, 5, 6, 11, 12):
        assert default_rows[oid]["iou"] >= 0.6, (oid, default_rows[oid])
    assert sum(r["iou"] >= 0.5 for r in default_rows.values()) >= 9  # of 12


@pytest.mark.xfail(strict=True, reason="known: the seated person is split into several segments "
                   "(IoU 0.44 on these frames without colour; 0.94 with the segmenter of 4df57f8, which merged the desk)")
def test_default_segmenter_keeps_the_person_whole(default_rows):
    assert default_rows[9]["iou"] >= 0.5  # person
