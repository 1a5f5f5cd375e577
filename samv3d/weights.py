"""Checkpoints samv3d uses: where they are looked for, safe loading and strict key checking.

Search order for a checkpoint ``name`` (see :data:`CHECKPOINTS`):

1. an explicit path (``--vggt-weights PATH`` etc.): a file, or a folder holding the file name;
2. ``$SAMV3D_HOME/<file name>``;
3. ``~/.cache/samv3d/<file name>``.

Nothing is ever downloaded: a missing file raises :class:`samv3d.errors.MissingWeightsError`
naming the file, every place searched and where to download it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from samv3d.errors import InputError, MissingWeightsError

__all__ = [
    "Checkpoint",
    "CHECKPOINTS",
    "CheckpointMismatchError",
    "cache_dirs",
    "search_paths",
    "find_weights",
    "load_state_dict_file",
    "strict_load",
    "key_listing",
]


@dataclass(frozen=True)
class Checkpoint:
    """One downloadable checkpoint."""

    name: str
    filename: str
    size: str
    url: str
    description: str


CHECKPOINTS: dict[str, Checkpoint] = {
    c.name: c
    for c in [
        Checkpoint(
            "vggt_1b",
            "model.pt",
            "~5.0 GB (1.26 B params, fp32)",
            "https://huggingface.co/facebook/VGGT-1B/resolve/main/model.pt",
            "VGGT-1B (facebook/VGGT-1B): depth, cameras, points and tracks; also SAM-V's 3D features",
        ),
        Checkpoint(
            "sam_vit_h",
            "sam_vit_h_4b8939.pth",
            "~2.56 GB (641 M params)",
            "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth",
            "Segment Anything ViT-H (facebookresearch/segment-anything release)",
        ),
        Checkpoint("sam_vit_l", "sam_vit_l_0b3195.pth", "~1.25 GB (312 M params)", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_l_0b3195.pth", "Segment Anything ViT-L (facebookresearch/segment-anything release)"),
        Checkpoint("sam_vit_b", "sam_vit_b_01ec64.pth", "~375 MB (94 M params)", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_b_01ec64.pth", "Segment Anything ViT-B (facebookresearch/segment-anything release)"),
        Checkpoint(
            "samv_stage2",
            "sam_v_stage2.pth",
            "~30 MB (7.5 M trainable params, slim format)",
            "https://huggingface.co/Frank-Gong123/SAM-V/resolve/main/sam_v_stage2.pth",
            "SAM-V fusion modules + mask decoder (stage 2; HF Frank-Gong123/SAM-V)",
        ),
    ]
}


class CheckpointMismatchError(InputError):
    """A checkpoint's keys or shapes do not match the model; the message lists them."""


def cache_dirs() -> list[Path]:
    """Folders searched after an explicit path: ``$SAMV3D_HOME`` (if set), ``~/.cache/samv3d``."""
    dirs = []
    env = os.environ.get("SAMV3D_HOME")
    if env:
        dirs.append(Path(env).expanduser())
    dirs.append(Path("~/.cache/samv3d").expanduser())
    return dirs


def _entry(name: str) -> Checkpoint:
    try:
        return CHECKPOINTS[name]
    except KeyError:
        raise InputError(f"unknown checkpoint {name!r}; known: {', '.join(CHECKPOINTS)}") from None


def search_paths(name: str, explicit_path: str | Path | None = None) -> list[Path]:
    """Every candidate file for checkpoint ``name``, in search order."""
    c = _entry(name)
    out = []
    if explicit_path is not None:
        p = Path(explicit_path).expanduser()
        out.append(p / c.filename if p.is_dir() else p)
    out += [d / c.filename for d in cache_dirs()]
    return out


