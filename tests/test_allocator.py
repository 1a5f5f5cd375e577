"""samv3d.allocator: glibc's malloc keeps freed blocks for reuse in a samv3d process."""

from __future__ import annotations

import subprocess
import sys

import pytest

from samv3d import allocator

linux_glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")


def _child(code: str, **env) -> str:
    import os

    e = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES", "SAMV3D_MALLOC")}
    e.update(env)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e, check=True)
    return r.stdout.strip()


@linux_glibc
def test_settings_are_taken():
    # every threshold is within what glibc accepts (mallopt returns 1 for each)
    assert _child("from samv3d.allocator import keep_freed_memory as k; print(k())") == "True"


@linux_glibc
@pytest.mark.parametrize("env", [{"SAMV3D_MALLOC": "default"}, {"MALLOC_TOP_PAD_": "4096"},
                                 {"MALLOC_MMAP_THRESHOLD_": "131072"}, {"MALLOC_ARENA_MAX": "1"},
                                 {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=1"}])
def test_user_settings_win(env):
    assert _child("from samv3d.allocator import keep_freed_memory as k; print(k())", **env) == "False"


def test_bad_choice_is_an_input_error(monkeypatch):
    from samv3d.errors import InputError

    monkeypatch.setenv("SAMV3D_MALLOC", "off")
    with pytest.raises(InputError, match="SAMV3D_MALLOC must be one of keep, default, got 'off'"):
        allocator.keep_freed_memory()


@linux_glibc
def test_only_the_shell_map_command_sets_it(tmp_path):
    # `samv3d map` from the shell sets it (a bad SAMV3D_MALLOC then stops it with exit 2 and one
    # line); main([...]) called from Python and other commands leave the allocator alone
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env["SAMV3D_MALLOC"] = "off"
    r = subprocess.run([sys.executable, "-m", "samv3d", "map", str(tmp_path / "none"), "-o", str(tmp_path / "o.ply")],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "samv3d map: error: SAMV3D_MALLOC must be one of keep, default, got 'off'"]
    code = ("import sys; from samv3d.cli import main; "
            "rc = main(['map', sys.argv[1], '-o', sys.argv[2]]); print(rc)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "none"), str(tmp_path / "o.ply")],
                       capture_output=True, text=True, env=env)
    assert r.stdout.strip() == "2" and "SAMV3D_MALLOC" not in r.stderr  # (the missing folder, not the variable)


@linux_glibc
def test_freed_blocks_are_reused():
    # a 16 MB block freed and asked for again: with the settings no page is faulted in the second
    # time; with glibc's defaults (mapped above 128 KB at first, then fresh heap pages) every page
    # is (4096 faults; 8 where the kernel backs the heap with 2 MB pages)
    code = """
import ctypes, resource, sys
from samv3d.allocator import keep_freed_memory
if sys.argv[-1] == 'keep':
    assert keep_freed_memory()
libc = ctypes.CDLL('libc.so.6')
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
n = 16 << 20
def touch():
    p = libc.malloc(n)
    ctypes.memset(p, 1, n)
    libc.free(p)
touch()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
touch()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""
    kept = int(_child(code.replace("sys.argv[-1]", "'keep'")))
    default = int(_child(code.replace("sys.argv[-1]", "'default'")))
    assert kept < 50 and 4 * kept < default, (kept, default)
