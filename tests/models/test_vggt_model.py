"""VGGT building blocks, memory knobs, pose encoding and checkpoint loading (tiny random models)."""

from __future__ import annotations

import math

import pytest
import torch

from samv3d.errors import MissingWeightsError
from samv3d.models.vggt import VGGT, load_vggt
from samv3d.models.vggt.pose_encoding import (
    extri_intri_to_pose_encoding,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    unproject_depth_map_to_point_map,
)
from samv3d.models.vggt.rope import RotaryEmbedding2D, patch_positions
from samv3d.weights import CheckpointMismatchError

TINY = dict(
    img_size=28, embed_dim=32, depth=4, num_heads=2, patch_embed_kwargs=dict(depth=1, num_heads=2),
    camera_kwargs=dict(trunk_depth=1, num_heads=2), dpt_features=16, dpt_out_channels=(8, 16, 32, 32),
    intermediate_layer_idx=(0, 1, 2, 3),
)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(123)  # inputs drawn with torch.rand are reproducible


def tiny(enable_track=False, **kw):
    state = torch.random.get_rng_state()
    torch.manual_seed(0)
    m = VGGT(enable_track=enable_track, track_kwargs=dict(features=16, hidden_size=32, corr_levels=2), **{**TINY, **kw})
    with torch.no_grad():  # non-degenerate random weights (zero-init tokens / LayerScale otherwise)
        for n, p in m.named_parameters():
            if p.ndim <= 1 or "token" in n or "pos_embed" in n:
                p.add_(0.2 * torch.randn_like(p))
    torch.random.set_rng_state(state)
    return m.eval()


def test_rope_layout_positions_and_rotation():
    pos = patch_positions(1, 2, 3, n_special=5)
    assert pos.shape == (1, 11, 2)
    assert pos[0, :5].abs().sum() == 0
    assert pos[0, 5].tolist() == [1, 1] and pos[0, 7].tolist() == [1, 3] and pos[0, 8].tolist() == [2, 1]
    rope = RotaryEmbedding2D(100.0)
    D = 8
    x = torch.randn(1, 1, 1, D)
    p = torch.tensor([[[2, 3]]])
    y = rope(x, p)
    # first half rotates with y=2, second with x=3; rotate-half pairs (i, i + d/2) within a half
    half = D // 2
    inv = 1.0 / 100.0 ** (torch.arange(0, half, 2).float() / half)
    for part, t in ((slice(0, half), 2.0), (slice(half, D), 3.0)):
        a, b = x[..., part][..., : half // 2], x[..., part][..., half // 2 :]
        c, s = torch.cos(t * inv), torch.sin(t * inv)
        want = torch.cat([a * c - b * s, b * c + a * s], dim=-1)
        torch.testing.assert_close(y[..., part], want)
    # relative property: q.k depends only on the position difference
    q, k = torch.randn(1, 1, 1, D), torch.randn(1, 1, 1, D)
    d1 = (rope(q, torch.tensor([[[1, 2]]])) * rope(k, torch.tensor([[[3, 5]]]))).sum()
    d2 = (rope(q, torch.tensor([[[4, 4]]])) * rope(k, torch.tensor([[[6, 7]]]))).sum()
    torch.testing.assert_close(d1, d2)


def test_keep_layers_and_chunking_do_not_change_results():
    m = tiny()
    x = torch.rand(1, 3, 3, 28, 42)
    with torch.no_grad():
        full = m(x, keep_layers="all", frames_chunk_size=None)
        lean = m(x, frames_chunk_size=1)
    kept = [i for i, t in enumerate(lean["aggregated_tokens_list"]) if t is not None]
    assert kept == m.consumed_layers() == [0, 1, 2, 3]
    for k in ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"):
        torch.testing.assert_close(lean[k], full[k], rtol=1e-5, atol=1e-6)
    m2 = tiny(intermediate_layer_idx=(0, 0, 1, 1))
    with torch.no_grad():
        out = m2(x)
    assert [t is not None for t in out["aggregated_tokens_list"]] == [True, True, False, True]


def test_reference_frame_token_and_sequence_order():
    # frame 0 gets the reference camera token: swapping frames 1 and 2 permutes outputs, but
    # moving frame 0 elsewhere changes them
    m = tiny()
    x = torch.rand(1, 3, 3, 28, 28)
    with torch.no_grad():
        a = m(x)["aggregated_tokens_list"][-1]
        b = m(x[:, [0, 2, 1]])["aggregated_tokens_list"][-1]
        c = m(x[:, [1, 0, 2]])["aggregated_tokens_list"][-1]
    torch.testing.assert_close(b[:, [0, 2, 1]], a, rtol=1e-4, atol=1e-5)
    assert (c[:, 1] - a[:, 0]).abs().max() > 1e-2


def test_4d_input_and_errors():
    m = tiny()
    with torch.no_grad():
        out = m(torch.rand(2, 3, 28, 28))
    assert out["depth"].shape == (1, 2, 28, 28, 1) and out["images"].shape == (1, 2, 3, 28, 28)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        m(torch.rand(1, 2, 3, 28, 30))


def test_track_head_shapes_and_query_frame_fixed():
    m = tiny(enable_track=True)
    q = torch.tensor([[5.0, 7.0], [20.0, 10.0], [13.5, 3.25]])
    with torch.no_grad():
        out = m(torch.rand(1, 3, 3, 28, 42), query_points=q)
    assert out["track"].shape == (1, 3, 3, 2) and out["vis"].shape == (1, 3, 3) and out["conf"].shape == (1, 3, 3)
    torch.testing.assert_close(out["track"][0, 0], q)  # the query frame keeps the query points
    assert torch.all((out["vis"] >= 0) & (out["vis"] <= 1)) and torch.all((out["conf"] >= 0) & (out["conf"] <= 1))


def test_pose_encoding_round_trip_and_intrinsics():
    torch.manual_seed(1)
    q = torch.randn(5, 4)
    R = quat_to_mat(q)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand(5, 3, 3), atol=1e-5, rtol=0)
    qn = q / q.norm(dim=-1, keepdim=True)
    qn = torch.where(qn[:, 3:] < 0, -qn, qn)
    torch.testing.assert_close(mat_to_quat(R), qn, atol=1e-5, rtol=0)
    enc = torch.cat([torch.randn(5, 3), qn, torch.tensor([[0.9, 1.1]]).expand(5, 2)], dim=-1)
    extri, K = pose_encoding_to_extri_intri(enc, (48, 64))
    assert extri.shape == (5, 3, 4) and K.shape == (5, 3, 3)
    torch.testing.assert_close(K[0, 1, 1], torch.tensor(24.0 / math.tan(0.45)))
    torch.testing.assert_close(K[0, 0, 0], torch.tensor(32.0 / math.tan(0.55)))
    assert K[0, 0, 2] == 32 and K[0, 1, 2] == 24
    torch.testing.assert_close(extri_intri_to_pose_encoding(extri, K, (48, 64)), enc, atol=1e-5, rtol=0)


