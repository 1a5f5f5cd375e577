"""Mechanisms of the geometric segmenter added for real captures, on tiny synthetic voxel graphs:
a support's local surface (a bent desk, a desk seen a centimetre lower from some frames) takes its
lower layers but not what lies on it; far, noisy surfaces are not cut by their own normal scatter;
small fragments join the object they are part of or are dropped as clutter between objects."""

from __future__ import annotations

import numpy as np

from samv3d.segment.objects import merge_small, segment_objects
from samv3d.segment.structure import absorb_atoms, local_support
from samv3d.segment.voxel_graph import VoxelGraph


def _grid(x0, x1, y0, y1, step=0.005):
    return np.stack(np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step), indexing="ij"), -1).reshape(-1, 2)


def _graph(xyz, lab, sigma, cam=(0.6, -0.8, 1.6)):
    view = np.asarray(cam) - xyz
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    return VoxelGraph.build(xyz, lab.astype(np.float32), np.full(len(xyz), sigma), view, 0.01)


def _parts(g, which, n):
    return np.bincount(g.point_voxel * n + which, minlength=len(g) * n).reshape(len(g), n).argmax(1)


def test_local_support_takes_the_lower_layer_of_a_bent_desk_not_the_book_on_it():
    """A 1.2 x 0.8 m desk bending down by 2 cm along x; a 20 cm band of it seen 1.5 cm lower
    (frames registered a centimetre apart); a 2.5 cm book on it. The support is the rest of the
    desk, as a plane fit would leave it: the lower band joins the support, the book stays free."""
    rng = np.random.default_rng(0)
    uv = _grid(0.0, 1.2, 0.0, 0.8)
    h = 0.75 - 0.02 * (uv[:, 0] / 1.2) ** 2
    right = (uv[:, 0] > 0.7) & (uv[:, 0] < 0.9)
    h = h - 0.015 * right
    book_uv = _grid(0.2, 0.45, 0.3, 0.5)
    book = np.c_[book_uv, 0.75 + 0.025 - 0.02 * (book_uv[:, 0] / 1.2) ** 2]
    under = (uv[:, 0] > 0.2) & (uv[:, 0] < 0.45) & (uv[:, 1] > 0.3) & (uv[:, 1] < 0.5)
    desk = np.c_[uv, h][~under]
    which = np.r_[np.where(right[~under], 1, 0), np.full(len(book), 2)]
    xyz = np.r_[desk, book] + rng.normal(0, 0.001, (len(desk) + len(book), 3))
    lab = np.tile([80.0, 0.0, 0.0], (len(xyz), 1))
    lab[which == 2] = [70.0, 8.0, 0.0]  # a little darker: within the colour tolerance of the desk
    g = _graph(xyz, lab, 0.001)
    part = _parts(g, which, 3)
    seg = np.where(part == 0, 0, -1)
    # the plane of the support, as a RANSAC fit gives it
    P = g.mean[part == 0]
    c = P.mean(0)
    n = np.linalg.svd(P - c)[2][-1]
    n = n if n[2] > 0 else -n
    segments = [{"normal": n.tolist(), "offset": float(-n @ c), "role": "horizontal_surface", "n_voxels": int((seg == 0).sum())}]
    e, s = local_support(g, seg, 0, segments[0])
    on = part == 0
    assert np.nanmedian(np.abs(e[on])) < 0.002 and np.nanmedian(s[on]) < 0.004  # follows the bend
    assert np.nanmedian(e[part == 2]) > 0.018  # the book stands 2.5 cm above its local desk
    # the lower band is 1-2 cm off the support's plane: no noise band of the plane takes it
    assert np.median(np.abs(g.mean[part == 1] @ n + segments[0]["offset"])) > 0.01
    supports = [(0, e, s)]
    obj = segment_objects(g, seg < 0, atom_filter=lambda v, a: absorb_atoms(g, seg, segments, v, a, supports))
    assert (seg[part == 1] == 0).mean() > 0.9  # the lower layer joined the desk
    assert (seg[part == 2] < 0).mean() > 0.9 and (obj[part == 2] >= 0).mean() > 0.9  # the book did not
    # without the local surface, the lower layer is left as an object
    seg0 = np.where(part == 0, 0, -1)
    obj0 = segment_objects(g, seg0 < 0)
    assert (obj0[part == 1] >= 0).mean() > 0.9


