"""SamPredictor: encode once, prompt in original-image pixels, masks at original size."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from samv3d.models.sam import SamPredictor, build_sam_from_config


@pytest.fixture(scope="module")
def predictor(sam_case):
    sam = build_sam_from_config(sam_case["config"])
    sam.load_state_dict(sam_case["state_dict"])
    p = SamPredictor(sam)
    raw = sam_case["inputs"]["raw_image"]
    p.set_torch_image(raw[None], tuple(int(v) for v in sam_case["inputs"]["original_size"]))
    return p


def test_predict_torch_matches_golden(predictor, sam_case):
    for name in ("points", "box", "two_boxes"):
        pin, pout = sam_case["inputs"]["prompts"][name], sam_case["outputs"]["prompts"][name]
        m, iou, low = predictor.predict_torch(pin["point_coords"], pin["point_labels"], pin["boxes"],
                                              multimask_output=True, return_logits=True)
        torch.testing.assert_close(m, pout["masks_postprocessed_multimask"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(iou, pout["iou_predictions_multimask"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(low, pout["low_res_masks_multimask"], rtol=1e-4, atol=1e-5)


def test_predict_numpy_takes_original_pixels(predictor, sam_case):
    pin = sam_case["inputs"]["prompts"]["points"]
    pout = sam_case["outputs"]["prompts"]["points"]
    H, W = predictor.original_size
    sx = predictor.input_size[1] / W
    sy = predictor.input_size[0] / H
    pts = pin["point_coords"][0].double().numpy() / np.array([sx, sy])
    masks, iou, low = predictor.predict(pts, pin["point_labels"][0].numpy(), multimask_output=False)
    assert masks.shape == (1, H, W) and masks.dtype == bool
    np.testing.assert_allclose(low, pout["low_res_masks_single"][0].numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(iou, pout["iou_predictions_single"][0].numpy(), rtol=1e-4, atol=1e-4)
    logits = pout["masks_postprocessed_single"][0].numpy()
    clear = np.abs(logits) > 1e-3
    assert np.array_equal(masks[clear], logits[clear] > 0)


def test_set_image_resizes_and_rejects_bad_input(sam_case):
    sam = build_sam_from_config(sam_case["config"])
    sam.load_state_dict(sam_case["state_dict"])
    p = SamPredictor(sam)
    with pytest.raises(RuntimeError):
        p.predict(np.array([[1.0, 2.0]]), np.array([1]))
    img = np.random.default_rng(0).integers(0, 256, (50, 30, 3), dtype=np.uint8)
    p.set_image(img)
    assert p.input_size == (128, 77) and p.original_size == (50, 30)
    m, iou, low = p.predict(box=np.array([2, 3, 20, 40]), multimask_output=True)
    assert m.shape == (3, 50, 30) and iou.shape == (3,) and low.shape == (3, 32, 32)
    with pytest.raises(ValueError):
        p.set_image(img.astype(np.float32))
