"""Standard views of an instance map: the input frames' viewpoints, a turntable orbit, a top-down
map with object ids, and :func:`write_renders`, which writes them all as PNGs (``samv3d render``,
``samv3d map --render``).

Conventions: as :mod:`viz.render` (OpenCV cameras, integer pixel centres, sizes (H, W)).
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from samv3d.atomic import check_relpath
from samv3d.scene import Cameras
from viz.camera import OrthoCamera, estimate_up, fit_radius, orbit_cameras, scene_bounds, topdown_camera
from viz.overlay import draw_labels, place_labels
from viz.render import Render, render_instance_map, render_views

__all__ = [
    "framing_bounds",
    "orbit_for_map",
    "frame_views",
    "render_orbit",
    "render_topdown",
    "render_frames",
    "draw_labels",
    "place_labels",
    "fit_view",
    "orbit_azimuths",
    "write_renders",
    "sample_frames",
    "VIEW_SPLAT_SCALE",
    "DEFAULT_FRAME_SAMPLE",
]

log = logging.getLogger("samv3d.viz")

#: Splat enlargement for views away from the input cameras (orbit, top-down). Seen from where
#: it was captured a fused map is gap-free at 1 voxel per splat; from elsewhere its voxel shell has
#: holes (surfaces sampled sparser than the voxel grid), which 1.5 x closes without visibly
#: fattening objects. Input-frame renders keep 1.0 (they are the IoU-faithful QA views).
VIEW_SPLAT_SCALE = 1.5


def _map_up(imap) -> np.ndarray:
    return estimate_up(getattr(imap, "cameras", None))


#: an object whose robust extent is over this share of the scene's counts as structure (a wall,
#: the floor, a counter run) for framing, whatever its ``kind``: segmenters other than the
#: geometric one mark no structure
STRUCTURE_EXTENT = 0.4


def _framing_points(imap) -> np.ndarray:
    """World points the standard views frame: the objects' points, without structure (entries
    of ``kind == "structure"``, or objects spanning more than :data:`STRUCTURE_EXTENT` of the
    scene's robust diagonal: on real rooms the segmenter's leftovers of walls and floors), at
    most 200k of them; all objects when that leaves fewer than 10 points, all points when the
    map has no object."""
    xyz = np.asarray(imap.xyz)
    inst = np.asarray(imap.instance)
    obj = inst > 0
    if obj.sum() < 10:
        return xyz
    lo, hi = scene_bounds(xyz, quantile=0.002)
    diag = float(np.linalg.norm(hi - lo))
    drop = []
    for o in getattr(imap, "objects", []) or []:
        kind = getattr(o, "kind", None)
        if kind == "structure":
            drop.append(int(o.id))
        elif len(getattr(o, "points", ())) >= 10 and diag > 0:
            p = np.asarray(o.points, dtype=np.float64)
            q = np.quantile(p, [0.02, 0.98], axis=0)
            e = q[1] - q[0]
            if np.linalg.norm(e) > STRUCTURE_EXTENT * diag:
                drop.append(int(o.id))
    keep = obj & ~np.isin(inst, drop) if drop else obj
    if keep.sum() < 10:
        keep = obj
    pts = xyz[keep]
    if len(pts) > 200_000:
        pts = pts[np.random.default_rng(0).choice(len(pts), 200_000, replace=False)]
    return pts


def framing_bounds(imap, pad: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Box the standard views frame: the robust bounds of the objects (:func:`_framing_points`:
    not the structure) grown by ``pad`` of their extent on each side (so their surroundings
    show), or all points' bounds when no object exists.

    Scenes lifted from depth often hold far, sparse background (floors, walls, sky noise); framing
    on it would shrink the objects to a few pixels.
    """
    return _bounds_of(imap, _framing_points(imap), pad)


