"""SAM's mask decoder: a two-way transformer over [iou token, mask tokens, prompt tokens] and the
image embedding, then hypernetwork MLPs x upscaled image features -> mask logits.

``MaskDecoder.forward`` has the official signature and returns ``(masks, iou_pred)``:
``multimask_output=True`` gives masks 1..3, ``False`` mask 0. Low-res masks are 4x the embedding
grid (256x256 for the released models). The embedding grid need not be square (SAM-V decodes a
64 x 64N panorama).

Batched decoding: ``forward_batched`` decodes several prompt sets of *different* lengths in one
call. They are padded and the padding is masked out of attention (see
``two_way_transformer``), so each set's result equals its own one-by-one ``forward``.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from .common import MLP, LayerNorm2d
from .two_way_transformer import TwoWayTransformer

__all__ = ["MaskDecoder"]


def _expand_batch(name: str, x: Tensor, b: int) -> Tensor:
    if x.shape[0] == b:
        return x
    if x.shape[0] == 1:
        return x.expand(b, *x.shape[1:])
    raise ValueError(f"{name} has batch {x.shape[0]}; expected 1 or {b} (one per prompt set)")


class MaskDecoder(nn.Module):
    """Official constructor arguments and state-dict names (``transformer.*``, ``iou_token``,
    ``mask_tokens``, ``output_upscaling``, ``output_hypernetworks_mlps``, ``iou_prediction_head``)."""

    def __init__(
        self,
        *,
        transformer_dim: int,
        transformer: TwoWayTransformer,
        num_multimask_outputs: int = 3,
        activation: type[nn.Module] = nn.GELU,
        iou_head_depth: int = 3,
        iou_head_hidden_dim: int = 256,
    ) -> None:
        super().__init__()
        self.transformer_dim = transformer_dim
        self.transformer = transformer
        self.num_multimask_outputs = num_multimask_outputs
        self.iou_token = nn.Embedding(1, transformer_dim)
        self.num_mask_tokens = num_multimask_outputs + 1
        self.mask_tokens = nn.Embedding(self.num_mask_tokens, transformer_dim)
        self.output_upscaling = nn.Sequential(
            nn.ConvTranspose2d(transformer_dim, transformer_dim // 4, kernel_size=2, stride=2),
            LayerNorm2d(transformer_dim // 4),
            activation(),
            nn.ConvTranspose2d(transformer_dim // 4, transformer_dim // 8, kernel_size=2, stride=2),
            activation(),
        )
        self.output_hypernetworks_mlps = nn.ModuleList(
            MLP(transformer_dim, transformer_dim, transformer_dim // 8, 3)
            for _ in range(self.num_mask_tokens)
        )
        self.iou_prediction_head = MLP(
            transformer_dim, iou_head_hidden_dim, self.num_mask_tokens, iou_head_depth
        )

    # ------------------------------------------------------------------------------------------
    def forward(
        self,
        image_embeddings: Tensor,
        image_pe: Tensor,
        sparse_prompt_embeddings: Tensor,
        dense_prompt_embeddings: Tensor,
        multimask_output: bool,
        token_mask: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Predict masks for ``B`` prompt sets.

        image_embeddings : (1 or B, D, h, w); image_pe : (1 or B, D, h, w)
        sparse_prompt_embeddings : (B, N, D); dense_prompt_embeddings : (1 or B, D, h, w)
        token_mask : optional (B, N) bool, False marks padding prompt tokens (ignored).

        Returns low-res mask logits ``(B, C, 4h, 4w)`` and IoU predictions ``(B, C)``, with
        ``C = num_multimask_outputs`` if ``multimask_output`` else 1.
        """
        masks, iou_pred = self.predict_masks(
            image_embeddings, image_pe, sparse_prompt_embeddings, dense_prompt_embeddings,
            token_mask=token_mask,
        )
        sl = slice(1, None) if multimask_output else slice(0, 1)
        return masks[:, sl], iou_pred[:, sl]

    def predict_masks(
        self,
        image_embeddings: Tensor,
        image_pe: Tensor,
        sparse_prompt_embeddings: Tensor,
        dense_prompt_embeddings: Tensor,
        token_mask: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """All ``num_mask_tokens`` masks ``(B, T, 4h, 4w)`` and IoU predictions ``(B, T)``."""
        if sparse_prompt_embeddings.ndim != 3 or sparse_prompt_embeddings.shape[-1] != self.transformer_dim:
            raise ValueError(
                f"sparse_prompt_embeddings must be (B, N, {self.transformer_dim}), "
                f"got {tuple(sparse_prompt_embeddings.shape)}"
            )
        B = sparse_prompt_embeddings.shape[0]
        out_tokens = torch.cat([self.iou_token.weight, self.mask_tokens.weight], dim=0)
        out_tokens = out_tokens.unsqueeze(0).expand(B, -1, -1)
        tokens = torch.cat([out_tokens, sparse_prompt_embeddings], dim=1)
        full_mask = None
        if token_mask is not None:
            if token_mask.shape != sparse_prompt_embeddings.shape[:2]:
                raise ValueError(
                    f"token_mask must be (B, N) = {tuple(sparse_prompt_embeddings.shape[:2])}, "
                    f"got {tuple(token_mask.shape)}"
                )
            full_mask = torch.cat(
                [token_mask.new_ones((B, out_tokens.shape[1])), token_mask.bool()], dim=1
            )

        src = _expand_batch("image_embeddings", image_embeddings, B)
        src = src + _expand_batch("dense_prompt_embeddings", dense_prompt_embeddings, B)
        pos_src = _expand_batch("image_pe", image_pe, B)
        b, c, h, w = src.shape

        hs, src = self.transformer(src, pos_src, tokens, token_mask=full_mask)
        iou_token_out = hs[:, 0, :]
        mask_tokens_out = hs[:, 1 : 1 + self.num_mask_tokens, :]

        upscaled = self.output_upscaling(src.transpose(1, 2).reshape(b, c, h, w))
        hyper_in = torch.stack(
            [mlp(mask_tokens_out[:, i, :]) for i, mlp in enumerate(self.output_hypernetworks_mlps)],
            dim=1,
        )
        b, c, h, w = upscaled.shape
        masks = (hyper_in @ upscaled.reshape(b, c, h * w)).reshape(b, -1, h, w)
        iou_pred = self.iou_prediction_head(iou_token_out)
        return masks, iou_pred

    # ------------------------------------------------------------------------------------------
    def forward_batched(
        self,
        image_embeddings: Tensor,
        image_pe: Tensor,
        sparse_prompt_embeddings: Sequence[Tensor],
        dense_prompt_embeddings: Tensor,
        multimask_output: bool,
    ) -> tuple[Tensor, Tensor]:
        """Decode P prompt sets of possibly different lengths in one call.

        sparse_prompt_embeddings : P tensors ``(N_p, D)`` or ``(1, N_p, D)``
        image_embeddings / image_pe / dense_prompt_embeddings : (1 or P, D, h, w)

        Returns ``(P, C, 4h, 4w)`` logits and ``(P, C)`` IoU predictions, equal (to float
        rounding) to decoding each set alone with :meth:`forward`.
        """
        sets = [s[0] if s.ndim == 3 else s for s in sparse_prompt_embeddings]
        if not sets:
            raise ValueError("forward_batched needs at least one prompt set")
        for i, s in enumerate(sets):
            if s.ndim != 2 or s.shape[-1] != self.transformer_dim:
                raise ValueError(
                    f"prompt set {i} must be (N, {self.transformer_dim}), got {tuple(s.shape)}"
                )
        n_max = max(s.shape[0] for s in sets)
        D = self.transformer_dim
        ref = sets[0]
        sparse = ref.new_zeros((len(sets), n_max, D))
        mask = torch.zeros((len(sets), n_max), dtype=torch.bool, device=ref.device)
        for i, s in enumerate(sets):
            sparse[i, : s.shape[0]] = s
            mask[i, : s.shape[0]] = True
        token_mask = None if bool(mask.all()) else mask
        return self.forward(
            image_embeddings, image_pe, sparse, dense_prompt_embeddings, multimask_output,
            token_mask=token_mask,
        )
