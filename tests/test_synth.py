"""Tests of the synthetic scene generator (samv3d.synth) and the ``samv3d synth`` command."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from samv3d.synth import (
    SHAPES,
    camera_rays,
    intrinsics_from_fov,
    load_gt,
    look_at,
    make_scene,
    sample_surface,
    write_synth,
)

SMALL = dict(size=(120, 160))  # (H, W): 160 wide, 120 high


def _mesh_scene(mesh):
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return rs


def _dist(mesh, pts):
    return _mesh_scene(mesh).compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def _labelled_points(s, frame, shift=0.0):
    """World points of every valid pixel of ``frame`` (optionally lifted from (u+shift, v+shift))."""
    cams = s.cameras
    d = s.depth_clean[frame]
    v, u = np.nonzero(d > 0)
    uv = np.stack([u, v], 1).astype(np.float64) + shift
    return cams.unproject(uv, d[v, u], frame), s.labels[frame][v, u]


# --------------------------------------------------------------------------------------------
# camera helpers
# --------------------------------------------------------------------------------------------


def test_look_at_is_opencv_rigid_and_points_at_target():
    eye, target = np.array([1.0, -2.0, 0.7]), np.array([0.1, 0.2, 0.05])
    T = look_at(eye, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, :3] @ eye + T[:3, 3], 0.0, atol=1e-12)  # camera centre
    pc = R @ target + T[:3, 3]
    np.testing.assert_allclose(pc[:2], 0.0, atol=1e-12)  # target on the optical axis
    assert pc[2] == pytest.approx(np.linalg.norm(target - eye))
    # world up (+z) points up in the image, i.e. towards -y_cam
    up_cam = R @ np.array([0.0, 0.0, 1.0])
    assert up_cam[1] < 0
    with pytest.raises(ValueError, match="parallel"):
        look_at([0, 0, 1], [0, 0, 0])


def test_intrinsics_from_fov_uses_pixel_centres():
    K = intrinsics_from_fov((120, 160), 90.0)  # (H, W)
    assert K[0, 0] == pytest.approx(80.0) and K[1, 1] == pytest.approx(80.0)
    assert (K[0, 2], K[1, 2]) == (79.5, 59.5)
    with pytest.raises(ValueError):
        intrinsics_from_fov((120, 160), 0.0)


def test_sample_surface_is_deterministic_and_on_mesh():
    m = o3d.geometry.TriangleMesh.create_box(1.0, 2.0, 3.0)
    a = sample_surface(np.asarray(m.vertices), np.asarray(m.triangles), 3000, np.random.default_rng(4))
    b = sample_surface(np.asarray(m.vertices), np.asarray(m.triangles), 3000, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert _dist(m, a).max() < 1e-5
    # area weighting: the two 2x3 faces (x = 0, x = 1) hold 12/22 of the area
    frac = np.mean((a[:, 0] < 1e-6) | (a[:, 0] > 1 - 1e-6))
    assert frac == pytest.approx(12 / 22, abs=0.03)


# --------------------------------------------------------------------------------------------
# the generated scene
# --------------------------------------------------------------------------------------------


def test_scene_structure(synth_small):
    s = synth_small
    sc = s.scene
    assert len(sc) == 4 and sc.layout == "synthetic" and sc.labels_consistent
    g = sc.geometry
    assert g.depth.shape == (4, 120, 160) and g.depth.dtype == np.float32 and g.metric
    assert g.source == "synthetic"
    np.testing.assert_array_equal(g.confidence, 1.0)
    assert sc.frames.images[0].shape == (120, 160, 3) and sc.frames.images[0].dtype == np.uint8
    assert s.object_ids == [1, 2, 3, 4, 5]
    assert set(s.meshes) == {1, 2, 3, 4, 5}
    assert all(isinstance(m, o3d.geometry.TriangleMesh) for m in s.meshes.values())
    assert all(o.shape in SHAPES for o in s.objects)
    for f in range(4):
        labs = np.unique(sc.labels[f])
        assert labs.dtype == np.int32
        assert set(labs.tolist()) <= {0, 1, 2, 3, 4, 5}
    # every object is seen, and by most views
    seen = np.array([[np.sum(sc.labels[f] == i) for f in range(4)] for i in s.object_ids])
    assert (seen.max(axis=1) > 30).all()
    # the floor makes almost all background depth valid; objects sit on the table (z >= 0)
    assert (s.depth_clean > 0).mean() > 0.95
    for m in s.meshes.values():
        assert np.asarray(m.vertices)[:, 2].min() == pytest.approx(0.0, abs=1e-9)


def test_deterministic_for_a_seed():
    a = make_scene(views=2, objects=3, seed=11, depth_noise=0.003, color_noise=4.0, **SMALL)
    b = make_scene(views=2, objects=3, seed=11, depth_noise=0.003, color_noise=4.0, **SMALL)
    c = make_scene(views=2, objects=3, seed=12, **SMALL)
    for i in range(2):
        np.testing.assert_array_equal(a.scene.frames.images[i], b.scene.frames.images[i])
        np.testing.assert_array_equal(a.scene.labels[i], b.scene.labels[i])
    np.testing.assert_array_equal(a.scene.geometry.depth, b.scene.geometry.depth)
    np.testing.assert_array_equal(a.cameras.cam_from_world, b.cameras.cam_from_world)
    assert [o.shape for o in a.objects] == [o.shape for o in b.objects]
    assert not np.array_equal(a.scene.frames.images[0], c.scene.frames.images[0])


def test_pixel_centre_convention_table_points_lie_on_table(synth_small):
    """Lifting pixel (u, v) with its depth lands on the table plane z = 0 exactly; the same
    depth lifted from (u + 0.5, v + 0.5) (Open3D's create_rays_pinhole convention) does not."""
    s = synth_small
    for f in range(len(s.cameras)):
        P, lab = _labelled_points(s, f)
        table = (lab == 0) & (np.abs(P[:, 2]) < 0.01) & (np.abs(P[:, :2]) < s.table["half_extent"][0] - 0.01).all(1)
        assert table.sum() > 2000
        assert np.abs(P[table, 2]).max() < 2e-5
        Q, _ = _labelled_points(s, f, shift=0.5)
        assert np.median(np.abs(Q[table, 2])) > 1e-3  # a half-pixel error would be caught


def test_labels_agree_with_meshes(synth_small):
    """Every pixel labelled i lifts onto mesh i's surface and not onto another object's."""
    s = synth_small
    for f in range(len(s.cameras)):
        P, lab = _labelled_points(s, f)
        for i in s.object_ids:
            sel = lab == i
            if not sel.any():
                continue
            assert _dist(s.meshes[i], P[sel]).max() < 1e-4, f"frame {f} object {i}"
            for j in s.object_ids:
                if j != i:
                    assert _dist(s.meshes[j], P[sel]).min() > 1e-3 or j in s.object(i).touches
        # background pixels are on the table or the floor
        bg = P[lab == 0]
        on_plane = np.minimum(np.abs(bg[:, 2]), np.abs(bg[:, 2] - s.table["floor_z"]))
        on_table_side = np.abs(np.abs(bg[:, :2]).max(1) - s.table["half_extent"][0]) < 1e-4
        assert np.all((on_plane < 1e-4) | on_table_side | (bg[:, 2] < 0))


def test_depth_is_z_not_ray_length(synth_small):
    s = synth_small
    P, lab = _labelled_points(s, 1)
    T = s.cameras.cam_from_world[1]
    z = (P @ T[:3, :3].T + T[:3, 3])[:, 2]
    d = s.depth_clean[1][s.depth_clean[1] > 0]
    np.testing.assert_allclose(z, d, rtol=1e-6)
    ray_len = np.linalg.norm(P - s.cameras.centers[1], axis=1)
    assert (ray_len - d).max() > 0.05  # corners: ray length differs from z by centimetres


def test_objects_do_not_overlap_and_keep_clearance(synth_small):
    s = synth_small
    pts = {i: s.gt_points(i, "surface", n=4000) for i in s.object_ids}
    for i in s.object_ids:
        rs = _mesh_scene(s.meshes[i])
        for j in s.object_ids:
            if j == i:
                continue
            assert not rs.compute_occupancy(o3d.core.Tensor(pts[j].astype(np.float32))).numpy().any()
            assert _dist(s.meshes[i], pts[j]).min() > 0.01  # >= 1.5 cm clearance by construction


def test_touching_and_thin_objects(synth_hard):
    s = synth_hard
    pairs = {(i, j) for o in s.objects for i, j in [(o.id, t) for t in o.touches]}
    assert pairs and all((j, i) in pairs for i, j in pairs)
    for i, j in pairs:
        pj = s.gt_points(j, "surface", n=6000)
        assert _dist(s.meshes[i], pj).min() < 1.5e-3, (i, j)  # in contact
        occ = _mesh_scene(s.meshes[i]).compute_occupancy(o3d.core.Tensor(pj.astype(np.float32))).numpy()
        assert occ.mean() < 0.01  # at most a sliver of interpenetration
    thin = [o for o in s.objects if o.thin]
    assert {o.shape for o in thin} == {"plate", "rod"}
    for o in thin:
        ext = s.meshes[o.id].get_oriented_bounding_box().extent
        assert ext.min() < 0.015
        assert max(np.sum(lab == o.id) for lab in s.labels) > 5  # and it is visible


def test_stacked_object_rests_on_its_base():
    s = make_scene(views=3, objects=4, seed=7, stacked=True, **SMALL)
    pairs = [(o.id, t) for o in s.objects for t in o.touches]
    assert len(pairs) == 2
    lows = {i: np.asarray(s.meshes[i].vertices)[:, 2].min() for i in s.object_ids}
    top = max(lows, key=lows.get)
    base = s.object(top).touches[0]
    assert s.object(base).shape in ("box", "cylinder")
    base_top = np.asarray(s.meshes[base].vertices)[:, 2].max()
    assert lows[top] == pytest.approx(base_top + 2e-4, abs=1e-9)
    assert s.object(top).world_from_object[2, 3] == pytest.approx(lows[top], abs=1e-9)
    # the top object's footprint lies within the base's top face
    pts = s.gt_points(top, "surface", n=3000)
    below = pts.copy()
    below[:, 2] = base_top - 1e-3
    occ = _mesh_scene(s.meshes[base]).compute_occupancy(o3d.core.Tensor(below.astype(np.float32))).numpy()
    assert occ.all()
    assert all(lows[i] == pytest.approx(0.0, abs=1e-9) for i in s.object_ids if i != top)
    assert max(np.sum(lab == top) for lab in s.labels) > 20


def test_occlusion_mode_occludes_objects():
    """Low cameras hide a sizeable part of some objects behind others."""
    low_s = make_scene(views=3, objects=6, seed=2, occlusion=True, **SMALL)
    high_s = make_scene(views=3, objects=6, seed=2, elevation=(70.0, 80.0), **SMALL)
    low, high = 1 - low_s.visible_fraction(), 1 - high_s.visible_fraction()
    assert low.shape == (6, 3)
    assert np.nanmin(low) >= 0 and np.nanmin(high) >= 0  # never more pixels than the object alone
    assert np.sum(low > 0.25) >= 2
    assert np.nanmean(low) > 2 * np.nanmean(high)
    # amodal masks contain the visible ones and match an independent single-object render
    for f in range(3):
        for i in low_s.object_ids:
            am = low_s.amodal_mask(i, f)
            assert not np.any((low_s.labels[f] == i) & ~am)
    i = int(np.nanargmax(low.max(axis=1))) + 1
    f = int(np.nanargmax(low[i - 1]))
    rs = _mesh_scene(low_s.meshes[i])
    origin, dirs = camera_rays(low_s.cameras.K[f], low_s.cameras.cam_from_world[f], (120, 160))
    rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], -1).reshape(-1, 6).astype(np.float32)
    alone = np.isfinite(rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()).reshape(120, 160)
    np.testing.assert_array_equal(low_s.amodal_mask(i, f), alone)


