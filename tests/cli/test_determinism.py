"""Determinism (issue 15): ``samv3d map`` gives the same bytes run to run and whatever the thread
count. Three real processes map one small scene (meshes and consistency on): 1 thread, 2
threads, and 2 threads again, each with another ``PYTHONHASHSEED`` (so set/dict-order
dependence shows too). Every output file is compared byte for byte: ``scene.ply``,
``scene.npz``, ``map.json``, ``consistency.json``, ``cameras.json``, ``objects/``, ``masks/``,
``meshes/`` and ``scene.glb``. Only ``meta.json`` may differ (wall times, thread settings:
README "Outputs")."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

#: what the issue's bar names; each must be present in every run
REQUIRED = ("scene.ply", "scene.map/scene.npz", "scene.map/map.json", "scene.map/consistency.json",
            "scene.map/scene.glb", "scene.map/meshes/scene.ply")


def _threads_env(n: int, seed: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONHASHSEED=str(seed))
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS", "SAMV3D_THREADS"):
        env[k] = str(n)
    return env


def _digests(out: Path) -> dict[str, str]:
    root = out.parent
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "meta.json"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from samv3d.synth import make_scene, write_synth

    root = tmp_path_factory.mktemp("det")
    scene = write_synth(make_scene(views=4, objects=3, seed=5, size=(96, 128)), root / "scene", progress=False)
    # torch reads its intra-op thread count from OMP_NUM_THREADS; set it explicitly too
    code = ("import os, sys, torch; torch.set_num_threads(int(os.environ['OMP_NUM_THREADS'])); "
            "from samv3d.cli import main; sys.exit(main(sys.argv[1:]))")
    out = {}
    for tag, n, seed in (("t1", 1, 1), ("t2", 2, 2), ("t2again", 2, 3)):
        o = root / tag / "scene.ply"
        p = subprocess.run([sys.executable, "-c", code, "map", str(scene), "-o", str(o), "--masks", "labels",
                            "--mesh", "--no-render", "-q"], env=_threads_env(n, seed), capture_output=True, timeout=600)
        assert p.returncode == 0, p.stderr.decode()
        out[tag] = _digests(o)
    return out


def test_outputs_present(runs):
    for tag, d in runs.items():
        missing = [r for r in REQUIRED if r not in d]
        assert not missing, (tag, missing)
        assert any(k.startswith("scene.map/meshes/") and k.endswith(".obj") for k in d), tag
        assert any(k.startswith("scene.map/objects/") for k in d), tag


def test_two_runs_same_bytes(runs):
    a, b = runs["t2"], runs["t2again"]
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []


def test_one_and_two_threads_same_bytes(runs):
    a, b = runs["t1"], runs["t2"]
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
