"""load_sam: strict keys, weights_only, clear errors."""

from __future__ import annotations

import pytest
import torch

from samv3d.errors import InputError, MissingWeightsError
from samv3d.models.sam import load_sam


@pytest.fixture()
def ckpt(tmp_path, sam_case):
    p = tmp_path / "sam_tiny.pth"
    torch.save(sam_case["state_dict"], p)
    return p


@torch.no_grad()
def test_load_roundtrip_reproduces_golden_embeddings(ckpt, sam_case):
    sam = load_sam(ckpt, config=sam_case["config"])
    assert not sam.training
    emb = sam.image_encoder(sam.preprocess(sam_case["inputs"]["raw_image"][None]))
    torch.testing.assert_close(emb, sam_case["outputs"]["image_embeddings"], rtol=1e-4, atol=1e-5)
    assert sam.pixel_mean.device.type == "cpu" and "pixel_mean" not in sam.state_dict()


def test_wrong_keys_are_listed(tmp_path, sam_case):
    sd = dict(sam_case["state_dict"])
    del sd["mask_decoder.iou_token.weight"]
    sd["mask_decoder.extra.weight"] = torch.zeros(3)
    sd["prompt_encoder.no_mask_embed.weight"] = torch.zeros(1, 7)
    p = tmp_path / "bad.pth"
    torch.save(sd, p)
    with pytest.raises(InputError) as e:
        load_sam(p, config=sam_case["config"])
    msg = str(e.value)
    assert "mask_decoder.iou_token.weight" in msg and "mask_decoder.extra.weight" in msg
    assert "prompt_encoder.no_mask_embed.weight" in msg and str(p) in msg


def test_checkpoint_for_another_variant_is_refused(ckpt):
    with pytest.raises(InputError) as e:
        load_sam(ckpt, variant="vit_b")
    msg = str(e.value)
    assert "vit_b" in msg and "image_encoder.blocks.4.norm1.weight" in msg  # first missing block
    assert "image_encoder.pos_embed" in msg  # mis-shaped


def test_truncated_file_is_refused(tmp_path, ckpt):
    data = ckpt.read_bytes()
    p = tmp_path / "truncated.pth"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated.pth"):
        load_sam(p, variant="vit_b")


class _NotATensor:
    def __init__(self):
        self.payload = 1


def test_pickle_with_objects_is_refused(tmp_path):
    p = tmp_path / "evil.pth"
    torch.save({"image_encoder.pos_embed": _NotATensor()}, p)
    with pytest.raises(InputError, match="weights_only"):
        load_sam(p, variant="vit_b")


def test_missing_file_says_where_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv("SAMV3D_HOME", str(tmp_path))
    with pytest.raises(MissingWeightsError) as e:
        load_sam(None, variant="vit_h")
    assert "sam_vit_h_4b8939.pth" in str(e.value)
    assert "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth" in str(e.value)
    with pytest.raises(MissingWeightsError, match="sam_vit_l_0b3195.pth"):
        load_sam(tmp_path / "nope.pth", variant="vit_l")


def test_folder_path_finds_the_released_file_name(tmp_path, sam_case):
    torch.save(sam_case["state_dict"], tmp_path / "sam_vit_b_01ec64.pth")
    sam = load_sam(tmp_path, variant="vit_b", config=sam_case["config"])
    assert sam.image_encoder.img_size == sam_case["config"]["image_encoder"]["kwargs"]["img_size"]
