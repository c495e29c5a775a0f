"""Config of the geometry stage (triplet SLAM engine and its predictors)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class VGGTConfig:
    """The VGGT predictor (GPU users; the package comes from its public repository)."""

    weights: str | None = field(default=None, metadata={"help": "local VGGT-1B weights (.safetensors or .pt)"})
    use_known_intrinsics: bool = field(default=True, metadata={"help": "replace predicted K by the dataset's"})
    image_width: int = field(default=518, metadata={"help": "model input width (multiple of 14)"})
    device: str = field(default="auto", metadata={"help": "auto | cpu | cuda[:N]"})


@dataclass(frozen=True)
class GeometryConfig:
    """Triplet SLAM: windows of keyframes, a predictor per window, chaining, ICP, loop closure, fusion."""

    predictor: Literal["auto", "rgbd", "vggt", "mono_mvs"] = field(
        default="auto", metadata={"help": "auto = rgbd for RGB-D scenes, vggt/mono_mvs for monocular"})
    window: int = field(default=3, metadata={"help": "keyframes per window (slides by one)"})
    conf_percentile: float = field(default=20.0, metadata={"help": "drop points below this confidence percentile"})
    icp: bool = field(default=True, metadata={"help": "refine each window against the previous one by ICP"})
    loop_closure: bool = True
    tsdf_voxel_m: float = field(default=0.02, metadata={"help": "TSDF voxel size for mesh.ply"})
    map_voxel_m: float = field(default=0.02, metadata={"help": "voxel size of the deduplicated map.ply"})
    max_depth_m: float = field(default=6.0, metadata={"help": "ignore depth beyond this"})
    colmap_check: bool = field(default=True, metadata={"help": "run pycolmap SfM on the keyframes and compare"})
    vggt: VGGTConfig = field(default_factory=VGGTConfig)
