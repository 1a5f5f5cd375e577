"""Virtual cameras for renders: look-at poses, turntable orbits and top-down orthographic views.

Orbit and look-at views are ordinary :class:`samv3d.scene.Cameras` (pinhole), so the renderer
treats them exactly like the input frames' cameras. The top-down map is orthographic, which a
pinhole ``K`` cannot express; :class:`OrthoCamera` holds it.

Conventions: OpenCV camera-from-world (x right, y down, z forward); integer pixel centres;
sizes (H, W); metres. "Up" is a world direction; :func:`estimate_up` takes it from the input
cameras (people hold cameras upright), falling back to the world -y of VGGT/OpenCV scenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from samv3d.scene import Cameras, check_shape, intrinsics_from_fov
from samv3d.scene import look_at as _look_at

__all__ = [
    "look_at",
    "intrinsics_from_fov",
    "estimate_up",
    "scene_bounds",
    "orbit_cameras",
    "fit_radius",
    "OrthoCamera",
    "topdown_camera",
]


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"{what} must be a finite non-zero vector, got {v.tolist()}")
    return v / n


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-from-world 4x4 of a camera at ``eye`` looking at ``target``.

    Parameters
    ----------
    eye, target : (3,) float, world coordinates
    up : (3,) float, world direction that appears up in the image (image -y)

    Returns
    -------
    (4, 4) float64 OpenCV camera-from-world (z forward towards ``target``, y down).

    Conventions: OpenCV camera-from-world (:func:`samv3d.scene.look_at`), except that a nearly
    parallel ``up`` is replaced by a perpendicular one instead of raising (top-down views).
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    check_shape("eye", eye, (3,))
    check_shape("target", target, (3,))
    z = _unit(target - eye, "target - eye")
    up = _unit(up, "up")
    if abs(float(np.dot(up, z))) > 0.999:
        # looking straight along up: pick any perpendicular direction as "up"
        alt = np.eye(3)[int(np.argmin(np.abs(z)))]
        up = _unit(alt - np.dot(alt, z) * z, "up")
    return _look_at(eye, target, up)


def estimate_up(cameras: Cameras | None) -> np.ndarray:
    """World "up" direction: the mean of the cameras' image-up axes (world ``-y`` without cameras).

    Conventions: OpenCV cameras, image up = camera ``-y``; returns a (3,) unit vector.
    """
    if cameras is None or len(cameras) == 0:
        return np.array([0.0, -1.0, 0.0])
    ups = -cameras.cam_from_world[:, 1, :3]  # camera -y axis in world = -(row 1 of R)
    m = ups.mean(axis=0)
    n = np.linalg.norm(m)
    if n < 0.3:  # cameras disagree (e.g. rolled hand-held scans): trust the first one
        return _unit(ups[0], "up")
    return m / n


def scene_bounds(xyz: np.ndarray, quantile: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Robust axis-aligned bounds ``(lo, hi)`` of points (ignores the outer ``quantile`` tails).

    Conventions: (M, 3) world points; non-finite points ignored.
    """
    P = np.asarray(xyz)
    if P.dtype not in (np.float32, np.float64):
        P = P.astype(np.float64)
    check_shape("xyz", P, (None, 3))
    # finite in float32 is finite in float64: the points are selected (and sampled) first and
    # only those converted, the same values as converting all of them first
    fin = np.all(np.isfinite(P), axis=1)
    if not fin.all():
        P = P[fin]
    if len(P) == 0:
        raise ValueError("scene_bounds: no finite points")
    if len(P) > 200_000:  # quantiles of a sample are plenty for framing
        P = P[np.random.default_rng(0).choice(len(P), 200_000, replace=False)]
    P = np.asarray(P, dtype=np.float64)
    lo = np.quantile(P, quantile, axis=0)
    hi = np.quantile(P, 1 - quantile, axis=0)
    return lo, hi


def orbit_cameras(
    center,
    radius: float,
    n_views: int = 8,
    size: tuple[int, int] = (480, 640),
    elevation_deg: float = 30.0,
    fov_deg: float = 60.0,
    up=(0.0, 0.0, 1.0),
    start_deg: float = 0.0,
) -> Cameras:
    """``n_views`` turntable cameras on a circle around ``center``, all looking at it.

    Parameters
    ----------
    center : (3,) world point the cameras look at
    radius : distance of every camera from ``center``
    n_views : number of views, evenly spaced in azimuth starting at ``start_deg``
    size : (H, W) image size
    elevation_deg : angle above the plane perpendicular to ``up``
    up : world up direction (see :func:`estimate_up`)

    Returns
    -------
    Cameras with ``n_views`` entries.

    Conventions: OpenCV camera-from-world; azimuth turns counter-clockwise about ``up``.
    """
    center = np.asarray(center, dtype=np.float64)
    check_shape("center", center, (3,))
    if n_views < 1:
        raise ValueError(f"n_views must be >= 1, got {n_views}")
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    up = _unit(up, "up")
    # a basis (a, b) of the plane perpendicular to up
    a = np.eye(3)[int(np.argmin(np.abs(up)))]
    a = _unit(a - np.dot(a, up) * up, "a")
    b = np.cross(up, a)
    el = np.radians(elevation_deg)
    K = intrinsics_from_fov(size, fov_deg)
    Ts = []
    for i in range(n_views):
        az = np.radians(start_deg) + 2 * np.pi * i / n_views
        d = np.cos(el) * (np.cos(az) * a + np.sin(az) * b) + np.sin(el) * up
        Ts.append(look_at(center + radius * d, center, up))
    return Cameras(np.repeat(K[None], n_views, 0), np.stack(Ts), np.tile(np.asarray(size, np.int64), (n_views, 1)))


