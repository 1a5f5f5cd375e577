"""3D consistency checks of multi-view masks against the fused instance map.

Masks that claim to be one object across views must agree with the geometry and with each other.
For every (object, frame) this module compares the object's 2D mask ``M`` with the object's
**projection** ``P`` into that frame and gives a verdict:

- ``P`` is the fused map rendered into the frame with a z-buffer against the frame's own depth:
  each valid depth pixel is lifted to 3D and takes the label of the nearest fused map point
  within ``match_voxels`` voxels. The frame's depth is the z-buffer: an occluded part of an
  object is never the surface a pixel sees, so it never counts.
- **reprojection agreement**: IoU, precision ``|M & P| / |M|`` and recall ``|M & P| / |P|``;
- **swap**: the mask overlaps another object's projection much better than its own
  (``IoU(M, P_other) >= swap_min_iou`` and ``>= IoU(M, P) + swap_margin``), or two objects'
  masks in one frame point at each other (mutual, each IoU at least ``swap_min_iou / 2``);
- **miss**: the object is visible by geometry (``|P| >= min_visible_px``, and at least
  ``min_visible_fraction`` of the image) but its mask is empty or tiny (``|M| < miss_ratio |P|``);
- **leak**: more than ``leak_fraction`` of the mask's pixels (and at least ``min_leak_px``) lift
  to points farther than ``leak_voxels`` voxels from every point lifted from the object's masks
  in the *other* frames (no other view supports them; the fused object is not the reference,
  because fusion may have absorbed part of the leak);
- otherwise **ok**.

Verdicts are tested in the order swap, miss, leak. An object's consistency score is the share of
its checked frames (frames where it is masked or visible) whose verdict is ok.

**Structure** (map entries of ``kind == "structure"``: floor, walls, table tops) is not checked:
a floor seen in part by every view has no single extent the views could agree on (each view's
floor mask reaches beyond what the others saw, and would read as a leak in every frame), and
it has no identity to swap. Structure is no swap partner of an object either. The report lists
the structure entries apart (``ConsistencyReport.structure``, ``consistency.json``
``"structure"``), and :func:`repair_tracks` never touches their masks.

``repair_tracks`` removes leaked pixels and re-projects (or drops) swapped and missed masks, so
the masks can be fused again.

Cost: every frame touches only what it sees. The map and each object's mask support are
bucketed once in hashed grids (:class:`mapping.neighbors.RadiusGrid`), so a frame's pixels
look only at map points and support voxels within a few voxels of them; each object's support is
one packed-key set with a per-voxel frame count ("the other views" = count minus this frame's
own), merged frame by frame, so memory is bounded by the map, not the sequence. Repairs test a
point only against frames whose view frustum holds it.

Conventions: OpenCV camera-from-world cameras, z-depth (0/non-finite invalid), integer pixel
centres; distances in map voxels.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from samv3d.scene import Geometry, Tracks

__all__ = [
    "ConsistencyConfig",
    "ConsistencyReport",
    "check_consistency",
    "repair_tracks",
    "projection_labels",
    "object_track_index",
]

VERDICTS = ("ok", "leak", "miss", "swap")


@dataclass(frozen=True)
class ConsistencyConfig:
    """Thresholds of the consistency checks (all named, all with defaults).

    Attributes
    ----------
    match_voxels : float
        A lifted pixel takes the label of the nearest map point within this many voxels.
    leak_voxels : float
        Mask pixels lifting farther than this from the object's masks in the other frames leak.
    leak_fraction : float
        Verdict "leak" when more than this share of the mask's pixels leak ...
    min_leak_px : int
        ... and at least this many.
    min_visible_px : int
        An object is "visible" in a frame when its projection has at least this many pixels ...
    min_visible_fraction : float
        ... and covers at least this share of the image.
    miss_ratio : float
        Verdict "miss" when the visible object's mask is smaller than ``miss_ratio * |P|``.
    swap_min_iou : float
        Verdict "swap" needs IoU(mask, other object's projection) at least this ...
    swap_margin : float
        ... and at least this much above IoU(mask, own projection).
    repair_voxels : float
        Depth tolerance (voxels, +1 % of z) of the other-view test used by repairs.
    """

    match_voxels: float = 1.5
    leak_voxels: float = 3.0
    leak_fraction: float = 0.10
    min_leak_px: int = 20
    min_visible_px: int = 50
    min_visible_fraction: float = 0.002
    miss_ratio: float = 0.2
    swap_min_iou: float = 0.3
    swap_margin: float = 0.2
    repair_voxels: float = 2.0

    @classmethod
    def from_dict(cls, d: Mapping) -> "ConsistencyConfig":
        """Build from a dict; unknown keys raise ``ValueError`` naming them."""
        from samv3d.config import config_from_dict

        return config_from_dict(cls, d, "consistency options")


@dataclass
class ConsistencyReport:
    """Result of :func:`check_consistency`.

    ``objects``: list of ``{"id", "source_id", "track", "score", "frames": [{"frame", "verdict",
    "iou", "precision", "recall", "mask_px", "visible_px", "leak_px", "leak_fraction",
    "swap_with", "swap_iou"}]}``, the entries of ``kind == "object"``; ``structure``: list of
    ``{"id", "source_id", "track", "role"}``, the structure entries, which are not checked
    (see the module docstring).
    """

    objects: list[dict]
    config: dict
    frame_names: list[str] | None = None
    summary: dict = field(default_factory=dict)
    structure: list[dict] = field(default_factory=list)

    def verdict(self, obj_id: int, frame: int) -> str | None:
        for o in self.objects:
            if o["id"] == obj_id:
                for fr in o["frames"]:
                    if fr["frame"] == frame:
                        return fr["verdict"]
        return None

    def flagged(self) -> list[tuple[int, int, str]]:
        """(object id, frame, verdict) of every (object, frame) whose verdict is not ok."""
        return [(o["id"], f["frame"], f["verdict"]) for o in self.objects for f in o["frames"] if f["verdict"] != "ok"]

    def to_json(self) -> dict:
        doc = {
            "schema_version": 1,
            "verdicts": list(VERDICTS),
            "config": self.config,
            "frame_names": self.frame_names,
            "summary": self.summary,
            "objects": self.objects,
        }
        if self.structure:  # (a map without structure writes the same file as before)
            doc["structure"] = self.structure
        return doc

    def save(self, path: str | Path) -> None:
        from samv3d.atomic import atomic_path

        with atomic_path(Path(path)) as tmp:
            tmp.write_text(json.dumps(self.to_json(), indent=1))

    def table(self, max_rows: int = 30) -> str:
        """A short fixed-width table: one row per object (id, score, counts per verdict)."""
        lines = [f"{'object':>6} {'source':>6} {'score':>5} {'ok':>3} {'leak':>4} {'miss':>4} {'swap':>4}  flagged frames"]
        for o in self.objects[:max_rows]:
            c = {v: 0 for v in VERDICTS}
            bad = []
            for f in o["frames"]:
                c[f["verdict"]] += 1
                if f["verdict"] != "ok":
                    bad.append(f"{f['frame']}:{f['verdict']}")
            src = "-" if o["source_id"] is None else str(o["source_id"])
            lines.append(
                f"{o['id']:>6} {src:>6} {o['score']:>5.2f} {c['ok']:>3} {c['leak']:>4} {c['miss']:>4} {c['swap']:>4}  {' '.join(bad[:8])}"
            )
        if len(self.objects) > max_rows:
            lines.append(f"... {len(self.objects) - max_rows} more objects")
        if self.structure:
            lines.append(f"structure (not checked): {len(self.structure)} entries, ids "
                         + " ".join(str(o["id"]) for o in self.structure[:12]) + (" ..." if len(self.structure) > 12 else ""))
        return "\n".join(lines)


def object_track_index(imap, tracks: Tracks) -> dict[int, int]:
    """Map each map object id to the index of the track holding its masks.

    Uses the object's ``source_id`` (the input mask id) when it names a track, else the object
    id itself. Objects without a matching track are left out.
    """
    out = {}
    for ob in imap.objects:
        for cand in (getattr(ob, "source_id", None), ob.id):
            if cand is None:
                continue
            hit = np.nonzero(tracks.ids == int(cand))[0]
            if len(hit):
                out[int(ob.id)] = int(hit[0])
                break
    return out


def _map_grid(imap, radius: float, labelled_only: bool = False):
    """(RadiusGrid over the map's points (or its labelled points), their labels (int64))."""
    from mapping.neighbors import RadiusGrid

    xyz = np.asarray(imap.xyz, dtype=np.float64)
    inst = np.asarray(imap.instance)
    if labelled_only:
        sel = inst > 0
        xyz, inst = xyz[sel], inst[sel]
    # the labels as int64, the type the nearest-label lookup takes (so no frame converts them)
    return RadiusGrid(xyz, radius), np.asarray(inst, dtype=np.int64)


def _nearest_labels(points: np.ndarray, grid, labels: np.ndarray) -> np.ndarray:
    """(H, W) int32 label of the nearest grid point within the grid's radius of each (H, W, 3)
    point (0 where the point is NaN, nothing is that near, or the nearest label is negative)."""
    H, W = points.shape[:2]
    return grid.nearest_label(points.reshape(-1, 3), labels).astype(np.int32).reshape(H, W)


def projection_labels(imap, geometry: Geometry, frame: int, match_voxels: float = 1.5, tree=None) -> tuple[np.ndarray, np.ndarray]:
    """Render the fused map into ``frame`` with the frame's depth as z-buffer.

    Each valid depth pixel is lifted to 3D and takes the label of the nearest map point within
    ``match_voxels`` voxels (``tree``: a ``(RadiusGrid, labels)`` pair from an earlier call, reused
    across frames; only map points near the frame's own surface are looked at).

    Returns
    -------
    labels : (H, W) int32, the map object id seen at each pixel (0 = none / unassigned / no depth)
    points : (H, W, 3) float64, the pixels' lifted world points (NaN where depth is invalid)

    Conventions: see module docstring.
    """
    from mapping.consistency_kernels import lift_frame

    pw = lift_frame(geometry.cameras, geometry.depth[frame], frame)
    if tree is None:
        tree = _map_grid(imap, match_voxels * float(imap.voxel_size))
    grid, labels = tree
    return _nearest_labels(pw, grid, labels), pw


class _MaskSupport:
    """Per object, the voxels its masks lift into, with per-voxel frame counts.

    Each object keeps one sorted packed-key set (``mapping.instance_map.voxel_keys`` packing)
    with, per voxel, the number of frames whose mask lifts into it and (where that count is 1)
    the one frame. "What do the other views say" about a mask of frame ``f``: the voxels whose
    count minus ``f``'s own is positive. Frames are merged in batches, so memory stays bounded
    by the objects' surfaces, not the sequence length.
    """

    def __init__(self, voxel: float) -> None:
        self.voxel = float(voxel)
        self.keys: dict[int, np.ndarray] = {}
        self.count: dict[int, np.ndarray] = {}
        self.only: dict[int, np.ndarray] = {}
        self._pending: dict[int, list[tuple[np.ndarray, int]]] = {}
        self._pending_n: dict[int, int] = {}
        self._grids: dict = {}
        self._frames: dict[int, int | None] = {}

    def add(self, oid: int, frame: int, keys: np.ndarray) -> None:
        """Add one frame's unique voxel keys of object ``oid``."""
        self._pending.setdefault(oid, []).append((keys, int(frame)))
        n = self._pending_n.get(oid, 0) + len(keys)
        self._pending_n[oid] = n
        if n > max(100_000, 2 * len(self.keys.get(oid, ()))):
            self._merge(oid)

    def _merge(self, oid: int) -> None:
        pend = self._pending.pop(oid, [])
        self._pending_n.pop(oid, None)
        if not pend:
            return
        ks = [self.keys.get(oid, np.zeros(0, np.int64))] + [k for k, _ in pend]
        cs = [self.count.get(oid, np.zeros(0, np.int64))] + [np.ones(len(k), np.int64) for k, _ in pend]
        fs = [self.only.get(oid, np.zeros(0, np.int64))] + [np.full(len(k), f, np.int64) for k, f in pend]
        k = np.concatenate(ks)
        c = np.concatenate(cs)
        f = np.concatenate(fs)
        uk, first, inv = np.unique(k, return_index=True, return_inverse=True)
        self.keys[oid] = uk
        self.count[oid] = np.bincount(inv, weights=c, minlength=len(uk)).astype(np.int64)
        self.only[oid] = f[first]

    def finish(self) -> None:
        for oid in list(self._pending):
            self._merge(oid)
        # per object, the frames whose masks it has: -1 (two or more frames), the one frame, or
        # None (no voxel), for has_other
        self._frames = {}
        for oid, c in self.count.items():
            if not len(c):
                self._frames[oid] = None
            elif np.any(c >= 2):
                self._frames[oid] = -1
            else:
                o = self.only[oid]
                self._frames[oid] = int(o[0]) if np.all(o == o[0]) else -1

    def has_other(self, oid: int, frame: int) -> bool:
        """Whether a frame other than ``frame`` masks ``oid`` (with valid depth)."""
        fr = self._frames.get(oid)
        return fr is not None and (fr == -1 or fr != int(frame))

    def supported(self, oid: int, frame: int, points: np.ndarray, radius: float) -> np.ndarray:
        """(M,) bool: the point lies closer than ``radius`` to the centre of a voxel that a
        frame other than ``frame`` masks as ``oid``."""
        from mapping.neighbors import RadiusGrid

        g = self._grids.get(oid)
        if g is None or g.radius != radius:
            centres = (_unpack(self.keys[oid]) + 0.5) * self.voxel
            g = self._grids[oid] = RadiusGrid(centres, radius, self.count[oid], self.only[oid])
        return g.any_other(points, frame)


_OFF = 1 << 20


def _pack(g: np.ndarray) -> np.ndarray:
    g = g + _OFF
    if len(g) and (g.min() < 0 or g.max() >= (1 << 21)):
        raise ValueError("consistency: points span more than 2^21 voxels per axis; use a larger voxel size")
    return (g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2]


def _unpack(keys: np.ndarray) -> np.ndarray:
    m = (1 << 21) - 1
    return np.stack([(keys >> 42) & m, (keys >> 21) & m, keys & m], axis=1) - _OFF


def _frame_index(tracks: Tracks) -> dict[int, list[int]]:
    """frame -> sorted track indices with a mask there (one pass over the stored crops)."""
    out: dict[int, list[int]] = {}
    for k, f, *_ in tracks.items():
        out.setdefault(int(f), []).append(int(k))
    return out


def _mask_support(geometry: Geometry, tracks: Tracks, obj_track: Mapping[int, int], voxel: float, by_frame=None) -> _MaskSupport:
    from mapping.consistency_kernels import crop_voxel_keys, lift_frame

    sup = _MaskSupport(voxel)
    track_obj = {k: oid for oid, k in obj_track.items()}
    by_frame = _frame_index(tracks) if by_frame is None else by_frame
    for f in range(len(geometry)):
        ks = [k for k in by_frame.get(f, []) if k in track_obj]
        if not ks:
            continue
        pw = lift_frame(geometry.cameras, geometry.depth[f], f)
        for k in ks:
            y0, x0, c = tracks.crop(k, f)
            keys = crop_voxel_keys(pw, y0, x0, c, voxel)
            if len(keys):
                sup.add(track_obj[k], f, keys)
    sup.finish()
    return sup


def _frustum_frames(geometry: Geometry, points: np.ndarray, skip: int) -> list[int]:
    """Frames (but ``skip``) whose view frustum may hold one of ``points`` (M, 3): the points'
    box is not wholly behind the camera or beyond one side of the image. Conservative (never
    leaves out a frame that sees a point)."""
    P = points[np.all(np.isfinite(points), axis=1)]
    if not len(P):
        return []
    lo, hi = P.min(axis=0), P.max(axis=0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cams = geometry.cameras
    T = cams.cam_from_world  # (N, 4, 4)
    pc = np.einsum("nij,cj->nci", T[:, :3, :3], corners) + T[:, None, :3, 3]  # (N, 8, 3)
    K = cams.K
    z = pc[..., 2]
    # image-plane bounds as half-spaces: u >= -0.5, u <= W - 0.5, likewise v (pinhole, skew kept)
    x, y = pc[..., 0], pc[..., 1]
    fx, s, cx = K[:, 0, 0, None], K[:, 0, 1, None], K[:, 0, 2, None]
    fy, cy = K[:, 1, 1, None], K[:, 1, 2, None]
    H = cams.sizes[:, 0, None].astype(np.float64)
    W = cams.sizes[:, 1, None].astype(np.float64)
    uz = fx * x + s * y + cx * z  # u * z
    vz = fy * y + cy * z
    out_side = (
        np.all(z <= 0, axis=1)
        | np.all(uz < -0.5 * z - 1e-9, axis=1) | np.all(uz > (W - 0.5) * z + 1e-9, axis=1)
        | np.all(vz < -0.5 * z - 1e-9, axis=1) | np.all(vz > (H - 0.5) * z + 1e-9, axis=1)
    )
    return [int(g) for g in np.flatnonzero(~out_side) if g != skip]


def _other_view_votes(
    points: np.ndarray, geometry: Geometry, tracks: Tracks, k: int, frame: int, tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """How many other frames see each world point inside / outside track ``k``'s mask.

    A frame "sees" a point when the point projects inside it with a z-depth within ``tol``
    (+1 % of z) of that frame's depth there (so occluded points are not counted). Only frames
    whose frustum may hold the points are looked at.

    Returns (agree, disagree), each (M,) int.
    """
    agree = np.zeros(len(points), np.int64)
    disagree = np.zeros(len(points), np.int64)
    for g in _frustum_frames(geometry, points, frame):
        uv, z = geometry.cameras.project(points, g)
        H, W = (int(x) for x in geometry.cameras.sizes[g])
        with np.errstate(invalid="ignore"):
            u = np.rint(uv[:, 0])
            v = np.rint(uv[:, 1])
            inb = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        idx = np.nonzero(inb)[0]
        uu, vv = u[idx].astype(np.int64), v[idx].astype(np.int64)
        d = geometry.depth[g][vv, uu]
        seen = np.isfinite(d) & (d > 0) & (np.abs(d - z[idx]) < tol + 0.01 * z[idx])
        idx, uu, vv = idx[seen], uu[seen], vv[seen]
        inside = tracks.mask(k, g)[vv, uu]
        agree[idx[inside]] += 1
        disagree[idx[~inside]] += 1
    return agree, disagree


def _grabcut_refine(image: np.ndarray, seed: np.ndarray, margin: int = 8, iterations: int = 3) -> np.ndarray:
    """Refine a seed mask on an RGB image with GrabCut (OpenCV), inside the seed's grown box.

    The eroded seed is sure foreground, the seed probable foreground, a ring of ``margin`` px
    around it probable background, everything else sure background.
    """
    import cv2

    H, W = seed.shape
    if image.shape[:2] != (H, W):
        image = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA)
    ys, xs = np.nonzero(seed)
    y0, y1 = max(0, ys.min() - 2 * margin), min(H, ys.max() + 2 * margin + 1)
    x0, x1 = max(0, xs.min() - 2 * margin), min(W, xs.max() + 2 * margin + 1)
    sm = seed[y0:y1, x0:x1].astype(np.uint8)
    gc = np.full(sm.shape, cv2.GC_BGD, np.uint8)
    ring = cv2.dilate(sm, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)).astype(bool)
    gc[ring] = cv2.GC_PR_BGD
    gc[sm.astype(bool)] = cv2.GC_PR_FGD
    gc[cv2.erode(sm, np.ones((5, 5), np.uint8)).astype(bool)] = cv2.GC_FGD
    if not (gc == cv2.GC_PR_BGD).any() or not np.isin(gc, (cv2.GC_FGD, cv2.GC_PR_FGD)).any():
        return seed
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    img = np.ascontiguousarray(image[y0:y1, x0:x1, ::-1])
    cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's global RNG: same input, same mask
    try:
        cv2.grabCut(img, gc, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return seed
    out = np.zeros_like(seed)
    out[y0:y1, x0:x1] = np.isin(gc, (cv2.GC_FGD, cv2.GC_PR_FGD))
    return out


def check_consistency(
    imap,
    geometry: Geometry,
    tracks: Tracks,
    config: ConsistencyConfig = ConsistencyConfig(),
    object_to_track: Mapping[int, int] | None = None,
    frame_names: Sequence[str] | None = None,
    progress: bool = False,
) -> ConsistencyReport:
    """Check every (object, frame) of ``tracks`` against the fused ``imap``; see module docstring.

    Parameters
    ----------
    imap : InstanceMap fused from ``tracks`` (``xyz``, ``instance``, ``objects``, ``voxel_size``)
    geometry : the Geometry the map was fused from (same frames as ``tracks``)
    tracks : the 2D masks (consistent across views, or associated to map objects by
        ``object_to_track``)
    object_to_track : map object id -> track index (default :func:`object_track_index`)

    Returns
    -------
    ConsistencyReport
    """
    n, H, W = geometry.depth.shape
    if tracks.n_frames != n:
        raise ValueError(f"tracks have {tracks.n_frames} frames but geometry has {n}")
    if not np.all(tracks.frame_sizes == (H, W)):
        raise ValueError("tracks frame sizes must equal the geometry's depth size (H, W)")
    o2t = dict(object_to_track) if object_to_track is not None else object_track_index(imap, tracks)
    vs = float(imap.voxel_size)
    tree = _map_grid(imap, config.match_voxels * vs)
    obj_ids = [int(o.id) for o in imap.objects if getattr(o, "kind", "object") != "structure"]
    obj_set = set(obj_ids)
    # structure is no swap partner: its projection pixels count as "no object" for the masks
    structure_ids = np.array(sorted(int(o.id) for o in imap.objects if getattr(o, "kind", "object") == "structure"), np.int64)
    t2o: dict[int, list[int]] = {}
    for oid in obj_ids:
        if oid in o2t:
            t2o.setdefault(o2t[oid], []).append(oid)
    min_vis = max(config.min_visible_px, int(np.ceil(config.min_visible_fraction * H * W)))
    by_frame = _frame_index(tracks)

    # pass 1: every mask lifted and voxelised per (object, frame): the evidence of each view
    support = _mask_support(geometry, tracks, {oid: o2t[oid] for oid in obj_ids if oid in o2t}, vs, by_frame)
    leak_r = config.leak_voxels * vs
    fused_grids: dict[int, object] = {}

    per_obj: dict[int, list[dict]] = {oid: [] for oid in obj_ids}
    frames = range(n)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc="consistency", unit="frame")
    from samv3d.threads import n_threads, ordered_map

    # structure is no swap partner: its points project as "no object" (label 0, as the
    # nearest-label lookup gives a point without one), so the frames need no pass of their own
    ptree = tree
    if len(structure_ids):
        lab = tree[1].copy()
        lab[np.isin(lab, structure_ids)] = 0
        ptree = (tree[0], lab)

    def project(f):
        return projection_labels(imap, geometry, f, config.match_voxels, ptree)

    # the next frame's projection is computed on a worker thread (compiled, GIL released) while
    # this one's records are made; frames come back in order, at most two in memory
    projections = ordered_map(project, frames, min(2, n_threads()), ahead=1)
    for f, (proj, pw) in zip(range(n), projections):
        proj_flat = proj.reshape(-1)
        proj_area = np.bincount(proj_flat, minlength=max(obj_ids, default=0) + 1)
        # the objects this frame masks or sees: the only ones it has to look at
        here = {oid for k in by_frame.get(f, []) for oid in t2o.get(k, [])}
        here.update(int(i) for i in np.flatnonzero(proj_area[1:] >= min_vis) + 1 if int(i) in obj_set)
        for oid in sorted(here):
            k = o2t.get(oid)
            crop = tracks.crop(k, f) if k is not None else None
            vis = int(proj_area[oid]) if oid < len(proj_area) else 0
            if crop is None and vis < min_vis:
                continue  # absent from this frame: neither masked nor visible
            per_obj[oid].append(_frame_record(imap, oid, f, crop, vis, W, proj_flat, proj_area, pw, support,
                                              fused_grids, leak_r))

    _assign_verdicts(per_obj, config, min_vis)
    return _report(imap, per_obj, o2t, config, frame_names)


def _structure_entries(imap, o2t: Mapping[int, int]) -> list[dict]:
    """The report's list of the (unchecked) structure entries."""
    out = []
    for ob in imap.objects:
        if getattr(ob, "kind", "object") == "structure":
            sid = getattr(ob, "source_id", None)
            out.append({"id": int(ob.id), "source_id": None if sid is None else int(sid), "track": o2t.get(int(ob.id)),
                        "role": getattr(ob, "role", None)})
    return out


def _frame_record(imap, oid: int, f: int, crop, vis: int, W: int, proj_flat, proj_area, pw, support, fused_grids,
                  leak_r: float) -> dict:
    """One (object, frame): mask vs the map's projection (IoU, precision, recall), the other
    object its mask overlaps most (swap candidate), and the mask pixels no other view's mask of
    the object supports in 3D (leak; the fused object when no other view masks it)."""
    from mapping.consistency_kernels import mask_overlap

    rec = {"frame": int(f), "mask_px": 0, "visible_px": vis}
    H = len(proj_flat) // W
    if crop is None:
        m_area, inter, cnt, pts = 0, 0, None, None
    else:
        # the mask's pixels: their count, those its own projection covers, per other object
        # those its projection covers, and their finite lifted points (raster order)
        y0, x0, c = crop
        m_area, inter, cnt, pts = mask_overlap(pw, proj_flat.reshape(H, W), y0, x0, c, oid, len(proj_area))
    rec["mask_px"] = int(m_area)
    union = m_area + vis - inter
    rec["iou"] = float(inter / union) if union else 1.0
    rec["precision"] = float(inter / m_area) if m_area else 0.0
    rec["recall"] = float(inter / vis) if vis else 0.0
    # swap: overlap with other objects' projections
    rec["swap_with"], rec["swap_iou"] = None, 0.0
    if m_area:
        cand = np.flatnonzero(cnt)
        if len(cand):
            ious = cnt[cand] / (m_area + proj_area[cand] - cnt[cand])
            bi = int(np.argmax(ious))
            rec["swap_with"], rec["swap_iou"] = int(cand[bi]), float(ious[bi])
    # leak: mask pixels that no other view's mask of this object supports in 3D
    leak_px = 0
    if m_area:
        if support.has_other(oid, f):
            if len(pts):
                leak_px = int((~support.supported(oid, f, pts, leak_r)).sum())
        else:  # masked in this frame only: compare with the fused object
            if oid not in fused_grids:
                from mapping.neighbors import RadiusGrid

                # the object's points in map order, converted to float64 after the selection
                # (the same values as selecting from the whole map converted)
                sel = np.flatnonzero(np.asarray(imap.instance) == oid)
                fused_grids[oid] = RadiusGrid(np.asarray(imap.xyz)[sel], leak_r)
            g = fused_grids[oid]
            if g.n == 0:
                leak_px = len(pts)
            elif len(pts):
                leak_px = int((g.nearest(pts) < 0).sum())
    rec["leak_px"] = leak_px
    rec["leak_fraction"] = float(leak_px / m_area) if m_area else 0.0
    return rec


def _assign_verdicts(per_obj: dict, config: ConsistencyConfig, min_vis: int) -> None:
    """Each record's ``verdict`` (in place)."""
    # verdicts, in order swap, miss, leak. A swap is also called when two objects' masks in one
    # frame each point at the other (mutual), even if the fused map lost much of one of them.
    by_frame: dict[int, dict[int, dict]] = {}
    for oid, recs in per_obj.items():
        for r in recs:
            by_frame.setdefault(r["frame"], {})[oid] = r
    for f, recs in by_frame.items():
        for oid, r in recs.items():
            other = recs.get(r["swap_with"]) if r["swap_with"] is not None else None
            mutual = (
                other is not None
                and other["swap_with"] == oid
                and max(r["swap_iou"], other["swap_iou"]) >= config.swap_min_iou
                and min(r["swap_iou"], other["swap_iou"]) >= 0.5 * config.swap_min_iou
                and r["iou"] < r["swap_iou"]
            )
            if r["mask_px"] and (
                (r["swap_iou"] >= config.swap_min_iou and r["swap_iou"] >= r["iou"] + config.swap_margin) or mutual
            ):
                verdict = "swap"
            elif r["visible_px"] >= min_vis and r["mask_px"] < config.miss_ratio * r["visible_px"]:
                verdict = "miss"
            elif r["leak_px"] >= config.min_leak_px and r["leak_fraction"] > config.leak_fraction:
                verdict = "leak"
            else:
                verdict = "ok"
            r["verdict"] = verdict


def _report(imap, per_obj: dict, o2t: dict, config: ConsistencyConfig, frame_names) -> ConsistencyReport:
    """Per-object scores (share of checked frames that are ok) and the summary."""
    objects = []
    for ob in imap.objects:
        oid = int(ob.id)
        if oid not in per_obj:  # structure: listed apart, unchecked
            continue
        fr = per_obj[oid]
        score = float(np.mean([r["verdict"] == "ok" for r in fr])) if fr else 1.0
        sid = getattr(ob, "source_id", None)
        objects.append(
            {
                "id": oid,
                "source_id": None if sid is None else int(sid),
                "track": o2t.get(oid),
                "score": score,
                "frames": fr,
            }
        )
    counts = {v: 0 for v in VERDICTS}
    for o in objects:
        for r in o["frames"]:
            counts[r["verdict"]] += 1
    summary = {
        "n_objects": len(objects),
        "n_checked": int(sum(counts.values())),
        "counts": counts,
        "mean_score": float(np.mean([o["score"] for o in objects])) if objects else 1.0,
    }
    structure = _structure_entries(imap, o2t)
    if structure:
        summary["n_structure_unchecked"] = len(structure)
    return ConsistencyReport(objects, dataclasses.asdict(config), None if frame_names is None else list(frame_names), summary,
                             structure)


def repair_tracks(
    tracks: Tracks,
    report: ConsistencyReport,
    imap,
    geometry: Geometry,
    config: ConsistencyConfig | None = None,
    swap: str = "project",
    miss: str = "project",
    frames=None,
) -> tuple[Tracks, dict]:
    """Repair the flagged (object, frame) masks; returns (repaired tracks, what was done).

    - **leak**: a mask pixel is removed when more of the other frames that see its 3D point
      (z-test within ``repair_voxels``) have it outside the object's mask than inside (the
      fused object itself may have absorbed part of the leak, so it is not the reference);
    - **swap**: ``swap="project"`` (default) re-assigns identities in that frame: the masks of
      the objects flagged there are matched to the objects' projections (the fused map rendered
      with the frame's depth as z-buffer: the identity the other views support) by Hungarian
      assignment on IoU, and an object no mask matches gets its projection; ``swap="drop"``
      empties the masks;
    - **miss**: ``miss="project"`` (default) fills the mask with the object's projection, refined
      on the frame's colours with GrabCut when ``frames`` are given (the projection only covers
      the surface the other views saw); ``miss="keep"`` leaves it empty.

    An empty mask is not neutral in fusion: the object's pixels in that frame then vote for
    "no object", which is why swapped and missed masks are re-projected rather than dropped by
    default. Structure entries of ``imap`` (``kind == "structure"``) are never repaired, even
    when a report lists them among its objects (one written before structure was left out).
    """
    if swap not in ("project", "drop") or miss not in ("project", "keep"):
        raise ValueError(f"repair_tracks: swap must be project|drop and miss project|keep, got {swap!r}, {miss!r}")
    names = {f.name for f in dataclasses.fields(ConsistencyConfig)}
    cfg = config or ConsistencyConfig(**{k: v for k, v in report.config.items() if k in names})
    out = tracks.copy()
    done: dict = {"trimmed": [], "reprojected": [], "dropped": []}
    structure = {int(o.id) for o in imap.objects if getattr(o, "kind", "object") == "structure"}
    if structure:
        report = dataclasses.replace(report, objects=[o for o in report.objects if int(o["id"]) not in structure])
    proj = _Projections(imap, geometry, cfg)
    _repair_swaps(out, tracks, report, proj, cfg, swap, done)
    # misses and leaks frame by frame (a frame's projections are cached only while it is worked
    # on, so memory does not grow with the sequence); within a frame in report order, which
    # gives the same masks as going object by object, since a repair reads only its own frame
    work: dict[int, list[tuple[int, int, dict, str]]] = {}
    for oi, o in enumerate(report.objects):
        if o["track"] is None:
            continue
        for ri, r in enumerate(o["frames"]):
            if r["verdict"] == "leak" or (r["verdict"] == "miss" and miss != "keep"):
                work.setdefault(int(r["frame"]), []).append((oi, ri, o, r["verdict"]))
    later: list[tuple[tuple[int, int], str, tuple]] = []
    vs = float(imap.voxel_size)
    for f in sorted(work):
        for oi, ri, o, v in work[f]:
            if v == "miss":
                _repair_miss(out, tracks, geometry, proj, frames, o, f, vs)
                later.append(((oi, ri), "reprojected", (o["id"], f, v)))
            else:
                trimmed = _repair_leak(out, tracks, geometry, proj, o["track"], f, cfg.repair_voxels * vs)
                if trimmed:  # a trim is reported (and made) only when it removes pixels
                    later.append(((oi, ri), "trimmed", (o["id"], f, trimmed)))
        proj.clear()
    for _, what, entry in sorted(later, key=lambda t: t[0]):
        done[what].append(entry)
    return out, done


class _Projections:
    """Per-frame projections of the map, built on first use and kept until :meth:`clear`:
    ``labels(f)`` -> (nearest map label per pixel, the pixels' world points) over all map
    points; ``objects(f)`` -> nearest label over labelled points only (an object's projection
    must not stop at unassigned points)."""

    def __init__(self, imap, geometry: Geometry, cfg: ConsistencyConfig):
        self.imap, self.geometry, self.cfg = imap, geometry, cfg
        self.radius = cfg.match_voxels * float(imap.voxel_size)
        self._tree = self._lab_tree = None
        self._proj: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._obj: dict[int, np.ndarray] = {}

    def labels(self, f: int):
        if f not in self._proj:
            if self._tree is None:
                self._tree = _map_grid(self.imap, self.radius)
            self._proj[f] = projection_labels(self.imap, self.geometry, f, self.cfg.match_voxels, self._tree)
        return self._proj[f]

    def objects(self, f: int) -> np.ndarray:
        if f not in self._obj:
            if self._lab_tree is None:
                self._lab_tree = _map_grid(self.imap, self.radius, labelled_only=True)
            self._obj[f] = _nearest_labels(self.labels(f)[1], *self._lab_tree)
        return self._obj[f]

    def clear(self) -> None:
        self._proj.clear()
        self._obj.clear()


def _repair_swaps(out: Tracks, tracks: Tracks, report: ConsistencyReport, proj: _Projections, cfg, swap: str,
                  done: dict) -> None:
    """Swaps: re-assign identities within each frame by matching the flagged objects' original
    masks to their projections (Hungarian on IoU); a mask nobody matches falls back to the
    object's projection. ``swap="drop"`` empties them."""
    from scipy.optimize import linear_sum_assignment

    swaps: dict[int, list[tuple[int, int]]] = {}
    for o in report.objects:
        for r in o["frames"]:
            if r["verdict"] == "swap" and o["track"] is not None:
                swaps.setdefault(r["frame"], []).append((o["id"], o["track"]))
    for f, members in sorted(swaps.items()):
        if swap == "drop":
            for oid, k in members:
                out.set_mask(k, f, np.zeros(tuple(tracks.frame_sizes[f]), bool))
                done["dropped"].append((oid, f))
            continue
        P = proj.objects(f)
        masks = [tracks.mask(k, f) for _, k in members]
        ious = np.zeros((len(members), len(members)))
        for i, (oid, _) in enumerate(members):
            pi = P == oid
            for j, m in enumerate(masks):
                u = (pi | m).sum()
                ious[i, j] = (pi & m).sum() / u if u else 0.0
        rows, cols = linear_sum_assignment(-ious)
        new = {i: P == members[i][0] for i in range(len(members))}
        for i, j in zip(rows, cols):
            if ious[i, j] >= cfg.swap_min_iou:
                new[i] = masks[j]
        for i, (oid, k) in enumerate(members):
            out.set_mask(k, f, new[i])
            done["reprojected"].append((oid, f, "swap"))
        proj.clear()


def _repair_miss(out: Tracks, tracks: Tracks, geometry: Geometry, proj: _Projections, frames, o: dict, f: int,
                 vs: float) -> None:
    """A missed mask becomes the object's projection, refined with GrabCut on the frame's
    colours when ``frames`` are given."""
    k = o["track"]
    seed = proj.objects(f) == o["id"]
    m = seed
    if frames is not None and seed.any():
        m = _grabcut_refine(frames.images[f], seed)
    if seed.any():
        # keep what GrabCut added, and the seed pixels whose nearest map point is not the
        # object's (the table around an object resting on it lies within the match radius of
        # the object's lowest points), only where the other views do not contradict it
        add = m & ~(seed & (proj.labels(f)[0] == o["id"]))
        if add.any():
            _, pw = proj.labels(f)
            vv, uu = np.nonzero(add)
            pts = pw[vv, uu]
            okp = np.isfinite(pts[:, 0])
            bad = ~okp
            if okp.any():
                ag, dis = _other_view_votes(pts[okp], geometry, tracks, k, f, 2 * vs)
                bad[okp] = dis >= ag  # an addition needs a supporting view
            m[vv[bad], uu[bad]] = False
        # never take pixels that other objects' masks claim in this frame
        for kk in tracks.masks_in_frame(f):
            if kk != k:
                m &= ~out.mask(kk, f)
    out.set_mask(k, f, m)


def _repair_leak(out: Tracks, tracks: Tracks, geometry: Geometry, proj: _Projections, k: int, f: int,
                 radius: float) -> int:
    """Keep a mask pixel unless the other frames that see its 3D point say it is not this object
    (the fused object itself may have absorbed part of the leak); pixels without depth cannot
    be confirmed and are removed. Returns the number of pixels removed."""
    _, pw = proj.labels(f)
    m = out.mask(k, f)
    vv, uu = np.nonzero(m)
    pts = pw[vv, uu]
    okp = np.isfinite(pts[:, 0])
    far = ~okp
    if okp.any():
        ag, dis = _other_view_votes(pts[okp], geometry, tracks, k, f, radius)
        far[okp] = dis > ag
    if far.any():
        m[vv[far], uu[far]] = False
        out.set_mask(k, f, m)
    return int(far.sum())
