"""3D consistency checks: injected faults are flagged with the right verdict; repair restores IoU."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mapping.config import FuseConfig
from mapping.consistency import ConsistencyConfig, check_consistency, projection_labels, repair_tracks
from mapping.fuse import fuse
from mapping.instance_map import InstanceMap, voxel_iou
from samv3d.scene import Cameras, Geometry, Tracks

VOXEL = 0.01


def _largest_frames(tracks: Tracks, k: int) -> list[int]:
    a = tracks.areas()[k]
    return [int(f) for f in np.argsort(-a)]


def _inject(synth, tracks: Tracks, rng):
    """Swap two objects in one frame, dilate one by 15 px into the background, delete one."""
    bad = tracks.copy()
    K = tracks.n_objects
    ks = rng.permutation(K)
    a, b, c, d = (int(x) for x in ks[:4])
    fa = _largest_frames(tracks, a)[0]
    fb = [f for f in _largest_frames(tracks, b) if tracks.area(a, f) > 0][0]
    f_swap = fa if tracks.area(b, fa) > 0 else fb
    ma, mb = tracks.mask(a, f_swap), tracks.mask(b, f_swap)
    bad.set_mask(a, f_swap, mb)
    bad.set_mask(b, f_swap, ma)
    f_dil = [f for f in _largest_frames(tracks, c) if f != f_swap][0]
    m = tracks.mask(c, f_dil)
    ring = cv2.dilate(m.astype(np.uint8), np.ones((31, 31), np.uint8)).astype(bool) & (synth.labels[f_dil] == 0)
    bad.set_mask(c, f_dil, m | ring)
    f_del = [f for f in _largest_frames(tracks, d) if f not in (f_swap, f_dil)][0]
    bad.set_mask(d, f_del, np.zeros_like(m))
    ids = tracks.ids
    faults = {(int(ids[a]), f_swap): "swap", (int(ids[b]), f_swap): "swap", (int(ids[c]), f_dil): "leak", (int(ids[d]), f_del): "miss"}
    return bad, faults


@pytest.fixture(scope="module", params=[4, 7])
def case(request):
    from samv3d.synth import make_scene

    synth = make_scene(views=6, objects=5, seed=request.param, size=(120, 160))
    tracks = Tracks.from_label_maps(synth.labels)
    cfg = FuseConfig(voxel_size=VOXEL)
    clean = fuse(synth.scene.geometry, tracks, synth.scene.frames, fuse_config=cfg)
    bad, faults = _inject(synth, tracks, np.random.default_rng(request.param))
    faulty = fuse(synth.scene.geometry, bad, synth.scene.frames, fuse_config=cfg)
    return synth, tracks, bad, faults, clean, faulty, cfg


def test_clean_masks_are_not_flagged(case):
    synth, tracks, _, _, clean, _, _ = case
    rep = check_consistency(clean, synth.scene.geometry, tracks)
    n = rep.summary["n_checked"]
    assert n >= tracks.n_objects * 4
    assert len(rep.flagged()) < 0.05 * n, rep.flagged()
    for o in rep.objects:
        assert o["source_id"] == o["id"]
        for f in o["frames"]:
            assert f["iou"] > 0.7


def test_injected_faults_flagged_with_right_verdict(case):
    synth, tracks, bad, faults, _, faulty, _ = case
    rep = check_consistency(faulty, synth.scene.geometry, bad)
    got = {(oid, f): v for oid, f, v in rep.flagged()}
    right = sum(got.get(key) == v for key, v in faults.items())
    assert right >= 0.9 * len(faults), (faults, got)
    clean_pairs = rep.summary["n_checked"] - len(faults)
    false = [k for k in got if k not in faults]
    assert len(false) < 0.05 * clean_pairs, false
    # JSON schema
    js = json.loads(json.dumps(rep.to_json()))
    o = js["objects"][0]
    assert {"id", "source_id", "score", "frames"} <= set(o)
    assert {"frame", "verdict", "iou"} <= set(o["frames"][0])
    # the object score is the share of ok frames
    for ob in js["objects"]:
        assert ob["score"] == pytest.approx(np.mean([f["verdict"] == "ok" for f in ob["frames"]]))


def test_repair_restores_3d_iou(case):
    synth, tracks, bad, faults, clean, faulty, cfg = case
    rep = check_consistency(faulty, synth.scene.geometry, bad)
    fixed, done = repair_tracks(bad, rep, faulty, synth.scene.geometry, frames=synth.scene.frames)
    repaired = fuse(synth.scene.geometry, fixed, synth.scene.frames, fuse_config=cfg)
    for oid in sorted({k[0] for k in faults}):
        g = synth.gt_points(oid, voxel_size=VOXEL)
        i_clean = voxel_iou(clean.object(oid).points, g, VOXEL)
        i_rep = voxel_iou(repaired.object(oid).points, g, VOXEL)
        assert i_rep >= i_clean - 0.03, (oid, i_clean, i_rep)


def test_trim_reported_only_when_it_removes_pixels(case):
    """A leak verdict on a clean mask that every other view confirms trims nothing: no "trimmed"
    entry and the mask is unchanged; the injected leak's trim removes pixels."""
    synth, tracks, bad, faults, clean, faulty, _ = case
    rep = check_consistency(clean, synth.scene.geometry, tracks)
    o = max(rep.objects, key=lambda o: len(o["frames"]))
    r = o["frames"][0]
    r["verdict"] = "leak"  # a false flag
    fixed, done = repair_tracks(tracks, rep, clean, synth.scene.geometry, frames=synth.scene.frames)
    k = o["track"]
    removed = int((tracks.mask(k, r["frame"]) & ~fixed.mask(k, r["frame"])).sum())
    assert [(t[0], t[1]) for t in done["trimmed"]] == ([(o["id"], r["frame"])] if removed else [])
    rep2 = check_consistency(faulty, synth.scene.geometry, bad)
    _, done2 = repair_tracks(bad, rep2, faulty, synth.scene.geometry, frames=synth.scene.frames)
    assert done2["trimmed"] and all(n > 0 for _, _, n in done2["trimmed"])