def _noisy_surface(sigma, rng, bend=0.1, step=0.008):
    """A seated-person-sized surface (0.5 x 0.8 m, bulging by ``bend`` m) of one colour, seen from
    3 m, sampled about once per 1 cm voxel (``step``, jittered), with depth noise ``sigma`` along
    the view."""
    uv = _grid(-0.25, 0.25, 0.0, 0.8, step)
    uv = uv + rng.uniform(-step / 2, step / 2, uv.shape)
    xyz = np.c_[uv[:, 0], -bend * (1 - (uv[:, 0] / 0.25) ** 2), uv[:, 1]]
    cam = np.array([0.0, -3.0, 1.0])
    d = xyz - cam
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return xyz + d * rng.normal(0, sigma, (len(xyz), 1)), cam


def test_noisy_far_surface_is_not_cut_by_its_own_normal_scatter():
    rng = np.random.default_rng(1)
    xyz, cam = _noisy_surface(0.008, rng)  # 8 mm: a Kinect at about 2.5-3 m
    g = _graph(xyz, np.tile([60.0, 5.0, 5.0], (len(xyz), 1)), 0.008, cam)
    free = np.ones(len(g), bool)
    share = lambda o: np.bincount(o).max() / len(o)  # noqa: E731
    assert share(segment_objects(g, free, noise_merge=0.0)) < 0.6  # the concave-share rule shatters it
    assert share(segment_objects(g, free)) > 0.85  # measured 0.43 and 0.93
    # two such surfaces meeting in a real crease (a box's inside corner) near the camera, with
    # little noise, stay apart: the rule only applies where the noise is high
    xyz2, cam2 = _noisy_surface(0.0005, rng, bend=0.0, step=0.004)
    wall = np.c_[np.full(len(xyz2), -0.25), xyz2[:, 0] - 0.25, xyz2[:, 2]]
    xyz2 = np.r_[xyz2, wall]
    g2 = _graph(xyz2, np.tile([60.0, 5.0, 5.0], (len(xyz2), 1)), 0.0005, (0.3, -1.2, 1.0))
    o2 = segment_objects(g2, np.ones(len(g2), bool))
    side = g2.mean[:, 0] < -0.24
    top = np.bincount(o2[~side]).argmax()
    assert (o2[~side] == top).mean() > 0.8 and (o2[side & (g2.mean[:, 1] < -0.05)] == top).mean() < 0.2


def test_fragments_join_their_object_or_are_dropped_as_clutter():
    """Labels on a 40 x 20 x 1 voxel slab: object A (x < 20, grey) holding a grey 3 x 3 patch of its
    own id 3; object B (x >= 22, grey); a red 2-voxel-wide strip between them (id 2); an isolated
    small object far away (id 4)."""
    ijk = np.array([(i, j, 0) for i in range(40) for j in range(20)] + [(i, j, 0) for i in range(60, 64) for j in range(4)])
    V = len(ijk)
    xyz = (ijk + 0.5) * 0.01
    lab = np.tile([60.0, 0.0, 0.0], (V, 1))
    obj = np.where(ijk[:, 0] < 20, 0, 1)
    strip = (ijk[:, 0] >= 20) & (ijk[:, 0] < 22)
    obj[strip] = 2
    lab[strip] = [50.0, 60.0, 40.0]
    patch = (ijk[:, 0] >= 8) & (ijk[:, 0] < 11) & (ijk[:, 1] >= 8) & (ijk[:, 1] < 11)
    obj[patch] = 3
    obj[ijk[:, 0] >= 60] = 4
    g = VoxelGraph.build(xyz, lab.astype(np.float32), np.full(V, 0.001), np.tile([0, 0, 1.0], (V, 1)), 0.01,
                         origin=np.zeros(3))
    vox = g.lookup(ijk)
    o = np.full(len(g), -1)
    o[vox] = obj
    out, dropped = merge_small(g, o, min_voxels=50)
    back = out[vox]
    assert dropped == 1 and np.all(back[strip] == -1)  # clutter between A and B
    assert len(set(back[(ijk[:, 0] < 20)])) == 1  # the patch joined A
    assert back[ijk[:, 0] >= 60][0] >= 0 and len(set(back[ijk[:, 0] >= 60])) == 1  # alone: stays
    assert len(set(back[back >= 0])) == 3


