"""The benchmark's 1024 resize (legacy nearest labels, bilinear images) and crop resizing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from samv3d.eval import score_tracks
from samv3d.eval.resize import nearest_indices, resize_crop, resize_image_bilinear, resize_labels, resize_labels_benchmark
from samv3d.scene import Tracks


@pytest.mark.parametrize("shape", [(480, 640), (690, 920), (37, 53), (1024, 1024), (1500, 2000)])
def test_legacy_nearest_is_pytorch_nearest(shape):
    rng = np.random.default_rng(0)
    lab = rng.integers(0, 5000, shape)
    ref = F.interpolate(torch.from_numpy(lab.astype(np.float32))[None, None], size=(1024, 1024), mode="nearest")
    ref = ref[0, 0].numpy().astype(np.int64)
    out = resize_labels_benchmark(lab)
    assert out.dtype == np.int64 and out.shape == (1024, 1024)
    assert np.array_equal(out, ref)


def test_legacy_vs_center_offsets():
    # 480 -> 1024 (x 2.1333): legacy reads floor(i * 0.46875), centre floor((i + .5) * 0.46875)
    leg, cen = nearest_indices(480, 1024, "legacy"), nearest_indices(480, 1024, "center")
    assert leg[:6].tolist() == [0, 0, 0, 1, 1, 2]
    assert cen[:6].tolist() == [0, 0, 1, 1, 2, 2]
    assert leg[-1] == 479 and cen[-1] == 479
    assert np.all(np.diff(leg) >= 0) and np.all(np.diff(cen) >= 0)


@pytest.mark.parametrize("mode", ["legacy", "center"])
def test_crop_resize_equals_full_resize(mode):
    rng = np.random.default_rng(1)
    full = np.zeros((30, 41), bool)
    full[7:19, 12:30] = rng.random((12, 18)) < 0.6
    for dst in [(64, 64), (11, 13), (30, 41)]:
        want = resize_labels(full, dst, mode)
        r = resize_crop(7, 12, full[7:19, 12:30], (30, 41), dst, mode)
        got = np.zeros(dst, bool)
        if r is not None:
            y0, x0, c = r
            got[y0 : y0 + c.shape[0], x0 : x0 + c.shape[1]] = c
        assert np.array_equal(got, want), dst


def test_benchmark_protocol_resize():
    # GT 6x8 native; a perfect native prediction stays perfect at 1024 (same legacy rule)
    gt = np.zeros((6, 8), np.int32)
    gt[1:4, 2:7] = 3
    gt[4:6, 0:3] = 5
    maps = [gt, gt[::-1].copy()]
    r = score_tracks([m.copy() for m in maps], maps, 1024)
    assert r["target_size"] == [1024, 1024] and r["t_miou"] == 1.0 and r["o_iou"] == 1.0
    tr = Tracks.from_label_maps(maps)
    assert score_tracks(tr, maps, resize=1024)["t_miou"] == 1.0
    # a prediction made at 1024 from the legacy-resized GT is perfect in the 1024 protocol ...
    big = [resize_labels_benchmark(m) for m in maps]
    assert score_tracks(big, maps, resize=1024)["t_miou"] == 1.0
    # ... and at native resolution the pixel counts are exact pooled areas (6*8 frame: 15 + 6 px)
    r_native = score_tracks(maps, maps)
    assert r_native["per_object_metrics"][0]["frame_metrics"][0]["gt_area"] == 15
    # a 1024 prediction scored at native size goes through centre-aligned nearest
    cen = [resize_labels(m, (1024, 1024), "center") for m in maps]
    assert score_tracks(cen, maps)["t_miou"] == 1.0


def test_bilinear_image_resize_matches_half_pixel_centres():
    img = np.array([[[0, 0, 0], [100, 100, 100]], [[200, 200, 200], [40, 40, 40]]], np.uint8)
    out = resize_image_bilinear(img, 4)
    assert out.shape == (4, 4, 3) and out.dtype == np.float32
    # output pixel (0, 1) samples source x = (1 + .5) / 2 - .5 = 0.25 on row 0 (clamped y)
    assert out[0, 1, 0] == pytest.approx(25.0)
    assert out[0, 0, 0] == pytest.approx(0.0) and out[3, 3, 0] == pytest.approx(40.0)
