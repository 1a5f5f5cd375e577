"""Room structure as bounded planar segments: floor, walls, ceiling, table tops and shelves.

``find_structure(graph, ...)`` finds planes by normal-guided RANSAC over the voxels of a
:class:`~samv3d.segment.voxel_graph.VoxelGraph` and keeps, for each plane, only its *connected*
inlier patches that are wide enough to be a support (a table top is a bounded patch, not an
infinite plane cutting everything at its height). The inlier distance of each voxel comes from
the measured depth noise of the points it holds (``sigma``, which grows with z^2 on Kinect-class
sensors) divided by the square root of their number, plus a registration slack; objects 1-4 cm
tall standing on a support stay above that band and are never taken with the plane.

Normals are compared sign-agnostically (``|n_a . n_b|``) and the inliers of every accepted plane
leave the pool, so a plane is never found twice with its normal flipped.

``guess_roles`` names each segment from its orientation against an up direction (the cameras'
mean image-up) and its height: ``floor`` (the lowest large horizontal segment, well below the
cameras), ``ceiling`` (horizontal, above the cameras), ``horizontal_surface`` (other horizontal
segments: tables, shelves, counters), ``wall`` (vertical) or ``surface`` (inclined).

Conventions: world frame of the graph; metres.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from samv3d.segment.voxel_graph import colmax, colmin

__all__ = ["find_structure", "guess_roles", "snap_up", "inlier_threshold", "release_by_color", "absorb_fragments",
           "local_support", "absorb_atoms"]


def inlier_threshold(graph, k_sigma: float, slack: float) -> np.ndarray:
    """(V,) per-voxel inlier distance: ``k_sigma * sigma / sqrt(n) + slack``."""
    return k_sigma * graph.sigma / np.sqrt(np.maximum(graph.count, 1)) + slack


def _components(n: int, edges: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Connected components of the sub-graph of selected voxels; -1 for unselected."""
    idx = np.nonzero(sel)[0]
    lab = np.full(n, -1, np.int64)
    if len(idx) == 0:
        return lab
    remap = np.full(n, -1, np.int64)
    remap[idx] = np.arange(len(idx))
    e = edges[sel[edges[:, 0]] & sel[edges[:, 1]]]
    g = coo_matrix((np.ones(len(e), np.int8), (remap[e[:, 0]], remap[e[:, 1]])), shape=(len(idx), len(idx)))
    _, comp = connected_components(g, directed=False)
    lab[idx] = comp
    return lab


def _patch_extent(P: np.ndarray) -> tuple[float, float]:
    """(sqrt of the 2 largest covariance eigenvalues) of a point set."""
    if len(P) < 4:
        return 0.0, 0.0
    ev = np.linalg.eigvalsh(np.cov((P - P.mean(0)).T))
    return float(np.sqrt(max(ev[-1], 0))), float(np.sqrt(max(ev[-2], 0)))