def _bounds_of(imap, pts: np.ndarray, pad: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """:func:`framing_bounds` from the framing points ``pts`` of ``imap``."""
    if len(pts) != len(imap.xyz) or np.any(np.asarray(imap.instance) > 0):
        lo, hi = scene_bounds(pts, quantile=0.002)
        ext = np.maximum(hi - lo, 1e-3)
        return lo - pad * ext, hi + pad * ext
    return scene_bounds(pts)


def _framing(imap) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """``(framing points, framing box)`` of ``imap`` (:func:`_framing_points`,
    :func:`framing_bounds`), computed once for all the standard views of one map."""
    pts = _framing_points(imap)
    return pts, _bounds_of(imap, pts)


def fit_view(cam_from_world: np.ndarray, K: np.ndarray, size: tuple[int, int], pts: np.ndarray,
             margin: float = 0.1, quantile: float = 0.001) -> np.ndarray:
    """``cam_from_world`` moved along its own axes (same orientation) so that ``pts`` (robustly:
    all but ``quantile`` on each side) fill the image up to ``margin`` of its size on the
    tighter axis, centred. Returns the new (4, 4) camera-from-world.

    Conventions: OpenCV camera-from-world, K in pixels, size (H, W).
    """
    T = np.array(cam_from_world, dtype=np.float64)
    H, W = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pc = pts @ T[:3, :3].T + T[:3, 3]
    # usable half-widths in normalised image coordinates, about the principal point
    tx = (min(cx, W - 1 - cx) - margin * W) / fx
    ty = (min(cy, H - 1 - cy) - margin * H) / fy
    # camera moved by d in its own frame: a point fits when |x + dx| <= tx (z + dz) (and so for
    # y), i.e. dz >= (x + dx) / tx - z and dz >= -(x + dx) / tx - z. With A = max(x / tx - z) and
    # B = max(-x / tx - z) the smallest dz is (A + B) / 2 at dx = tx (B - A) / 2 (exact; the
    # maxima taken as the 1 - quantile quantiles, robust to stray points)
    d = np.zeros(3)
    dz = []
    for axis, t in ((0, tx), (1, ty)):
        A = float(np.quantile(pc[:, axis] / t - pc[:, 2], 1 - quantile))
        B = float(np.quantile(-pc[:, axis] / t - pc[:, 2], 1 - quantile))
        d[axis] = t * (B - A) / 2
        dz.append((A + B) / 2)
    d[2] = max(dz)
    Z = pc[:, 2] + d[2]
    front = Z > 1e-9
    for axis in (0, 1):
        if dz[axis] < d[2] - 1e-12 and front.sum() >= 2:
            # the other axis sets the distance: centre this one at that distance (the centred
            # offset above holds only at this axis' own distance). g is increasing in the offset
            x, zz = pc[front, axis], Z[front]

            def g(o):
                lo_q, hi_q = np.quantile((x + o) / zz, [quantile, 1 - quantile])
                return float(hi_q + lo_q)

            span = float(np.ptp(x)) + float(np.max(np.abs(x))) + 1.0
            a, b = d[axis] - span, d[axis] + span
            for _ in range(50):
                mid = 0.5 * (a + b)
                a, b = (mid, b) if g(mid) < 0 else (a, mid)
            d[axis] = 0.5 * (a + b)
    # never closer than the points' near side
    z = pc[:, 2] + d[2]
    near = float(np.quantile(z, quantile))
    zc = float(np.median(z))
    if not zc > 0:
        d[2] += -zc + float(np.ptp(pc[:, 2])) + 1e-3
    elif near < 0.1 * zc:
        d[2] += 0.1 * zc - near
    T[:3, 3] += d
    return T


def orbit_azimuths(cameras: Cameras | None, up: np.ndarray, n_views: int, min_half_deg: float = 45.0,
                   margin_deg: float = 20.0) -> list[float] | None:
    """Azimuths (degrees, in :func:`viz.camera.orbit_cameras`' convention) of ``n_views`` orbit
    views on the side the input cameras saw the scene from, or None for a full turntable.

    A capture that surrounds its objects (the cameras' viewing directions, projected onto the
    ground plane, spread all around: mean resultant length < 0.3) gets the full turntable. A
    room scanned from inside sees its objects from one side only; orbit views from behind would
    show the backs of walls and counters. Its views sweep the arc the cameras cover (their 95th
    percentile deviation from the mean direction, plus ``margin_deg``, at least
    ``min_half_deg`` on each side), end to end.
    """
    if cameras is None or len(cameras) == 0 or n_views < 1:
        return None
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    # the basis of orbit_cameras' ground plane
    a = np.eye(3)[int(np.argmin(np.abs(up)))]
    a = a - np.dot(a, up) * up
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    back = -np.asarray(cameras.cam_from_world)[:, 2, :3]  # from the scene towards each camera
    x, y = back @ a, back @ b
    ok = np.hypot(x, y) > 0.2  # cameras looking straight down say nothing about the side
    if ok.sum() < 2:
        return None
    phi = np.arctan2(y[ok], x[ok])
    mean = np.mean(np.exp(1j * phi))
    if abs(mean) < 0.3:
        return None
    c = float(np.angle(mean))
    dev = np.abs(np.angle(np.exp(1j * (phi - c))))
    half = max(np.degrees(float(np.quantile(dev, 0.95))) + margin_deg, min_half_deg)
    if half >= 180.0 - 180.0 / n_views:
        return None
    if n_views == 1:
        return [float(np.degrees(c))]
    return [float(np.degrees(c) - half + 2 * half * i / (n_views - 1)) for i in range(n_views)]


def orbit_for_map(imap, n_views: int = 8, size: tuple[int, int] = (480, 640), elevation_deg: float = 30.0, fov_deg: float = 50.0,
                  framing: tuple | None = None) -> Cameras:
    """Turntable cameras framing the objects, up = :func:`viz.camera.estimate_up`.

    The views start around :func:`framing_bounds` (the bounding sphere of the box fills the
    view), all around the objects, or on the arc the input cameras saw them from
    (:func:`orbit_azimuths`: a room scanned from inside shows only the backs of its walls from
    behind); then each view is framed on the objects' points as that view sees them
    (:func:`frame_views`): a room's box is mostly empty, and its sphere would leave the objects
    small and off-centre.

    Conventions: returns OpenCV camera-from-world ``Cameras`` of image size ``size = (H, W)``
    (integer pixel centres), each seen from ``elevation_deg`` above the ground plane.
    ``framing``: :func:`_framing` of ``imap`` when the caller has it.
    """
    pts, (lo, hi) = _framing(imap) if framing is None else framing
    center = 0.5 * (lo + hi)
    radius = fit_radius(lo, hi, fov_deg, size, margin=1.0)
    up = _map_up(imap)
    az = orbit_azimuths(getattr(imap, "cameras", None), up, n_views)
    if az is None:
        cams = orbit_cameras(center, radius, n_views, size, elevation_deg, fov_deg, up=up)
    else:
        one = [orbit_cameras(center, radius, 1, size, elevation_deg, fov_deg, up=up, start_deg=a) for a in az]
        cams = Cameras(np.concatenate([c.K for c in one]), np.concatenate([c.cam_from_world for c in one]),
                       np.concatenate([c.sizes for c in one]))
    # then each view moved in (or out) and re-centred so the objects fill it: a sphere around
    # the box leaves a flat room small in a mostly black frame
    pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    pts = pts[:: max(1, len(pts) // 20_000)]  # plenty for quantiles, and quick
    if len(pts) < 10:
        return cams
    return frame_views(cams, pts)


def frame_views(cams: Cameras, points: np.ndarray, fill: float = 0.85, quantile: float = 0.001) -> Cameras:
    """Each camera moved along its own axes (orientation kept: an orbit stays an orbit) so that
    ``points`` (all but ``quantile`` on each side) fill ``fill`` of the image on the binding
    axis, centred (:func:`fit_view`, exact). Conventions: OpenCV camera-from-world; ``points``
    (M, 3) world."""
    P = np.asarray(points, dtype=np.float64)
    if len(P) < 10:
        return cams
    margin = (1.0 - fill) / 2
    T = np.stack([fit_view(cams.cam_from_world[i], cams.K[i], tuple(int(x) for x in cams.sizes[i]), P, margin, quantile)
                  for i in range(len(cams))])
    return Cameras(cams.K.copy(), T, cams.sizes.copy())


def render_orbit(
    imap, n_views: int = 8, size: tuple[int, int] = (480, 640), color: str = "instance", mode: str = "flat",
    elevation_deg: float = 30.0, **kw,
) -> list[Render]:
    """``n_views`` turntable renders around the map (see :func:`orbit_for_map`); splats are
    :data:`VIEW_SPLAT_SCALE` x the voxel footprint unless ``splat_scale`` is given."""
    framing = _framing(imap)
    cams = orbit_for_map(imap, n_views, size, elevation_deg, framing=framing)
    kw.setdefault("splat_scale", VIEW_SPLAT_SCALE)
    return list(_views(imap, cams, range(len(cams)), clip_box=framing[1], color=color, mode=mode, **kw))


def _centroids(imap) -> tuple[np.ndarray, np.ndarray]:
    """(ids (K,), centroids (K, 3)) from ``imap.objects`` (falling back to point means)."""
    ids, cents = [], []
    objs = list(getattr(imap, "objects", []) or [])
    inst = np.asarray(imap.instance)
    xyz = np.asarray(imap.xyz)
    if objs:
        for o in objs:
            c = getattr(o, "centroid", None)
            if c is None:
                sel = inst == int(o.id)
                if not sel.any():
                    continue
                c = xyz[sel].mean(axis=0)
            ids.append(int(o.id))
            cents.append(np.asarray(c, dtype=np.float64))
    else:
        for i in np.unique(inst[inst > 0]):
            ids.append(int(i))
            cents.append(xyz[inst == i].mean(axis=0))
    return np.array(ids, dtype=np.int64), np.array(cents, dtype=np.float64).reshape(-1, 3)


def render_topdown(
    imap, size: int | tuple[int, int] = 800, color: str = "instance", mode: str = "flat", labels: bool = True,
    framing: tuple | None = None, **kw
) -> tuple[Render, OrthoCamera]:
    """Orthographic top-down map of the whole scene, with object ids drawn at their centroids.

    The label text is drawn on ``rgb`` only (``ids`` stays decodable). Returns the render and the
    camera (so callers can place more marks).

    Conventions: the camera looks down the estimated world up axis (:func:`viz.camera.estimate_up`);
    ``size`` is the longer side or an explicit ``(H, W)``; ``framing``: :func:`_framing` of
    ``imap`` when the caller has it.
    """
    lo, hi = (_framing(imap) if framing is None else framing)[1]
    cam = topdown_camera(lo, hi, _map_up(imap), size=size)
    kw.setdefault("splat_scale", VIEW_SPLAT_SCALE)
    r = render_instance_map(imap, cam, color=color, mode=mode, **kw)
    if labels:
        ids, cents = _centroids(imap)
        if len(ids):
            uv, _ = cam.project(cents)
            # bigger objects first: when labels crowd, the small ones give way
            uid, cnt = np.unique(np.asarray(imap.instance), return_counts=True)
            pos = np.clip(np.searchsorted(uid, ids), 0, len(uid) - 1)
            npts = np.where(uid[pos] == ids, cnt[pos], 0)
            r = Render(draw_labels(r.rgb, uv, [str(i) for i in ids], priority=npts), r.ids, r.depth)
    return r, cam


def render_frames(imap, color: str = "instance", mode: str = "flat", frames: Sequence[int] | None = None, **kw) -> list[Render]:
    """Renders from the map's own input cameras, each at its frame's resolution."""
    cams = getattr(imap, "cameras", None)
    if cams is None:
        raise ValueError("the instance map has no cameras, so there are no input viewpoints to render")
    idx = range(len(cams)) if frames is None else frames
    return [render_instance_map(imap, cams, i, color=color, mode=mode, **kw) for i in idx]


def _frame_stems(imap) -> list[str]:
    """The output names of the input frames' renders: the frame names the map carries, as they
    are (they are already image stems; re-deriving ``Path(name).stem`` would cut timestamp names
    such as ``1305031790.645155`` to ``1305031790`` and make every frame overwrite the last),
    or ``000000``... when the map has none."""
    names = [str(nm) for nm in (getattr(imap, "frame_names", None) or [])]
    n = len(imap.cameras)
    if len(names) != n or len(set(names)) != n:
        names = [f"{i:06d}" for i in range(n)]
    return [check_relpath(nm, "frame name") for nm in names]


class _PointSubset:
    """The points of an instance map that ``keep`` selects, with the fields the renderers read
    (those the points renderer does not read when given colours are selected on first use)."""

    def __init__(self, imap, keep: np.ndarray) -> None:
        self.keep = keep
        self._imap = imap
        self.xyz = np.asarray(imap.xyz)[keep]
        self.instance = np.asarray(imap.instance)[keep]
        self.objects = getattr(imap, "objects", [])
        self.voxel_size = getattr(imap, "voxel_size", None)
        self.cameras = getattr(imap, "cameras", None)

    @functools.cached_property
    def rgb(self) -> np.ndarray:
        return np.asarray(self._imap.rgb)[self.keep]

    @functools.cached_property
    def score(self) -> np.ndarray:
        return np.asarray(self._imap.score)[self.keep]

    @functools.cached_property
    def point_attrs(self) -> dict:
        attrs = getattr(self._imap, "point_attrs", None) or {}
        return {k: np.asarray(v)[self.keep] for k, v in attrs.items() if len(np.asarray(v)) == len(self.keep)}


def _near_keep(xyz64: np.ndarray, cam_from_world: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray | None:
    """(M,) bool: the points of ``xyz64`` (float64) not between the camera and the framed box
    (nearer than the box's nearest corner); None when none is that near."""
    lo, hi = box
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    near = float(np.min(corners @ R.T + t, axis=0)[2])
    if not near > 0:
        return None
    z = xyz64 @ R[2] + t[2]
    keep = z >= near
    return None if keep.all() else keep


def _near_clipped(imap, cam_from_world: np.ndarray, box: tuple[np.ndarray, np.ndarray]):
    """The map without the points between the camera and the framed box (nearer than the box's
    nearest corner): from outside a scanned room those are the walls and ceiling in front of the
    objects. The map itself when nothing is that near."""
    keep = _near_keep(np.asarray(imap.xyz, dtype=np.float64), cam_from_world, box)
    return imap if keep is None else _PointSubset(imap, keep)


def _views(imap, cams, frames, clip_box=None, **kw):
    """Renders of ``frames`` in order, one by one (so progress shows; a few ahead on worker
    threads, :func:`samv3d.threads.ordered_map`), or in one batch for "open3d".
    ``clip_box`` (lo, hi): leave out, per view, the points nearer than the box (points backend)."""
    if kw.get("backend") == "open3d":
        yield from render_views(imap, cams, list(frames), **kw)
        return
    from samv3d.threads import ordered_map

    clip = clip_box is not None and kw.get("backend", "points") == "points"
    # with the points' colours given, a clipped view renders the map's own arrays with a mask
    # (the same picture as the clipped map's, without copying it per view), and the clipping
    # depths come from one float64 copy of the points for all views
    masked = clip and kw.get("colors") is not None
    xyz64 = np.asarray(imap.xyz, dtype=np.float64) if masked else None

    def one(f):
        if masked:
            return render_instance_map(imap, cams, f, only=_near_keep(xyz64, cams.cam_from_world[f], clip_box), **kw)
        src = _near_clipped(imap, cams.cam_from_world[f], clip_box) if clip else imap
        return render_instance_map(src, cams, f, **kw)

    # a few views render at once on worker threads (the kernels, numpy and OpenCV release the
    # GIL), handed back in order
    yield from ordered_map(one, frames)


#: Frames rendered by default (``samv3d map``): an evenly spaced sample of at most this many.
DEFAULT_FRAME_SAMPLE = 12
#: Contact sheets tile at most this many frames (an evenly spaced sample of those rendered).
SHEET_MAX = 36


def sample_frames(n: int, k: int | None) -> list[int]:
    """At most ``k`` evenly spaced frame indices of ``n`` (first and last included; all of them
    when ``k`` is None or ``k >= n``)."""
    if k is None or k >= n:
        return list(range(n))
    if k <= 0:
        return []
    return sorted({int(i) for i in np.round(np.linspace(0, n - 1, k)).astype(np.int64)})


def _frame_list(frames, n: int) -> list[int]:
    """``frames`` of :func:`write_renders` as sorted indices: False/None none, True or "all" every
    frame, an int an evenly spaced sample of that many, else the given indices."""
    if frames is None or frames is False:
        return []
    if frames is True or frames == "all":
        return list(range(n))
    if isinstance(frames, (int, np.integer)):
        return sample_frames(n, int(frames))
    idx = sorted({int(i) for i in frames})
    bad = [i for i in idx if not 0 <= i < n]
    if bad:
        raise IndexError(f"frames {bad[:3]} out of range for {n} cameras")
    return idx


def _thumb(im: np.ndarray, width: int = 320) -> np.ndarray:
    """``im`` resized as :func:`viz.overlay.contact_sheet` does (so a sheet of thumbs is the sheet
    of the full images)."""
    import cv2

    h = max(1, int(round(im.shape[0] * width / im.shape[1])))
    return cv2.resize(im, (width, h), interpolation=cv2.INTER_AREA if im.shape[1] > width else cv2.INTER_NEAREST)


def _sheet_picks(rendered: list[int]) -> set[int]:
    return {rendered[i] for i in sample_frames(len(rendered), SHEET_MAX)}


def _write_orbit(imap, out: Path, views: int, size, gif: bool, bar, framing, pngs: "_PngWrites", **kw) -> list[Path]:
    """``orbit_000.png`` ... (and with ``gif`` ``orbit.gif``, streamed from the same renders) for
    :func:`write_renders`; ``framing`` is :func:`_framing` of ``imap``; ``kw`` goes to
    :func:`render_instance_map`."""
    from viz.image_io import save_gif

    cams = orbit_for_map(imap, views, size, framing=framing)
    vkw = {"splat_scale": VIEW_SPLAT_SCALE, **kw}
    written: list[Path] = []

    def orbit():
        for i, r in enumerate(_views(imap, cams, range(views), clip_box=framing[1], **vkw)):
            written.append(pngs.save(out / f"orbit_{i:03d}.png", r.rgb))
            bar.update(1)
            yield r.rgb

    if gif:
        written.append(save_gif(out / "orbit.gif", orbit(), fps=max(1.0, views / 4)))
    else:
        for _ in orbit():
            pass
    return written


class _PngWrites:
    """PNG files encoded and written on worker threads (pillow's zlib releases the GIL) while
    the next views render; the bytes are those of :func:`viz.image_io.save_png`. At most a few
    images wait; :meth:`finish` waits for all and raises the first failure, in the order the
    files were asked for."""

    def __init__(self, workers: int) -> None:
        from collections import deque

        self.pool = None
        self.workers = workers
        self.pending: deque = deque()
        if workers > 1:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="samv3d-png")

    def save(self, path: Path, image: np.ndarray) -> Path:
        from viz.image_io import save_png

        if self.pool is None:
            return save_png(path, image)
        while len(self.pending) >= 2 * self.workers:  # bounded memory: wait for the oldest
            self.pending.popleft().result()
        self.pending.append(self.pool.submit(save_png, path, image))
        return Path(path)

    def finish(self) -> None:
        """Wait for every file; the first failure (in order) raises."""
        while self.pending:
            self.pending.popleft().result()

    def close(self) -> None:
        """Drop the files not started yet, wait for those being written."""
        for f in self.pending:
            f.cancel()
        self.pending.clear()
        if self.pool is not None:
            self.pool.shutdown(wait=True)


def _write_frames(imap, out: Path, todo, frame_idx, over_idx, photos, backend: str, color: str, mode: str, kw: dict,
                  pngs: _PngWrites, bar) -> list[Path]:
    """``frames/``, ``overlays/`` and their contact sheets for :func:`write_renders`."""
    from samv3d.threads import ordered_map
    from viz.overlay import contact_sheet, overlay_labels, reprojection_overlay

    written: list[Path] = []
    stems = _frame_stems(imap)
    names = list(getattr(imap, "frame_names", None) or stems)
    if callable(photos):
        def get_photo(nm, st):
            return photos(nm)
    else:
        def get_photo(nm, st):
            return photos.get(nm, photos.get(st))
    want_f, want_o = set(frame_idx), set(over_idx)
    sheet_f, sheet_o = _sheet_picks(frame_idx), _sheet_picks(over_idx)
    f_thumbs, f_names, o_thumbs, o_names = [], [], [], []
    # ids of a frame render are the overlay's (not with open3d's colours other than ids)
    ids_ok = backend != "open3d" or color == "instance"
    okw = {k: v for k, v in kw.items() if k != "colors"}
    # open3d renders the frames in one batch (its own process): those come in order from
    # one generator, on this thread; the points backend renders each frame (and builds its
    # overlay) on a worker thread, a few frames ahead, handed back in order
    batch = backend == "open3d"
    renders = _views(imap, imap.cameras, (f for f in todo if f in want_f), color=color, mode=mode, **kw) if batch else None

    def frame_work(i):
        r = None
        if i in want_f:
            r = next(renders) if batch else render_instance_map(imap, imap.cameras, i, color=color, mode=mode, **kw)
        over = None
        if i in want_o:
            nm = names[i] if i < len(names) else stems[i]
            photo = get_photo(nm, stems[i])
            if photo is not None:
                if r is not None and ids_ok and tuple(photo.shape[:2]) == tuple(r.ids.shape):
                    over = overlay_labels(photo, r.ids, 0.5)
                else:
                    over, _ = reprojection_overlay(imap, i, photo, **okw)
        return i, r, over

    for i, r, over in ordered_map(frame_work, todo, 1 if batch else None):
        if r is not None:
            written.append(pngs.save(out / "frames" / f"{stems[i]}.png", r.rgb))
            if i in sheet_f:
                f_thumbs.append(_thumb(r.rgb))
                f_names.append(stems[i])
        if over is not None:
            written.append(pngs.save(out / "overlays" / f"{stems[i]}.png", over))
            if i in sheet_o:
                o_thumbs.append(_thumb(over))
                o_names.append(stems[i])
        bar.update(1)
    if f_thumbs:
        written.append(pngs.save(out / "frames_sheet.png", contact_sheet(f_thumbs, f_names)))
    if o_thumbs:
        written.append(pngs.save(out / "overlays_sheet.png", contact_sheet(o_thumbs, o_names)))
    elif over_idx:
        log.warning("no photo matched the map's frame names %s...: no overlays written", names[:3])
    return written


class RendersStopped(Exception):
    """:func:`write_renders` was stopped (its ``stop`` event set) before it finished."""


class _Stoppable:
    """A progress bar whose ``update`` raises :class:`RendersStopped` once ``stop`` is set: every
    view of :func:`write_renders` passes there when it is done."""

    def __init__(self, bar, stop) -> None:
        self.bar, self.stop = bar, stop

    def update(self, n: int = 1) -> None:
        if self.stop.is_set():
            raise RendersStopped("renders stopped")
        self.bar.update(n)

    def close(self) -> None:
        self.bar.close()


def write_renders(
    imap,
    out_dir: str | Path,
    views: int = 8,
    frames: bool | int | str | Sequence[int] = False,
    topdown: bool = False,
    color: str = "instance",
    shaded: bool = False,
    size: tuple[int, int] = (480, 640),
    gif: bool = False,
    progress: bool = True,
    photos=None,
    stop=None,
    **kw,
) -> list[Path]:
    """Write PNG renders of an instance map into ``out_dir``; returns the written paths.

    - ``orbit_000.png`` ... (``views`` turntable views at ``size`` (H, W)), plus ``orbit.gif``
      with ``gif=True`` (streamed: one view in memory at a time);
    - ``topdown.png`` with ``topdown=True`` (object ids at centroids);
    - ``frames/<image stem>.png``: the map from input frames' viewpoints, at their resolution;
      ``frames`` is True or "all" (every frame), an int N (an evenly spaced sample of at most N,
      :func:`sample_frames`) or a list of frame indices; plus ``frames_sheet.png`` (a contact
      sheet of at most :data:`SHEET_MAX` of them);
    - ``overlays/<image stem>.png`` and ``overlays_sheet.png`` with ``photos`` (``{frame name:
      (H, W, 3) uint8 photo}``, or a callable ``name -> photo or None`` so that photos are read
      one at a time): the reprojection overlay, the fused instances rendered from each photo's
      own camera and laid over it, for the frames ``frames`` selects (every frame when
      ``frames`` is False); frames without a photo are skipped. An overlay is built from the
      frame's render when both are made (same ids), not rendered again.

    Views are rendered a few at a time on worker threads and their PNGs encoded on others
    (:func:`samv3d.threads.n_threads`; the files do not depend on the number): memory holds a
    few renders (plus sheet thumbnails), whatever the number of frames. Point colours are
    computed once for all views. Every file is written atomically. ``stop``: a
    ``threading.Event``; once it is set the next finished view raises :class:`RendersStopped`
    (a caller rendering on a thread of its own stops it so). ``kw`` goes to
    :func:`viz.render.render_instance_map` (``backend``, ``point_size``, ``meshes``, ``scores``).
    """
    from tqdm import tqdm

    from samv3d.threads import n_threads
    from viz.render import point_colors

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mode = "shaded" if shaded else "flat"
    written: list[Path] = []
    n_cams = len(imap.cameras) if getattr(imap, "cameras", None) is not None else 0
    frame_idx = _frame_list(frames, n_cams)
    over_idx = (list(range(n_cams)) if frames is None or frames is False else frame_idx) if photos else []
    todo = sorted(set(frame_idx) | set(over_idx))
    n_total = views + (1 if topdown else 0) + len(todo)
    backend = kw.get("backend", "points")
    if backend == "points" and "colors" not in kw:
        kw["colors"] = point_colors(imap, color, kw.get("scores"))  # the palette, once
    framing = _framing(imap) if views > 0 or topdown else None  # once for the orbit and the top-down view
    bar = tqdm(total=n_total, desc="render", unit="view", disable=not progress)
    if stop is not None:
        bar = _Stoppable(bar, stop)
    pngs = _PngWrites(n_threads())
    try:
        if views > 0:
            written += _write_orbit(imap, out, views, size, gif, bar, framing, pngs, color=color, mode=mode, **kw)
        if topdown:
            r, _ = render_topdown(imap, size=max(size), color=color, mode=mode, framing=framing, **kw)
            written.append(pngs.save(out / "topdown.png", r.rgb))
            bar.update(1)
        if todo:
            written += _write_frames(imap, out, todo, frame_idx, over_idx, photos, backend, color, mode, kw, pngs, bar)
        pngs.finish()
    finally:
        pngs.close()
        bar.close()
    return written
