"""Config of the floorplan stage."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class FloorplanConfig:
    """Gravity-aligned top-down semantic floorplan."""

    resolution_m: float = field(default=0.05, metadata={"help": "occupancy grid cell size"})
    smooth_sigma_m: float = field(default=0.05, metadata={"help": "Gaussian smoothing of object densities"})

    # --- map input
    map_conf_percentile: float = field(
        default=0.0, metadata={"help": "drop map points below this percentile of their confidence (0 = keep all)"})
    ransac_voxel_m: float = field(
        default=0.03, metadata={"help": "voxel size the map is thinned to before plane fitting"})
    scale_from_alignment: bool = field(
        default=True, metadata={"help": "when geometry/alignment.json holds a Sim(3), scale the map to metres"})

    # --- floor and ceiling
    plane_dist_m: float = field(default=0.03, metadata={"help": "RANSAC inlier distance for floor, ceiling, walls"})
    ransac_iterations: int = field(default=1000, metadata={"help": "RANSAC iterations per plane"})
    max_up_tilt_deg: float = field(
        default=35.0, metadata={"help": "a floor/ceiling normal may deviate this much from the camera up"})
    min_floor_points: int = field(default=200, metadata={"help": "fewest inliers of a floor/ceiling plane"})
    max_horizontal_planes: int = field(default=8, metadata={"help": "horizontal planes tried when looking for the floor"})
    require_floor: bool = field(
        default=False,
        metadata={"help": "fail when no floor plane is found (else the floor is placed at the low 1% of heights)"})

    # --- walls
    wall_min_z_m: float = field(default=0.1, metadata={"help": "wall points start this high above the floor"})
    door_height_m: float = field(
        default=1.9, metadata={"help": "walls are split where nothing lies between wall_min_z_m and this height"})
    max_wall_tilt_deg: float = field(default=10.0, metadata={"help": "a wall normal may deviate this much from horizontal"})
    max_walls: int = field(default=40, metadata={"help": "RANSAC rounds when extracting walls"})
    min_wall_points: int = field(default=150, metadata={"help": "fewest inliers of a wall plane"})
    min_wall_height_m: float = field(default=1.0, metadata={"help": "a wall plane must span at least this height"})
    min_wall_top_frac: float = field(
        default=0.6, metadata={"help": "a wall plane must reach this fraction of the ceiling height (2.5 m without ceiling)"})
    min_wall_length_m: float = field(default=0.3, metadata={"help": "shorter wall segments are dropped"})
    wall_bridge_gap_m: float = field(
        default=0.2, metadata={"help": "gaps in a wall up to this length are bridged (occlusion, noise)"})
    wall_coherence_gap_m: float = field(
        default=0.5, metadata={"help": "a wall plane is refitted to its largest piece without gaps over this"})
    wall_bin_min_points: int = field(default=3, metadata={"help": "points a wall bin needs to count as wall"})
    align_to_walls: bool = field(
        default=True, metadata={"help": "rotate the floor frame about z so the dominant walls run along x and y"})

    # --- occupancy and rooms
    obstacle_max_z_m: float = field(default=2.0, metadata={"help": "points up to this height mark occupied cells"})
    floor_band_m: float = field(default=0.05, metadata={"help": "points within this height of z = 0 mark floor cells"})
    door_min_wall_m: float = field(
        default=0.5, metadata={"help": "only walls at least this long take part in closing door gaps"})
    local_floor_window_m: float = field(
        default=1.0, metadata={"help": "heights above a local ground (median over this window) absorb a map bent by "
                                       "drift; 0 = above the floor plane"})
    local_floor_search_m: float = field(
        default=0.2, metadata={"help": "the local ground is looked for within this height of the floor plane"})
    door_close_width_m: float = field(
        default=1.5, metadata={"help": "wall gaps up to this width (doors) are closed when separating rooms"})
    min_room_area_m2: float = field(default=1.0, metadata={"help": "smaller free-space regions are not rooms"})
    min_room_width_m: float = field(default=0.5, metadata={"help": "regions narrower than this everywhere are not rooms"})
    carve_free_space: bool = field(
        default=True, metadata={"help": "count the space the cameras saw through (at their height) as room interior"})
    camera_hfov_deg: float = field(
        default=60.0, metadata={"help": "horizontal field of view for carving when geometry/keyframes has no K"})
    carve_band_m: float = field(default=0.3, metadata={"help": "obstacles within this height of a camera stop its view"})
    carve_max_range_m: float = field(default=8.0, metadata={"help": "longest line of sight carved"})
    carve_max_cameras: int = field(default=300, metadata={"help": "cameras used for carving (spread along the path)"})
    split_neck_width_m: float = field(
        default=1.0, metadata={"help": "split free space where it narrows below this width (0 = never)"})
    room_simplify_m: float = field(default=0.05, metadata={"help": "Douglas-Peucker tolerance of room outlines"})

    # --- object footprints
    min_object_points: int = field(default=20, metadata={"help": "objects with fewer points get no footprint"})
    footprint_threshold: float = field(
        default=0.02, metadata={"help": "footprint cells: smoothed density >= this fraction of the object's 95th "
                                        "percentile (low: the semantics stage already removed outliers, and a "
                                        "chair's sparse legs and back belong to its footprint)"})

    # --- evaluation against synthetic ground truth
    eval_wall_dist_m: float = field(
        default=0.15, metadata={"help": "a wall point matches a wall within this distance"})
    eval_wall_angle_deg: float = field(default=10.0, metadata={"help": "and within this angle"})
    eval_sample_m: float = field(default=0.05, metadata={"help": "wall segments are sampled at this step for P/R"})

    def __post_init__(self):
        positive = ("resolution_m", "ransac_voxel_m", "plane_dist_m", "door_height_m", "min_wall_length_m",
                    "door_close_width_m", "eval_wall_dist_m", "eval_sample_m", "camera_hfov_deg",
                    "carve_band_m", "carve_max_range_m",
                    "wall_coherence_gap_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.smooth_sigma_m < 0 or self.split_neck_width_m < 0:
            raise ValueError("smooth_sigma_m and split_neck_width_m must be >= 0")
        if not 0 <= self.map_conf_percentile < 100:
            raise ValueError(f"map_conf_percentile must be in [0, 100), got {self.map_conf_percentile!r}")
        if not 0 < self.footprint_threshold < 1:
            raise ValueError(f"footprint_threshold must be in (0, 1), got {self.footprint_threshold!r}")
        if not 0 < self.max_up_tilt_deg < 90 or not 0 < self.max_wall_tilt_deg < 90:
            raise ValueError("max_up_tilt_deg and max_wall_tilt_deg must be in (0, 90)")
        if self.door_height_m <= self.wall_min_z_m:
            raise ValueError("door_height_m must be above wall_min_z_m")
