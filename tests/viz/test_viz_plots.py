"""PR curves and consistency bars: real PNGs with the palette colours in them."""

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from PIL import Image  # noqa: E402

from viz.colors import TABLE, id_colors  # noqa: E402
from viz.plots import plot_consistency_bars, plot_pr_curves  # noqa: E402


def _has_colour(img, rgb, tol=3, min_px=20):
    return int(np.all(np.abs(img.astype(int) - np.asarray(rgb, int)) <= tol, axis=-1).sum()) >= min_px


def test_pr_curves_png(tmp_path):
    rec = np.linspace(0, 1, 11)
    p = plot_pr_curves(
        {"samv3d": (rec, 1 - 0.2 * rec), "baseline": (rec, 1 - 0.6 * rec)}, tmp_path / "pr.png", ap={"samv3d": 0.9}
    )
    img = np.asarray(Image.open(p).convert("RGB"))
    assert img.shape[0] > 200 and img.shape[1] > 200
    assert (np.any(img < 250, axis=-1)).mean() > 0.05  # axes, curves, text: a real picture
    assert _has_colour(img, TABLE[0]) and _has_colour(img, TABLE[1])  # one palette colour per method
    with pytest.raises(ValueError, match="equal 1-D"):
        plot_pr_curves({"x": ([0, 1], [1])}, tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()


def test_consistency_bars_png(tmp_path):
    ids = [3, 7, 12, 40]
    p = plot_consistency_bars(ids, [0.95, 0.4, 0.8, 0.99], tmp_path / "bars.png", threshold=0.5)
    img = np.asarray(Image.open(p).convert("RGB"))
    for i in ids:
        assert _has_colour(img, id_colors(i), tol=2, min_px=50), i  # each bar in its object's colour
    # taller score -> more pixels of that colour (bars are equally wide)
    n = {i: int(np.all(np.abs(img.astype(int) - id_colors(i).astype(int)) <= 2, axis=-1).sum()) for i in (3, 7)}
    assert n[3] > 1.5 * n[7]
