"""Mesh export: TSDF scene mesh, vertex labels, object meshes vs ground truth, GLB round trip."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mapping.instance_map import InstanceMap
from mapping.mesh import MeshConfig, export_meshes, label_vertices, read_mesh_labels

VOXEL = 0.01


def _gt_map(synth) -> InstanceMap:
    """An instance map made of the scene's ground-truth visible points (voxel centres)."""
    xyz, inst = [], []
    for oid in synth.object_ids:
        P = synth.gt_points(oid, voxel_size=VOXEL)
        xyz.append(P)
        inst.append(np.full(len(P), oid))
    xyz = np.concatenate(xyz)
    return InstanceMap.from_points(xyz, np.full((len(xyz), 3), 200, np.uint8), np.concatenate(inst), voxel_size=VOXEL)


def _distance_to_mesh(points, vertices, faces):
    import open3d as o3d
    import open3d.core as o3c

    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3c.Tensor(np.asarray(vertices, np.float32)), o3c.Tensor(np.asarray(faces, np.uint32)))
    return rs.compute_distance(o3c.Tensor(np.asarray(points, np.float32))).numpy()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from samv3d.synth import make_scene

    synth = make_scene(views=6, objects=4, seed=2, size=(120, 160))
    imap = _gt_map(synth)
    out = tmp_path_factory.mktemp("meshes") / "scene.map"
    t0 = time.perf_counter()
    meta = export_meshes(imap, synth.scene.geometry, synth.scene.frames, out, MeshConfig())
    return synth, imap, out, meta, time.perf_counter() - t0


def test_object_meshes_match_ground_truth(exported):
    import trimesh

    synth, imap, out, meta, _ = exported
    for oid in synth.object_ids:
        rec = meta["objects"][oid]
        assert rec["surface_ply"] is not None, oid
        m = trimesh.load(out / rec["surface_ply"], process=False)
        gt = synth.meshes[oid]
        gv, gf = np.asarray(gt.vertices), np.asarray(gt.triangles)
        # mesh -> GT surface, and visible GT surface -> mesh
        samples = m.sample(3000, seed=0) if hasattr(m, "sample") else m.vertices
        d1 = _distance_to_mesh(samples, gv, gf)
        vis = synth.gt_points(oid)
        d2 = _distance_to_mesh(vis, m.vertices, m.faces)
        chamfer = 0.5 * (d1.mean() + d2.mean())
        assert chamfer < 2 * VOXEL, (oid, chamfer)
        coverage = float((d2 < 2 * VOXEL).mean())
        assert coverage >= 0.9, (oid, coverage)


def test_closed_meshes_are_watertight_and_named(exported):
    import trimesh

    synth, imap, out, meta, _ = exported
    for oid in synth.object_ids:
        rec = meta["objects"][oid]
        assert rec["closed_method"] in ("fill_holes", "poisson", "convex_hull")
        m = trimesh.load(out / rec["closed_ply"], process=False)
        assert rec["watertight"] == m.is_watertight
        assert m.is_watertight
        assert (out / rec["closed_obj"]).is_file()
        # the closed mesh encloses (most of) the object's points
        P = imap.object(oid).points if hasattr(imap, "object") else imap.xyz[imap.instance == oid]
        lo, hi = m.bounds
        assert np.mean(np.all((P >= lo - VOXEL) & (P <= hi + VOXEL), axis=1)) > 0.95


def test_scene_mesh_labels_round_trip(exported):
    import open3d as o3d

    synth, imap, out, meta, _ = exported
    labels = read_mesh_labels(out / "meshes" / "scene.ply")
    m = o3d.io.read_triangle_mesh(str(out / "meshes" / "scene.ply"))
    assert len(labels) == len(m.vertices) == meta["n_vertices"] > 0
    assert set(np.unique(labels)) == set(synth.object_ids) | {-1}
    # labelled vertices lie on (near) their GT object
    V = np.asarray(m.vertices)
    for oid in synth.object_ids:
        gt = synth.meshes[oid]
        d = _distance_to_mesh(V[labels == oid], np.asarray(gt.vertices), np.asarray(gt.triangles))
        assert np.median(d) < VOXEL


def test_glb_round_trip_node_names(exported):
    import trimesh

    synth, imap, out, meta, _ = exported
    sc = trimesh.load(out / "scene.glb")
    names = set(sc.graph.nodes_geometry)
    for oid in synth.object_ids:
        assert f"object_{oid}" in names
    assert "background" in names


def test_label_vertices_radius():
    V = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0]], float)
    P = np.array([[0.05, 0, 0], [1.1, 0, 0]])
    L = label_vertices(V, P, np.array([3, 7]), max_distance=0.2)
    assert L.tolist() == [3, 7, -1]


def test_mesh_config_rejects_unknown_keys():
    with pytest.raises(ValueError, match="mesh options: unknown key"):
        MeshConfig.from_dict({"voxel": 0.1})


def test_split_by_label_equals_per_label_cut():
    from mapping.mesh import LabelledMesh, cut_object_mesh, split_by_label

    rng = np.random.default_rng(0)
    V = rng.normal(size=(200, 3)).astype(np.float32)
    F = rng.integers(0, 200, size=(600, 3)).astype(np.int32)
    L = rng.choice([-1, 2, 5], size=200).astype(np.int32)
    m = LabelledMesh(V, F, np.zeros((200, 3), np.uint8), L)
    parts = split_by_label(m)
    for lab in (-1, 2, 5):
        a, b = parts[lab], cut_object_mesh(m, lab)
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        assert (a.labels == lab).all()
    assert sum(len(p.faces) for p in parts.values()) == int((L[F] == L[F][:, :1]).all(1).sum())