def find_structure(
    graph,
    rng: np.random.Generator,
    max_planes: int = 12,
    k_sigma: float = 3.0,
    slack: float | None = None,
    normal_deg: float = 25.0,
    min_extent: float = 0.15,
    min_area: float = 0.08,
    hypotheses: int = 400,
    max_failures: int = 4,
    grow_steps: int = 0,
    convex_tol: float = 0.1,
    island_gap: float = 0.1,
    connect_voxels: int = 3,
    near_share: float = 0.5,
    patch_gap: float = 0.3,
) -> tuple[np.ndarray, list[dict]]:
    """Bounded planar support segments of a voxel graph.

    Parameters
    ----------
    graph : VoxelGraph
    max_planes : at most this many planes are tried successfully
    k_sigma, slack : inlier distance ``k_sigma * sigma / sqrt(n) + slack`` (slack None: 0.6 voxel)
    normal_deg : a voxel farther than half its inlier distance from the plane must also have its
        normal within this angle of the plane's (sign-agnostic)
    min_extent : a patch is a support when its second in-plane std is at least this (metres) ...
    min_area : ... and its area (voxels x voxel area) at least this (m^2)
    grow_steps : after a patch is accepted, voxels joined to it across convex edges (a table's
        rounded or bevelled rim, the band where a wall meets a cupboard top) within
        ``3 x`` the inlier distance of the plane are added, this many rings deep. Objects standing
        on a support meet it in a concave crease and are never grown into.
    patch_gap : accepted patches of one plane closer than this (metres) are one segment
    near_share : voxels closer than ``near_share`` x their inlier distance are inliers whatever
        their normal; farther ones need the plane's normal
    connect_voxels : inlier patches are connected components on a grid this many voxels coarse
    island_gap : smaller inlier patches of an accepted plane within this distance (metres) of its
        accepted patches join them.

    Returns
    -------
    seg : (V,) int64 segment index per voxel, -1 for non-structure
    segments : list of {"normal", "offset", "n_voxels", "area", "extent"} (``n . x + d = 0``,
        ``normal`` canonical: its largest-magnitude component positive)
    """
    V = len(graph)
    seg = np.full(V, -1, np.int64)
    segments: list[dict] = []
    if V < 10:
        return seg, segments
    slack = 0.6 * graph.size if slack is None else slack
    thr = inlier_threshold(graph, k_sigma, slack)
    cos_n = np.cos(np.radians(normal_deg))
    P = graph.mean
    planar = graph.residual < np.maximum(2.0 * thr, graph.size)  # hypotheses come from flat patches
    tried = np.zeros(V, bool)  # voxels of rejected hypotheses' inlier sets: sampled no more
    failures = 0
    ea, eb = graph.edges[:, 0], graph.edges[:, 1]
    if grow_steps > 0:  # the edges' convexity, for growing only
        dvec = P[eb] - P[ea]
        convex = np.einsum("ij,ij->i", graph.normal[eb] - graph.normal[ea], dvec) / (np.linalg.norm(dvec, axis=1) + 1e-12) > convex_tol
    while len(segments) < max_planes and failures < max_failures:
        free = seg < 0
        cand = np.nonzero(free & planar & ~tried)[0]
        if len(cand) < 10:
            break
        pool = np.nonzero(free)[0]
        n, d, seed = _best_plane(graph, rng, cand, pool, thr, cos_n, near_share, hypotheses)
        dist_all = np.abs(P @ n + d)
        inl_all = free & (dist_all < thr) & ((dist_all < near_share * thr) | (np.abs(graph.normal @ n) > cos_n))
        first_new = len(segments)
        comp = _inlier_patches(graph, inl_all, connect_voxels)
        grow = (convex, ea, eb, dist_all < 3 * thr + 0.01, grow_steps) if grow_steps > 0 else None
        _accept_patches(graph, comp, seg, segments, n, d, min_area, min_extent, grow)
        if len(segments) > first_new:
            failures = 0
            _join_islands(P, seg, inl_all, first_new, len(segments), island_gap)
            _merge_close_patches(P, seg, segments, first_new, patch_gap)
            for kk in range(first_new, len(segments)):
                segments[kk]["n_voxels"] = int((seg == kk).sum())
                segments[kk]["area"] = float(segments[kk]["n_voxels"] * graph.size**2)
        else:
            failures += 1
            tried |= inl_all
            tried[seed] = True
    return seg, segments


