"""Argument types shared by several subcommands (samv3d.cli._args)."""

import pytest


def test_cli_argument_types():
    import argparse

    from samv3d.cli._args import image_size, resize

    assert image_size("640x480") == (480, 640)  # typed W x H, returned (H, W)
    assert resize("1024") == 1024 and resize("320x240") == (240, 320) and resize("native") is None
    for bad in ("640", "4x4", "axb"):
        with pytest.raises(argparse.ArgumentTypeError):
            image_size(bad)
    for bad in ("-5", "0x10", "big"):
        with pytest.raises(argparse.ArgumentTypeError):
            resize(bad)


def test_device_auto_and_prompt_alias(monkeypatch):
    """``--device auto|cpu|cuda[:N]`` everywhere (auto resolved where models run), and ``--point``
    an alias of ``--prompt`` in ``map`` as ``--prompt`` is one of ``--point`` in ``segment``."""
    import argparse

    import torch

    from samv3d.cli import build_parser
    from samv3d.cli._args import device_name
    from samv3d.cli.map import options_from_args
    from samv3d.device import resolve_device
    from samv3d.errors import InputError
    from samv3d.pipeline import MapOptions

    assert device_name("auto") == "auto" and device_name("cuda:1") == "cuda:1"
    for bad in ("tpu", "cuda:", "CPU"):
        with pytest.raises(argparse.ArgumentTypeError):
            device_name(bad)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda" and resolve_device("cpu") == "cpu"
    MapOptions(device="auto").validate()
    with pytest.raises(InputError, match="device must be"):
        MapOptions(device="gpu").validate()
    parser = build_parser()
    a = parser.parse_args(["map", "in", "-o", "out.ply", "--point", "3,4@1", "--device", "auto"])
    b = parser.parse_args(["map", "in", "-o", "out.ply", "--prompt", "3,4@1"])
    assert options_from_args(a).prompts == options_from_args(b).prompts == [(3.0, 4.0, 1, 1)]
    assert options_from_args(a).device == "auto"
    s1 = parser.parse_args(["segment", "frames", "--prompt", "3,4@1"])
    s2 = parser.parse_args(["segment", "frames", "--point", "3,4@1"])
    assert s1.point == s2.point and s1.device == "auto"


def test_cli_limits_openblas_threads_unless_set():
    """The command sets OPENBLAS_NUM_THREADS=1 before numpy loads (its products are (N, 3) @ (3, 3)
    point transforms, where OpenBLAS's threads only burn CPU); a value the user set is kept."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    code = "import sys, os, samv3d.cli; assert 'numpy' not in sys.modules; print(os.environ['OPENBLAS_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    env["PYTHONPATH"] = str(repo)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "1"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "3"}, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == "3"
