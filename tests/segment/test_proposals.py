"""SAM automatic mask proposals (spec §3.2): filter order and operators, NMS, sort, top-k,
coordinates, on hand-made decoder outputs and on the tiny golden SAM."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch

from samv3d.segment.proposals import ProposalGenerator

S = 32  # SAM input square of the fake model; low-res logits are S x S too (G = 8)


def _rect(x0, y0, x1, y1, low=None, value=5.0):
    """32x32 logits: -5 outside, ``value`` on the inclusive rectangle; ``low`` pixels set to 0.5."""
    m = np.full((S, S), -5.0, np.float32)
    m[y0:y1 + 1, x0:x1 + 1] = value
    for (x, y) in low or []:
        m[y, x] = 0.5  # > 0 (in the mask) but not > 1: counts against stability
    return m


# candidate index = point * 3 + mask level; (logits, predicted IoU)
CANDIDATES = [
    (_rect(0, 0, 3, 3), 0.95),                                  # 0 kept (16 px)
    (_rect(6, 0, 8, 3), 0.88),                                  # 1 IoU exactly 0.88: dropped (strict >)
    (_rect(10, 0, 14, 3, low=[(10, 0)]), 0.95),                 # 2 stability 19/20 = 0.95: kept (>=)
    (_rect(0, 20, 4, 24, value=0.5), 0.99),                     # 3 stability 0: dropped
    (_rect(20, 0, 23, 3, low=[(20, 0), (21, 0)]), 0.90),        # 4 stability 14/16: dropped
    (_rect(0, 10, 4, 14), 0.97),                                # 5 kept, best
    (_rect(0, 10, 4, 13), 0.96),                                # 6 box IoU 12/16 = 0.75 with 5: NMS drops it
    (_rect(10, 10, 14, 14), 0.95),                              # 7 kept, ties 0 on (IoU, stab), larger area
    (_rect(20, 10, 23, 13), 0.95),                              # 8 kept, full tie with 0: after 0
    (_rect(28, 28, 29, 29), 0.90),                              # 9 kept
    (np.full((S, S), -5.0, np.float32), 0.95),                  # 10 empty: stability 0/0 = NaN, dropped
    (_rect(20, 20, 25, 20), 0.93),                              # 11 one-row box (zero area): kept
]
EXPECTED_ORDER = [5, 7, 0, 8, 2, 11, 9]


class FakeDecoderGenerator(ProposalGenerator):
    """Replaces the SAM decoder call by the hand-made table above (keyed by grid point)."""

    def __init__(self, grid_xy, **kw):
        sam = types.SimpleNamespace(img_size=S, mask_threshold=0.0)
        super().__init__(sam, points_per_side=2, **kw)
        self.grid_xy = np.asarray(grid_xy, np.float64)
        self.calls = []

    def _decode(self, emb, coords):
        c = coords.cpu().numpy()
        self.calls.append(c)
        low, iou = [], []
        for p in c:
            i = int(np.flatnonzero(np.all(np.isclose(self.grid_xy, p), axis=1))[0])
            low.append(np.stack([CANDIDATES[3 * i + k][0] for k in range(3)]))
            iou.append([CANDIDATES[3 * i + k][1] for k in range(3)])
        return torch.from_numpy(np.stack(low)), torch.tensor(iou, dtype=torch.float32)


GRID = [(8, 8), (24, 8), (8, 24), (24, 24)]  # 2x2 cell centres of the 32-px square, row-major


def test_filters_nms_and_order_on_hand_made_logits():
    gen = FakeDecoderGenerator(GRID, points_per_batch=3)  # 4 points -> batches of 3 and 1
    pr = gen.from_embedding(torch.zeros(1, 4, 8, 8), (S, S))
    # grid points were decoded in row-major order, 3 then 1 per call, in the input frame
    assert [len(c) for c in gen.calls] == [3, 1]
    np.testing.assert_allclose(np.concatenate(gen.calls), GRID)
    assert pr.stats == {"decoded": 12, "iou": 11, "stability": 8, "crop_edge": 8, "nms": 7}
    order = EXPECTED_ORDER
    iou = np.array([CANDIDATES[i][1] for i in order], np.float32)
    np.testing.assert_array_equal(pr.predicted_iou, iou)
    np.testing.assert_allclose(pr.stability_score, [1, 1, 1, 1, 0.95, 1, 1], rtol=1e-7)
    np.testing.assert_array_equal(pr.area, [25, 25, 16, 16, 20, 6, 4])
    for j, i in enumerate(order):
        np.testing.assert_array_equal(pr.masks[j], CANDIDATES[i][0] > 0)
    np.testing.assert_array_equal(pr.boxes[0], [0, 10, 4, 14])
    np.testing.assert_array_equal(pr.boxes_xywh[0], [0, 10, 4, 4])
    np.testing.assert_array_equal(pr.points, [GRID[i // 3] for i in order])
    np.testing.assert_array_equal(pr.crop_boxes, np.tile([0, 0, S, S], (7, 1)))
    assert pr.n_candidates == 7 and pr.masks.dtype == bool


def test_top_k_cut_and_disabled_filters():
    gen = FakeDecoderGenerator(GRID, points_per_batch=64, max_proposals=4)
    pr = gen.from_embedding(torch.zeros(4, 8, 8), (S, S))
    assert len(gen.calls) == 1
    assert len(pr) == 4 and pr.n_candidates == 7
    np.testing.assert_array_equal(pr.predicted_iou, np.float32([CANDIDATES[i][1] for i in EXPECTED_ORDER[:4]]))
    # thresholds <= 0 disable the filters; NMS 1.0 suppresses nothing; the empty mask is skipped
    gen = FakeDecoderGenerator(GRID, pred_iou_thresh=0, stability_score_thresh=0, box_nms_thresh=1.0,
                               max_proposals=None)
    pr = gen.from_embedding(torch.zeros(4, 8, 8), (S, S))
    assert pr.stats["iou"] == 12 and pr.stats["stability"] == 12 and pr.stats["nms"] == 12
    assert len(pr) == 11  # candidate 10 (empty) is dropped after sorting
    assert np.all(pr.area > 0)
    assert pr.predicted_iou[0] == np.float32(0.99)  # candidate 3 (stability 0) now first


def test_box_nms_threshold_is_strict():
    # IoU(5, 6) = 0.75: a 0.75 threshold keeps both, 0.74 drops 6
    gen = FakeDecoderGenerator(GRID, box_nms_thresh=0.75, max_proposals=None)
    assert gen.from_embedding(torch.zeros(4, 8, 8), (S, S)).stats["nms"] == 8
    gen = FakeDecoderGenerator(GRID, box_nms_thresh=0.74, max_proposals=None)
    assert gen.from_embedding(torch.zeros(4, 8, 8), (S, S)).stats["nms"] == 7


def test_original_size_points_and_mask_resolution():
    """A squashed embedding of a 16 x 24 (H x W) frame: grid points are taken in the frame and
    mapped into the square (x * 32 / 24, y * 32 / 16); masks come back at 16 x 24 through SAM's
    post-processing (bilinear to the square, then to the frame)."""
    gen = FakeDecoderGenerator(GRID, max_proposals=None, stability_score_thresh=0)
    pr = gen.from_embedding(torch.zeros(4, 8, 8), (16, 24))
    np.testing.assert_allclose(np.concatenate(gen.calls), GRID)  # e.g. (6, 4) * (32/24, 32/16) = (8, 8)
    assert pr.masks.shape[1:] == (16, 24)
    # candidate 5 (rows 10..14, cols 0..4 of the square) resized to 16 x 24
    j = int(np.flatnonzero(pr.predicted_iou == np.float32(0.97))[0])
    lo = torch.from_numpy(CANDIDATES[5][0])[None, None]
    ref = torch.nn.functional.interpolate(lo, (16, 24), mode="bilinear", align_corners=False)[0, 0]
    np.testing.assert_array_equal(pr.masks[j], (ref > 0).numpy())
    assert pr.stability_score[j] == pytest.approx(float((ref > 1).sum() / (ref > -1).sum()))
    np.testing.assert_allclose(pr.points[j], [18.0, 4.0])  # its grid point (0.75 W, 0.25 H) in the frame


@pytest.fixture(scope="module")
def sam_tiny(golden_dir):
    from samv3d.models.sam import build_sam_from_config

    case = torch.load(golden_dir / "sam_tiny.pt", map_location="cpu", weights_only=True)
    sam = build_sam_from_config(case["config"])
    sam.load_state_dict(case["state_dict"])
    return sam.eval()


def test_real_sam_matches_predictor_per_point(sam_tiny):
    """With the tiny golden SAM, filters off and NMS 1.0, every proposal is one of the masks
    ``SamPredictor.predict`` gives for its grid point (multimask), with its IoU."""
    from samv3d.models.sam import SamPredictor

    rng = np.random.default_rng(3)
    image = (rng.random((40, 56, 3)) * 255).astype(np.uint8)
    gen = ProposalGenerator(sam_tiny, points_per_side=3, points_per_batch=4, pred_iou_thresh=0,
                            stability_score_thresh=0, box_nms_thresh=1.0, max_proposals=None)
    pr = gen.generate(image)
    pred = SamPredictor(sam_tiny)
    pred.set_image(image)
    ref = {}
    for p in np.unique(pr.points, axis=0):
        masks, ious, _ = pred.predict(p[None], np.array([1]), multimask_output=True)
        ref[tuple(p)] = (masks, ious)
    assert len(ref) == len(np.unique(pr.points, axis=0)) and len(pr) > 0
    for j in range(len(pr)):
        masks, ious = ref[tuple(pr.points[j])]
        k = int(np.argmin(np.abs(ious - pr.predicted_iou[j])))
        assert abs(float(ious[k]) - float(pr.predicted_iou[j])) < 1e-5
        assert (masks[k] != pr.masks[j]).sum() <= 2  # float noise can flip a logit ~0
    # shared embedding path = own encoding path
    emb, in_size = gen.embed(image)
    pr2 = gen.from_embedding(emb, image.shape[:2], input_size=in_size)
    np.testing.assert_array_equal(pr2.masks, pr.masks)
    np.testing.assert_array_equal(pr2.predicted_iou, pr.predicted_iou)
    # sorted by (IoU, stability, area) descending
    key = list(zip(pr.predicted_iou, pr.stability_score, pr.area))
    assert key == sorted(key, reverse=True)


def test_crop_layers(sam_tiny):
    rng = np.random.default_rng(4)
    image = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    gen = ProposalGenerator(sam_tiny, points_per_side=2, crop_n_layers=1, pred_iou_thresh=0,
                            stability_score_thresh=0, max_proposals=None)
    emb, in_size = gen.embed(image)
    with pytest.raises(ValueError, match="crop layers need the image"):
        gen.from_embedding(emb, image.shape[:2], in_size)
    pr = gen.generate(image)
    assert len(pr) >= 1
    for j in range(len(pr)):
        x0, y0, x1, y1 = pr.crop_boxes[j]
        ys, xs = np.nonzero(pr.masks[j])
        assert xs.min() >= x0 and xs.max() < x1 and ys.min() >= y0 and ys.max() < y1
        assert x0 <= pr.points[j, 0] < x1 and y0 <= pr.points[j, 1] < y1
        np.testing.assert_array_equal(pr.boxes[j], [xs.min(), ys.min(), xs.max(), ys.max()])
    # 1 + 4 crops x 4 points x 3 levels decoded
    assert pr.stats["decoded"] == 5 * 4 * 3


def test_fast_postprocess_is_bit_equal_to_sam_postprocess():
    from samv3d.models.sam.transforms import postprocess_masks
    from samv3d.segment.proposals import _postprocess

    low = torch.randn(3, 1, 16, 16, generator=torch.Generator().manual_seed(0)) * 4
    torch.testing.assert_close(_postprocess(low, (64, 64), (64, 64), 64), postprocess_masks(low, (64, 64), (64, 64), 64),
                               rtol=0, atol=0)
    torch.testing.assert_close(_postprocess(low, (48, 64), (30, 40), 64), postprocess_masks(low, (48, 64), (30, 40), 64),
                               rtol=0, atol=0)
