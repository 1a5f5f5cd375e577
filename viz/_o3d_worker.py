"""Child process for :func:`viz.render.render_points_open3d` (Open3D OffscreenRenderer).

Usage: ``python -m viz._o3d_worker IN.npz OUT.npz``. Reads xyz, colors, K (n, 3, 3),
T (n, 4, 4) camera-from-world, sizes (n, 2) as (H, W), point_size (n,) and footprint (the voxel
size times the splat scale, 0 = none); writes rgb_<i> (H, W, 3) uint8 and depth_<i> (H, W)
float32 (z-depth) per view. With a footprint, points are grouped by their projected voxel size
``ceil(f * footprint / z)`` pixels, one geometry (and point size) per group, since Open3D sizes
points in pixels whatever their depth. One renderer per distinct
image size, reused across views (starting one costs 5-17 s on lavapipe). Isolated in its own
process so a hung or crashing renderer never takes the caller with it.
"""

from __future__ import annotations

import sys

import numpy as np


def _renderer(rendering, W, H):
    r = rendering.OffscreenRenderer(W, H)
    r.scene.set_background([0.0, 0.0, 0.0, 1.0])
    r.scene.view.set_post_processing(False)  # exact colours (no tone mapping)
    r.scene.view.set_shadowing(False)  # shadows cost 21-57 s a frame on lavapipe
    r.scene.view.set_antialiasing(False)
    return r


def _cloud(o3d, xyz, colors):
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz.astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    return pcd


def main(inp: str, out: str) -> int:
    import open3d as o3d
    import open3d.visualization.rendering as rendering

    with np.load(inp) as z:
        xyz, colors, K, T = z["xyz"], z["colors"], z["K"], z["T"]
        sizes = z["sizes"].astype(int)
        point_size = np.broadcast_to(z["point_size"], (len(K),)).astype(float)
        footprint = float(z["footprint"]) if "footprint" in z.files else 0.0
    renderers = {}
    res = {}
    for i in range(len(K)):
        H, W = (int(s) for s in sizes[i])
        if (H, W) not in renderers:
            renderers[(H, W)] = _renderer(rendering, W, H)
        r = renderers[(H, W)]
        r.scene.clear_geometry()
        if footprint > 0:
            zc = xyz.astype(np.float64) @ T[i, 2, :3] + T[i, 2, 3]
            f = 0.5 * (K[i, 0, 0] + K[i, 1, 1])
            px = np.clip(np.ceil(f * footprint / np.maximum(zc, 1e-9)), 1, 15).astype(int)
            px[zc <= 0] = 0
            groups = [(int(k), px == k) for k in np.unique(px) if k > 0]
        else:
            groups = [(point_size[i], np.ones(len(xyz), bool))]
        for k, sel in groups:
            mat = rendering.MaterialRecord()
            mat.shader = "defaultUnlit"
            mat.point_size = float(k)
            r.scene.add_geometry(f"points_{k}", _cloud(o3d, xyz[sel], colors[sel]), mat)
        # after add_geometry: near/far come from the scene bounds. Open3D/Filament pixels have
        # integer *corners* (pixel i spans [i, i + 1)); samv3d's have integer centres, so the
        # principal point moves by half a pixel (without it a point at u = 40.0 lands in column 39)
        intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[i, 0, 0], K[i, 1, 1], K[i, 0, 2] + 0.5, K[i, 1, 2] + 0.5)
        r.setup_camera(intr, T[i])
        res[f"rgb_{i}"] = np.asarray(r.render_to_image())[..., :3].astype(np.uint8)
        res[f"depth_{i}"] = np.asarray(r.render_to_depth_image(z_in_view_space=True)).astype(np.float32)
    np.savez(out, **res)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
