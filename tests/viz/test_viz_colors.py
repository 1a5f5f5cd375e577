"""Palette: fixed colours, uniqueness, exact inverse, scalar colormap."""

import numpy as np
import pytest

from viz.colors import BACKGROUND, MAX_DECODABLE_ID, TABLE, UNASSIGNED, id_colors, ids_from_colors, scalar_colors


def _hex(c):
    return "%02x%02x%02x" % tuple(int(x) for x in c)


def test_fixed_colours_are_stable():
    # these exact values are part of the file formats' look: changing them recolours every PLY
    got = [_hex(c) for c in id_colors([1, 2, 256, 257, 1000, 65535])]
    assert got == ["e6194b", "3cb44b", "0f3cb4", "fe8055", "64ef64", "884f97"]
    assert tuple(id_colors(-1)) == UNASSIGNED and tuple(id_colors(0)) == UNASSIGNED


def test_all_decodable_ids_unique_and_inverse_exact():
    ids = np.arange(1, MAX_DECODABLE_ID + 1)
    cols = id_colors(ids)
    packed = (cols[:, 0].astype(np.int64) << 16) | (cols[:, 1].astype(np.int64) << 8) | cols[:, 2]
    assert len(np.unique(packed)) == len(ids)
    assert not np.any(np.all(cols == UNASSIGNED, axis=1))
    assert not np.any(np.all(cols == BACKGROUND, axis=1))
    np.testing.assert_array_equal(ids_from_colors(cols), ids)
    # image-shaped input, with background and grey
    img = np.zeros((2, 3, 3), np.uint8)
    img[0, 0] = id_colors(7)
    img[0, 1] = UNASSIGNED
    img[1, 2] = id_colors(4242)
    np.testing.assert_array_equal(ids_from_colors(img), [[7, -1, 0], [0, 0, 4242]])


def test_table_is_distinguishable():
    import cv2

    lab = cv2.cvtColor(TABLE[None].astype(np.float32) / 255, cv2.COLOR_RGB2Lab)[0]
    d = np.linalg.norm(lab[:, None] - lab[None], axis=-1) + np.eye(len(lab)) * 1e9
    assert d[:20, :20].min() > 20  # the first 20 ids are clearly different
    assert d.min() > 10  # all 256 differ by more than a just-noticeable step
    chroma = np.hypot(lab[:, 1], lab[:, 2])
    assert chroma.min() > 20  # none is greyish (grey = unassigned)


def test_unknown_colour_strict():
    img = np.array([[[1, 2, 3]]], np.uint8)
    assert ids_from_colors(img)[0, 0] == 0
    with pytest.raises(ValueError, match="not a palette colour"):
        ids_from_colors(img, strict=True)


def test_scalar_colors_ends_and_nan():
    c = scalar_colors(np.array([0.0, 0.5, 1.0, np.nan]), 0.0, 1.0)
    assert tuple(c[0]) == (68, 1, 84) and tuple(c[2]) == (253, 231, 37)
    assert tuple(c[3]) == UNASSIGNED
    # monotone in brightness-ish: the green channel grows along viridis
    g = scalar_colors(np.linspace(0, 1, 20), 0, 1)[:, 1].astype(int)
    assert np.all(np.diff(g) >= 0)


def test_id_colors_lookup_matches_the_masked_reference():
    """id_colors' one gather gives the colours of the per-range masks it replaced."""
    from viz.colors import _hashed_colors

    def reference(ids):
        ids = np.asarray(ids).astype(np.int64)
        out = np.empty(ids.shape + (3,), dtype=np.uint8)
        out[...] = UNASSIGNED
        small = (ids >= 1) & (ids <= len(TABLE))
        out[small] = TABLE[ids[small] - 1]
        big = ids > len(TABLE)
        if np.any(big):
            out[big] = _hashed_colors(ids[big])
        return out

    rng = np.random.default_rng(3)
    cases = [rng.integers(-5, 300, 5000), rng.integers(-1, 65536, (40, 50)), np.array(-1), np.array(0), np.array(256),
             np.array(257), np.array([7]), np.zeros((3, 0), np.int64), rng.integers(0, 200, 10).astype(np.int32)]
    for ids in cases:
        got = id_colors(ids)
        assert got.dtype == np.uint8 and got.flags.writeable
        assert np.array_equal(got, reference(ids))
