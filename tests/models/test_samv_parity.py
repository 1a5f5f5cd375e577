"""SAM-V parity with the official SamVGGT: golden samv_tiny outputs, slim loading, layouts."""

from __future__ import annotations

import json

import pytest
import torch

from samv3d.models.sam.parity import flatten
from samv3d.models.samv_parity import build_case_model, manifest, run


@pytest.fixture(scope="module")
def slim_path(golden_dir):
    path = golden_dir / "samv_tiny_slim_checkpoint.pth"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


def _check_all(case, outputs):
    ours, golden = flatten(outputs), flatten(case["outputs"])
    n_float = n_int = n_bool = 0
    for key, g in golden.items():
        if not torch.is_tensor(g):
            continue
        assert key in ours, f"missing output {key}"
        o = ours[key]
        assert o.shape == g.shape, f"{key}: shape {tuple(o.shape)} vs golden {tuple(g.shape)}"
        if g.dtype == torch.bool:
            # visualize masks: a pixel may only flip where the logit is ~0
            group, tag = key.split(".")[1], key.rsplit("_", 1)[-1]
            low = outputs["groups"][group][f"low_res_logits_{tag}"]
            S = case["inputs"]["sam_pre"].shape[-1]
            N = case["inputs"]["sam_pre"].shape[1]
            logits = torch.nn.functional.interpolate(low, (S, S), mode="bilinear", align_corners=False)
            logits = torch.nn.functional.interpolate(logits, (S, S * N), mode="bilinear", align_corners=False)
            flips = o != g
            assert flips.sum() <= 1 + g.numel() // 100000, key
            assert torch.all(logits[flips].abs() < 1e-4), key
            n_bool += 1
        elif g.dtype in (torch.int64, torch.int32):
            assert torch.equal(o, g), f"{key}: integer output differs"
            n_int += 1
        else:
            torch.testing.assert_close(o, g, rtol=1e-4, atol=1e-5, msg=lambda m: f"{key}: {m}")
            n_float += 1
    return n_float, n_int, n_bool


@pytest.fixture(scope="module")
def samv_outputs(samv_case):
    return run(samv_case)


def test_every_golden_output_matches(samv_case, samv_outputs):
    n_float, n_int, n_bool = _check_all(samv_case, samv_outputs)
    n_groups = len(samv_case["inputs"]["prompt_groups"])
    # per group: 2x(logits, iou) + sparse/dense/fused/kv/attn + 3 decoder inputs; shared 6;
    # everything mode: its input points + sparse, fused, logits, iou
    assert n_float == n_groups * 12 + 6 + 5
    assert n_int == n_groups + 2  # fuse_cell_xy per group + everything-mode inputs
    assert n_bool == 2 * n_groups


def test_slim_replaces_random_trainable_modules(samv_case, slim_path):
    golden = samv_case["state_dict"]
    model = build_case_model(samv_case, slim=slim_path)
    sd = model.state_dict()
    for k in ("embedding_fusion_mlp.net.0.weight", "cross_attention_fusion.cross_attention.in_proj_weight",
              "sam.mask_decoder.iou_token.weight"):
        assert torch.equal(sd[k], golden[k])


def test_cells_are_truncated_without_half_pixel(samv_case, samv_outputs):
    out = samv_outputs
    g = samv_case["inputs"]["prompt_groups"][0]
    S = samv_case["inputs"]["sam_pre"].shape[-1]
    G = samv_case["config"]["samv"]["token_grid"]
    expect = torch.clamp((g["point_coords"] * (G / S)).floor().long(), 0, G - 1)
    assert torch.equal(out["groups"]["group0"]["fuse_cell_xy"][0], expect)


@pytest.mark.parametrize("name", ["samv_trainable", "samv_full_model"])
def test_full_size_layout_equals_manifest(golden_dir, name):
    path = golden_dir / f"{name}.json"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    golden = json.loads(path.read_text())
    ours = manifest(name)
    assert list(ours["keys"]) == list(golden["keys"])
    assert ours["keys"] == golden["keys"]
    assert ours["num_tensors"] == golden["num_tensors"]
    assert ours["num_elements"] == golden["num_elements"]


def test_parity_cli_with_slim_checkpoint(samv_case, golden_dir, slim_path, tmp_path):
    """``python -m samv3d.models.parity CASE --slim FILE``: base weights from the case, the
    trainable modules only from the slim file through the real loader; all outputs match."""
    from samv3d.models.parity import main

    out = tmp_path / "o.pt"
    assert main([str(golden_dir / "samv_tiny.pt"), "--slim", str(slim_path), "-o", str(out)]) == 0
    _check_all(samv_case, torch.load(out, weights_only=True))
    assert main(["--manifest", "samv_trainable", "-o", str(tmp_path / "m.json")]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["num_tensors"] == 142


def test_upstream_forward_batch_of_groups(samv_case):
    """``SamV.forward`` with upstream's list-of-samples signature: both golden groups as a B=2
    batch (each sample its own copy of the scene) equal their B=1 golden outputs."""
    groups = samv_case["inputs"]["prompt_groups"]
    if len({len(g["point_labels"]) for g in groups}) != 1:
        pytest.skip("groups of different lengths cannot be stacked upstream")
    model = build_case_model(samv_case)
    sam_pre = samv_case["inputs"]["sam_pre"].expand(len(groups), -1, -1, -1, -1)
    out = model(sam_pre, [g["point_coords"] for g in groups], [g["point_labels"] for g in groups],
                [g["point_frame_indices"] for g in groups], multimask_output=True, visualize=True)
    for i in range(len(groups)):
        gold = samv_case["outputs"]["groups"][f"group{i}"]
        torch.testing.assert_close(out["low_res_logits"][i:i + 1], gold["low_res_logits_multimask"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(out["iou_predictions"][i:i + 1], gold["iou_predictions_multimask"], rtol=1e-4, atol=1e-5)
        assert out["masks"].shape[1:] == gold["masks_multimask"].shape[1:]


def test_full_size_constants():
    with torch.device("meta"):
        from samv3d.models.samv import build_samv

        m = build_samv("vit_h", enable_track=False)
    assert (m.grid, m.sam_input_size, m.vggt_input_size, m.sam_dim, m.vggt_dim) == (64, 1024, 896, 256, 2048)
    assert m.embedding_fusion_mlp.net[0].weight.shape == (768, 2304, 1, 1)
    assert m.cross_attention_fusion.cross_attention.num_heads == 8