def test_floor_left_among_the_objects_becomes_structure():
    """With one plane allowed, RANSAC finds a wall and stops; the floor, left as a big object, is
    recognised as floor (level, flat, far below the cameras) and becomes structure at the height
    RANSAC finds it at when it may."""
    from samv3d.segment.geometric import GeometricConfig, segment_geometric
    from samv3d.synth_room import make_room

    r = make_room(seed=0, size=(240, 320), views=5, pairs=1, flat=1)
    one = segment_geometric(r.scene.geometry, GeometricConfig(max_planes=1), images=r.scene.frames.images)
    roles = [s["role"] for s in one.meta["structure"]]
    assert roles == ["wall", "floor"] and one.meta["fragments"]["floor_from_objects"] == 1, roles
    two = segment_geometric(r.scene.geometry, GeometricConfig(max_planes=2), images=r.scene.frames.images)
    assert [s["role"] for s in two.meta["structure"]] == ["wall", "floor"] and "floor_from_objects" not in two.meta["fragments"]
    f1, f2 = one.meta["structure"][1], two.meta["structure"][1]
    assert abs(f1["height"] - f2["height"]) < 0.01 and f1["n_voxels"] > 0.8 * f2["n_voxels"]


def test_colour_change_crossed_only_where_the_regions_meet_convexly():
    """A 40 x 24 voxel slab, light on the left (x < 20, L 80) and dark on the right (L 50: a
    colour change beyond ``color_merge``, within ``convex_color``); each half is two atoms (rows
    y < 6 and y >= 6 with normals tilted 30 degrees apart, joined across a convex fold). The two
    halves meet convexly along the first 6 rows only (a rim contact) and in a concave crease along
    the other 18 (normals set by hand). The convex spot alone used to join the halves; the whole
    boundary between the two same-coloured regions is mostly a crease, so they stay apart, and
    each half stays whole."""
    ijk = np.array([(i, j, 0) for i in range(40) for j in range(24)])
    V = len(ijk)
    left = ijk[:, 0] < 20
    lab = np.where(left[:, None], [80.0, 0.0, 0.0], [50.0, 0.0, 0.0])
    g = VoxelGraph.build((ijk + 0.5) * 0.01, lab.astype(np.float32), np.full(V, 0.001), np.tile([0, 0, 1.0], (V, 1)),
                         0.01, origin=np.zeros(3))
    vox = g.lookup(ijk)
    low = ijk[:, 1] < 6
    s, t = 0.26, np.where(low, -0.26, 0.26)  # x tilt (towards / away from the other half), y tilt (the fold)
    sx = np.where(low, np.where(left, -s, s), np.where(left, s, -s))  # convex at the low rows, concave above
    n = np.c_[sx, t, np.ones(V)]
    g.normal[vox] = n / np.linalg.norm(n, axis=1, keepdims=True)
    old = segment_objects(g, np.ones(V, bool), group_convex=False)[vox]
    new = segment_objects(g, np.ones(V, bool))[vox]
    assert len(set(old)) == 1  # the convex spot joined light and dark
    assert len(set(new[left])) == 1 and len(set(new[~left])) == 1 and new[left][0] != new[~left][0]


def test_raised_pieces_of_one_toy_join_each_other_not_the_paper_under_it():
    """A grey sheet of paper (40 x 20 x 1 voxels, one object) and on it a two-coloured toy two
    voxels tall (a red and a blue half, 80 voxels each: two fragments). Each half shares more edges
    with the paper than with the other half and none of them has the paper's colour: as clutter
    they used to be dropped. The toy stands above the support (raised), the paper lies in it: the
    paper leaves the halves' boundary, so each half is enclosed by the other and they join,
    whatever their colours, into one object apart from the paper."""
    paper = [(i, j, 0) for i in range(40) for j in range(20)]
    toy = [(i, j, k) for i in range(10, 20) for j in range(5, 13) for k in (1, 2)]
    ijk = np.array(paper + toy)
    V = len(ijk)
    is_toy = np.arange(V) >= len(paper)
    red = is_toy & (ijk[:, 0] < 15)
    lab = np.tile([70.0, 0.0, 0.0], (V, 1))
    lab[red] = [45.0, 60.0, 40.0]
    lab[is_toy & ~red] = [40.0, 10.0, -50.0]
    g = VoxelGraph.build((ijk + 0.5) * 0.01, lab.astype(np.float32), np.full(V, 0.001), np.tile([0, 0, 1.0], (V, 1)),
                         0.01, origin=np.zeros(3))
    vox = g.lookup(ijk)
    o = np.full(len(g), -1)
    o[vox] = np.where(is_toy, np.where(red, 1, 2), 0)
    raised = np.zeros(len(g))
    raised[vox[is_toy]] = 1.0
    before, dropped = merge_small(g, o, min_voxels=200)
    assert dropped == 2 and np.all(before[vox[is_toy]] == -1)
    after, dropped = merge_small(g, o, min_voxels=200, raised=raised)
    t = after[vox[is_toy]]
    assert dropped == 0 and len(set(t)) == 1 and t[0] >= 0 and t[0] != after[vox[0]]


