"""Child process for :func:`viz.render.render_points_open3d` (Open3D OffscreenRenderer).

Usage: ``python -m viz._o3d_worker IN.npz OUT.npz``. Reads xyz, colors, K, T (camera-from-world),
size (H, W), point_size; writes rgb (H, W, 3) uint8 and depth (H, W) float32 (z-depth).
Isolated in its own process so a hung or crashing renderer never takes the caller with it.
"""

from __future__ import annotations

import sys

import numpy as np


def main(inp: str, out: str) -> int:
    import open3d as o3d
    import open3d.visualization.rendering as rendering

    with np.load(inp) as z:
        xyz, colors, K, T = z["xyz"], z["colors"], z["K"], z["T"]
        H, W = (int(s) for s in z["size"])
        point_size = float(z["point_size"])
    r = rendering.OffscreenRenderer(W, H)
    r.scene.set_background([0.0, 0.0, 0.0, 1.0])
    r.scene.view.set_post_processing(False)  # exact colours (no tone mapping)
    r.scene.view.set_shadowing(False)  # shadows cost 21-57 s a frame on lavapipe
    r.scene.view.set_antialiasing(False)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz.astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    mat = rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    mat.point_size = point_size
    r.scene.add_geometry("points", pcd, mat)
    # after add_geometry: near/far come from the scene bounds
    # Open3D/Filament pixels have integer *corners* (pixel i spans [i, i + 1)); samv3d's have
    # integer centres, so the principal point moves by half a pixel (measured: without it a
    # point at u = 40.0 lands in column 39)
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
    r.setup_camera(intr, T)
    rgb = np.asarray(r.render_to_image())[..., :3].copy()
    depth = np.asarray(r.render_to_depth_image(z_in_view_space=True)).astype(np.float32)
    np.savez(out, rgb=rgb.astype(np.uint8), depth=depth)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
