"""mapping.instance_map: packed layout, boxes, queries, conversions, voxel IoU."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.instance_map import InstanceMap, oriented_box, voxel_iou
from samv3d.scene import Cameras


def _map():
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.1, 0.1, (200, 3)) + [1.0, 0.0, 2.0]
    b = rng.uniform(-0.05, 0.05, (100, 3)) + [-1.0, 0.0, 3.0]
    bg = rng.uniform(-3, 3, (300, 3)) + [0, 0, 6.0]
    xyz = np.concatenate([bg[:150], a, bg[150:], b])
    inst = np.concatenate([np.full(150, -1), np.full(200, 5), np.full(150, -1), np.full(100, 2)])
    rgb = rng.integers(0, 255, (len(xyz), 3)).astype(np.uint8)
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    cams = Cameras(K, np.eye(4), [96, 128])
    return InstanceMap.from_points(xyz, rgb, inst, None, 0.02, cameras=cams, frame_names=["f0"],
                                   object_frames={5: {0: 123}}, source_ids={5: 5, 2: 2}), a, b, rgb, inst


def test_packed_layout_views_and_fields():
    m, a, b, rgb, inst = _map()
    assert m.ids.tolist() == [2, 5]
    assert m.offsets.tolist() == [0, 100, 300]
    assert m.n_unassigned == 300 and (m.instance[300:] == -1).all()
    assert m.xyz.dtype == np.float32 and m.rgb.dtype == np.uint8 and m.instance.dtype == np.int32 and m.score.dtype == np.float32
    o = m.object(5)
    assert np.shares_memory(o.points, m.xyz) and np.shares_memory(o.colors, m.rgb)
    np.testing.assert_allclose(o.centroid, a.astype(np.float32).mean(0), atol=1e-6)
    np.testing.assert_allclose(o.aabb[0], a.astype(np.float32).min(0), atol=1e-7)
    assert o.n_points == 200 and o.frames == {0: 123} and o.source_id == 5 and o.n_views == 1
    # colours follow their points through the sort
    np.testing.assert_array_equal(o.colors, rgb[inst == 5])
    assert m.score[: 300].min() == 1.0 and m.score[300:].max() == 0.0
    with pytest.raises(KeyError, match="ids are"):
        m.object(9)
    with pytest.raises(ValueError, match="positive or -1"):
        InstanceMap.from_points(np.zeros((2, 3)), np.zeros((2, 3), np.uint8), np.array([0, 1]))


def test_oriented_box_of_rotated_cuboid():
    rng = np.random.default_rng(1)
    ext = np.array([0.4, 0.2, 0.1])
    P = (rng.uniform(-0.5, 0.5, (4000, 3)) * ext)
    P = np.concatenate([P, np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)]) * ext])
    R = Rotation.from_euler("xyz", [30, -20, 50], degrees=True).as_matrix()
    Q = P @ R.T + [1, 2, 3]
    box = oriented_box(Q)
    np.testing.assert_allclose(box.extent, ext, atol=1e-2)  # PCA box: axes from sample covariance
    np.testing.assert_allclose(np.abs(box.R.T @ R), np.eye(3), atol=2e-2)
    assert np.linalg.det(box.R) == pytest.approx(1.0)
    np.testing.assert_allclose(box.center, [1, 2, 3], atol=5e-3)
    assert box.contains(Q).all()
    far = box.center + box.R[:, 0] * (box.extent[0] / 2 + 0.05)  # just outside along the first box axis
    assert box.contains(np.stack([box.center, far])).tolist() == [True, False]
    with pytest.raises(ValueError, match="points must have shape"):
        box.contains(box.center)
    q = box.quaternion_xyzw()
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), box.R, atol=1e-9)
    assert box.corners().shape == (8, 3)


def test_spatial_queries():
    m, a, b, _, _ = _map()
    assert [o.id for o in m.objects_in_box([0.8, -1, 1.5], [1.2, 1, 2.5])] == [5]
    assert [o.id for o in m.objects_in_box([-5, -5, -5], [5, 5, 5], mode="contains")] == [2, 5]
    assert m.objects_in_box([0.0, -1, 0], [0.95, 1, 5], mode="centroid") == []
    assert [o.id for o in m.objects_in_box([0.0, -1, 0], [0.95, 1, 5], mode="intersects")] == [5]
    assert m.nearest_object([0.5, 0, 2]).id == 5
    o, d = m.nearest_object([-1, 0, 3.5], return_distance=True)
    assert o.id == 2 and d == pytest.approx(np.linalg.norm(b.astype(np.float32) - [-1, 0, 3.5], axis=1).min(), rel=1e-5)
    near = m.objects_within([0, 0, 2.5], 1.2)
    assert [x.id for x in near] == [5, 2]
    assert m.objects_within([0, 10, 0], 0.5) == []


def test_object_at_pixel_by_projection():
    m, a, b, _, _ = _map()
    K = m.cameras.K[0]
    u, v = (K @ [1.0, 0.0, 2.0])[:2] / 2.0
    assert m.object_at_pixel(0, u, v).id == 5
    u, v = (K @ [-1.0, 0.0, 3.0])[:2] / 3.0
    assert m.object_at_pixel("f0", u, v).id == 2
    lab = m.render_labels(0)
    assert lab.shape == (96, 128) and set(np.unique(lab)) <= {-1, 0, 2, 5}
    with pytest.raises(IndexError):
        m.object_at_pixel(0, 500, 3)


def test_conversions():
    m, *_ = _map()
    pc = m.to_open3d()
    assert tuple(pc.point["instance"].shape) == (600, 1) and str(pc.point["instance"].dtype) == "Int32"
    np.testing.assert_array_equal(pc.point["instance"].numpy()[:, 0], m.instance)
    leg = m.object(5).to_open3d()
    assert len(leg.points) == 200
    np.testing.assert_allclose(np.asarray(leg.colors) * 255, m.object(5).colors, atol=1e-4)
    tm = m.object(2).to_trimesh()
    assert tm.vertices.shape == (100, 3)
    assert m.to_trimesh().vertices.shape == (600, 3)


def test_voxel_iou():
    vs = 0.1
    a = np.array([[0.05, 0.05, 0.05], [0.15, 0.05, 0.05], [0.06, 0.04, 0.01]])  # 2 voxels
    b = np.array([[0.15, 0.05, 0.05], [0.25, 0.05, 0.05]])  # 2 voxels, 1 shared
    assert voxel_iou(a, b, vs) == pytest.approx(1 / 3)
    assert voxel_iou(a, a, vs) == 1.0
    assert voxel_iou(np.zeros((0, 3)), np.zeros((0, 3)), vs) == 1.0
    assert voxel_iou(a, np.zeros((0, 3)), vs) == 0.0
    # negative coordinates floor correctly
    assert voxel_iou([[-0.01, 0, 0]], [[-0.09, 0.0, 0.0]], vs) == 1.0
    assert voxel_iou([[-0.01, 0, 0]], [[0.01, 0.0, 0.0]], vs) == 0.0


def test_stable_order_is_numpys_stable_argsort():
    from mapping.instance_map import stable_order

    rng = np.random.default_rng(3)
    big = np.iinfo(np.int64).max
    for keys in (rng.integers(1, 150, 5000), np.where(rng.random(5000) < 0.3, big, rng.integers(1, 150, 5000)),
                 rng.integers(0, 0xFFFF, 5000), np.r_[rng.integers(1, 70000, 50), [big, big]],  # ids past 16 bits
                 rng.integers(-3, 5, 100), np.zeros(0, np.int64), np.full(7, big)):
        keys = np.asarray(keys, np.int64)
        np.testing.assert_array_equal(stable_order(keys), np.argsort(keys, kind="stable"))


def test_rows_product_same_bits_as_one_product():
    from mapping.instance_map import _PRODUCT_ROWS, _rows_product

    rng = np.random.default_rng(4)
    for n in (5, 2 * _PRODUCT_ROWS - 1, 2 * _PRODUCT_ROWS, 2 * _PRODUCT_ROWS + 1, 3 * _PRODUCT_ROWS + 17, 100_003):
        Q = (rng.random((n, 3)) - 0.5) * 7.0
        V = np.linalg.eigh(Q.T @ Q)[1][:, ::-1]  # a reversed view, as in the boxes
        np.testing.assert_array_equal(_rows_product(Q, V), Q @ V)
