"""Regenerate ``render_example.png`` (the README's render figure):
``python docs/images/make_render_example.py``.

A synthetic tabletop (``samv3d.synth``), fused at 5 mm from its ground-truth labels, then:
photo | reprojection overlay (the fused 3D instances rendered from the photo's own camera) |
shaded orbit view | top-down map with object ids.
"""

from pathlib import Path

import numpy as np

from mapping.config import FuseConfig
from mapping.fuse import fuse
from samv3d.synth import make_scene
from viz.image_io import save_png
from viz.overlay import add_title, reprojection_overlay
from viz.views import render_orbit, render_topdown


def main() -> None:
    s = make_scene(views=4, objects=6, seed=3, size=(240, 320))
    sc = s.scene
    m = fuse(sc.geometry, sc.label_tracks(), sc.frames, fuse_config=FuseConfig(voxel_size=0.005))
    photo = sc.frames.images[0]
    over, _ = reprojection_overlay(m, 0, photo, alpha=0.55)
    orbit = render_orbit(m, n_views=8, size=(240, 320), mode="shaded")[1].rgb
    top, _ = render_topdown(m, size=(240, 320), mode="shaded")
    panels = [
        add_title(photo, "input frame"),
        add_title(over, "reprojection overlay"),
        add_title(orbit, "orbit view (--shaded)"),
        add_title(top.rgb, "top-down (--topdown)"),
    ]
    gap = np.zeros((panels[0].shape[0], 4, 3), np.uint8)
    row = np.concatenate([p if i == 0 else np.concatenate([gap, p], 1) for i, p in enumerate(panels)], 1)
    out = Path(__file__).with_name("render_example.png")
    save_png(out, row)
    print(out, row.shape)


if __name__ == "__main__":
    main()