def _best_plane(graph, rng, cand, pool, thr, cos_n: float, near_share: float, hypotheses: int):
    """RANSAC over plane hypotheses from the voxels' own normals (scored on at most 6000 free
    voxels by point count), refined twice by weighted least squares on its inliers. Returns
    (normal, offset, the seed voxel)."""
    P, Nv = graph.mean, graph.normal
    h = cand[rng.integers(0, len(cand), size=min(hypotheses, len(cand)))]
    n_h = Nv[h]
    d_h = -np.einsum("ij,ij->i", n_h, P[h])
    sub = pool if len(pool) <= 6000 else pool[rng.choice(len(pool), 6000, replace=False)]
    from samv3d.segment import kernels as K

    if K.HAVE_NUMBA:
        score = K.plane_scores(P[sub] @ n_h.T, Nv[sub] @ n_h.T, d_h, thr[sub], near_share, cos_n, graph.count[sub])
    else:
        dist = np.abs(P[sub] @ n_h.T + d_h)
        agree = np.abs(Nv[sub] @ n_h.T) > cos_n
        inl = (dist < thr[sub, None]) & ((dist < near_share * thr[sub, None]) | agree)
        score = (inl * graph.count[sub, None]).sum(0)
    b = int(np.argmax(score))
    n, d = n_h[b], d_h[b]
    tp = thr[pool]
    for _ in range(2):  # refine on the inliers (least squares), recount
        dist = np.abs((P @ n)[pool] + d)  # a row's product does not depend on the other rows
        ok = dist < tp
        far = ok & ~(dist < near_share * tp)  # the normal decides only there
        ok[far] = np.abs(Nv[pool[far]] @ n) > cos_n
        if ok.sum() < 3:
            break
        Q = P[pool[ok]]
        w = graph.count[pool[ok]].astype(np.float64)
        c = (Q * w[:, None]).sum(0) / w.sum()
        _, _, vt = np.linalg.svd((Q - c) * np.sqrt(w)[:, None], full_matrices=False)
        n = vt[-1]
        d = -float(n @ c)
    return n, d, h[b]


def _inlier_patches(graph, inl_all, connect_voxels: int) -> np.ndarray:
    """Connected inlier patches on a grid ``connect_voxels`` coarser (far or oblique surfaces are
    sampled sparsely): per-voxel patch index, -1 off the plane."""
    from samv3d.segment.voxel_graph import voxel_components

    P = graph.mean
    comp = np.full(len(graph), -1, np.int64)
    ii = np.nonzero(inl_all)[0]
    if len(ii):
        cg = np.floor((P[ii] - colmin(P)) / (connect_voxels * graph.size)).astype(np.int64)
        comp[ii] = voxel_components(cg)[1]
    return comp


def _accept_patches(graph, comp, seg, segments: list, n, d, min_area: float, min_extent: float, grow) -> None:
    """Patches large and wide enough become segments (largest first), each grown ``grow_steps``
    rings across convex edges near the plane (rims); ``seg`` and ``segments`` are updated."""
    if not (comp >= 0).any():
        return
    convex, ea, eb, near, grow_steps = grow if grow is not None else (None, None, None, None, 0)
    area_vox = graph.size**2
    sizes = np.bincount(comp[comp >= 0])
    for ci in np.argsort(-sizes, kind="stable"):
        if sizes[ci] * area_vox < min_area:
            break
        mem = np.nonzero(comp == ci)[0]
        ext = _patch_extent(graph.mean[mem])
        if ext[1] < min_extent:
            continue
        k = len(segments)
        seg[mem] = k
        for _ in range(grow_steps):
            sa, sb = seg[ea] == k, seg[eb] == k
            m1 = convex & sa & (seg[eb] < 0) & near[eb]
            m2 = convex & sb & (seg[ea] < 0) & near[ea]
            if not (m1.any() or m2.any()):
                break
            seg[eb[m1]] = k
            seg[ea[m2]] = k
        nn = n if n[np.argmax(np.abs(n))] > 0 else -n
        dd = d if nn is n else -d
        segments.append({"normal": nn.tolist(), "offset": float(dd), "n_voxels": int((seg == k).sum()),
                         "area": float((seg == k).sum() * area_vox), "extent": [ext[0], ext[1]]})


