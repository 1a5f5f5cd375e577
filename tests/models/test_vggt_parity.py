"""VGGT parity with the official implementation (golden case) and full-size layout."""

from __future__ import annotations

import json

import pytest
import torch

from samv3d.models import parity
from samv3d.models.vggt import VGGT
from samv3d.models.vggt.parity import build_from_config, run


@pytest.fixture(scope="module")
def case(golden_dir):
    return torch.load(golden_dir / "vggt_tiny.pt", map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def outputs(case):
    return parity.run_case(case)


def _compare(ours, ref, path):
    if isinstance(ref, (list, tuple)):
        assert isinstance(ours, (list, tuple)) and len(ours) == len(ref), path
        for i, (a, b) in enumerate(zip(ours, ref)):
            _compare(a, b, f"{path}[{i}]")
    elif isinstance(ref, int):
        assert ours == ref, path
    elif ref.dtype in (torch.int64, torch.int32, torch.bool):
        assert ours.dtype == ref.dtype and torch.equal(ours, ref), path
    else:
        assert ours.shape == ref.shape, (path, ours.shape, ref.shape)
        torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5, msg=lambda m: f"{path}: {m}")


def test_every_golden_output_matches(case, outputs):
    assert list(outputs) == list(case["outputs"])  # same keys, same order
    for key, ref in case["outputs"].items():
        _compare(outputs[key], ref, key)


def test_parity_is_tight_not_just_within_tolerance(case, outputs):
    # a faithful port lands at float32 noise (README: <~5e-6); 1e-4 would mean a real difference
    for key in ("depth", "world_points", "pose_enc", "world_points_from_depth_unprojection"):
        err = (outputs[key] - case["outputs"][key]).abs().max().item()
        assert err < 2e-5, (key, err)


def test_dispatcher_cli_writes_outputs(tmp_path, golden_dir, case):
    out = tmp_path / "out.pt"
    assert parity.main([str(golden_dir / "vggt_tiny.pt"), "-o", str(out)]) == 0
    got = torch.load(out, weights_only=True)
    torch.testing.assert_close(got["depth"], case["outputs"]["depth"], rtol=1e-4, atol=1e-5)
    assert got["patch_start_idx"] == 5


def test_unknown_case_is_a_clear_error(case):
    bad = dict(case, case="nope_tiny")
    with pytest.raises(KeyError, match="no parity runner for case 'nope_tiny'"):
        parity.run_case(bad)


def test_full_size_layout_equals_official_manifest(golden_dir, tmp_path):
    ref = json.loads((golden_dir / "vggt_1b.json").read_text())
    with torch.device("meta"):
        model = VGGT()
    sd = model.state_dict()
    assert [(k, list(v.shape)) for k, v in sd.items()] == [(k, v) for k, v in ref["keys"].items()]
    assert sum(v.numel() for v in sd.values()) == ref["num_elements"] == 1256537516
    # and through the tool
    out = tmp_path / "m.json"
    assert parity.main(["--manifest", "vggt_1b", "-o", str(out)]) == 0
    assert json.loads(out.read_text())["keys"] == ref["keys"]
    no_track = parity.write_manifest("vggt_1b_no_track", tmp_path / "n.json")
    assert no_track["num_tensors"] == 1797 - sum(k.startswith("track_head.") for k in ref["keys"])


def test_build_follows_config_not_golden_sizes(case):
    # a different tiny config (other depth, heads, layers, grid) builds and runs from its config
    cfg = json.loads(json.dumps(case["config"]))
    cfg["aggregator"]["kwargs"].update(depth=4, num_heads=4, embed_dim=48, img_size=42)
    cfg["patch_embed"]["kwargs"].update(embed_dim=48, depth=1, num_heads=3, img_size=42)
    cfg["camera_head"]["kwargs"].update(dim_in=96, trunk_depth=2, num_heads=2)
    for h in ("point_head", "depth_head"):
        cfg[h]["kwargs"].update(dim_in=96, features=16, out_channels=[8, 16, 24, 24], intermediate_layer_idx=[0, 1, 2, 3])
    model = build_from_config(cfg).eval()
    sd = model.state_dict()
    assert sd["aggregator.patch_embed.pos_embed"].shape == (1, 10, 48)
    assert sd["aggregator.frame_blocks.3.attn.q_norm.weight"].shape == (12,)
    with torch.no_grad():
        out = model(torch.rand(1, 2, 3, 28, 42))
    assert out["depth"].shape == (1, 2, 28, 42, 1)
    assert out["world_points"].shape == (1, 2, 28, 42, 3)
    assert len(out["aggregated_tokens_list"]) == 4 and out["aggregated_tokens_list"][0].shape == (1, 2, 5 + 6, 96)
    assert torch.all(out["depth_conf"] > 1)


def test_runner_handles_a_conv_patch_embed_case(case):
    # a case built with Aggregator(patch_embed="conv") and no DINO: runs from its config alone
    cfg = json.loads(json.dumps(case["config"]))
    cfg.pop("patch_embed")
    cfg["aggregator"]["kwargs"]["patch_embed"] = "conv"
    model = build_from_config(cfg)
    sd = model.state_dict()
    assert "aggregator.patch_embed.proj.weight" in sd and not any(k.startswith("aggregator.patch_embed.blocks") for k in sd)
    fake = {"case": "vggt_tiny", "config": cfg, "state_dict": sd, "inputs": case["inputs"], "outputs": None}
    out = run(fake)
    assert out["aggregator.patch_embed.out"].shape == (6, 20, 32)
    assert out["depth"].shape == case["outputs"]["depth"].shape
