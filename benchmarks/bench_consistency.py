"""Consistency-check sweep: inject faults into ground-truth masks of synthetic scenes (seeds 1-8),
count flagged faults / false flags, and the 3D IoU of repaired objects vs the clean run."""
import sys; import os; sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'tests', 'mapping'))
import numpy as np
from test_consistency import _inject, VOXEL
from samv3d.synth import make_scene
from samv3d.scene import Tracks
from mapping.fuse import fuse
from mapping.config import FuseConfig
from mapping.consistency import check_consistency, repair_tracks
from mapping.instance_map import voxel_iou
tot=right=fp=clean_n=0; worst=[]
for seed in range(1,9):
    synth = make_scene(views=6, objects=5, seed=seed, size=(120, 160))
    tracks = Tracks.from_label_maps(synth.labels); cfg = FuseConfig(voxel_size=VOXEL)
    clean = fuse(synth.scene.geometry, tracks, synth.scene.frames, fuse_config=cfg)
    rc = check_consistency(clean, synth.scene.geometry, tracks); fp += len(rc.flagged()); clean_n += rc.summary['n_checked']
    bad, faults = _inject(synth, tracks, np.random.default_rng(seed))
    faulty = fuse(synth.scene.geometry, bad, synth.scene.frames, fuse_config=cfg)
    rep = check_consistency(faulty, synth.scene.geometry, bad)
    got = {(o, f): v for o, f, v in rep.flagged()}
    tot += len(faults); right += sum(got.get(k)==v for k,v in faults.items())
    fixed,_ = repair_tracks(bad, rep, faulty, synth.scene.geometry, frames=synth.scene.frames)
    rp = fuse(synth.scene.geometry, fixed, synth.scene.frames, fuse_config=cfg)
    for oid in sorted({k[0] for k in faults}):
        g = synth.gt_points(oid, voxel_size=VOXEL)
        d = voxel_iou(clean.object(oid).points, g, VOXEL) - voxel_iou(rp.object(oid).points, g, VOXEL)
        worst.append((round(d,3), seed, oid, faults_v := [v for k,v in faults.items() if k[0]==oid]))
    print(seed, {k:v for k,v in faults.items() if got.get(k)!=v}, [k for k in got if k not in faults])
print('detect', right, tot, 'fp', fp, clean_n); print(sorted(worst)[-6:])
