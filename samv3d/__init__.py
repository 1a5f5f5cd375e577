"""samv3d: multi-view consistent instance masks lifted into a fused 3D instance map.

Importing ``samv3d`` is light (no torch/open3d); heavy modules load on first use.

>>> import samv3d
>>> m = samv3d.load_map("scene.ply")          # doctest: +SKIP
>>> scene = samv3d.load_scene("frames/")      # doctest: +SKIP
"""

from __future__ import annotations

from samv3d._version import __version__

__all__ = ["__version__", "load_map", "load_scene", "save_scene"]


def load_map(path):
    """Load an instance map from ``scene.ply`` or ``scene.map/`` (see ``mapping.io.load_map``)."""
    from mapping.io import load_map as _load_map

    return _load_map(path)


def load_scene(path, **kwargs):
    """Read a scene folder of any supported layout (see ``samv3d.io.load_scene``)."""
    from samv3d.io import load_scene as _load_scene

    return _load_scene(path, **kwargs)


def save_scene(scene, path, **kwargs):
    """Write a ``Scene`` in the samv3d layout (see ``samv3d.io.save_scene``)."""
    from samv3d.io import save_scene as _save_scene

    return _save_scene(scene, path, **kwargs)
