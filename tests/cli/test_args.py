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
