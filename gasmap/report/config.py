"""Config of the report stage and of the ORB-style sparse baseline it compares against."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class ReportConfig:
    """Benchmark report: gasmap vs the ORB-style sparse baseline (and pycolmap)."""

    baseline: bool = field(default=True, metadata={"help": "run the ORB-style sparse baseline"})
    coverage_threshold_m: float = field(
        default=0.05, metadata={"help": "a reference point counts as covered within this distance (coverage map)"})
    coverage_max_points: int = field(
        default=200000,
        metadata={"help": "reference points drawn in the coverage maps (random subset; metrics use all)"})
    floor_cell_m: float = field(
        default=0.10, metadata={"help": "top-down cell size for the floor area of the map-density metric"})
    figure_dpi: int = field(default=110, metadata={"help": "resolution of the embedded figures"})

    def __post_init__(self):
        if self.coverage_threshold_m <= 0 or self.floor_cell_m <= 0:
            raise ValueError("coverage_threshold_m and floor_cell_m must be > 0")
        if self.coverage_max_points < 1000:
            raise ValueError("coverage_max_points must be >= 1000")


@dataclass(frozen=True)
class BaselineConfig:
    """ORB-style sparse baseline: ORB features, PnP tracking against a local map, local bundle adjustment."""

    n_features: int = field(default=2000, metadata={"help": "ORB features kept per keyframe"})
    grid_cols: int = field(default=8, metadata={"help": "bucketing grid columns (spreads features)"})
    grid_rows: int = field(default=6, metadata={"help": "bucketing grid rows"})
    scale_factor: float = field(default=1.2, metadata={"help": "ORB pyramid scale factor"})
    n_levels: int = field(default=8, metadata={"help": "ORB pyramid levels"})
    ratio: float = field(default=0.8, metadata={"help": "Lowe ratio test for descriptor matches"})
    max_hamming: int = field(default=64, metadata={"help": "reject matches with a larger Hamming distance"})
    ransac_reproj_px: float = field(default=3.0, metadata={"help": "PnP-RANSAC inlier threshold (pixels)"})
    min_inliers: int = field(default=25, metadata={"help": "fewer PnP inliers = tracking lost"})
    local_window: int = field(default=5, metadata={"help": "keyframes in the local map and in local BA"})
    local_ba: bool = field(default=True, metadata={"help": "run local bundle adjustment after each keyframe"})
    ba_iterations: int = field(default=10, metadata={"help": "max solver iterations of one local BA"})
    min_depth_m: float = field(default=0.3, metadata={"help": "RGB-D: ignore depth below this"})
    max_depth_m: float = field(default=6.0, metadata={"help": "RGB-D: ignore depth beyond this"})
    init_min_parallax_deg: float = field(
        default=1.0, metadata={"help": "monocular: median triangulation angle needed to initialise"})
    init_min_points: int = field(default=80, metadata={"help": "monocular: triangulated points needed to initialise"})
    relocalize_tries: int = field(
        default=2, metadata={"help": "lost frames to try relocalising against the whole map before re-initialising"})

    def __post_init__(self):
        if self.n_features < 100:
            raise ValueError("n_features must be >= 100")
        if self.grid_cols < 1 or self.grid_rows < 1:
            raise ValueError("grid_cols and grid_rows must be >= 1")
        if not 0 < self.ratio <= 1:
            raise ValueError("ratio must be in (0, 1]")
        if self.local_window < 2:
            raise ValueError("local_window must be >= 2")
        if self.min_inliers < 6:
            raise ValueError("min_inliers must be >= 6 (PnP needs at least 4, RANSAC more)")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ValueError("need 0 < min_depth_m < max_depth_m")