def fit_radius(lo, hi, fov_deg: float, size: tuple[int, int], margin: float = 1.1) -> float:
    """Distance at which a sphere around the box ``[lo, hi]`` fills the narrower field of view."""
    half = 0.5 * np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float))
    H, W = size
    fov_x = np.radians(fov_deg)
    fov_y = 2 * np.arctan(np.tan(fov_x / 2) * H / W)
    fov = min(fov_x, fov_y)
    return float(max(half, 1e-6) * margin / np.sin(fov / 2))


@dataclass
class OrthoCamera:
    """An orthographic camera: ``u = scale * x_cam + cx``, ``v = scale * y_cam + cy``.

    Attributes
    ----------
    cam_from_world : (4, 4) float64 OpenCV camera-from-world (z = viewing direction)
    scale : float, pixels per metre
    cx, cy : float, pixel of the camera-frame origin's projection
    size : (H, W)

    Conventions: integer pixel centres; "depth" is camera z (larger = farther).
    """

    cam_from_world: np.ndarray
    scale: float
    cx: float
    cy: float
    size: tuple[int, int]

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(uv (M, 2) float64, z (M,) float64) of world points ``(M, 3)``.

        Conventions: OpenCV camera-from-world; ``u = scale * x_cam + cx``, ``v = scale * y_cam +
        cy`` (integer uv = pixel centres); ``z`` is camera z (larger = farther).
        """
        P = np.asarray(points_world, dtype=np.float64)
        check_shape("points_world", P, (None, 3))
        T = np.asarray(self.cam_from_world, dtype=np.float64)
        pc = P @ T[:3, :3].T + T[:3, 3]
        uv = np.stack([self.scale * pc[:, 0] + self.cx, self.scale * pc[:, 1] + self.cy], axis=1)
        return uv, pc[:, 2]


def topdown_camera(lo, hi, up, size: int | tuple[int, int] = 800, margin: float = 0.05) -> OrthoCamera:
    """Orthographic camera looking down ``-up`` that frames the box ``[lo, hi]``.

    ``size`` is the longer image side (int; the other side follows the box's aspect ratio) or an
    explicit (H, W). The camera sits above the box, so depth grows downwards from the top.

    Conventions: OpenCV camera axes; image up = the ground-plane world axis along which the box is
    shorter (landscape maps).
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    check_shape("lo", lo, (3,))
    check_shape("hi", hi, (3,))
    check_shape("up", np.asarray(up), (3,))
    up = _unit(up, "up")
    center = 0.5 * (lo + hi)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    ext_up = float(np.ptp(corners @ up))
    eye = center + up * (ext_up + 1.0)
    # image "up" = one of the two world axes most perpendicular to ``up`` (projected into the
    # ground plane): the one along which the box is shorter, so the map is landscape
    axes = np.eye(3)[[2, 0, 1]]
    two = np.argsort(np.abs(axes @ up), kind="stable")[:2]
    cand = [_unit(axes[i] - np.dot(axes[i], up) * up, "image up") for i in two]
    ext = [float(np.ptp(corners @ c)) for c in cand]
    a = cand[1] if ext[1] < ext[0] - 1e-12 else cand[0]
    T = look_at(eye, center, up=a)
    pc = corners @ T[:3, :3].T + T[:3, 3]
    ext_x = float(np.ptp(pc[:, 0])) or 1e-3
    ext_y = float(np.ptp(pc[:, 1])) or 1e-3
    ex, ey = ext_x * (1 + 2 * margin), ext_y * (1 + 2 * margin)
    if isinstance(size, (int, np.integer)):
        long_side = int(size)
        scale = (long_side - 1) / max(ex, ey)
        if ex >= ey:
            W, H = long_side, max(16, int(np.ceil(scale * ey - 1e-9)) + 1)
        else:
            H, W = long_side, max(16, int(np.ceil(scale * ex - 1e-9)) + 1)
    else:
        H, W = (int(s) for s in size)
        scale = min((W - 1) / ex, (H - 1) / ey)
    mid = 0.5 * (pc.min(axis=0) + pc.max(axis=0))
    cx = (W - 1) / 2 - scale * mid[0]
    cy = (H - 1) / 2 - scale * mid[1]
    return OrthoCamera(T, float(scale), float(cx), float(cy), (H, W))
