"""VGGTGeometry with a tiny random VGGT: shapes, pixel/intrinsics mapping back, metric rescale."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from samv3d.geometry.vggt import VGGTGeometry, _sample_back, metric_scale_from_depth, preprocess_frames
from samv3d.models.vggt import VGGT
from samv3d.models.vggt.pose_encoding import pose_encoding_to_extri_intri
from samv3d.scene import Cameras, Frames


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = VGGT(img_size=28, embed_dim=32, depth=2, num_heads=2, patch_embed_kwargs=dict(depth=1, num_heads=2),
             camera_kwargs=dict(trunk_depth=1, num_heads=2), dpt_features=16, dpt_out_channels=(8, 16, 16, 16),
             intermediate_layer_idx=(0, 1, 1, 1), enable_track=False)
    with torch.no_grad():
        m.camera_head.pose_branch.fc2.weight.mul_(0.01)
        m.camera_head.pose_branch.fc2.bias[7:] = 0.3  # FoV ~ 4 x 0.3 rad after the 4 iterations
    return m.eval()


def frames(n=3, H=48, W=64, seed=0):
    rng = np.random.default_rng(seed)
    base = np.linspace(0, 255, W, dtype=np.float64)[None, :, None] * np.ones((H, 1, 3))
    return Frames([np.clip(base + rng.normal(0, 20, (H, W, 3)), 0, 255).astype(np.uint8) for _ in range(n)])


def _rays(K, u, v):
    p = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return p / p[..., 2:]


@pytest.mark.parametrize("mode,size,HW", [("crop", 56, (48, 64)), ("crop", 56, (80, 40)), ("pad", 56, (40, 72)), ("square", 56, (48, 64)), ("squash", 56, (48, 64))])
def test_shapes_and_intrinsics_map_back(model, mode, size, HW):
    H, W = HW
    fr = frames(2, H, W)
    geo, tok = VGGTGeometry(model, mode=mode, image_size=size).run(fr)
    assert geo.depth.shape == (2, H, W) and geo.confidence.shape == (2, H, W)
    assert np.all(geo.cameras.sizes == (H, W)) and geo.metric is False and geo.source == "vggt"
    imgs, boxes = preprocess_frames(fr, mode, size)
    assert torch.equal(tok.images, imgs)
    h, w = imgs.shape[-2:]
    assert h % 14 == 0 and w % 14 == 0
    assert tok.last.shape == (1, 2, 5 + (h // 14) * (w // 14), 64)
    with torch.no_grad():
        out = model(imgs[None])
    extri, Kn = pose_encoding_to_extri_intri(out["pose_enc"][0], (h, w))
    np.testing.assert_allclose(geo.cameras.cam_from_world[:, :3, :4], extri.numpy(), atol=1e-6)
    # the ray through an original pixel centre equals the ray through its network position
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    for i in range(2):
        x0, y0, x1, y1 = boxes[i]
        xn = x0 + (u + 0.5) * (x1 - x0) / W - 0.5
        yn = y0 + (v + 0.5) * (y1 - y0) / H - 0.5
        np.testing.assert_allclose(_rays(geo.cameras.K[i], u, v), _rays(Kn[i].double().numpy(), xn, yn), atol=1e-9)
    if mode == "squash":  # whole network frame, anisotropic: exactly Cameras.rescaled
        ref = Cameras(Kn.double().numpy(), geo.cameras.cam_from_world, (h, w)).rescaled((H, W))
        np.testing.assert_allclose(geo.cameras.K, ref.K, rtol=1e-12)
    # depth comes from the network depth at the mapped positions (bilinear); interior check
    dn = out["depth"][0, 0, ..., 0].numpy()
    valid = geo.depth[0] > 0
    assert valid.mean() > (0.45 if (mode == "crop" and H > W) else 0.99)
    lo, hi = float(dn.min()), float(dn.max())
    assert geo.depth[0][valid].min() >= lo - 1e-5 and geo.depth[0][valid].max() <= hi + 1e-5


def test_crop_mode_portrait_rows_outside_are_invalid(model):
    fr = frames(1, 120, 40)  # 56 wide -> 168 tall -> cropped to 56 rows
    imgs, boxes = preprocess_frames(fr, "crop", 56)
    assert imgs.shape[-2:] == (56, 56) and boxes[0][1] == -56 and boxes[0][3] == 112
    geo, _ = VGGTGeometry(model, mode="crop", image_size=56).run(fr)
    rows_valid = (geo.depth[0] > 0).any(axis=1)
    assert not rows_valid[:35].any() and rows_valid[45:75].all() and not rows_valid[85:].any()


def test_sample_back_is_exact_on_linear_maps():
    h, w, H, W = 14, 28, 30, 50
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    maps = torch.stack([xx, yy])
    box = np.array([3.0, 2.0, 25.0, 12.0])
    out, inside = _sample_back(maps, box, H, W, "bilinear")
    u = np.arange(W)
    v = np.arange(H)
    np.testing.assert_allclose(out[0, 0].numpy(), 3 + (u + 0.5) * 22 / W - 0.5, atol=1e-4)
    np.testing.assert_allclose(out[1, :, 0].numpy(), 2 + (v + 0.5) * 10 / H - 0.5, atol=1e-4)
    assert inside.all()


def test_pad_mode_white_border_and_box():
    fr = frames(1, 28, 56)
    imgs, boxes = preprocess_frames(fr, "pad", 56)
    assert imgs.shape == (1, 3, 56, 56)
    np.testing.assert_allclose(boxes[0], [0, 14, 56, 42])
    assert torch.all(imgs[0, :, :14] == 1.0) and torch.all(imgs[0, :, 42:] == 1.0)
    sq, b2 = preprocess_frames(fr, "square", 56)
    np.testing.assert_allclose(b2[0], [0, 14, 56, 42])
    assert torch.all(sq[0, :, :13] == 0.0)


def test_metric_rescale_from_sensor_and_user_scale(model):
    fr = frames(2)
    g0, _ = VGGTGeometry(model, mode="crop", image_size=56).run(fr)
    sensor = g0.depth * 2.5
    sensor[0, :5] = 0  # holes are ignored
    g1, _ = VGGTGeometry(model, mode="crop", image_size=56, points="depth").run(fr, sensor_depth=sensor)
    assert g1.metric is True
    np.testing.assert_allclose(g1.depth, g0.depth * 2.5, rtol=1e-5)
    np.testing.assert_allclose(g1.cameras.cam_from_world[:, :3, 3], g0.cameras.cam_from_world[:, :3, 3] * 2.5, rtol=1e-6)
    np.testing.assert_allclose(g1.cameras.K, g0.cameras.K)
    # points from depth are consistent with the rescaled cameras: projecting gives back the pixel
    uv, z = g1.cameras.project(g1.points[1].reshape(-1, 3), 1)
    np.testing.assert_allclose(z, g1.depth[1].reshape(-1), rtol=1e-4)
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    np.testing.assert_allclose(uv[:, 0], u.reshape(-1), atol=1e-3)
    g2, _ = VGGTGeometry(model, mode="crop", image_size=56, points="head").run(fr, scale=0.5)
    np.testing.assert_allclose(g2.depth, g0.depth * 0.5, rtol=1e-6)
    assert g2.points.shape == (2, 48, 64, 3) and np.isfinite(g2.points).all()
    with torch.no_grad():  # point head resampled to the frame, then scaled
        wp = model(preprocess_frames(fr, "crop", 56)[0][None])["world_points"][0, 0].numpy()
    assert np.abs(g2.points[0]).max() <= 0.5 * np.abs(wp).max() + 1e-5
    with pytest.raises(ValueError, match="at least"):
        metric_scale_from_depth(g0.depth, g0.confidence, np.zeros_like(g0.depth))


def test_bad_arguments(model, tmp_path):
    from samv3d.errors import MissingWeightsError

    with pytest.raises(MissingWeightsError, match="nope.pt not found.*VGGT-1B"):
        VGGTGeometry.from_checkpoint(tmp_path / "nope.pt", device="cpu")
    with pytest.raises(ValueError, match="mode"):
        VGGTGeometry(model, mode="stretch")
    with pytest.raises(ValueError, match="multiple of 14"):
        preprocess_frames(frames(1), "crop", 50)
    fr = Frames([frames(1, 48, 64).images[0], frames(1, 40, 64).images[0]])
    with pytest.raises(ValueError, match="differ in size"):
        VGGTGeometry(model, image_size=56).run(fr)


def test_squash_input_equals_samv_front_end():
    # one VGGT pass can serve SAM-V: "squash" builds exactly SAM-V's VGGT input
    samv = pytest.importorskip("samv3d.models.samv")
    import torch.nn.functional as F

    fr = frames(2, 60, 80, seed=3)
    ours, boxes = preprocess_frames(fr, "squash", 112, squash_size=128)
    x = torch.from_numpy(np.stack(fr.images)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(128, 128), mode="bilinear", align_corners=False)  # SAM-V's 1024 squash
    ref, coords = samv.preprocess_vggt_images(x, 112)
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(boxes, [[0, 0, 112, 112]] * 2)