def _boxes_on_a_table(blue_x):
    """A grey table top (40 x 20 x 1 voxels), a magenta box on it (10 x 8 x 4 voxels: 320) and a
    blue box two voxels tall touching it over ``blue_x``; (graph, voxel of each ijk, part, raised)."""
    table = [(i, j, 0) for i in range(40) for j in range(20)]
    mag = [(i, j, k) for i in range(10, 20) for j in range(5, 13) for k in range(1, 5)]
    blue = [(i, j, k) for i in blue_x for j in range(5, 13) for k in (1, 2)]
    ijk = np.array(table + mag + blue)
    V = len(ijk)
    part = np.r_[np.zeros(len(table), int), np.ones(len(mag), int), np.full(len(blue), 2)]
    lab = np.tile([70.0, 0.0, 0.0], (V, 1))
    lab[part == 1] = [40.0, 52.0, -33.0]
    lab[part == 2] = [27.0, 31.0, -52.0]  # 29.5 from the magenta: beyond the 25 colour gate
    g = VoxelGraph.build((ijk + 0.5) * 0.01, lab.astype(np.float32), np.full(V, 0.001), np.tile([0, 0, 1.0], (V, 1)),
                         0.01, origin=np.zeros(3))
    vox = g.lookup(ijk)
    o = np.full(len(g), -1)
    o[vox] = part
    raised = np.zeros(len(g))
    raised[vox[part > 0]] = 1.0
    return g, vox, o, part, raised


def test_small_raised_object_beside_a_whole_one_of_another_colour_stays_apart():
    """A blue box mostly hidden behind a magenta one it touches (6 x 8 x 2 voxels: 96, a fragment;
    the magenta box, 320 voxels, is whole), both standing above the table (raised). The blue box
    is not a piece of the magenta one, nor clutter: it stays apart (seed 7 of bench_segment_room
    joined them, the blue box 0.075 IoU). A blue bit of 16 voxels (fringe) still joins it."""
    g, vox, o, part, raised = _boxes_on_a_table(range(4, 10))
    out, dropped = merge_small(g, o, min_voxels=200, raised=raised)
    b, m = out[vox[part == 2]], out[vox[part == 1]]
    assert dropped == 0 and len(set(b)) == 1 and b[0] >= 0 and b[0] != m[0] and b[0] != out[vox[0]]
    old, _ = merge_small(g, o, min_voxels=200, raised=raised, part_share=1.0)  # the rule off
    assert np.all(old[vox[part == 2]] == old[vox[part == 1]][0])
    g, vox, o, part, raised = _boxes_on_a_table(range(9, 10))  # 1 x 8 x 2 = 16 voxels
    out, dropped = merge_small(g, o, min_voxels=200, raised=raised)
    assert dropped == 0 and np.all(out[vox[part == 2]] == out[vox[part == 1]][0])


def _box_on_table_graph():
    """A grey table top (30 x 20 voxels, k = 0) with a blue box (6 x 6 x 4 voxels, k = 1..4) on it,
    the box's bottom layer (k = 1) left inside the table segment as the noise band leaves it, and
    the table voxels under the box (mixed voxels: blue too); a darker grey patch (a shadow) beside
    the box. (graph, voxel of each ijk, ijk, colour part: 0 table, 1 box, 2 shadow)."""
    ijk = np.array([(i, j, 0) for i in range(30) for j in range(20)] +
                   [(i, j, k) for i in range(10, 16) for j in range(6, 12) for k in range(1, 5)])
    part = np.zeros(len(ijk), int)
    part[(ijk[:, 0] >= 10) & (ijk[:, 0] < 16) & (ijk[:, 1] >= 6) & (ijk[:, 1] < 12)] = 1
    part[(ijk[:, 2] == 0) & (ijk[:, 0] >= 16) & (ijk[:, 0] < 19) & (ijk[:, 1] >= 6) & (ijk[:, 1] < 12)] = 2
    lab = np.array([[70.0, 2.0, 15.0], [27.0, 31.0, -52.0], [48.0, 2.0, 12.0]])[part]
    g = VoxelGraph.build((ijk + 0.5) * 0.01, lab.astype(np.float32), np.full(len(ijk), 0.001),
                         np.tile([0, 0, 1.0], (len(ijk), 1)), 0.01, origin=np.zeros(3))
    return g, g.lookup(ijk), ijk, part


