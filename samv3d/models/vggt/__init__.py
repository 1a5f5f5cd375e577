"""samv3d's own VGGT (facebookresearch/vggt) implementation, checkpoint-compatible with VGGT-1B.

Modules: ``rope`` (2-D RoPE), ``layers`` (attention, MLP, blocks), ``dino`` (DINOv2 patch embed),
``aggregator``, ``camera_head``, ``dpt_head``, ``track_head``, ``pose_encoding``, ``model``
(:class:`VGGT`, :func:`load_vggt`).
"""

from samv3d.models.vggt.aggregator import Aggregator
from samv3d.models.vggt.camera_head import CameraHead
from samv3d.models.vggt.dino import DinoPatchEmbed
from samv3d.models.vggt.dpt_head import DPTHead
from samv3d.models.vggt.model import VGGT, load_vggt
from samv3d.models.vggt.pose_encoding import (
    extri_intri_to_pose_encoding,
    pose_encoding_to_extri_intri,
    unproject_depth_map_to_point_map,
)
from samv3d.models.vggt.track_head import TrackHead

__all__ = [
    "VGGT",
    "load_vggt",
    "Aggregator",
    "CameraHead",
    "DinoPatchEmbed",
    "DPTHead",
    "TrackHead",
    "pose_encoding_to_extri_intri",
    "extri_intri_to_pose_encoding",
    "unproject_depth_map_to_point_map",
]
