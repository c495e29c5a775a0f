"""Config of the semantics stage (detection, segmentation, back-projection, instance fusion)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class SemanticsConfig:
    """Detect objects, segment each box, lift masks to 3D and fuse instances by voxel IoU (GAS)."""

    detector: Literal["auto", "ssd_coco", "frcnn", "gt"] = field(
        default="auto", metadata={"help": "auto = gt on synthetic scenes, ssd_coco otherwise"})
    segmenter: Literal["depth_grabcut", "sam", "box"] = "depth_grabcut"
    min_score: float = field(default=0.5, metadata={"help": "detection score threshold (GAS: 0.5)"})
    voxel_size_m: float = field(default=0.05, metadata={"help": "voxel size for instance IoU (GAS: 5 cm)"})
    merge_iou: float = field(default=0.3, metadata={"help": "merge observations above this voxel IoU (GAS: 0.3)"})
    frcnn_weights: str | None = field(default=None, metadata={"help": "local torchvision Faster R-CNN weights"})
    sam_checkpoint: str | None = field(default=None, metadata={"help": "local Segment Anything checkpoint"})
    sam_model_type: str = "vit_h"