def _join_islands(P, seg, inl_all, first: int, end: int, island_gap: float) -> None:
    """The plane's smaller inlier islands within ``island_gap`` of an accepted patch join it (a far
    wall seen sparsely, a floor cut by chair legs into pieces)."""
    mine = np.nonzero(np.isin(seg, np.arange(first, end)))[0]
    rest = np.nonzero(inl_all & (seg < 0))[0]
    if len(rest) and len(mine):
        from scipy.spatial import cKDTree

        dd, ii = cKDTree(P[mine]).query(P[rest], k=1, distance_upper_bound=island_gap)
        ok = np.isfinite(dd)
        seg[rest[ok]] = seg[mine[ii[ok]]]


def _merge_close_patches(P, seg, segments: list, first: int, patch_gap: float) -> None:
    """Patches of one plane closer than ``patch_gap`` are one segment (a desk top cut into pieces
    by the keyboard and papers on it is still one desk); segments after ``first`` renumbered."""
    new_ids = list(range(first, len(segments)))
    if len(new_ids) < 2:
        return
    from scipy.spatial import cKDTree

    trees = {kk: cKDTree(P[seg == kk]) for kk in new_ids}
    parent = {kk: kk for kk in new_ids}
    for i_, ka in enumerate(new_ids):
        for kb in new_ids[i_ + 1:]:
            if trees[ka].sparse_distance_matrix(trees[kb], patch_gap).nnz:
                ra, rb = parent[ka], parent[kb]
                for kk in new_ids:
                    if parent[kk] == rb:
                        parent[kk] = ra
    for kk in new_ids:
        seg[seg == kk] = parent[kk]
    keep = sorted(set(parent.values()))
    remap = {old: first + i_ for i_, old in enumerate(keep)}
    for kk in new_ids:
        if kk in remap and remap[kk] != kk:
            seg[seg == kk] = remap[kk]
    segments[first:] = [segments[kk] for kk in keep]


def release_by_color(graph, seg: np.ndarray, segments: list[dict], min_voxels: int, delta: float = 22.0,
                     lightness_weight: float = 0.5, max_share: float = 0.25) -> int:
    """Give back to the free pool the parts of a structure segment whose colour differs from the
    segment's own (median Lab, lightness weighted by ``lightness_weight``) by more than ``delta``
    and that form connected patches of at least ``min_voxels`` holding less than ``max_share`` of the
    segment: a magazine or a sheet of paper lying on a table is inside the plane's noise band but
    not of its colour. Returns the number of voxels released (``seg`` is changed in place)."""
    from samv3d.segment import kernels as K

    released = 0
    todo = []  # a segment's release touches only its own voxels: all off-colour sets first
    tag = np.full(len(graph), -1, np.int64)
    for k in range(len(segments)):
        mem = np.nonzero(seg == k)[0]
        if len(mem) < 4 * min_voxels:
            continue
        lab = graph.lab[mem].astype(np.float64)
        d = lab - np.median(lab, axis=0)
        d[:, 0] *= lightness_weight
        off = np.sqrt((d**2).sum(1)) > delta
        if not off.any():
            continue
        tag[mem[off]] = k
        todo.append((k, mem, off))
    # the components of every set at once (edges join two voxels of the same set only)
    comp_all = K.tag_components(graph.edges, tag) if todo and K.HAVE_NUMBA else None
    for k, mem, off in todo:
        sel = np.zeros(len(graph), bool)
        sel[mem[off]] = True
        comp = np.where(sel, comp_all, -1) if comp_all is not None else _components(len(graph), graph.edges, sel)
        sizes = np.bincount(comp[comp >= 0])
        ok = (sizes >= min_voxels) & (sizes < max_share * len(mem))
        rel = sel & (comp >= 0)
        rel[rel] = ok[comp[rel]]
        seg[rel] = -1
        released += int(rel.sum())
        segments[k]["n_voxels"] = int((seg == k).sum())
        segments[k]["released_by_color"] = int(rel.sum())
    return released


