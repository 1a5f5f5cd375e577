"""Quality bars of the fused instance map on small synthetic scenes (3D IoU at the map's voxel size).

IoU: fused object points and ground-truth visible object points (``SynthScene.gt_points``) are
voxelised on the same world-origin grid at the map's voxel size and compared as voxel sets
(``mapping.instance_map.voxel_iou``); each ground-truth object is matched to its best fused
object, so the per-view test does not depend on the arbitrary ids association assigns.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mapping.config import FuseConfig, LiftConfig
from mapping.fuse import fuse
from mapping.instance_map import voxel_iou
from samv3d.scene import Tracks

VS = 0.01


def _scene(seed, size=(120, 160), views=5):  # size (H, W)
    from samv3d.synth import make_scene

    return make_scene(views=views, objects=5, seed=seed, size=size, touching=seed % 2 == 1)


def best_ious(synth, m, vs=VS):
    out = {}
    for gid in synth.object_ids:
        gt = synth.gt_points(gid, voxel_size=vs)
        out[gid] = max((voxel_iou(o.points, gt, vs) for o in m.objects), default=0.0)
    return out


def degrade(labels, seed, jitter=3, drop=0.1, flip=0.05):
    """Masks with boundaries jittered by up to +-``jitter`` px (dilate/erode per object-view),
    ``drop`` of the object-views removed, ``flip`` of each mask's pixels given to the nearest
    other object of the frame."""
    rng = np.random.default_rng(seed)
    views = [(f, int(i)) for f, lab in enumerate(labels) for i in np.unique(lab) if i > 0]
    n_drop = int(round(drop * len(views)))
    dropped = {views[j] for j in rng.choice(len(views), n_drop, replace=False)}
    out = []
    for f, lab in enumerate(labels):
        new = np.zeros_like(lab)
        for i in rng.permutation([int(i) for i in np.unique(lab) if i > 0]):
            if (f, i) in dropped:
                continue
            m = (lab == i).astype(np.uint8)
            r = int(rng.integers(-jitter, jitter + 1))
            k = np.ones((2 * abs(r) + 1, 2 * abs(r) + 1), np.uint8)
            m = cv2.dilate(m, k) if r > 0 else cv2.erode(m, k) if r < 0 else m
            new[m > 0] = i
        present = [int(i) for i in np.unique(new) if i > 0]
        cents = {i: np.array(np.nonzero(new == i)).mean(axis=1) for i in present}
        for i in present:
            others = [j for j in present if j != i]
            if not others:
                continue
            nb = min(others, key=lambda j: np.linalg.norm(cents[j] - cents[i]))
            ys, xs = np.nonzero(new == i)
            sel = rng.choice(len(ys), int(round(flip * len(ys))), replace=False)
            new[ys[sel], xs[sel]] = nb
        out.append(new)
    return out


@pytest.mark.parametrize("seed, size, views", [(0, (120, 160), 5), (3, (120, 160), 5), (2, (240, 320), 8), (5, (240, 320), 8)])
def test_ground_truth_masks_and_depth(seed, size, views):
    # measured, seeds 0-5: worst object 0.960-0.976 at 160x120 / 5 views and 0.960-0.996 at
    # 320x240 / 8 views (0.855-0.972 before off-surface parts: a torus's lowest voxels are full
    # of table points and seen by one view each)
    s = _scene(seed, size=size, views=views)
    sc = s.scene
    m = fuse(sc.geometry, sc.label_tracks(), sc.frames, LiftConfig(), FuseConfig(voxel_size=VS))
    iou = best_ious(s, m)
    assert min(iou.values()) >= 0.9, iou
    # every object keeps its input id
    assert sorted(m.ids.tolist()) == s.object_ids
    assert m.meta["fuse"]["unassigned_masked_fraction"] < 0.05
    # boxes and frames are filled in
    o = m.object(s.object_ids[0])
    assert o.n_views >= 1 and o.obb.extent.max() > 0 and 0 < o.score <= 1


def test_per_view_ids_are_associated():
    s = _scene(1)
    sc = s.scene
    cons = fuse(sc.geometry, sc.label_tracks(), sc.frames, LiftConfig(), FuseConfig(voxel_size=VS))
    rng = np.random.default_rng(1)
    permuted = []
    for lab in sc.labels:
        p = np.r_[0, rng.permutation(np.arange(1, 40))]
        permuted.append(p[lab])
    tr = Tracks.from_label_maps(permuted, consistent=False)
    assert not tr.consistent and tr.n_objects > 5
    pv = fuse(sc.geometry, tr, sc.frames, LiftConfig(), FuseConfig(voxel_size=VS))
    a, b = best_ious(s, cons), best_ious(s, pv)
    assert pv.n_objects == cons.n_objects == 5
    assert all(b[i] >= a[i] - 0.05 for i in a), (a, b)
    assert all(o.source_id is None for o in pv.objects)


def test_missing_masks_do_not_erase_objects():
    # 10 % of the object-views dropped: a view that did not segment an object says nothing about it
    # measured: every object >= 0.90 (seeds 0-2, 8 views) vs 0.73-0.87 worst when every background
    # vote counts against every object
    s = _scene(0, size=(120, 160), views=8)
    sc = s.scene
    deg = degrade(sc.labels, 0, jitter=0, drop=0.1, flip=0.0)
    tr = Tracks.from_label_maps(deg)
    m = fuse(sc.geometry, tr, sc.frames, LiftConfig(), FuseConfig(voxel_size=VS))
    naive = fuse(sc.geometry, tr, sc.frames, LiftConfig(),
                 FuseConfig(voxel_size=VS, presence_aware_background=False, background_weight=1.0))
    iou, iou_naive = best_ious(s, m), best_ious(s, naive)
    assert min(iou.values()) >= 0.88, iou
    assert sum(iou.values()) > sum(iou_naive.values()) + 0.1, (iou, iou_naive)


@pytest.mark.parametrize("seed", [1, 2])
def test_degraded_masks(seed):
    # +-3 px boundary jitter, 10 % object-views dropped, 5 % of pixels flipped to a neighbour, at
    # 640x480 with 8 views. Measured, seeds 0-5, defaults: every object >= 0.85 (worst 0.857, mean
    # 0.944; 0.807 / 0.914 before the mask-fit rule and mapping.missed); before those, without the
    # silhouette cut (mask_silhouette_slope=0) the worst was 0.754 (a torus: dilated masks bleed
    # past its tube onto the table behind). Seeds 1 and 2 held the worst tori.
    s = _scene(seed, size=(480, 640), views=8)
    sc = s.scene
    tr = Tracks.from_label_maps(degrade(sc.labels, seed))
    m = fuse(sc.geometry, tr, sc.frames, LiftConfig(), FuseConfig(voxel_size=VS))
    iou = best_ious(s, m)
    assert min(iou.values()) >= 0.8, iou
    assert m.meta["lift"]["mask_depth_edge"] > 0


def test_degraded_masks_low_resolution():
    # the same noise at 320x240 is twice as strong relative to the objects. Seeds 0-2, 8 views,
    # mean / worst: 0.932 / 0.889, 0.902 / 0.787, 0.889 / 0.749 with the mask-fit
    # rule and the extension over unopposed voxels (mapping.missed); 0.873 / 0.782, 0.855 / 0.762,
    # 0.845 / 0.720 without (LiftConfig.mask_fit_px=0, FuseConfig.grow_iterations=0)
    s = _scene(0, size=(240, 320), views=8)
    sc = s.scene
    tr = Tracks.from_label_maps(degrade(sc.labels, 0))
    m = fuse(sc.geometry, tr, sc.frames, LiftConfig(), FuseConfig(voxel_size=VS))
    base = fuse(sc.geometry, tr, sc.frames, LiftConfig(mask_fit_px=0), FuseConfig(voxel_size=VS, grow_iterations=0))
    iou, iou0 = best_ious(s, m), best_ious(s, base)
    v, v0 = np.array(list(iou.values())), np.array(list(iou0.values()))
    assert v.mean() >= 0.9 and v.min() >= 0.85, iou
    assert v.mean() > v0.mean() + 0.02 and v.min() > v0.min() + 0.05, (iou, iou0)


@pytest.mark.parametrize("seed", [6, 8])
def test_eroded_and_missed_masks(seed):
    # issue 16: masks per (object, view) 10 % dropped, else dilated or eroded by 1-3 px
    # (samv3d.synth.degrade_masks), 320x240, 6 views. Seeds 6 / 8, mean / worst object: 0.935 /
    # 0.876, 0.931 / 0.855; before the mask-fit rule and the extension over unopposed voxels
    # 0.832 / 0.765, 0.814 / 0.733 (views that eroded a mask voted background on its rim, and
    # voxels only such views saw were lost; dilated rims bled onto the table)
    from samv3d.synth import degrade_masks, make_scene

    s = make_scene(views=6, objects=5, seed=seed, size=(240, 320), touching=seed % 2 == 1)
    sc = s.scene
    m = fuse(sc.geometry, degrade_masks(sc.labels, seed), sc.frames, LiftConfig(), FuseConfig(voxel_size=VS))
    iou = np.array(list(best_ious(s, m).values()))
    assert iou.min() >= 0.82 and iou.mean() >= 0.9, iou
    assert m.meta["fuse"]["grown"]["grown"] > 0 and m.meta["lift"]["mask_dilated_rim"] > 0
