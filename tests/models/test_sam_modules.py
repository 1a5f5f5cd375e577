"""SAM building blocks against definitional references, on sizes other than the golden case."""

from __future__ import annotations

import math

import pytest
import torch

from samv3d.models.sam import build_sam_from_config
from samv3d.models.sam.image_encoder import Attention, Block, get_rel_pos
from samv3d.models.sam.prompt_encoder import PromptEncoder


def _tiny_config(img=160, patch=16, embed=32, heads=2, window=4, prompt_dim=16):
    g = img // patch
    return {
        "image_encoder": {"cls": "ImageEncoderViT", "kwargs": {
            "img_size": img, "patch_size": patch, "embed_dim": embed, "depth": 2,
            "num_heads": heads, "mlp_ratio": 2, "out_chans": prompt_dim, "qkv_bias": True,
            "norm_layer": "torch.nn.LayerNorm(eps=1e-6)", "use_rel_pos": True,
            "window_size": window, "global_attn_indexes": [1]}},
        "prompt_encoder": {"cls": "PromptEncoder", "kwargs": {
            "embed_dim": prompt_dim, "image_embedding_size": [g, g],
            "input_image_size": [img, img], "mask_in_chans": 8}},
        "mask_decoder": {"cls": "MaskDecoder", "kwargs": {
            "transformer_dim": prompt_dim, "num_multimask_outputs": 3, "iou_head_depth": 3,
            "iou_head_hidden_dim": 16,
            "transformer": {"cls": "TwoWayTransformer", "kwargs": {
                "depth": 2, "embedding_dim": prompt_dim, "mlp_dim": 32, "num_heads": 2}}}},
        "sam": {"pixel_mean": [123.675, 116.28, 103.53], "pixel_std": [58.395, 57.12, 57.375]},
    }


def _randomize(module: torch.nn.Module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for t in list(module.parameters()):
            t.copy_(t.mean() + 0.3 * torch.randn(t.shape, generator=g))


@pytest.fixture(scope="module")
def tiny_sam():
    torch.manual_seed(0)
    sam = build_sam_from_config(_tiny_config())
    _randomize(sam)
    return sam.eval()


def _naive_attention(attn: Attention, x: torch.Tensor) -> torch.Tensor:
    """Explicit softmax attention with the rel-pos bias written out index by index."""
    B, H, W, C = x.shape
    nh = attn.num_heads
    hd = C // nh
    qkv = attn.qkv(x).reshape(B, H * W, 3, nh, hd).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]  # (B, nh, N, hd)
    logits = (q * hd**-0.5) @ k.transpose(-1, -2)
    if attn.use_rel_pos:
        # table row for query row i and key row k is i - k + (H - 1) (equal q/k sizes)
        ii = torch.arange(H)
        jj = torch.arange(W)
        th = attn.rel_pos_h
        tw = attn.rel_pos_w
        if th.shape[0] != 2 * H - 1:
            th = torch.nn.functional.interpolate(th.t()[None], size=2 * H - 1, mode="linear")[0].t()
        if tw.shape[0] != 2 * W - 1:
            tw = torch.nn.functional.interpolate(tw.t()[None], size=2 * W - 1, mode="linear")[0].t()
        Rh = th[ii[:, None] - ii[None, :] + H - 1]  # (H, H, hd)
        Rw = tw[jj[:, None] - jj[None, :] + W - 1]
        qg = q.reshape(B, nh, H, W, hd)
        bias = torch.zeros(B, nh, H, W, H, W)
        for a in range(H):
            for b in range(W):
                bh = (qg[:, :, a, b, None, :] * Rh[a][None, None]).sum(-1)  # (B, nh, H)
                bw = (qg[:, :, a, b, None, :] * Rw[b][None, None]).sum(-1)  # (B, nh, W)
                bias[:, :, a, b] = bh[..., :, None] + bw[..., None, :]
        logits = logits + bias.reshape(B, nh, H * W, H * W)
    out = logits.softmax(-1) @ v
    return attn.proj(out.transpose(1, 2).reshape(B, H, W, C))


@torch.no_grad()
def test_global_attention_with_rel_pos_matches_explicit_formula():
    torch.manual_seed(1)
    attn = Attention(24, num_heads=3, use_rel_pos=True, input_size=(5, 7))
    _randomize(attn, 1)
    x = torch.randn(2, 5, 7, 24)
    torch.testing.assert_close(attn(x), _naive_attention(attn, x), rtol=1e-5, atol=1e-5)