def test_noise_options():
    clean = make_scene(views=2, objects=3, seed=5, **SMALL)
    noisy = make_scene(views=2, objects=3, seed=5, depth_noise=0.005, color_noise=6.0, depth_dropout=0.1, **SMALL)
    np.testing.assert_array_equal(noisy.depth_clean, clean.depth_clean)
    np.testing.assert_array_equal(noisy.scene.labels[0], clean.scene.labels[0])
    d, d0 = noisy.scene.geometry.depth, clean.depth_clean
    both = (d > 0) & (d0 > 0)
    assert np.std(d[both] - d0[both]) == pytest.approx(0.005, rel=0.05)
    assert np.mean((d == 0) & (d0 > 0)) / np.mean(d0 > 0) == pytest.approx(0.1, abs=0.01)
    quad = make_scene(views=2, objects=3, seed=5, depth_noise=0.004, depth_noise_model="quadratic", **SMALL)
    dq = quad.scene.geometry.depth
    r = (dq[both] - d0[both]) / d0[both] ** 2
    assert np.std(r) == pytest.approx(0.004, rel=0.05)
    assert abs(np.corrcoef(np.abs(dq[both] - d0[both]), d0[both])[0, 1]) > 0.1  # grows with depth
    im = noisy.scene.frames.images[0].astype(float)
    im0 = clean.scene.frames.images[0].astype(float)
    mid = (im0 > 30) & (im0 < 225)  # away from clipping
    assert np.std(im[mid] - im0[mid]) == pytest.approx(6.0, rel=0.06)