def test_projection_uses_frame_depth_as_zbuffer():
    # object 1: a far plane at z=2 filling the view; object 2: a near plane at z=1, left half only
    H, W = 40, 60
    K = np.array([[50.0, 0, 29.5], [0, 50.0, 19.5], [0, 0, 1]])
    cams = Cameras(K[None], np.eye(4)[None], [[H, W]])
    depth = np.full((H, W), 2.0, np.float32)
    depth[:, : W // 2] = 1.0
    g = Geometry(depth[None], cams)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    far = cams.unproject(np.c_[u.ravel(), v.ravel()].astype(float), np.full(H * W, 2.0), 0)  # whole far plane, also behind
    near = cams.unproject(np.c_[u[:, : W // 2].ravel(), v[:, : W // 2].ravel()].astype(float), np.full(H * W // 2, 1.0), 0)
    xyz = np.concatenate([far, near])
    inst = np.r_[np.full(len(far), 1), np.full(len(near), 2)]
    imap = InstanceMap.from_points(xyz, np.zeros((len(xyz), 3), np.uint8), inst, voxel_size=0.02)
    lab, _ = projection_labels(imap, g, 0)
    assert (lab[:, : W // 2] == 2).all()  # the occluded part of the far plane does not count
    assert (lab[:, W // 2 :] == 1).all()
    # a mask of object 1 over the whole image: precision 0.5 (half of it is occluded by object 2)
    tr = Tracks([[H, W]], [1, 2])
    tr.set_mask(0, 0, np.ones((H, W), bool))
    tr.set_mask(1, 0, lab == 2)
    rep = check_consistency(imap, g, tr, ConsistencyConfig(min_leak_px=10**9))
    r1 = rep.objects[0]["frames"][0]
    assert r1["precision"] == pytest.approx(0.5)
    assert r1["recall"] == pytest.approx(1.0)
    assert r1["iou"] == pytest.approx(0.5)


def test_config_rejects_unknown_keys():
    with pytest.raises(ValueError, match="consistency options: unknown key"):
        ConsistencyConfig.from_dict({"leak": 1})


def test_repaired_miss_mask_matches_the_object(case):
    # the re-projected mask of a missed (object, frame) covers the object and not the table it
    # rests on: seed pixels whose nearest map point is not the object need another view's support
    synth, tracks, bad, faults, _, faulty, _ = case
    rep = check_consistency(faulty, synth.scene.geometry, bad)
    fixed, _ = repair_tracks(bad, rep, faulty, synth.scene.geometry, frames=synth.scene.frames)
    (oid, f), = [k for k, v in faults.items() if v == "miss"]
    m = fixed.mask(tracks.index_of(oid), f)
    gt = synth.labels[f] == oid
    fp, tp = int((m & ~gt).sum()), int((m & gt).sum())
    assert tp >= 0.9 * gt.sum() and fp <= 0.03 * gt.sum(), (oid, f, tp, fp, int(gt.sum()))


@pytest.fixture(scope="module")
def floor_case():
    """A synthetic tabletop whose masks also hold the floor and table (every valid-depth pixel no
    object covers) as one id per view, marked as structure: each view's floor mask reaches past
    what the other views saw, which the leak test would flag in every frame."""
    from samv3d.synth import make_scene

    synth = make_scene(views=6, objects=4, seed=4, size=(120, 160))
    depth = synth.scene.geometry.depth
    gt = np.stack(synth.labels)
    labels = np.where((gt == 0) & (depth > 0), 99, gt).astype(np.int32)
    tracks = Tracks.from_label_maps(labels)
    m = fuse(synth.scene.geometry, tracks, synth.scene.frames, fuse_config=FuseConfig(voxel_size=VOXEL))
    return synth, tracks, m


def test_structure_is_not_checked_and_never_repaired(floor_case):
    synth, tracks, m = floor_case
    floor = [o for o in m.objects if o.source_id == 99]
    assert len(floor) == 1
    fid = floor[0].id
    report = check_consistency(m, synth.scene.geometry, tracks)
    # as an object the floor is flagged in most frames (what structure must be spared from)
    assert sum(f["verdict"] == "leak" for o in report.objects if o["id"] == fid for f in o["frames"]) >= 3
    m.set_kinds({99: {"kind": "structure", "role": "floor"}})
    rep = check_consistency(m, synth.scene.geometry, tracks)
    assert fid not in [o["id"] for o in rep.objects]
    assert rep.structure == [{"id": fid, "source_id": 99, "track": int(np.flatnonzero(tracks.ids == 99)[0]), "role": "floor"}]
    assert rep.summary["n_objects"] == len(m.objects) - 1 and rep.summary["n_structure_unchecked"] == 1
    assert json.loads(json.dumps(rep.to_json()))["structure"][0]["id"] == fid
    # the objects' records are those of the check without the floor, except that the floor is
    # no swap partner: no record names it
    assert all(f["swap_with"] != fid for o in rep.objects for f in o["frames"])
    before = {o["id"]: [f["frame"] for f in o["frames"]] for o in report.objects if o["id"] != fid}
    assert {o["id"]: [f["frame"] for f in o["frames"]] for o in rep.objects} == before
    # repair never touches structure masks, even from a report that lists it among the objects
    k = int(np.flatnonzero(tracks.ids == 99)[0])
    for r in (rep, report):
        fixed, done = repair_tracks(tracks, r, m, synth.scene.geometry)
        assert all(e[0] != fid for what in ("trimmed", "reprojected", "dropped") for e in done[what])
        for f in range(tracks.n_frames):
            np.testing.assert_array_equal(fixed.mask(k, f), tracks.mask(k, f))
