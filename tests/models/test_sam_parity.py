"""SAM parity with the official implementation: golden sam_tiny outputs and full-size layouts."""

from __future__ import annotations

import json

import pytest
import torch

from samv3d.models.sam.parity import compare, flatten, manifest, run


@pytest.fixture(scope="module")
def sam_outputs(sam_case):
    return run(sam_case)


def test_every_golden_output_matches(sam_case, sam_outputs):
    ours = flatten(sam_outputs)
    golden = flatten(sam_case["outputs"])
    checked = 0
    for key, g in golden.items():
        if not torch.is_tensor(g):
            continue
        assert key in ours, f"missing output {key}"
        o = ours[key]
        if g.dtype == torch.bool:
            continue  # thresholded masks: checked against the logits below
        torch.testing.assert_close(o, g, rtol=1e-4, atol=1e-5, msg=lambda m: f"{key}: {m}")
        checked += 1
    # all prompt cases x {multimask, single} x {low-res, iou, postprocessed} + embeddings
    n_cases = len(sam_case["outputs"]["prompts"])
    assert checked >= 6 + n_cases * 8
    errs = compare(sam_outputs, sam_case["outputs"])
    assert max(v for k, v in errs.items() if not k.endswith(".masks")) < 1e-5


def test_thresholded_masks_agree_where_logits_are_clear(sam_case, sam_outputs):
    g = sam_case["outputs"]["sam_forward_points_multimask"]
    o = sam_outputs["sam_forward_points_multimask"]
    logits = sam_outputs["prompts"]["points"]["masks_postprocessed_multimask"]
    diff = o["masks"] != g["masks"]
    assert not bool((diff & (logits.abs() >= 1e-4)).any())
    # the masks are neither empty nor full, so the comparison means something
    assert 0 < int(g["masks"].sum()) < g["masks"].numel()


def test_preprocess_matches(sam_case, sam_outputs):
    torch.testing.assert_close(
        sam_outputs["preprocessed_image"], sam_case["inputs"]["preprocessed_image"], rtol=0, atol=1e-6
    )


@pytest.mark.parametrize("variant", ["vit_b", "vit_l", "vit_h"])
def test_full_size_layout_matches_manifest(golden_dir, variant):
    path = golden_dir / f"sam_{variant}.json"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    want = json.loads(path.read_text())
    got = manifest(variant)
    assert list(got["keys"]) == list(want["keys"])  # same keys, same order
    assert got["keys"] == {k: list(v) for k, v in want["keys"].items()}
    assert got["num_tensors"] == want["num_tensors"]
    assert got["num_elements"] == want["num_elements"]


def test_parity_cli_runs_the_case_and_writes_manifests(golden_dir, tmp_path, sam_case):
    from samv3d.models.parity import main

    out = tmp_path / "sam_out.pt"
    assert main([str(golden_dir / "sam_tiny.pt"), "-o", str(out)]) == 0
    ours = torch.load(out, weights_only=True)
    errs = compare(ours, sam_case["outputs"])
    assert max(v for k, v in errs.items() if not k.endswith(".masks")) < 1e-5
    m = tmp_path / "vit_h.json"
    assert main(["--manifest", "sam_vit_h", "-o", str(m)]) == 0
    want = json.loads((golden_dir / "sam_vit_h.json").read_text())
    assert json.loads(m.read_text())["keys"] == want["keys"]
