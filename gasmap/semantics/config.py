"""Config of the semantics stage (detection, segmentation, back-projection, instance fusion)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

#: Default indoor classes kept from the COCO label map (names after synonym merging, see
#: :data:`gasmap.semantics.labels.SYNONYMS`).
INDOOR_CLASSES = (
    "chair", "sofa", "bed", "dining table", "toilet", "tv", "laptop", "potted plant", "refrigerator",
    "oven", "microwave", "sink", "book", "clock", "vase", "bottle", "cup", "bench", "keyboard", "mouse",
    "backpack", "suitcase", "teddy bear", "bowl", "toaster", "hair drier", "umbrella", "handbag",
)


@dataclass(frozen=True)
class SemanticsConfig:
    """Detect objects, segment each box, lift masks to 3D and fuse instances by voxel IoU (GAS)."""

    detector: Literal["auto", "ssd_coco", "frcnn", "gt"] = field(
        default="auto", metadata={"help": "auto = gt when the sequence has instance masks, ssd_coco otherwise"})
    segmenter: Literal["depth_grabcut", "sam", "box"] = field(
        default="depth_grabcut", metadata={"help": "per-box segmenter: depth_grabcut (weight-free), sam, box"})
    depth_source: Literal["auto", "keyframe", "sensor"] = field(
        default="auto", metadata={"help": "depth that masks are lifted with: keyframe (geometry's, after "
                                          "geometry.conf_percentile dropped its least confident pixels, oblique "
                                          "table tops among them), sensor (the RGB-D sequence's own depth), auto "
                                          "= sensor for an RGB-D scene whose sequence has depth, else keyframe"})
    min_score: float = field(default=0.5, metadata={"help": "detection score threshold (GAS: 0.5)"})
    classes: tuple[str, ...] = field(
        default=INDOOR_CLASSES,
        metadata={"help": "COCO classes kept (after synonyms: couch->sofa, tvmonitor->tv, ...); empty = all"})
    frame_step: int = field(
        default=10, metadata={"help": "process a keyframe when its frame index is >= this many frames after "
                                      "the last processed one (GAS: every 10th frame); 1 = every keyframe"})
    ssd_tiles: tuple[tuple[int, int], ...] = field(
        default=(), metadata={"help": "ssd_coco: also run on these grids of overlapping tiles, [columns, rows] "
                                      "each, every tile at the net's 300×300 input, for small/far objects the "
                                      "whole image misses; [] = whole image only, the default: through the "
                                      "workflow on SUN3D fragment 2 (5 keyframes) no grid found another object, "
                                      "at 6-15x the detector's CPU; [[4, 3]] (12 tiles) found the middle far "
                                      "chair in 4 of its 25 even frames"})
    ssd_tile_overlap: float = field(
        default=0.5, metadata={"help": "ssd_coco: fraction of a tile's width/height its neighbour shares"})
    ssd_border_px: float = field(
        default=3.0, metadata={"help": "ssd_coco: a tile box within this of an inner tile border is cut "
                                       "(the object goes on beyond the tile)"})
    ssd_cut_cover: float = field(
        default=0.5, metadata={"help": "ssd_coco: drop a cut tile box when an uncut box of its class (the whole "
                                       "image's or another tile's) holds at least this fraction of its area"})
    ssd_tile_max_box: float = field(
        default=0.3, metadata={"help": "ssd_coco: drop a tile box wider/taller than this fraction of the image's "
                                       "width/height: the whole image sees objects that large, and a tile "
                                       "seeing a part of one out of context often gives it a wrong class"})
    ssd_nms_iou: float = field(default=0.5, metadata={"help": "ssd_coco: NMS IoU over whole-image + tile boxes"})
    min_box_px: int = field(default=16, metadata={"help": "drop boxes whose shorter side is below this (pixels)"})
    voxel_size_m: float = field(default=0.05, metadata={"help": "voxel size for instance IoU (GAS: 5 cm)"})
    merge_criterion: Literal["iou", "overlap"] = field(
        default="overlap", metadata={"help": "iou = |A∩B|/|A∪B| (GAS); overlap = |A∩B|/min(|A|,|B|) "
                                             "(robust to partial views)"})
    merge_iou: float = field(default=0.3, metadata={"help": "merge observations above this voxel IoU (GAS: 0.3)"})
    merge_overlap: float = field(
        default=0.5, metadata={"help": "merge above this overlap ratio when merge_criterion = overlap"})
    final_merge: bool = field(default=True, metadata={"help": "final pass merging over-split instances"})
    merge_contact_voxels: int = field(
        default=8, metadata={"help": "final pass also merges same-class instances touching along at least "
                                     "this many voxels (pieces of one object seen from different sides); "
                                     "0 = off"})
    min_observations: int = field(
        default=2, metadata={"help": "drop instances seen in fewer processed keyframes: at GAS's one frame in "
                                     "10 an object stays in view for several, and a one-off is more often an "
                                     "occluder's pixels in a neighbour's box (1 = keep all, as GAS)"})
    min_mask_fraction: float = field(
        default=0.05, metadata={"help": "skip an observation whose mask covers less of its box (a sliver of "
                                        "an occluded object is unreliable)"})
    min_points: int = field(default=50, metadata={"help": "skip an observation with fewer 3D points"})
    depth_edge_rel: float = field(
        default=0.05, metadata={"help": "depth discontinuity: neighbour depth differs by more than this fraction"})
    edge_erode_px: int = field(default=2, metadata={"help": "remove mask pixels this close to a depth edge"})
    outlier_neighbors: int = field(default=20, metadata={"help": "statistical outlier removal: neighbours"})
    outlier_std: float = field(default=2.0, metadata={"help": "statistical outlier removal: std ratio"})
    keep_largest_cluster: bool = field(
        default=True, metadata={"help": "keep the largest DBSCAN cluster of an observation (drops background "
                                        "seen through or behind the object)"})
    floor: bool = field(
        default=True, metadata={"help": "find the floor plane (RANSAC): refines up and removes floor pixels "
                                        "from masks"})
    floor_tol_m: float = field(
        default=0.04, metadata={"help": "pixels within this of the floor are floor (the most; see floor_tol_sigmas)"})
    floor_tol_sigmas: float = field(
        default=3.0, metadata={"help": "floor tolerance = this many times the floor's measured height spread "
                                       "(1.4826 MAD of the points near the plane), within [floor_tol_min_m, "
                                       "floor_tol_m]: a 3 cm stand base on a clean floor is kept, a noisy "
                                       "sensor's floor is still removed; 0 = always floor_tol_m"})
    floor_tol_min_m: float = field(
        default=0.01, metadata={"help": "the least floor tolerance (plane fit and pose errors)"})
    cluster_keep_ratio: float = field(
        default=0.2, metadata={"help": "keep_largest_cluster also keeps clusters at least this fraction of "
                                       "the largest (a pot under a plant, the legs under a seat)"})
    cluster_link_step_m: float = field(
        default=0.08, metadata={"help": "keep_largest_cluster also keeps a smaller cluster whose pixels lie "
                                        "in one mask region with a kept cluster's, no depth step larger than "
                                        "this (m) between them, when it stands under or within their floor "
                                        "footprint and not above their top: a TV's pole 4.5 cm behind its "
                                        "screen, not the wall behind it; 0 = off"})
    floor_supported_classes: tuple[str, ...] = field(
        default=("chair", "sofa", "bed", "dining table", "toilet", "refrigerator", "oven", "potted plant",
                 "bench"),
        metadata={"help": "classes that stand on the floor: their boxes/height ranges are extended down to "
                          "the floor (legs and pots are thin or hidden); needs a floor plane"})
    support_evidence_classes: tuple[str, ...] = field(
        default=("tv",),
        metadata={"help": "classes that stand on the floor or hang on a wall (a TV on a stand or on the wall): "
                          "extended down to the floor like floor_supported_classes only when the processed "
                          "keyframes' depth does not show the column under the object as free space (rays "
                          "through it ending beyond it); empty = off"})
    floor_support_gap_m: float = field(
        default=1.0, metadata={"help": "extend only when the object's lowest point is this close to the floor "
                                       "(above a dining table's top, ~0.75 m: often all that survives of a "
                                       "table whose legs are thin) and it does not rest on another instance"})
    max_depth_m: float = field(default=8.0, metadata={"help": "ignore depth beyond this"})
    grabcut_iters: int = field(
        default=3, metadata={"help": "depth_grabcut: GrabCut iterations (0 = the depth band alone)"})
    grabcut_max_px: int = field(
        default=160, metadata={"help": "depth_grabcut: run GrabCut on the box ROI resized to at most this many "
                                       "pixels on a side (speed)"})
    grabcut_grow_step_m: float = field(
        default=0.08, metadata={"help": "depth_grabcut: add the depth-band pixels reachable from GrabCut's "
                                        "mask without crossing a depth step larger than this (m), which "
                                        "GrabCut's smoothness drops on thin parts (a TV's pole and stand, "
                                        "chair legs); 0 = off"})
    overlays: int = field(default=6, metadata={"help": "write overlay PNGs for this many keyframes"})
    frcnn_weights: str | None = field(default=None, metadata={"help": "local torchvision Faster R-CNN weights"})
    sam_checkpoint: str | None = field(default=None, metadata={"help": "local Segment Anything checkpoint"})
    sam_model_type: Literal["vit_h", "vit_l", "vit_b", "default"] = field(default="vit_h", metadata={
        "help": "Segment Anything model type (default = vit_h); must match the checkpoint (checked on load)"})
    device: str = field(default="cpu", metadata={"help": "torch device for frcnn/sam"})

    def __post_init__(self):
        if not 0.0 <= self.min_score <= 1.0:
            raise ValueError(f"min_score must be in [0, 1], got {self.min_score}")
        if self.voxel_size_m <= 0:
            raise ValueError(f"voxel_size_m must be > 0, got {self.voxel_size_m}")
        if not 0.0 < self.merge_iou <= 1.0 or not 0.0 < self.merge_overlap <= 1.0:
            raise ValueError("merge_iou and merge_overlap must be in (0, 1]")
        if self.floor_tol_sigmas < 0 or not 0 <= self.floor_tol_min_m <= self.floor_tol_m:
            raise ValueError("floor_tol_sigmas must be >= 0 and 0 <= floor_tol_min_m <= floor_tol_m")
        if self.cluster_link_step_m < 0:
            raise ValueError(f"cluster_link_step_m must be >= 0, got {self.cluster_link_step_m}")
        if self.grabcut_grow_step_m < 0:
            raise ValueError(f"grabcut_grow_step_m must be >= 0, got {self.grabcut_grow_step_m}")
        if self.frame_step < 1:
            raise ValueError(f"frame_step must be >= 1, got {self.frame_step}")
        if any(not isinstance(g, (tuple, list)) or len(g) != 2 or min(g) < 1 or max(g) < 2
               for g in self.ssd_tiles):
            raise ValueError(f"ssd_tiles: each grid is [columns, rows], both >= 1 and not [1, 1], got "
                             f"{self.ssd_tiles!r}")
        if not 0.0 <= self.ssd_tile_overlap < 1.0:
            raise ValueError(f"ssd_tile_overlap must be in [0, 1), got {self.ssd_tile_overlap}")
        if not 0.0 < self.ssd_tile_max_box <= 1.0:
            raise ValueError(f"ssd_tile_max_box must be in (0, 1], got {self.ssd_tile_max_box}")
        if not 0.0 < self.ssd_cut_cover <= 1.0:
            raise ValueError(f"ssd_cut_cover must be in (0, 1], got {self.ssd_cut_cover}")
