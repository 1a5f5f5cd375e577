"""mapping.associate: voxel co-occurrence, greedy one-mask-per-view grouping."""

from __future__ import annotations

import numpy as np

from mapping.associate import associate_masks, cooccurrence, overlap_scores, union_find_merge


def _brute(cells, labels):
    sets = {}
    for c, l in zip(cells.tolist(), labels.tolist()):
        sets.setdefault(l, set()).add(c)
    out = {}
    ls = sorted(sets)
    for i, a in enumerate(ls):
        for b in ls[i + 1 :]:
            n = len(sets[a] & sets[b])
            if n:
                out[(a, b)] = n
    return out, {k: len(v) for k, v in sets.items()}


def test_cooccurrence_matches_brute_force():
    rng = np.random.default_rng(0)
    pairs = np.unique(np.stack([rng.integers(0, 60, 800), rng.integers(0, 12, 800)], 1), axis=0)
    cells, labels = pairs[:, 0], pairs[:, 1]
    a, b, inter, sizes, sample = cooccurrence(cells, labels)
    want, wsizes = _brute(cells, labels)
    assert sample == 1 and sizes == wsizes
    assert dict(zip(zip(a.tolist(), b.tolist()), inter.tolist())) == want
    sc = overlap_scores(a, b, inter, sizes)
    i = 0
    assert sc[i] == inter[i] / min(sizes[int(a[i])], sizes[int(b[i])])


def test_cooccurrence_subsamples_when_too_many_pairs():
    cells = np.repeat(np.arange(2000), 30)
    labels = np.tile(np.arange(30), 2000)
    a, b, inter, sizes, sample = cooccurrence(cells, labels, max_pairs=200_000)
    assert sample > 1
    sc = overlap_scores(a, b, inter, sizes)
    np.testing.assert_allclose(sc, 1.0)  # every label covers every (kept) cell
    assert 2000 / sample * 0.5 < sizes[0] < 2000 / sample * 2


def test_union_find_respects_one_mask_per_frame():
    # masks 0 (frame 0), 1 (frame 1), 2 (frame 0): 0-1 strong, 1-2 weaker -> 2 cannot join
    a = np.array([0, 1]); b = np.array([1, 2]); s = np.array([0.9, 0.8])
    g = union_find_merge(3, a, b, s, 0.5, [{0}, {1}, {0}])
    assert g[0] == g[1] != g[2]
    g = union_find_merge(3, a, b, s, 0.5, None)  # plain union-find chains everything
    assert len(set(g.tolist())) == 1
    g = union_find_merge(3, a, b, s, 0.85, [{0}, {1}, {0}])
    assert g[0] == g[1] != g[2]


def test_associate_masks_groups_and_orders_by_size():
    # object A seen as masks 0 (f0), 2 (f1), 4 (f2); object B as 1, 3, 5; B larger
    rows = []
    for f in range(3):
        rows += [(c, 2 * f) for c in range(10 + f, 20 + f)]
        rows += [(c, 2 * f + 1) for c in range(100 + f, 130 + f)]
    r = np.array(rows)
    group, rep = associate_masks(r[:, 0], r[:, 1], 6, [{0}, {0}, {1}, {1}, {2}, {2}], threshold=0.5)
    assert group.tolist() == [1, 0, 1, 0, 1, 0]
    assert rep["groups"] == 2


def test_cooccurrence_same_for_sorted_and_shuffled_rows():
    # sorted rows skip the lexsort, small labels are counted by bincount: the same results
    rng = np.random.default_rng(1)
    pairs = np.unique(np.stack([rng.integers(0, 300, 4000), rng.integers(0, 40, 4000)], 1), axis=0)
    perm = rng.permutation(len(pairs))
    big = pairs.copy()
    big[:, 1] = big[:, 1] * 10**9  # labels too large for the bincount
    for p in (pairs, big):
        r0 = cooccurrence(p[:, 0], p[:, 1])
        r1 = cooccurrence(p[perm, 0], p[perm, 1])
        for x, y in zip(r0, r1):
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
            else:
                assert x == y
