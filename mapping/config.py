"""Configuration of the mapping stages: one frozen dataclass per stage, every knob documented.

``LiftConfig`` controls how pixels become points (``mapping.lift``); ``FuseConfig`` controls how
points become a voxel map with instance labels (``mapping.fuse``). Both map one-to-one onto the
``lift`` / ``fuse`` sections of a config file and onto CLI flags; ``from_dict`` rejects unknown
keys so a typo in a config file is an error, not a silently ignored setting.

>>> from mapping.config import LiftConfig, FuseConfig
>>> LiftConfig(depth_max=3.0, conf_min=2.0)            # doctest: +ELLIPSIS
LiftConfig(depth_min=0.0, depth_max=3.0, conf_min=2.0, ...)
>>> FuseConfig.from_dict({"voxel_size": 0.01}).voxel_size
0.01
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal, Mapping

from samv3d.config import config_from_dict

__all__ = ["LiftConfig", "FuseConfig"]


@dataclass(frozen=True)
class LiftConfig:
    """How depth pixels are lifted to world points (``mapping.lift``).

    Each filter removes points (or mask evidence) for one named reason, counted under that name
    in ``LiftedPoints.report``; filters run in the order of ``mapping.lift.POINT_FILTERS`` then
    ``EVIDENCE_FILTERS``, and a pixel is counted by the first one that removes it. Measured
    effects of the defaults: ``benchmarks/README.md``.
    """

    depth_min: float = 0.0
    """Drop points with z-depth below this (geometry units: metres when metric)."""
    depth_max: float = math.inf
    """Drop points with z-depth above this."""
    conf_min: float = 0.0
    """Drop pixels with depth confidence below this (VGGT's ``depth_conf`` >= 1, 5 = confident; sensors: 1); 0 off."""
    conf_drop_percentile: float = 0.0
    """Drop the lowest this-many percent of each frame's remaining confidences (VGGT's ``conf_thres``); 0 off."""
    flying_pixel_jump: float = 0.05
    """Drop pixels whose depth is more than this relative jump behind a valid 4-neighbour (edge interpolation); 0 off."""
    mask_depth_edge_px: int = 0
    """Mask pixels more than ``mask_depth_jump`` behind a pixel of the same mask within this radius cast no vote; 0 off."""
    mask_depth_jump: float = 0.05
    """Relative depth jump for ``mask_depth_edge_px``."""
    mask_silhouette_jump: float = 0.0
    """Cut masks along depth steps above this relative jump; parts behind the main part cast no vote; 0: use the slope."""
    mask_silhouette_slope: float = 6.0
    """The same cut with steps measured in pixel footprints (``slope * z / f``, resolution-independent); 0 off."""
    boundary_erosion_px: int = 0
    """Pixels within this Chebyshev distance of a label change carry no mask evidence; 0 off."""
    boundary_mode: Literal["abstain", "drop"] = "abstain"
    """What ``boundary_erosion_px`` pixels become: geometry casting no vote, or no point at all."""
    mask_fit_px: int = 3
    """Masks whose silhouette (depth steps) lies within this many px outside (inside) them look eroded (dilated): an eroded mask's uncovered rim is a near miss that does not stop the object being extended there (``mapping.missed``), a dilated mask's rim casts no vote; 0 off."""
    boundary_soft_px: float = 0.0
    """Scale votes by ``clip((dist + 0.5) / boundary_soft_px, 0.05, 1)``, ``dist`` in pixels to a label change; 0 off."""
    pixel_stride: int = 1
    """Lift every n-th pixel in u and v (a speed knob for previews)."""

    def __post_init__(self) -> None:
        if not (self.depth_min >= 0 and self.depth_max > self.depth_min):
            raise ValueError(f"LiftConfig: need 0 <= depth_min < depth_max, got {self.depth_min}, {self.depth_max}")
        if self.conf_min < 0:
            raise ValueError(f"LiftConfig.conf_min must be >= 0, got {self.conf_min}")
        if not 0.0 <= self.conf_drop_percentile < 100.0:
            raise ValueError(f"LiftConfig.conf_drop_percentile must be in [0, 100), got {self.conf_drop_percentile}")
        if self.flying_pixel_jump < 0:
            raise ValueError(f"LiftConfig.flying_pixel_jump must be >= 0, got {self.flying_pixel_jump}")
        if int(self.boundary_erosion_px) != self.boundary_erosion_px or self.boundary_erosion_px < 0:
            raise ValueError(f"LiftConfig.boundary_erosion_px must be a non-negative integer, got {self.boundary_erosion_px}")
        if int(self.mask_depth_edge_px) != self.mask_depth_edge_px or self.mask_depth_edge_px < 0:
            raise ValueError(f"LiftConfig.mask_depth_edge_px must be a non-negative integer, got {self.mask_depth_edge_px}")
        if not 0.0 < self.mask_depth_jump < 1.0:
            raise ValueError(f"LiftConfig.mask_depth_jump must be in (0, 1), got {self.mask_depth_jump}")
        if not (0.0 <= self.mask_silhouette_jump < 1.0):
            raise ValueError(f"LiftConfig.mask_silhouette_jump must be in [0, 1), got {self.mask_silhouette_jump}")
        if not (self.mask_silhouette_slope >= 0 and math.isfinite(self.mask_silhouette_slope)):
            raise ValueError(f"LiftConfig.mask_silhouette_slope must be >= 0, got {self.mask_silhouette_slope}")
        if int(self.mask_fit_px) != self.mask_fit_px or self.mask_fit_px < 0:
            raise ValueError(f"LiftConfig.mask_fit_px must be a non-negative integer, got {self.mask_fit_px}")
        if self.boundary_mode not in ("abstain", "drop"):
            raise ValueError(f"LiftConfig.boundary_mode must be 'abstain' or 'drop', got {self.boundary_mode!r}")
        if not (self.boundary_soft_px >= 0 and math.isfinite(self.boundary_soft_px)):
            raise ValueError(f"LiftConfig.boundary_soft_px must be >= 0, got {self.boundary_soft_px}")
        if int(self.pixel_stride) != self.pixel_stride or self.pixel_stride < 1:
            raise ValueError(f"LiftConfig.pixel_stride must be a positive integer, got {self.pixel_stride}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "LiftConfig":
        return config_from_dict(cls, data, "lift config")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def replace(self, **kw) -> "LiftConfig":
        return dataclasses.replace(self, **kw)


@dataclass(frozen=True)
class FuseConfig:
    """How lifted points become a labelled voxel map (``mapping.fuse``; its module docstring
    describes the steps). Measured effects of the defaults: ``benchmarks/README.md``.
    """

    voxel_size: float | None = None
    """Voxel edge (geometry units); None: ``max(median depth / 200, 1.5 x median pixel footprint)`` (``auto_voxel_size``)."""
    use_confidence: bool = True
    """Weight every vote by the point's depth confidence (else by the mask score alone)."""
    background_weight: float = 0.5
    """Weight of a "no mask here" vote relative to a mask vote (a missed mask is weaker evidence than a mask); 0: masks only."""
    presence_aware_background: bool = True
    """A background vote counts against an object only in frames where that object has a mask."""
    vote_threshold: float = 0.5
    """Minimum share of a voxel's vote weight (background included) for its winner; else unassigned. Ties: unassigned."""
    part_share: float | None = 0.3
    """Minority instances with at least this share keep their own point in a voxel (two surfaces in one voxel); None off."""
    part_min_views: int = 2
    """A ``part_share`` minority also needs votes from this many frames (a one-view leak makes no points)."""
    part_offset_voxels: float | None = 0.3
    """A minority also keeps its point when it lies this many voxels off the plane of the voxel's owner; None off."""
    part_offset_share: float = 0.1
    """Minimum share of a part admitted by ``part_offset_voxels``."""
    merge_overlap: float | None = 0.8
    """Merge two instances whose support overlap ``|A & B| / min(|A|, |B|)`` is at least this; None off."""
    support_share: float = 0.3
    """Vote share that puts a voxel in an instance's support (for merging)."""
    split_gap_voxels: int = 2
    """Split instances into 3D-connected parts on the grid coarsened by this factor, keep the largest; 0 off."""
    min_object_voxels: int = 3
    """Instances with fewer voxels after splitting become unassigned."""
    smooth_iterations: int = 1
    """Passes of the 3D majority hole filling (a voxel takes a label held by most observed neighbours and voted there)."""
    grow_iterations: int = 4
    """Passes extending objects into adjacent unassigned voxels that no view votes against and that continue their surface (``mapping.missed``: masks missed or eroded there); 0 off."""
    smooth_majority: float = 0.5
    """Neighbour share a label needs in the majority filter."""
    associate_overlap: float = 0.25
    """Per-view masks: link two masks of different frames whose voxel overlap is at least this."""
    associate_voxel_factor: int = 2
    """Per-view masks: measure overlaps on the voxel grid coarsened by this factor."""
    max_pairs: int = 20_000_000
    """Bound on voxel co-occurrence pairs for merging/association (beyond it: a deterministic subsample)."""
    kernel: Literal["auto", "numpy", "numba"] = "auto"
    """Fusion kernels: compiled (numba, ``samv3d[fast]``), the numpy reference (same bits), or numba when installed."""

    def __post_init__(self) -> None:
        if self.voxel_size is not None and not (self.voxel_size > 0 and math.isfinite(self.voxel_size)):
            raise ValueError(f"FuseConfig.voxel_size must be positive (or None = auto), got {self.voxel_size}")
        if self.background_weight < 0:
            raise ValueError(f"FuseConfig.background_weight must be >= 0, got {self.background_weight}")
        if not 0.0 <= self.vote_threshold <= 1.0:
            raise ValueError(f"FuseConfig.vote_threshold must be in [0, 1], got {self.vote_threshold}")
        if self.part_share is not None and not 0.0 < self.part_share <= 1.0:
            raise ValueError(f"FuseConfig.part_share must be in (0, 1] or None, got {self.part_share}")
        if self.part_offset_voxels is not None and not (self.part_offset_voxels > 0 and math.isfinite(self.part_offset_voxels)):
            raise ValueError(f"FuseConfig.part_offset_voxels must be positive (or None), got {self.part_offset_voxels}")
        if not 0.0 < self.part_offset_share <= 1.0:
            raise ValueError(f"FuseConfig.part_offset_share must be in (0, 1], got {self.part_offset_share}")
        if self.merge_overlap is not None and not 0.0 < self.merge_overlap <= 1.0:
            raise ValueError(f"FuseConfig.merge_overlap must be in (0, 1] or None, got {self.merge_overlap}")
        if not 0.0 <= self.support_share <= 1.0:
            raise ValueError(f"FuseConfig.support_share must be in [0, 1], got {self.support_share}")
        if not 0.0 <= self.smooth_majority < 1.0:
            raise ValueError(f"FuseConfig.smooth_majority must be in [0, 1), got {self.smooth_majority}")
        for name in ("split_gap_voxels", "min_object_voxels", "part_min_views", "smooth_iterations", "grow_iterations"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"FuseConfig.{name} must be a non-negative integer, got {v}")
        if not 0.0 < self.associate_overlap <= 1.0:
            raise ValueError(f"FuseConfig.associate_overlap must be in (0, 1], got {self.associate_overlap}")
        if int(self.associate_voxel_factor) != self.associate_voxel_factor or self.associate_voxel_factor < 1:
            raise ValueError(f"FuseConfig.associate_voxel_factor must be a positive integer, got {self.associate_voxel_factor}")
        if self.kernel not in ("auto", "numpy", "numba"):
            raise ValueError(f"FuseConfig.kernel must be 'auto', 'numpy' or 'numba', got {self.kernel!r}")
        if self.max_pairs < 1000:
            raise ValueError(f"FuseConfig.max_pairs must be >= 1000, got {self.max_pairs}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "FuseConfig":
        return config_from_dict(cls, data, "fuse config")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def replace(self, **kw) -> "FuseConfig":
        return dataclasses.replace(self, **kw)
