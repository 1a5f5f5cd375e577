"""The issue's bar: an instance map rendered from a ground-truth camera of a synthetic scene
matches the ground-truth label image (per-object IoU), on both render paths."""

import numpy as np
import pytest

from viz.colors import ids_from_colors
from viz.render import render_instance_map, render_meshes


def _ious(ids_img, gt, visible):
    return {i: float(((ids_img == i) & (gt == i)).sum() / ((ids_img == i) | (gt == i)).sum()) for i in visible}


@pytest.fixture(scope="module")
def fused_map(synth_small):
    from mapping.config import FuseConfig
    from mapping.fuse import fuse

    sc = synth_small.scene
    return fuse(sc.geometry, sc.label_tracks(), sc.frames, fuse_config=FuseConfig(voxel_size=0.005))


def test_point_render_of_fused_map_matches_gt_labels(synth_small, fused_map):
    cams = synth_small.cameras
    all_ious = []
    for f in range(len(cams)):
        gt = synth_small.labels[f]
        r = render_instance_map(fused_map, cams, f)
        assert r.rgb.shape == synth_small.scene.frames.images[f].shape
        # the flat render decodes back to the id image (objects and the grey unassigned table)
        np.testing.assert_array_equal(ids_from_colors(r.rgb), r.ids)
        ious = _ious(r.ids, gt, synth_small.visible_ids(f))
        for i, v in ious.items():
            area = int((gt == i).sum())
            # objects that show at least 200 px clear the bar; smaller, occluded slivers lose
            # up to half a voxel of silhouette per side and only have to stay recognisable
            assert v >= (0.85 if area >= 200 else 0.65), (f, i, area, v)
        all_ious += list(ious.values())
    assert np.median(all_ious) >= 0.9


def test_mesh_render_of_gt_meshes_is_exact(synth_small):
    cams = synth_small.cameras
    ids = synth_small.object_ids
    for f in range(len(cams)):
        gt = synth_small.labels[f]
        r = render_meshes([synth_small.meshes[i] for i in ids], cams, f, ids=ids)
        ious = _ious(r.ids, gt, synth_small.visible_ids(f))
        assert min(ious.values()) >= 0.99, ious
        # depth agrees with the scene's own ray-cast where an object was hit
        obj = gt > 0
        np.testing.assert_allclose(r.depth[obj], synth_small.depth_clean[f][obj], rtol=1e-4, atol=1e-5)


def test_mesh_backend_on_the_maps_own_meshes_via_cli(synth_small, fused_map, tmp_path):
    """The second render path end to end: ``mapping.mesh`` object meshes in ``scene.map/meshes``,
    ray-cast by ``samv3d render --backend mesh --frames``, decoded from the PNGs."""
    from PIL import Image

    from mapping.io import save_map
    from mapping.mesh import export_meshes
    from samv3d.cli import main

    sc = synth_small.scene
    ply = tmp_path / "scene.ply"
    save_map(fused_map, ply)
    export_meshes(fused_map, sc.geometry, sc.frames, tmp_path / "scene.map")
    out = tmp_path / "renders"
    assert main(["render", str(tmp_path / "scene.map"), "-o", str(out), "--views", "0", "--frames", "--backend", "mesh", "-q"]) == 0
    for f, name in enumerate(sc.frames.names):
        ids = ids_from_colors(np.asarray(Image.open(out / "frames" / f"{name}.png")))
        gt = synth_small.labels[f]
        for i, v in _ious(ids, gt, synth_small.visible_ids(f)).items():
            assert v >= (0.85 if (gt == i).sum() >= 200 else 0.65), (f, i, v)