def find_weights(name: str, explicit_path: str | Path | None = None) -> Path:
    """Path of checkpoint ``name`` or raise :class:`MissingWeightsError`.

    An explicit path that does not exist is an error by itself (no silent fallback to the
    cache: the user asked for that file).
    """
    c = _entry(name)
    cands = search_paths(name, explicit_path)
    if explicit_path is not None:
        if cands[0].is_file():
            return cands[0]
        raise MissingWeightsError(
            f"{c.description}: checkpoint {cands[0]} not found (expected file {c.filename!r}, {c.size}); "
            f"download it from {c.url}"
        )
    for p in cands:
        if p.is_file():
            return p
    where = ", ".join(str(p) for p in cands)
    raise MissingWeightsError(
        f"{c.description}: checkpoint {c.filename!r} ({c.size}) not found; looked in: {where}. "
        f"Download it from {c.url} into $SAMV3D_HOME or ~/.cache/samv3d, or pass its path explicitly"
    )


def load_state_dict_file(path: str | Path, key: str | None = None) -> dict:
    """Read a checkpoint's tensors safely.

    ``.safetensors`` files are read with ``safetensors`` (if installed); anything else with
    ``torch.load(weights_only=True)``, so pickled code is refused. A dict wrapping the weights
    under ``key`` (or, by default, ``"model"``, ``"state_dict"`` or ``"model_state_dict"``) is
    unwrapped. Raises :class:`InputError` naming the file when it is unreadable or holds no
    tensor dict.
    """
    import torch

    p = Path(path)
    if not p.is_file():
        raise MissingWeightsError(f"checkpoint {p} not found")
    if p.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError:
            raise InputError(f"{p}: reading .safetensors needs the 'safetensors' package (pip install safetensors)") from None
        try:
            return dict(load_file(str(p)))
        except Exception as e:  # corrupt header etc.
            raise InputError(f"{p}: not a readable safetensors file ({e})") from e
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:
        try:
            obj = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as e2:
            raise InputError(
                f"{p}: cannot be loaded safely with torch.load(weights_only=True) ({type(e2).__name__}: "
                f"{str(e2).splitlines()[0] if str(e2) else ''}); samv3d refuses checkpoints that pickle code"
            ) from e
    if isinstance(obj, Mapping):
        for k in ([key] if key else ["model", "state_dict", "model_state_dict"]):
            if k in obj and isinstance(obj[k], Mapping):
                obj = obj[k]
                break
    if not isinstance(obj, Mapping) or not obj:
        raise InputError(f"{p}: holds no tensor dict (got {type(obj).__name__})")
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise InputError(f"{p}: entries that are not tensors: {', '.join(map(str, bad[:10]))}" + (" ..." if len(bad) > 10 else ""))
    return dict(obj)


def key_listing(title: str, items: list[str], n: int = 20) -> str:
    """``"\n  title (count): a, b, ... (+k more)"`` (first ``n`` items), or ``""`` when empty: the
    lines checkpoint errors use to list missing / unexpected / mis-shaped keys."""
    if not items:
        return ""
    more = f" ... (+{len(items) - n} more)" if len(items) > n else ""
    return f"\n  {title} ({len(items)}): " + ", ".join(items[:n]) + more


def strict_load(module, state_dict: Mapping, what: str = "checkpoint", assign: bool = False) -> None:
    """Load ``state_dict`` into ``module`` requiring identical keys and shapes.

    A ``module.`` prefix (DataParallel / DDP checkpoints) is stripped. On any difference raises
    :class:`CheckpointMismatchError` listing (first 20 of each, plus counts) the missing,
    unexpected and mis-shaped keys; nothing is loaded in that case.
    """
    sd = dict(state_dict)
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    own = module.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shape = [f"{k} {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}" for k in own if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shape:
        raise CheckpointMismatchError(
            f"{what} does not match the model: {len(missing)} missing, {len(unexpected)} unexpected, "
            f"{len(shape)} mis-shaped keys"
            + key_listing("missing", missing)
            + key_listing("unexpected", unexpected)
            + key_listing("mis-shaped", shape)
        )
    module.load_state_dict(sd, strict=True, assign=assign)