@torch.no_grad()
def test_attention_chunking_bounds_memory_without_changing_results(monkeypatch):
    torch.manual_seed(4)
    attn = Attention(16, num_heads=2, use_rel_pos=True, input_size=(4, 6))
    _randomize(attn, 4)
    x = torch.randn(5, 4, 6, 16)
    full = attn(x)
    monkeypatch.setattr(Attention, "max_bias_bytes", 2 * 24 * 24 * 4 * 2)  # 2 items per chunk
    torch.testing.assert_close(attn(x), full, rtol=1e-6, atol=1e-6)


@torch.no_grad()
def test_window_block_pads_with_unmasked_zero_tokens():
    """Grid 10 with window 4: padded to 12, the zero tokens act as keys (through qkv bias)."""
    torch.manual_seed(2)
    blk = Block(16, num_heads=2, mlp_ratio=2, use_rel_pos=True, window_size=4, input_size=(10, 10))
    _randomize(blk, 2)
    x = torch.randn(1, 10, 10, 16)
    ws = 4
    xn = blk.norm1(x)
    xp = torch.nn.functional.pad(xn, (0, 0, 0, 2, 0, 2))  # zeros after the norm
    out = torch.zeros_like(xp)
    for i in range(0, 12, ws):
        for j in range(0, 12, ws):
            out[:, i:i + ws, j:j + ws] = _naive_attention(blk.attn, xp[:, i:i + ws, j:j + ws])
    y = x + out[:, :10, :10]
    ref = y + blk.mlp(blk.norm2(y))
    torch.testing.assert_close(blk(x), ref, rtol=1e-5, atol=1e-5)
    # masking the padded tokens would give a different answer: the test can tell
    assert blk.attn.qkv.bias.abs().max() > 0.1


def test_get_rel_pos_resamples_tables_of_other_length():
    table = torch.arange(5, dtype=torch.float32)[:, None].repeat(1, 3)  # linear ramp 0..4
    r = get_rel_pos(4, 4, table)  # needs 7 rows: resampled
    assert r.shape == (4, 4, 3)
    # query 0 / key 0 sits at the centre of the resampled ramp
    centre = torch.nn.functional.interpolate(table.t()[None], size=7, mode="linear")[0, 0, 3]
    torch.testing.assert_close(r[0, 0, 0], centre)


@torch.no_grad()
def test_prompt_encoder_conventions():
    torch.manual_seed(3)
    pe = PromptEncoder(embed_dim=16, image_embedding_size=(6, 10), input_image_size=(96, 160),
                       mask_in_chans=8)
    _randomize(pe, 3)
    assert "pe_layer.positional_encoding_gaussian_matrix" in pe.state_dict()
    G = pe.pe_layer.positional_encoding_gaussian_matrix

    def fourier(x, y):  # normalised (x, y) -> encoding
        c = (2 * torch.tensor([x, y]) - 1) @ G * 2 * math.pi
        return torch.cat([c.sin(), c.cos()])

    coords = torch.tensor([[[10.0, 20.0], [150.0, 5.0], [3.0, 90.0]]])
    labels = torch.tensor([[1, 0, -1]], dtype=torch.int32)
    sparse, dense = pe((coords, labels), None, None)
    assert sparse.shape == (1, 4, 16)  # padding point appended (no boxes)
    w = [e.weight[0] for e in pe.point_embeddings]
    torch.testing.assert_close(sparse[0, 0], fourier(10.5 / 160, 20.5 / 96) + w[1])
    torch.testing.assert_close(sparse[0, 1], fourier(150.5 / 160, 5.5 / 96) + w[0])
    torch.testing.assert_close(sparse[0, 2], pe.not_a_point_embed.weight[0])
    torch.testing.assert_close(sparse[0, 3], pe.not_a_point_embed.weight[0])
    assert dense.shape == (1, 16, 6, 10)
    torch.testing.assert_close(dense[0, :, 2, 7], pe.no_mask_embed.weight[0])

    box = torch.tensor([[4.0, 8.0, 100.0, 60.0]])
    sparse_b, _ = pe((coords[:, :2], labels[:, :2]), box, None)
    assert sparse_b.shape == (1, 4, 16)  # no padding point with a box
    torch.testing.assert_close(sparse_b[0, 2], fourier(4.5 / 160, 8.5 / 96) + w[2])
    torch.testing.assert_close(sparse_b[0, 3], fourier(100.5 / 160, 60.5 / 96) + w[3])

    dpe = pe.get_dense_pe()
    assert dpe.shape == (1, 16, 6, 10)
    torch.testing.assert_close(dpe[0, :, 4, 1], fourier(1.5 / 10, 4.5 / 6))

    mask = torch.randn(2, 1, 24, 40)
    _, dense_m = pe(None, None, mask)
    assert dense_m.shape == (2, 16, 6, 10)
    assert not torch.allclose(dense_m[0], dense_m[1])