def absorb_fragments(graph, seg: np.ndarray, segments: list[dict], obj: np.ndarray, thr: np.ndarray,
                     near: float = 2.0, share: float = 0.6, color_delta: float = 22.0, lightness_weight: float = 0.5) -> int:
    """Object candidates that are leftovers of a structure segment go to it: at least ``share`` of
    their voxels lie within ``near x`` the inlier distance of the segment's plane, they touch the
    segment, and their mean colour is within ``color_delta`` of the segment's median colour (a
    far wall's sparse, noisy patches; a table's rim). ``seg`` / ``obj`` change in place; returns
    the number of candidates absorbed."""
    if not segments or obj.max(initial=-1) < 0:
        return 0
    K = int(obj.max()) + 1
    e = graph.edges
    # computed once: a candidate's voxel count, mean colour and its contacts with structure
    # voxels only change when it is absorbed (then it is gone), and a segment's own voxels only
    # change in its own turn
    a2, b2 = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    m = (seg[a2] >= 0) & (obj[b2] >= 0)
    contact_seg, contact_obj = seg[a2[m]], obj[b2[m]]
    sel = obj >= 0
    o = obj[sel]
    cnt0 = np.bincount(o, minlength=K)
    lab = np.stack([np.bincount(o, weights=graph.lab[sel, c], minlength=K) for c in range(3)], 1) / np.maximum(cnt0, 1)[:, None]
    alive = np.ones(K, bool)
    absorbed = 0
    for k, sg in enumerate(segments):
        if "offset" not in sg or sg.get("role") == "leg":
            continue
        n, d = np.asarray(sg["normal"]), sg["offset"]
        smem = seg == k
        if not smem.any():
            continue
        med = np.median(graph.lab[smem].astype(np.float64), axis=0)
        cnt = np.where(alive, cnt0, 0)
        touch = np.zeros(K, bool)
        touch[contact_obj[contact_seg == k]] = True
        dl = lab - med
        dl[:, 0] *= lightness_weight
        same = np.sqrt((dl**2).sum(1)) < color_delta
        cand = touch & same & (cnt > 0)
        # the plane distance only of the candidates' voxels (a row's product does not depend on
        # which other rows are in the product)
        sel = (obj >= 0) & cand[np.maximum(obj, 0)]
        close = np.abs(graph.mean[sel] @ n + d) < near * thr[sel]
        frac = np.bincount(obj[sel], weights=close, minlength=K) / np.maximum(cnt, 1)
        take = np.nonzero((frac >= share) & cand)[0]
        if len(take):
            m = np.isin(obj, take)
            seg[m] = k
            obj[m] = -1
            alive[take] = False
            absorbed += len(take)
            sg["n_voxels"] = int((seg == k).sum())
    return absorbed


