"""Segment Anything (SAM), our own port that loads the official checkpoints unchanged.

Modules: ``image_encoder`` (ViT), ``prompt_encoder``, ``two_way_transformer``, ``mask_decoder``,
``common`` (LayerNorm2d, MLPs), ``transforms`` (resize / preprocess / postprocess), ``model``
(the ``Sam`` wrapper, builders, ``load_sam``), ``predictor`` (encode once, prompt many),
``parity`` (golden-case runner).
"""

from .image_encoder import ImageEncoderViT
from .mask_decoder import MaskDecoder
from .model import SAM_CHECKPOINTS, SAM_VARIANTS, Sam, build_sam, build_sam_from_config, load_sam, sam_config
from .predictor import SamPredictor
from .prompt_encoder import PositionEmbeddingRandom, PromptEncoder
from .transforms import ResizeLongestSide, postprocess_masks, preprocess
from .two_way_transformer import TwoWayTransformer

__all__ = [
    "ImageEncoderViT",
    "PromptEncoder",
    "PositionEmbeddingRandom",
    "TwoWayTransformer",
    "MaskDecoder",
    "Sam",
    "SamPredictor",
    "SAM_VARIANTS",
    "SAM_CHECKPOINTS",
    "sam_config",
    "build_sam",
    "build_sam_from_config",
    "load_sam",
    "ResizeLongestSide",
    "preprocess",
    "postprocess_masks",
]