def test_box_foot_inside_the_table_band_goes_to_the_box_by_colour_not_the_shadow():
    """Seed 7 of bench_segment_room: 6 % of a blue box's pixels went to the table, its bottom
    centimetre being inside the table's noise band. Colour tells them apart: the blue foot (ring 1)
    and the blue mixed voxels under it (ring 2) join the box; the grey table and a shadow beside
    the box (darker only: lightness counts half) stay structure."""
    from samv3d.segment.structure import release_rims

    g, vox, ijk, part = _box_on_table_graph()
    for rings, want_under in ((1, False), (2, True)):
        seg = np.full(len(g), -1)
        obj = np.full(len(g), -1)
        in_table = ijk[:, 2] <= 1
        seg[vox[in_table]] = 0
        obj[vox[~in_table]] = 0
        segments = [{"normal": [0.0, 0.0, 1.0], "offset": -0.005, "role": "horizontal_surface", "n_voxels": int(in_table.sum())}]
        moved = release_rims(g, seg, segments, obj, rings=rings)
        foot = vox[(part == 1) & (ijk[:, 2] == 1)]
        under = vox[(part == 1) & (ijk[:, 2] == 0)]
        assert np.all(obj[foot] == 0) and np.all(seg[foot] == -1)
        assert np.all(obj[under] == 0) == want_under and np.all(seg[under] == 0) != want_under
        assert np.all(seg[vox[part == 0]] == 0) and np.all(seg[vox[part == 2]] == 0)  # table, shadow
        assert moved == len(foot) + want_under * len(under)
        assert segments[0]["n_voxels"] == int((seg == 0).sum())


def test_dust_of_a_box_joins_it_past_a_nearer_object_of_another_colour():
    """Seed 7 of bench_segment_room: the face of a blue box that only one view sees, at a grazing
    angle, is islands of 11 and 4 voxels 5-7 voxels off the rest of the box, 3 voxels from a magenta
    box; ``min_cluster_voxels`` dropped them (67 of the box's pixels in that view). A blue island
    joins the blue box within the radius; one beyond it, and a grey one, do not."""
    from samv3d.segment.objects import adopt_dust

    blue_box = [(i, j, k) for i in range(0, 5) for j in range(0, 5) for k in range(0, 4)]  # 100
    magenta = [(i, j, k) for i in range(9, 14) for j in range(0, 5) for k in range(0, 4)]  # 100
    near = [(i, j, 0) for i in range(9, 12) for j in range(7, 11)]  # 12: 3 from magenta, >= 5 from blue
    far = [(i, j, 0) for i in range(0, 3) for j in range(16, 20)]  # 12: 12 from the blue box
    grey = [(i, j, 0) for i in range(0, 3) for j in range(7, 11)]  # 12: 3 from the blue box, grey
    ijk = np.array(blue_box + magenta + near + far + grey)
    part = np.repeat([0, 1, 2, 3, 4], [len(blue_box), len(magenta), len(near), len(far), len(grey)])
    lab = np.array([[27.0, 31.0, -52.0], [40.0, 52.0, -33.0], [26.0, 30.0, -49.0], [27.0, 31.0, -52.0],
                    [60.0, 0.0, 0.0]])[part]
    g = VoxelGraph.build((ijk + 0.5) * 0.01, lab.astype(np.float32), np.full(len(ijk), 0.001),
                         np.tile([0, 0, 1.0], (len(ijk), 1)), 0.01, origin=np.zeros(3))
    vox = g.lookup(ijk)
    obj = np.full(len(g), -1)
    obj[vox] = part
    assert adopt_dust(g, obj, min_voxels=30, radius=8.0) == 1
    assert np.all(obj[vox[part == 2]] == 0)  # joined the blue box, not the nearer magenta one
    assert np.all(obj[vox[part == 3]] == 3) and np.all(obj[vox[part == 4]] == 4)
    assert np.all(obj[vox[part == 1]] == 1)
