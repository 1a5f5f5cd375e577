"""Instance palette: one fixed, distinguishable colour per instance id, and its inverse.

Every PLY colouring, render and overlay in samv3d takes its colours from here, so object 7 is the
same colour in ``scene.ply``, in every render and in every overlay, on every run.

- ids ``1..256`` use a fixed table (greedy farthest-point colours in CIELAB, Glasbey's method,
  seeded with Trubetskoy's 20 "simple distinct colours" minus black/white/grey/navy; no colour
  is near black, white or grey).
- ids ``257..65535`` use a fixed bijection of the id onto colours whose channels lie in
  [64, 254] (bright enough on the black render background); constants were chosen so none of
  them collides with the table, grey or the background.
- unassigned points (``-1``, any id <= 0 in point labels) are grey :data:`UNASSIGNED`;
  render background is :data:`BACKGROUND`.

:func:`ids_from_colors` inverts :func:`id_colors` exactly for ids ``1..MAX_DECODABLE_ID``, so
a flat (unlit, unblended) render decodes back to instance ids.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BACKGROUND",
    "UNASSIGNED",
    "MAX_DECODABLE_ID",
    "TABLE",
    "id_colors",
    "ids_from_colors",
    "scalar_colors",
]

#: render background colour (RGB)
BACKGROUND = (0, 0, 0)
#: colour of unassigned points (instance -1)
UNASSIGNED = (128, 128, 128)
#: largest id that :func:`ids_from_colors` decodes
MAX_DECODABLE_ID = 65535

_TABLE_HEX = (
    "e6194b", "3cb44b", "ffe119", "0082c8", "f58230", "911eb4", "46f0f0", "f032e6",
    "d2f53c", "fabed4", "008080", "dcbeff", "aa6e28", "800000", "aaffc3", "808000",
    "ffd7b4", "0000ff", "00ff00", "871e5a", "0069f0", "005a1e", "ff1e00", "ff3ca5",
    "4b3c87", "c36969", "c387ff", "e1e178", "00ff78", "87d2ff", "78a569", "694bff",
    "5a4b1e", "e178b4", "00ffb4", "69d20f", "f0b43c", "b400ff", "9678a5", "1ec396",
    "ffa578", "d23c1e", "0f5a78", "7896ff", "87b42d", "b42d96", "ff78f0", "b49669",
    "96ff87", "783c2d", "ff6987", "3c7800", "693c5a", "a50f3c", "78c3b4", "d2e1a5",
    "5a3cb4", "965ab4", "4b96b4", "3c694b", "c35aff", "f0c378", "ffa5ff", "c3b40f",
    "a5ff00", "4b5a00", "ff7869", "c30f69", "ff0f78", "004b87", "87b4ff", "00875a",
    "96d278", "781e87", "ff96a5", "00c3e1", "a54b2d", "6900c3", "c38796", "2d69c3",
    "00ffe1", "8769ff", "ff1ec3", "f05a00", "003cd2", "96964b", "00e12d", "00a500",
    "a55a87", "c3f069", "96f0ff", "f0002d", "e1a596", "ffe15a", "78784b", "001ee1",
    "b4870f", "2de178", "96694b", "ffa500", "b496f0", "69e196", "5a6996", "b44b00",
    "f000ff", "c33c3c", "b4f0d2", "783c00", "96a5d2", "a5ff5a", "00b4ff", "963c4b",
    "b400d2", "78d24b", "c30fb4", "c35ad2", "785a00", "5a9678", "c34b78", "783c78",
    "d296c3", "00a596", "7869b4", "1e4bb4", "00872d", "ffc30f", "7869e1", "a5b44b",
    "e1784b", "e1964b", "781eff", "5ab469", "965a69", "a5c300", "4b783c", "69e1c3",
    "d269c3", "ff69a5", "783cd2", "e1e13c", "78c396", "69963c", "78ff3c", "f069ff",
    "d2b44b", "c3785a", "69f05a", "ff69c3", "4b9600", "a54b96", "ff9687", "d24b96",
    "ffa5e1", "ff5a4b", "c3780f", "962d2d", "d20096", "d21e5a", "6987d2", "d2f096",
    "4b5a2d", "0087ff", "d20000", "962df0", "0078a5", "f0f000", "d2c387", "d287d2",
    "a5c396", "c34b5a", "96783c", "5a4b78", "a50000", "96a500", "c3d24b", "a55ae1",
    "ffd2ff", "e14bc3", "ff8700", "ff5a69", "69b400", "698700", "f0693c", "ffa53c",
    "00c378", "69ffc3", "a5e13c", "2dc3c3", "872d00", "00d24b", "2da5b4", "d27896",
    "b4c378", "f0b487", "b496d2", "c3964b", "961e4b", "d21e2d", "782d4b", "873cb4",
    "ff4b2d", "960096", "b40f78", "965a2d", "2d96f0", "d23cff", "f03c87", "005aff",
    "00a569", "ff87e1", "b43c1e", "ffd269", "a59600", "3cb4e1", "a578c3", "2d5a00",
    "00695a", "96ffa5", "e187f0", "78b44b", "ff87b4", "006978", "a5001e", "1ec30f",
    "b4c3ff", "78d269", "a5a5f0", "69782d", "00690f", "ffe1a5", "871e78", "00961e",
    "69875a", "5aa5e1", "3c873c", "693c96", "96e100", "a55a00", "00e1a5", "691ea5",
    "4b2dd2", "4ba578", "87781e", "ff965a", "a5f087", "69c3d2", "d2695a", "e16987",
    "00ff96", "96d25a", "d278ff", "e18700", "00ff5a", "6987b4", "2d69a5", "0f3cb4",
)

#: (256, 3) uint8 colours of ids 1..256
TABLE = np.array([[int(h[i : i + 2], 16) for i in (0, 2, 4)] for h in _TABLE_HEX], dtype=np.uint8)
TABLE.setflags(write=False)

# -- ids > 256: a bijection of 21-bit codes onto (64..254)^3 colours ------------------------------
_BITS = 21
_MASK = (1 << _BITS) - 1
_MUL = 0x1B3A5D  # odd, so invertible mod 2^21 (chosen: no id in 257..65535 hits a reserved colour)
_ADD = 0x0A3F17
_MUL_INV = pow(_MUL, -1, 1 << _BITS)
# 7-bit channel code b -> level 64 + b + b // 2 (strictly increasing, 64..254)
_LEVEL = (64 + np.arange(128) + np.arange(128) // 2).astype(np.uint8)
_LEVEL_INV = np.full(256, -1, dtype=np.int64)
_LEVEL_INV[_LEVEL] = np.arange(128)


def _mix(x: np.ndarray) -> np.ndarray:
    x = (x * _MUL + _ADD) & _MASK
    x ^= x >> 11
    return x


def _unmix(y: np.ndarray) -> np.ndarray:
    y = y ^ (y >> 11)  # inverse of x ^= x >> 11 on 21 bits (11 * 2 >= 21)
    return ((y - _ADD) * _MUL_INV) & _MASK


def _hashed_colors(ids: np.ndarray) -> np.ndarray:
    code = _mix(ids.astype(np.int64) & _MASK)
    out = np.empty(ids.shape + (3,), dtype=np.uint8)
    out[..., 0] = _LEVEL[(code >> 14) & 127]
    out[..., 1] = _LEVEL[(code >> 7) & 127]
    out[..., 2] = _LEVEL[code & 127]
    return out


_LOOKUP = np.vstack([np.array([UNASSIGNED], dtype=np.uint8), TABLE])
_LOOKUP.setflags(write=False)


def id_colors(ids) -> np.ndarray:
    """Palette colours of instance ids.

    Parameters
    ----------
    ids : (...) integer array
        Instance ids; values <= 0 (``-1`` unassigned, ``0`` none) get :data:`UNASSIGNED`.

    Returns
    -------
    (..., 3) uint8 RGB colours, stable across runs and machines.
    """
    ids = np.asarray(ids)
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        if not np.all(np.isfinite(ids)) or not np.all(ids == np.round(ids)):
            raise ValueError(f"id_colors: ids must be integers, got dtype {ids.dtype}")
    ids = ids.astype(np.int64)
    # one gather: row 0 of the lookup is UNASSIGNED (ids <= 0), row k the table's k-th colour;
    # ids past the table take their hashed colour over the last row
    out = np.take(_LOOKUP, np.clip(ids, 0, len(TABLE)), axis=0)  # a new array, also for one id
    big = ids > len(TABLE)
    if np.any(big):
        out[big] = _hashed_colors(ids[big])
    return out


def _pack(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.int64)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


_TABLE_KEYS = _pack(TABLE)
_TABLE_ORDER = np.argsort(_TABLE_KEYS)
_TABLE_SORTED = _TABLE_KEYS[_TABLE_ORDER]
_BG_KEY = int(_pack(np.array(BACKGROUND)))
_UN_KEY = int(_pack(np.array(UNASSIGNED)))


def ids_from_colors(image, strict: bool = False) -> np.ndarray:
    """Decode a flat instance render back to ids (inverse of :func:`id_colors`).

    Parameters
    ----------
    image : (..., 3) uint8
        RGB colours (a flat render: unlit, no blending).
    strict : bool
        Raise ``ValueError`` on colours that are not background, grey or a palette colour
        (instead of mapping them to 0).

    Returns
    -------
    (...) int32 ids: palette colours -> their id (1..MAX_DECODABLE_ID), :data:`UNASSIGNED` -> -1,
    :data:`BACKGROUND` and unknown colours -> 0.
    """
    img = np.asarray(image)
    if img.shape[-1:] != (3,) or img.dtype != np.uint8:
        raise ValueError(f"ids_from_colors: image must be (..., 3) uint8, got shape {img.shape} dtype {img.dtype}")
    key = _pack(img)
    out = np.zeros(key.shape, dtype=np.int32)
    # table ids
    pos = np.clip(np.searchsorted(_TABLE_SORTED, key), 0, len(_TABLE_SORTED) - 1)
    in_table = _TABLE_SORTED[pos] == key
    out[in_table] = (_TABLE_ORDER[pos[in_table]] + 1).astype(np.int32)
    out[key == _UN_KEY] = -1
    # hashed ids
    rest = ~in_table & (key != _UN_KEY) & (key != _BG_KEY)
    if np.any(rest):
        r, g, b = img[rest][:, 0], img[rest][:, 1], img[rest][:, 2]
        lr, lg, lb = _LEVEL_INV[r], _LEVEL_INV[g], _LEVEL_INV[b]
        ok = (lr >= 0) & (lg >= 0) & (lb >= 0)
        ids = np.zeros(len(r), dtype=np.int64)
        ids[ok] = _unmix((lr[ok] << 14) | (lg[ok] << 7) | lb[ok])
        ok &= (ids > len(TABLE)) & (ids <= MAX_DECODABLE_ID)
        if strict and not np.all(ok):
            bad = img[rest][~ok][0]
            raise ValueError(f"ids_from_colors: colour {tuple(int(c) for c in bad)} is not a palette colour")
        ids[~ok] = 0
        out[rest] = ids.astype(np.int32)
    return out


# viridis anchors (matplotlib's, sampled at 9 points), interpolated linearly
_VIRIDIS = np.array(
    [
        [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
        [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37],
    ],
    dtype=np.float64,
)


def scalar_colors(values, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Map scalars (consistency scores, confidences) to viridis colours.

    Parameters
    ----------
    values : (...) float; non-finite values get :data:`UNASSIGNED`.
    vmin, vmax : range mapped to the colormap ends (default: finite min / max).

    Returns
    -------
    (..., 3) uint8.
    """
    v = np.asarray(values, dtype=np.float64)
    fin = np.isfinite(v)
    if vmin is None:
        vmin = float(v[fin].min()) if fin.any() else 0.0
    if vmax is None:
        vmax = float(v[fin].max()) if fin.any() else 1.0
    span = vmax - vmin if vmax > vmin else 1.0
    t = np.clip((np.where(fin, v, vmin) - vmin) / span, 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i0 = np.minimum(np.floor(t).astype(np.int64), len(_VIRIDIS) - 2)
    w = (t - i0)[..., None]
    rgb = _VIRIDIS[i0] * (1 - w) + _VIRIDIS[i0 + 1] * w
    out = np.round(rgb).astype(np.uint8)
    out[~fin] = UNASSIGNED
    return out