def release_rims(graph, seg: np.ndarray, segments: list[dict], obj: np.ndarray, rings: int = 2,
                 object_delta: float = 12.0, structure_delta: float = 22.0, lightness_weight: float = 0.5) -> int:
    """Structure voxels at an object's foot go to the object when their colour says so: where a
    box stands on a table or leans on a wall, its bottom centimetre lies inside the plane's noise
    band (and its voxels mix the two surfaces' normals), so geometry cannot tell them apart but
    colour can. A structure voxel (not a leg) touching an object voxel joins the touching object
    whose mean colour is nearest, when that colour is within ``object_delta`` of its own and its
    segment's median colour is farther than ``structure_delta`` (CIE Lab, lightness weighted by
    ``lightness_weight``), for ``rings`` rings (each ring may reach the voxels the last one took).
    Lightness counts half, so a shadow beside a light object stays structure; beside a dark one it
    can move, and colour bled over a blurred edge (motion blur, JPEG chroma) gives an object a
    voxel of its support now and then: on the 7-Scenes kitchen the red gamepad gains its blurred
    edge while the magazine and the chairs gain their feet.
    ``seg`` / ``obj`` change in place; returns the number of voxels moved."""
    if not segments or obj.max(initial=-1) < 0:
        return 0
    K = int(obj.max()) + 1
    lab = graph.lab.astype(np.float64)
    w = np.array([lightness_weight, 1.0, 1.0])
    sel = obj >= 0
    cnt = np.bincount(obj[sel], minlength=K)
    omean = np.stack([np.bincount(obj[sel], weights=lab[sel, c], minlength=K) for c in range(3)], 1) / np.maximum(cnt, 1)[:, None]
    smed = np.full((len(segments), 3), np.nan)
    eligible = np.zeros(len(segments) + 1, bool)  # index -1 (no segment): never
    for k, sg in enumerate(segments):
        mem = seg == k
        if sg.get("role") != "leg" and mem.any():
            smed[k] = np.median(lab[mem], axis=0)
            eligible[k] = True
    e = graph.edges
    a2, b2 = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    moved = 0
    for _ in range(rings):
        m = eligible[seg[a2]] & (seg[a2] >= 0) & (obj[b2] >= 0)
        a, o = a2[m], obj[b2[m]]
        if not len(a):
            break
        d_obj = np.sqrt((((lab[a] - omean[o]) * w) ** 2).sum(1))
        order = np.lexsort((o, d_obj, a))  # per voxel: the nearest colour first (ties: lower id)
        a, o, d_obj = a[order], o[order], d_obj[order]
        first = np.r_[True, a[1:] != a[:-1]]
        a, o, d_obj = a[first], o[first], d_obj[first]
        d_seg = np.sqrt((((lab[a] - smed[seg[a]]) * w) ** 2).sum(1))
        take = (d_obj < object_delta) & (d_seg > structure_delta)
        if not take.any():
            break
        seg[a[take]] = -1
        obj[a[take]] = o[take]
        moved += int(take.sum())
    if moved:
        for k, sg in enumerate(segments):
            sg["n_voxels"] = int((seg == k).sum())
    return moved


def snap_up(segments: list[dict], up: np.ndarray, max_deg: float = 45.0) -> np.ndarray:
    """``up`` replaced by the normal of the largest segment (by area) within ``max_deg`` of it (the
    floor or a table top is level to better than the cameras' mean orientation), signed like ``up``;
    ``up`` itself when no segment is that close."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    best, area = None, 0.0
    for s in segments:
        n = np.asarray(s["normal"], np.float64)
        if abs(n @ up) > np.cos(np.radians(max_deg)) and s["area"] > area:
            best, area = n * np.sign(n @ up), s["area"]
    return up if best is None else best / np.linalg.norm(best)


def guess_roles(segments: list[dict], graph, seg: np.ndarray, up: np.ndarray, camera_heights: np.ndarray,
                horizontal_deg: float = 20.0) -> None:
    """Add ``"role"`` and ``"height"`` (mean height along ``up``) to every segment in place."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    cam_hi = float(np.max(camera_heights)) if len(camera_heights) else -np.inf
    cos_h = np.cos(np.radians(horizontal_deg))
    heights = []
    for k, s in enumerate(segments):
        h = float(np.median(graph.mean[seg == k] @ up)) if (seg == k).any() else 0.0
        s["height"] = h
        heights.append(h)
        c = abs(float(np.dot(s["normal"], up)))
        s["orientation"] = "horizontal" if c > cos_h else ("vertical" if c < np.sin(np.radians(horizontal_deg)) else "inclined")
    hor = [k for k, s in enumerate(segments) if s["orientation"] == "horizontal"]
    floor_h = None
    # the floor: the lowest horizontal segment of some size (0.1 m^2) at least 0.9 m below the
    # cameras' median height (a desk or table top is nearer to a hand-held or robot camera)
    cam_med = float(np.median(camera_heights)) if len(camera_heights) else np.inf
    area = {k: float((seg == k).sum()) * graph.size**2 for k in hor}
    big = [k for k in hor if area[k] >= 0.1 and segments[k]["height"] < cam_med - 0.9]
    if big:
        floor_h = min(segments[k]["height"] for k in big)
    for k, s in enumerate(segments):
        if s["orientation"] == "vertical":
            s["role"] = "wall"
        elif s["orientation"] == "inclined":
            s["role"] = "surface"
        elif floor_h is not None and s["height"] < floor_h + 0.1:
            s["role"] = "floor"
        elif s["height"] > cam_hi + 0.2:
            s["role"] = "ceiling"
        else:
            s["role"] = "horizontal_surface"


