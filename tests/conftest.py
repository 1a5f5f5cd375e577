"""Shared pytest fixtures: paths to the golden data, small synthetic scenes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _golden_dir() -> Path:
    env = os.environ.get("SAMV3D_GOLDEN")
    if env:
        return Path(env)
    for cand in (REPO.parent / "shared" / "golden", REPO / "shared" / "golden"):
        if cand.is_dir():
            return cand
    return REPO.parent / "shared" / "golden"


GOLDEN = _golden_dir()


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    if not GOLDEN.is_dir():
        pytest.skip(f"golden data not found at {GOLDEN} (set SAMV3D_GOLDEN)")
    return GOLDEN
