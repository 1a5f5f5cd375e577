"""Prompted single-image prediction with SAM: encode an image once, decode many prompts.

Same behaviour as the official ``SamPredictor``: the image (H, W, 3) uint8 RGB is resized so its
longest side is the model's input size, prompts are given in ORIGINAL image pixels (x, y) and are
scaled into the resized frame, masks come back at the original resolution (logits > 0).
"""

from __future__ import annotations

import numpy as np
import torch

from .model import Sam
from .transforms import ResizeLongestSide

__all__ = ["SamPredictor"]


class SamPredictor:
    """``set_image`` once, then ``predict`` (numpy) or ``predict_torch`` (batched tensors)."""

    def __init__(self, sam: Sam) -> None:
        self.model = sam
        self.transform = ResizeLongestSide(sam.img_size)
        self.reset_image()

    def reset_image(self) -> None:
        self.features: torch.Tensor | None = None
        self.original_size: tuple[int, int] | None = None
        self.input_size: tuple[int, int] | None = None

    @property
    def device(self) -> torch.device:
        return self.model.device

    @property
    def is_image_set(self) -> bool:
        return self.features is not None

    @torch.no_grad()
    def set_image(self, image: np.ndarray, image_format: str = "RGB") -> None:
        """image : (H, W, 3) uint8 in ``image_format`` ("RGB" or "BGR")."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
        if image_format not in ("RGB", "BGR"):
            raise ValueError(f"image_format must be 'RGB' or 'BGR', got {image_format!r}")
        if image_format != self.model.image_format:
            image = image[..., ::-1]
        resized = self.transform.apply_image(image)
        t = torch.as_tensor(resized, device=self.device).permute(2, 0, 1)[None].float()
        self.set_torch_image(t, image.shape[:2])

    @torch.no_grad()
    def set_torch_image(self, transformed_image: torch.Tensor, original_image_size: tuple[int, int]) -> None:
        """transformed_image : (1, 3, h, w) RGB 0-255, longest side already = img_size."""
        S = self.model.img_size
        if transformed_image.ndim != 4 or transformed_image.shape[1] != 3 or max(transformed_image.shape[2:]) != S:
            raise ValueError(
                f"transformed_image must be (1, 3, h, w) with longest side {S}, got "
                f"{tuple(transformed_image.shape)}"
            )
        self.reset_image()
        self.original_size = (int(original_image_size[0]), int(original_image_size[1]))
        self.input_size = (int(transformed_image.shape[2]), int(transformed_image.shape[3]))
        self.features = self.model.image_encoder(self.model.preprocess(transformed_image))

    def get_image_embedding(self) -> torch.Tensor:
        if self.features is None:
            raise RuntimeError("call set_image(...) before get_image_embedding()")
        return self.features

    def predict(
        self,
        point_coords: np.ndarray | None = None,
        point_labels: np.ndarray | None = None,
        box: np.ndarray | None = None,
        mask_input: np.ndarray | None = None,
        multimask_output: bool = True,
        return_logits: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One prompt set in original-image pixels.

        point_coords : (N, 2) (x, y); point_labels : (N,) 1 fg / 0 bg; box : (4,) x0, y0, x1, y1;
        mask_input : (1, 4g, 4g) low-res logits from a previous call.
        Returns masks ``(C, H, W)`` (bool, or float logits with ``return_logits``), IoU
        predictions ``(C,)`` and low-res logits ``(C, 4g, 4g)``.
        """
        if self.features is None:
            raise RuntimeError("call set_image(...) before predict(...)")
        dev = self.device
        coords = labels = boxes = masks = None
        if point_coords is not None:
            if point_labels is None:
                raise ValueError("point_labels must be given with point_coords")
            pc = np.asarray(point_coords, dtype=np.float64).reshape(-1, 2)
            pl = np.asarray(point_labels).reshape(-1)
            if pl.shape[0] != pc.shape[0]:
                raise ValueError(f"{pc.shape[0]} points but {pl.shape[0]} labels")
            pc = self.transform.apply_coords(pc, self.original_size)
            coords = torch.as_tensor(pc, dtype=torch.float32, device=dev)[None]
            labels = torch.as_tensor(pl, dtype=torch.int64, device=dev)[None]
        if box is not None:
            b = self.transform.apply_boxes(np.asarray(box, dtype=np.float64).reshape(1, 4), self.original_size)
            boxes = torch.as_tensor(b, dtype=torch.float32, device=dev)
        if mask_input is not None:
            masks = torch.as_tensor(np.asarray(mask_input), dtype=torch.float32, device=dev)[None]
        m, iou, low = self.predict_torch(coords, labels, boxes, masks, multimask_output, return_logits)
        return m[0].cpu().numpy(), iou[0].float().cpu().numpy(), low[0].float().cpu().numpy()

    @torch.no_grad()
    def predict_torch(
        self,
        point_coords: torch.Tensor | None,
        point_labels: torch.Tensor | None,
        boxes: torch.Tensor | None = None,
        mask_input: torch.Tensor | None = None,
        multimask_output: bool = True,
        return_logits: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Batched prompts already in the RESIZED frame: (B, N, 2), (B, N), (B, 4), (B, 1, 4g, 4g).

        Returns masks ``(B, C, H, W)``, IoU ``(B, C)``, low-res logits ``(B, C, 4g, 4g)``.
        """
        if self.features is None:
            raise RuntimeError("call set_image(...) before predict_torch(...)")
        points = (point_coords, point_labels) if point_coords is not None else None
        sparse, dense = self.model.prompt_encoder(points=points, boxes=boxes, masks=mask_input)
        low, iou = self.model.mask_decoder(
            image_embeddings=self.features,
            image_pe=self.model.prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=multimask_output,
        )
        masks = self.model.postprocess_masks(low, self.input_size, self.original_size)
        if not return_logits:
            masks = masks > self.model.mask_threshold
        return masks, iou, low
