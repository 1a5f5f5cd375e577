"""SAM resize / preprocess / postprocess (torch only, no torchvision)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from samv3d.models.sam.transforms import (
    ResizeLongestSide,
    get_preprocess_shape,
    postprocess_masks,
    preprocess,
)


@pytest.mark.parametrize(
    "hw, long, want",
    [((72, 96), 128, (96, 128)), ((480, 640), 1024, (768, 1024)), ((1000, 333), 1024, (1024, 341)),
     ((101, 37), 64, (64, 23))],
)
def test_preprocess_shape(hw, long, want):
    assert get_preprocess_shape(*hw, long) == want


def test_apply_image_matches_pil_bilinear():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(45, 70, 3), dtype=np.uint8)
    img = np.ascontiguousarray(np.repeat(np.repeat(img, 2, 0), 2, 1))  # 90 x 140, some structure
    tr = ResizeLongestSide(64)
    ours = tr.apply_image(img)
    h, w = get_preprocess_shape(90, 140, 64)
    pil = np.asarray(Image.fromarray(img).resize((w, h), Image.BILINEAR))
    assert ours.shape == pil.shape == (h, w, 3)
    assert np.abs(ours.astype(int) - pil.astype(int)).max() <= 1


def test_coords_and_boxes_scale_per_axis():
    tr = ResizeLongestSide(1024)
    pts = np.array([[[100.0, 50.0]]])
    out = tr.apply_coords(pts, (480, 640))
    np.testing.assert_allclose(out, [[[160.0, 80.0]]])
    boxes = torch.tensor([[0.0, 0.0, 640.0, 480.0]])
    torch.testing.assert_close(tr.apply_boxes_torch(boxes, (480, 640)), torch.tensor([[0.0, 0.0, 1024.0, 768.0]]))


def test_preprocess_normalises_and_pads():
    x = torch.full((3, 10, 12), 255.0)
    y = preprocess(x, 16)
    assert y.shape == (3, 16, 16)
    torch.testing.assert_close(y[0, 0, 0], torch.tensor((255 - 123.675) / 58.395))
    assert float(y[:, 10:].abs().max()) == 0.0 and float(y[:, :, 12:].abs().max()) == 0.0


def test_postprocess_crops_padding_before_resizing():
    # logits: left part (valid input region) = 1, padded region = -1
    low = torch.full((1, 1, 8, 8), -1.0)
    low[..., :6, :] = 1.0  # input occupies the top 6/8 of the padded square (96 of 128)
    out = postprocess_masks(low, input_size=(96, 128), original_size=(48, 64), img_size=128)
    assert out.shape == (1, 1, 48, 64)
    assert float(out[..., :40, :].min()) == pytest.approx(1.0)  # far from the crop edge
    assert float(out[..., -1, :].max()) < 1.0  # the bottom row sees the padded -1
