"""Headless pictures of instance maps: no display, no GPU.

- :mod:`viz.colors`: the instance palette (fixed colour per id, grey unassigned) and its inverse.
- :mod:`viz.camera`: look-at, turntable orbits, top-down orthographic cameras.
- :mod:`viz.render`: z-buffered numpy point splatter, RaycastingScene mesh renderer, optional
  Open3D OffscreenRenderer (subprocess with a time-out), ``render_instance_map``.
- :mod:`viz.views`: orbit / top-down / input-frame views and ``write_renders`` (``samv3d render``).
- :mod:`viz.overlay`: masks over photos, contact sheets, side-by-side, reprojection overlays.
- :mod:`viz.plots`: precision-recall curves and consistency bars (matplotlib, Agg).
- :mod:`viz.image_io`: atomic PNG / GIF writing.

Submodules import their heavy dependencies (OpenCV, Open3D, matplotlib) lazily.
"""