def test_unprojection_matches_projection():
    torch.manual_seed(2)
    qn = torch.nn.functional.normalize(torch.randn(2, 4), dim=-1)
    enc = torch.cat([torch.randn(2, 3), qn, torch.full((2, 2), 1.0)], dim=-1)
    extri, K = pose_encoding_to_extri_intri(enc, (6, 8))
    depth = torch.rand(2, 6, 8) + 1
    pts = unproject_depth_map_to_point_map(depth, extri, K)
    cam = pts @ extri[:, None, :3, :3].transpose(-1, -2) + extri[:, None, None, :3, 3]
    torch.testing.assert_close(cam[..., 2], depth, atol=1e-5, rtol=0)
    uv = cam @ K[:, None].transpose(-1, -2)
    u = uv[..., 0] / uv[..., 2]
    torch.testing.assert_close(u[0, 3], torch.arange(8.0), atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match=r"intrinsics must have shape \(2, 3, 3\)"):
        unproject_depth_map_to_point_map(depth, extri, K[:1])
    with pytest.raises(ValueError, match=r"extrinsics must have shape"):
        unproject_depth_map_to_point_map(depth, extri[:, :2], K)


def test_load_vggt_strict_prefix_and_errors(tmp_path, monkeypatch):
    ref = tiny(enable_track=True)
    sd = {"module." + k: v for k, v in ref.state_dict().items()}
    path = tmp_path / "model.pt"
    torch.save(sd, path)
    track = dict(features=16, hidden_size=32, corr_levels=2)
    m = load_vggt(path, track_kwargs=track, **TINY)
    x = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        torch.testing.assert_close(m(x)["depth"], ref(x)["depth"])
    # without the track head, its keys in the file are ignored
    m2 = load_vggt(path, enable_track=False, **TINY)
    assert m2.track_head is None
    # a mismatching file lists what is wrong
    bad = dict(ref.state_dict())
    bad.pop("camera_head.embed_pose.bias")
    bad["aggregator.camera_token"] = torch.zeros(1, 2, 1, 7)
    bad["extra.weight"] = torch.zeros(1)
    torch.save(bad, path)
    with pytest.raises(CheckpointMismatchError) as e:
        load_vggt(path, track_kwargs=track, **TINY)
    msg = str(e.value)
    assert "1 missing, 1 unexpected, 1 mis-shaped" in msg
    assert "camera_head.embed_pose.bias" in msg and "extra.weight" in msg and "(1, 2, 1, 7)" in msg
    # missing file: names the file and where to get it
    monkeypatch.setenv("SAMV3D_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("HOME", str(tmp_path / "user"))
    with pytest.raises(MissingWeightsError, match=r"model\.pt.*huggingface\.co/facebook/VGGT-1B"):
        load_vggt(None)


def test_load_vggt_bf16_aggregator(tmp_path):
    ref = tiny()
    path = tmp_path / "model.pt"
    torch.save(ref.state_dict(), path)
    m = load_vggt(path, enable_track=False, aggregator_dtype=torch.bfloat16, **TINY)
    assert m.aggregator.camera_token.dtype == torch.bfloat16 and m.aggregator._resnet_mean.dtype == torch.float32
    assert m.depth_head.norm.weight.dtype == torch.float32
    x = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        a, b = ref(x), m(x)
    assert b["depth"].dtype == torch.float32
    assert ((a["depth"] - b["depth"]).abs() / a["depth"]).max() < 0.05


def test_load_vggt_safetensors(tmp_path):
    st = pytest.importorskip("safetensors.torch")
    ref = tiny()
    p = tmp_path / "model.safetensors"
    st.save_file({k: v.contiguous() for k, v in ref.state_dict().items()}, str(p))
    m = load_vggt(p, enable_track=False, **TINY)
    torch.testing.assert_close(m.state_dict()["aggregator.camera_token"], ref.state_dict()["aggregator.camera_token"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA autocast")
def test_autocast_bf16_close_to_fp32():  # pragma: no cover - GPU only
    m = tiny().cuda()
    x = torch.rand(1, 2, 3, 28, 28, device="cuda")
    with torch.no_grad():
        a = m(x)["depth"]
        b = m(x, autocast_dtype=torch.bfloat16)["depth"]
    assert b.dtype == torch.float32
    assert ((a - b).abs() / a.abs()).max() < 0.1