def _box_sum(a: np.ndarray, w: int) -> np.ndarray:
    """Sums of a (ni, nj, ...) grid over (2w+1)^2 windows centred on each cell (zero outside)."""
    pad = ((w + 1, w), (w + 1, w)) + ((0, 0),) * (a.ndim - 2)
    c = np.cumsum(np.cumsum(np.pad(a, pad), 0), 1)
    k = 2 * w + 1
    return c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]


def local_support(graph, seg: np.ndarray, k: int, segment: dict, cell: float = 0.08, window: int = 3,
                  min_voxels: int = 30, passes: int = 3, floor: float = 0.002, reach: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Height of every voxel above the *local* surface of structure segment ``k``, and that
    surface's local noise.

    Real supports are not ideal planes (a desk top bends by centimetres, frames are registered to
    a centimetre): the segment's voxels are binned on an in-plane grid of ``cell`` metres and, per
    cell, a plane ``h = a + b u + c v`` is fitted by least squares to the segment's voxels in the
    ``(2 window + 1)^2`` cells around it (about half a metre), twice more without the voxels off it
    by more than 2.5 times the window's rms (things lying on it). Returns ``(e, s)``: (V,) signed
    height above the local surface (positive on the side the cameras see; NaN where fewer than
    ``min_voxels`` support voxels are in the window, e.g. farther than ``window`` cells from the
    segment, or farther than ``reach`` from its plane) and (V,) the window's rms about its plane
    (at least ``floor``)."""
    mem_all = seg == k
    n = np.asarray(segment["normal"], np.float64)
    d = float(segment["offset"])
    if (graph.normal[mem_all] @ n).sum() < 0:
        n, d = -n, -d
    e_out = np.full(len(graph), np.nan)
    s_out = np.full(len(graph), np.nan)
    if mem_all.sum() < min_voxels:
        return e_out, s_out
    r_all = graph.mean @ n + d
    sub = np.nonzero(mem_all | (np.abs(r_all) < reach))[0]  # nothing farther can be on it
    P, mem, r = graph.mean[sub], mem_all[sub], r_all[sub]
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    uv = np.stack([P @ e1, P @ e2], 1)
    lo = colmin(uv[mem]) - window * cell  # the fits reach ``window`` cells beyond the segment
    uv = uv - lo
    ij = np.floor(uv / cell).astype(np.int64)
    shape = colmax(ij[mem]) + 1 + window
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
    flat = np.where(inside, ij[:, 0] * shape[1] + ij[:, 1], 0)
    sel = mem & inside
    from samv3d.segment import kernels as K

    use_kernel = K.HAVE_NUMBA
    all_idx, mem_idx = np.arange(len(sub)), np.nonzero(mem)[0]
    for it in range(passes):
        if use_kernel:
            Gm = K.cell_moments(flat, uv, r, np.nonzero(sel)[0], shape[0] * shape[1])
        else:
            x, y, z = uv[sel, 0], uv[sel, 1], r[sel]
            M = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y, z, x * z, y * z, z * z], 1)
            Gm = np.stack([np.bincount(flat[sel], weights=M[:, q], minlength=shape[0] * shape[1]) for q in range(10)], 1)
        Gm = _box_sum(Gm.reshape(shape[0], shape[1], 10), window).reshape(-1, 10)
        A = Gm[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)
        b = Gm[:, 6:9]
        ok = Gm[:, 0] >= min_voxels
        A[~ok] = np.eye(3)
        b = np.where(ok[:, None], b, 0.0)
        coef = np.linalg.solve(A + 1e-9 * np.eye(3), b[..., None])[..., 0]
        sse = Gm[:, 9] - 2 * np.einsum("ij,ij->i", coef, b) + np.einsum("ij,ijk,ik->i", coef, A, coef)
        rms = np.sqrt(np.maximum(sse, 0.0) / np.maximum(Gm[:, 0], 1.0))
        last = it == passes - 1
        if use_kernel:
            e, s, good = K.cell_residuals(flat, inside, ok, coef, rms, r, uv, floor, all_idx if last else mem_idx)
        else:
            w = slice(None) if last else mem  # the support's own voxels until the last pass
            c = coef[flat[w]]
            good = inside[w] & ok[flat[w]]
            e = np.where(good, r[w] - (c[:, 0] + c[:, 1] * uv[w, 0] + c[:, 2] * uv[w, 1]), np.nan)
            s = np.where(good, np.maximum(rms[flat[w]], floor), np.nan)
        if not last:
            sel = np.zeros(len(sub), bool)
            sel[mem_idx[good & (np.abs(e) < 2.5 * s)]] = True
    e_out[sub], s_out[sub] = e, s
    return e_out, s_out


def absorb_atoms(graph, seg: np.ndarray, segments: list[dict], voxels: np.ndarray, atom: np.ndarray, supports: list,
                 band: float = 3.0, below: float = 0.05, share: float = 0.6, normal_deg: float = 25.0,
                 color_delta: float = 22.0, lightness_weight: float = 0.5) -> np.ndarray:
    """Atoms (``atom`` labels of the free ``voxels``) that continue a support surface go to it:
    at least ``share`` of their voxels lie within ``band`` x the local noise of the local surface
    of a segment (``supports``: ``(k, e, s)`` from :func:`local_support`), or below it by at most
    ``below`` (metres: the support seen a little lower from other frames; nothing lies inside a
    desk), with their normal within ``normal_deg`` of the segment's, and their mean colour is
    within ``color_delta`` of the segment's median (a desk registered a centimetre apart in some
    frames, a wavy table top). Objects standing on the support rise above the band and stay. ``seg`` is updated in place; returns a
    bool per atom (True: absorbed)."""
    na = int(atom.max()) + 1 if len(atom) else 0
    cnt = np.maximum(np.bincount(atom, minlength=na), 1)
    best = np.zeros(na)
    best_k = np.full(na, -1, np.int64)
    lab = np.stack([np.bincount(atom, weights=graph.lab[voxels, q], minlength=na) for q in range(3)], 1) / cnt[:, None]
    cos_n = np.cos(np.radians(normal_deg))
    for k, e, s in supports:
        dl = lab - np.median(graph.lab[seg == k].astype(np.float64), axis=0)
        dl[:, 0] *= lightness_weight
        same = ~(np.sqrt((dl**2).sum(1)) >= color_delta)
        ev, sv = e[voxels], s[voxels]
        n = np.asarray(segments[k]["normal"], np.float64)
        # the normal test only where the rest holds (a row's product does not depend on the others)
        near = np.isfinite(ev) & (ev < band * np.nan_to_num(sv)) & (ev > -below) & same[atom]
        near[near] = np.abs(graph.normal[voxels[near]] @ n) > cos_n
        frac = np.bincount(atom, weights=near, minlength=na) / cnt
        frac[~same] = 0.0
        better = frac > best
        best[better], best_k[better] = frac[better], k
    gone = best >= share
    take = gone[atom]
    seg[voxels[take]] = best_k[atom[take]]
    for k in np.unique(best_k[gone]):
        segments[int(k)]["n_voxels"] = int((seg == k).sum())
    return gone