def test_gt_points(synth_small):
    s = synth_small
    vis = s.gt_points(2)
    n_pix = sum(int(np.sum(lab == 2)) for lab in s.labels)
    assert vis.shape == (n_pix, 3)
    assert _dist(s.meshes[2], vis).max() < 1e-4
    surf = s.gt_points(2, "surface", n=5000)
    assert surf.shape == (5000, 3) and _dist(s.meshes[2], surf).max() < 1e-5
    vox = s.gt_points(2, "surface", voxel_size=0.01, n=5000)
    keys = np.floor(vox / 0.01 + 1e-9).astype(int)
    assert len(np.unique(keys, axis=0)) == len(vox)
    np.testing.assert_allclose(vox / 0.01 - np.floor(vox / 0.01), 0.5, atol=1e-6)  # voxel centres
    sets = s.gt_point_sets(voxel_size=0.02)
    assert set(sets) == set(s.object_ids)
    with pytest.raises(ValueError, match="source"):
        s.gt_points(2, "bogus")
    with pytest.raises(KeyError):
        s.gt_points(99)


def test_render_new_view_matches_original(synth_small):
    s = synth_small
    out = s.render(s.cameras.K[2], s.cameras.cam_from_world[2], (120, 160))  # (H, W)
    assert out["rgb"].shape == (120, 160, 3) and out["depth"].shape == (120, 160) and out["labels"].shape == (120, 160)
    np.testing.assert_array_equal(out["labels"], s.labels[2])
    np.testing.assert_array_equal(out["depth"], s.depth_clean[2])
    rgb = np.clip(np.round(out["rgb"] * 255), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(rgb, s.scene.frames.images[2])


def test_bad_arguments():
    with pytest.raises(ValueError, match="views"):
        make_scene(views=0, **SMALL)
    with pytest.raises(ValueError, match="shape"):
        make_scene(views=1, shapes=["teapot"], **SMALL)
    with pytest.raises(ValueError, match="size"):
        make_scene(views=1, size=(4, 4))
    with pytest.raises(ValueError, match=r"size \(H, W\) must be at least \(8, 8\), got \(64, 4\)"):
        make_scene(views=1, size=(64, 4))  # (H, W): 4 pixels wide
    with pytest.raises(ValueError, match=r"size must be \(H, W\)"):
        make_scene(views=1, size=(120, 160, 3))


def test_sizes_are_height_first():
    """``make_scene``, ``SynthScene.render`` and ``camera_rays`` take (H, W), as samv3d.scene does."""
    s = make_scene(views=1, objects=2, seed=3, size=(40, 96), shadows=False)  # 96 wide, 40 high
    assert s.scene.frames.images[0].shape == (40, 96, 3) and s.depth_clean.shape == (1, 40, 96)
    assert s.cameras.sizes.tolist() == [[40, 96]] and s.params["size"] == [40, 96]
    K = s.cameras.K[0]
    assert (K[0, 2], K[1, 2]) == (47.5, 19.5)  # principal point ((W - 1) / 2, (H - 1) / 2)
    origin, dirs = camera_rays(K, s.cameras.cam_from_world[0], (40, 96))
    assert dirs.shape == (40, 96, 3)
    np.testing.assert_allclose(dirs[19, 47] @ s.cameras.cam_from_world[0][:3, :3].T, [-0.5 / K[0, 0], -0.5 / K[1, 1], 1.0])
    out = s.render(K, s.cameras.cam_from_world[0], (40, 96))
    assert out["labels"].shape == (40, 96)
    np.testing.assert_array_equal(out["labels"], s.labels[0])
    # the former W-first call forms fail loudly instead of rendering a transposed image
    with pytest.raises(TypeError):
        camera_rays(K, s.cameras.cam_from_world[0], 96, 40)
    with pytest.raises(TypeError):
        intrinsics_from_fov(96, 40, 60.0)


# --------------------------------------------------------------------------------------------
# writing and the CLI
# --------------------------------------------------------------------------------------------


def test_write_synth_round_trip(synth_small, synth_scene_dir):
    from samv3d.io import load_scene

    s = synth_small
    sc = load_scene(synth_scene_dir)
    assert sc.layout == "samv3d" and len(sc) == 4
    np.testing.assert_allclose(sc.geometry.depth, s.scene.geometry.depth, atol=0.5e-3 + 1e-6)
    for f in range(4):
        np.testing.assert_array_equal(sc.labels[f], s.labels[f])
        np.testing.assert_array_equal(sc.frames.images[f], s.scene.frames.images[f])
    np.testing.assert_allclose(sc.geometry.cameras.K, s.cameras.K, atol=1e-9)
    np.testing.assert_allclose(sc.geometry.cameras.cam_from_world, s.cameras.cam_from_world, atol=1e-9)
    gt = load_gt(synth_scene_dir)
    assert gt["object_ids"] == s.object_ids
    assert [o["shape"] for o in gt["objects"]] == [o.shape for o in s.objects]
    np.testing.assert_array_equal(gt["depth_clean"], s.depth_clean)
    for i, m in gt["meshes"].items():
        np.testing.assert_allclose(np.asarray(m.vertices), np.asarray(s.meshes[i].vertices), atol=1e-6)
    doc = json.loads((synth_scene_dir / "gt" / "objects.json").read_text())
    np.testing.assert_allclose(doc["objects"][0]["world_from_object"], s.objects[0].world_from_object)


def test_write_synth_refuses_foreign_folder(tmp_path, synth_small):
    from samv3d.errors import InputError

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not a samv3d scene"):
        write_synth(synth_small, foreign)
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_cli_synth(tmp_path, capsys):
    from samv3d.cli import main
    from samv3d.io import load_scene

    out = tmp_path / "s"
    rc = main(["synth", str(out), "--views", "3", "--objects", "2", "--seed", "3", "--size", "96x64", "--thin", "-q"])
    assert rc == 0
    sc = load_scene(out)
    assert len(sc) == 3 and sc.frames.images[0].shape == (64, 96, 3)
    assert sc.geometry.depth.shape == (3, 64, 96)
    doc = json.loads((out / "gt" / "objects.json").read_text())
    assert {o["shape"] for o in doc["objects"]} == {"plate", "rod"}
    assert doc["params"]["seed"] == 3 and (out / "gt" / "meshes" / "001.ply").is_file()
    with pytest.raises(SystemExit) as e:
        main(["synth", str(tmp_path / "t"), "--size", "96by64"])
    assert e.value.code == 2
    assert main(["synth", str(tmp_path / "t"), "--views", "0"]) == 2
    assert "--views" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "t"), "--objects", "2", "--thin", "--stacked", "--size", "32x24"]) == 2
    assert "stacked=True needs two non-thin objects" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()
