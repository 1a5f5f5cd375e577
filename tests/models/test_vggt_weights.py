"""samv3d.weights (search order, safe loading, strict key check) and `samv3d weights`."""

from __future__ import annotations

import pytest
import torch

from samv3d.cli import main
from samv3d.errors import InputError, MissingWeightsError
from samv3d.weights import CHECKPOINTS, CheckpointMismatchError, find_weights, load_state_dict_file, search_paths, strict_load


@pytest.fixture
def homes(tmp_path, monkeypatch):
    home = tmp_path / "samv3d_home"
    user = tmp_path / "user"
    monkeypatch.setenv("SAMV3D_HOME", str(home))
    monkeypatch.setenv("HOME", str(user))
    return home, user / ".cache" / "samv3d"


def test_search_order_and_missing_message(homes, tmp_path):
    home, cache = homes
    with pytest.raises(MissingWeightsError) as e:
        find_weights("vggt_1b")
    msg = str(e.value)
    assert "'model.pt'" in msg and str(home / "model.pt") in msg and str(cache / "model.pt") in msg
    assert "https://huggingface.co/facebook/VGGT-1B" in msg
    cache.mkdir(parents=True)
    (cache / "model.pt").write_bytes(b"x")
    assert find_weights("vggt_1b") == cache / "model.pt"
    home.mkdir()
    (home / "model.pt").write_bytes(b"x")
    assert find_weights("vggt_1b") == home / "model.pt"  # $SAMV3D_HOME wins over the cache
    explicit = tmp_path / "mine.pt"
    explicit.write_bytes(b"x")
    assert find_weights("vggt_1b", explicit) == explicit
    assert find_weights("vggt_1b", home) == home / "model.pt"  # a folder holding the file
    with pytest.raises(MissingWeightsError, match="nope.pt not found"):
        find_weights("vggt_1b", tmp_path / "nope.pt")  # explicit path: no silent fallback
    assert search_paths("sam_vit_h")[-1].name == "sam_vit_h_4b8939.pth"
    with pytest.raises(InputError, match="unknown checkpoint"):
        find_weights("vggt_2b")


def test_load_state_dict_file_is_safe(tmp_path):
    good = tmp_path / "good.pt"
    torch.save({"model": {"a.weight": torch.ones(2)}}, good)
    assert list(load_state_dict_file(good)) == ["a.weight"]  # wrapper unwrapped
    evil = tmp_path / "evil.pt"
    torch.save({"a": torch.ones(1), "fn": print}, evil)
    with pytest.raises(InputError, match="weights_only=True"):
        load_state_dict_file(evil)
    mixed = tmp_path / "mixed.pt"
    torch.save({"a": torch.ones(1), "step": 3}, mixed)
    with pytest.raises(InputError, match="not tensors: step"):
        load_state_dict_file(mixed)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(InputError, match="junk.safetensors"):
        load_state_dict_file(junk)


def test_strict_load_lists_differences():
    m = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    sd = {"module." + k: v.clone() + 1 for k, v in m.state_dict().items()}
    strict_load(m, sd)
    assert torch.equal(m[0].bias, sd["module.0.bias"])
    bad = {f"x{i}": torch.zeros(1) for i in range(25)}
    bad["0.weight"] = torch.zeros(5, 3)
    with pytest.raises(CheckpointMismatchError) as e:
        strict_load(m, bad, what="test ckpt")
    msg = str(e.value)
    assert msg.startswith("test ckpt does not match the model: 3 missing, 25 unexpected, 1 mis-shaped")
    assert "(+5 more)" in msg and "0.weight (5, 3) vs model (4, 3)" in msg


def test_cli_lists_every_checkpoint(homes, tmp_path, capsys):
    home, _ = homes
    home.mkdir()
    (home / "sam_vit_h_4b8939.pth").write_bytes(b"x")
    assert main(["weights"]) == 0
    out = capsys.readouterr().out
    for c in CHECKPOINTS.values():
        assert c.filename in out
    assert f"found: {home / 'sam_vit_h_4b8939.pth'}" in out
    n_missing = len(CHECKPOINTS) - 1  # every registered checkpoint but the one placed above
    assert out.count("MISSING") == n_missing and "https://huggingface.co/Frank-Gong123/SAM-V" in out
    assert main(["weights", "--check"]) == 2
    assert f"{n_missing} checkpoint(s) missing" in capsys.readouterr().err
