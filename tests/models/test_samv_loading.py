"""SAM-V slim checkpoint loader: upstream's verification, clear errors, weights_only."""

from __future__ import annotations

import collections

import pytest
import torch

from samv3d.errors import InputError, MissingWeightsError
from samv3d.models.samv import (
    SLIM_FORMAT,
    TRAINABLE_PREFIXES,
    build_tiny_samv,
    load_samv,
    load_slim_checkpoint,
    trainable_state_dict,
)
from samv3d.weights import CheckpointMismatchError


def _slim(sd, **over):
    obj = {"format": SLIM_FORMAT, "model_state_dict": dict(sd), "trainable_prefixes": list(TRAINABLE_PREFIXES),
           "num_tensors": len(sd), "base_models": {"sam": "tiny", "vggt": "tiny"}, "source_checkpoint": "x.pth"}
    obj.update(over)
    return obj


@pytest.fixture(scope="module")
def donor_sd():
    return trainable_state_dict(build_tiny_samv(seed=1))


@pytest.fixture()
def model():
    return build_tiny_samv(seed=0)


def _save(tmp_path, obj, name="slim.pth"):
    p = tmp_path / name
    torch.save(obj, p)
    return p


def test_slim_loads_only_trainable_modules(model, donor_sd, tmp_path):
    frozen_before = model.sam.image_encoder.patch_embed.proj.weight.clone()
    meta = load_slim_checkpoint(model, _save(tmp_path, _slim(donor_sd)))
    sd = model.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in donor_sd.items())
    assert torch.equal(model.sam.image_encoder.patch_embed.proj.weight, frozen_before)
    assert meta["format"] == SLIM_FORMAT and meta["loaded_keys"] == len(donor_sd)
    # the three prefixes, in the released proportions: MLP convs, fusion block, SAM decoder
    assert sum(k.startswith("embedding_fusion_mlp.") for k in donor_sd) == 4
    assert sum(k.startswith("cross_attention_fusion.") for k in donor_sd) == 18


def _assert_unchanged(model, before):
    after = model.state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items()), "a failed load must not change weights"


def test_unexpected_key_is_listed(model, donor_sd, tmp_path):
    before = {k: v.clone() for k, v in model.state_dict().items()}
    sd = dict(donor_sd)
    sd["cross_attention_fusion.extra_proj.weight"] = torch.zeros(2)
    with pytest.raises(CheckpointMismatchError, match=r"1 unexpected(.|\n)*cross_attention_fusion.extra_proj.weight"):
        load_slim_checkpoint(model, _save(tmp_path, _slim(sd)))
    _assert_unchanged(model, before)


def test_missing_trainable_key_is_listed(model, donor_sd, tmp_path):
    sd = dict(donor_sd)
    del sd["sam.mask_decoder.iou_token.weight"]
    with pytest.raises(CheckpointMismatchError, match=r"missing(.|\n)*sam.mask_decoder.iou_token.weight"):
        load_slim_checkpoint(model, _save(tmp_path, _slim(sd)))


def test_num_tensors_mismatch(model, donor_sd, tmp_path):
    with pytest.raises(CheckpointMismatchError, match="num_tensors says 999"):
        load_slim_checkpoint(model, _save(tmp_path, _slim(donor_sd, num_tensors=999)))


def test_misshaped_key_is_listed(model, donor_sd, tmp_path):
    sd = dict(donor_sd)
    sd["embedding_fusion_mlp.net.0.bias"] = torch.zeros(3)
    with pytest.raises(CheckpointMismatchError, match=r"embedding_fusion_mlp.net.0.bias \(3,\)"):
        load_slim_checkpoint(model, _save(tmp_path, _slim(sd)))


def test_wrong_format_and_raw_dict_refused(model, donor_sd, tmp_path):
    with pytest.raises(InputError, match="not a SAM-V slim checkpoint"):
        load_slim_checkpoint(model, _save(tmp_path, _slim(donor_sd, format="something-else")))
    with pytest.raises(InputError, match="not a SAM-V slim checkpoint"):
        load_slim_checkpoint(model, _save(tmp_path, dict(donor_sd), "raw.pth"))


def test_truncated_file(model, donor_sd, tmp_path):
    p = _save(tmp_path, _slim(donor_sd))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated/corrupt or pickles"):
        load_slim_checkpoint(model, p)


class _NotATensor:
    pass


def test_pickle_of_non_tensors_refused(model, donor_sd, tmp_path):
    obj = _slim(donor_sd)
    obj["note"] = collections.OrderedDict(evil=_NotATensor())
    with pytest.raises(InputError, match=r"weights_only=True"):
        load_slim_checkpoint(model, _save(tmp_path, obj))


def test_trainable_only_training_checkpoint(model, donor_sd, tmp_path):
    obj = {"model_state_format": "sam-v-trainable-only-v1", "model_state_dict": dict(donor_sd),
           "trainable_keys": sorted(donor_sd) + ["sam.mask_decoder.not_there"], "epoch": 3}
    with pytest.raises(CheckpointMismatchError, match="declared trainable_keys absent"):
        load_slim_checkpoint(model, _save(tmp_path, obj))
    obj["trainable_keys"] = sorted(donor_sd)
    assert load_slim_checkpoint(model, _save(tmp_path, obj))["epoch"] == 3


def test_load_samv_missing_weights_fail_fast(tmp_path, monkeypatch):
    monkeypatch.setenv("SAMV3D_HOME", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(MissingWeightsError, match="sam_vit_h_4b8939.pth"):
        load_samv()
    (tmp_path / "sam_vit_h_4b8939.pth").write_bytes(b"")
    (tmp_path / "model.pt").write_bytes(b"")
    # SAM and VGGT files present: the slim checkpoint is still found missing before any loading
    with pytest.raises(MissingWeightsError, match=r"sam_v_stage2.pth(.|\n)*huggingface.co/Frank-Gong123/SAM-V"):
        load_samv()