@torch.no_grad()
def test_batched_decode_equals_one_by_one(tiny_sam):
    sam = tiny_sam
    img = torch.rand(1, 3, 160, 160) * 255
    emb = sam.image_encoder(sam.preprocess(img[0])[None])
    pe = sam.prompt_encoder.get_dense_pe()
    prompt_sets = [
        ((torch.tensor([[[30.0, 40.0]]]), torch.tensor([[1]])), None),
        ((torch.tensor([[[10.0, 12.0], [100.0, 90.0], [140.0, 20.0]]]), torch.tensor([[1, 0, 1]])), None),
        ((torch.tensor([[[60.0, 60.0]]]), torch.tensor([[1]])), torch.tensor([[20.0, 30.0, 120.0, 110.0]])),
    ]
    sparse_list, singles = [], []
    for points, box in prompt_sets:
        sparse, dense = sam.prompt_encoder(points, box, None)
        sparse_list.append(sparse)
        singles.append(sam.mask_decoder(emb, pe, sparse, dense, multimask_output=True))
    assert len({s.shape[1] for s in sparse_list}) > 1  # different lengths: padding is exercised
    dense = sam.prompt_encoder.no_mask_embed.weight.reshape(1, -1, 1, 1).expand(1, -1, 10, 10)
    masks, iou = sam.mask_decoder.forward_batched(emb, pe, sparse_list, dense, multimask_output=True)
    assert masks.shape == (3, 3, 40, 40) and iou.shape == (3, 3)
    for i, (m1, i1) in enumerate(singles):
        torch.testing.assert_close(masks[i : i + 1], m1, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(iou[i : i + 1], i1, rtol=1e-4, atol=1e-5)
    # without the key mask the padded batch would differ: the mask is doing real work
    n = max(s.shape[1] for s in sparse_list)
    padded = torch.stack([torch.nn.functional.pad(s[0], (0, 0, 0, n - s.shape[1])) for s in sparse_list])
    unmasked, _ = sam.mask_decoder(emb, pe, padded, dense, multimask_output=True)
    assert (unmasked[0] - singles[0][0][0]).abs().max() > 1e-3


@torch.no_grad()
def test_decoder_per_set_image_embeddings_and_nonsquare_grid(tiny_sam):
    """Image batch = prompt batch (one embedding per set), on a 10 x 30 'panorama' grid."""
    dec = tiny_sam.mask_decoder
    torch.manual_seed(5)
    emb = torch.randn(2, 16, 10, 30)
    pe = torch.randn(1, 16, 10, 30)
    dense = torch.randn(2, 16, 10, 30)
    sparse = torch.randn(2, 3, 16)
    m, iou = dec(emb, pe, sparse, dense, multimask_output=False)
    assert m.shape == (2, 1, 40, 120) and iou.shape == (2, 1)
    for b in range(2):
        mb, ib = dec(emb[b : b + 1], pe, sparse[b : b + 1], dense[b : b + 1], multimask_output=False)
        torch.testing.assert_close(m[b : b + 1], mb, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(iou[b : b + 1], ib, rtol=1e-4, atol=1e-5)


@torch.no_grad()
def test_end_to_end_forward_shapes(tiny_sam):
    sam = tiny_sam
    img = torch.rand(3, 120, 160) * 255  # resized from 90 x 120
    out = sam([{"image": img, "original_size": (90, 120),
                "point_coords": torch.tensor([[[50.0, 60.0]]]), "point_labels": torch.tensor([[1]])}],
              multimask_output=True)[0]
    assert out["masks"].shape == (1, 3, 90, 120) and out["masks"].dtype == torch.bool
    assert out["low_res_logits"].shape == (1, 3, 40, 40)
    assert out["iou_predictions"].shape == (1, 3)
    with pytest.raises(ValueError, match="larger than the SAM input"):
        sam.preprocess(torch.rand(3, 200, 100))
