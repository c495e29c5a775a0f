"""The COCO 90-id label map (as used by the TensorFlow Object Detection API models such as
SSD-MobileNet-V2 and by torchvision's detectors), synonym merging and the indoor class filter.

Ids that COCO left unused (12, 26, 29, 30, 45, 66, 68, 69, 71, 83) are absent.
"""

from __future__ import annotations

#: COCO category id (1..90) -> name
COCO_LABELS: dict[int, str] = {
    1: "person", 2: "bicycle", 3: "car", 4: "motorcycle", 5: "airplane", 6: "bus", 7: "train", 8: "truck",
    9: "boat", 10: "traffic light", 11: "fire hydrant", 13: "stop sign", 14: "parking meter", 15: "bench",
    16: "bird", 17: "cat", 18: "dog", 19: "horse", 20: "sheep", 21: "cow", 22: "elephant", 23: "bear",
    24: "zebra", 25: "giraffe", 27: "backpack", 28: "umbrella", 31: "handbag", 32: "tie", 33: "suitcase",
    34: "frisbee", 35: "skis", 36: "snowboard", 37: "sports ball", 38: "kite", 39: "baseball bat",
    40: "baseball glove", 41: "skateboard", 42: "surfboard", 43: "tennis racket", 44: "bottle",
    46: "wine glass", 47: "cup", 48: "fork", 49: "knife", 50: "spoon", 51: "bowl", 52: "banana", 53: "apple",
    54: "sandwich", 55: "orange", 56: "broccoli", 57: "carrot", 58: "hot dog", 59: "pizza", 60: "donut",
    61: "cake", 62: "chair", 63: "couch", 64: "potted plant", 65: "bed", 67: "dining table", 70: "toilet",
    72: "tv", 73: "laptop", 74: "mouse", 75: "remote", 76: "keyboard", 77: "cell phone", 78: "microwave",
    79: "oven", 80: "toaster", 81: "sink", 82: "refrigerator", 84: "book", 85: "clock", 86: "vase",
    87: "scissors", 88: "teddy bear", 89: "hair drier", 90: "toothbrush",
}

#: other spellings -> the name used throughout gasmap (applied to detector output and GT classes)
SYNONYMS: dict[str, str] = {
    "couch": "sofa", "tvmonitor": "tv", "tv monitor": "tv", "television": "tv", "monitor": "tv",
    "diningtable": "dining table", "table": "dining table", "desk": "dining table",
    "pottedplant": "potted plant", "plant": "potted plant", "fridge": "refrigerator", "armchair": "chair",
    "hairdryer": "hair drier", "hair dryer": "hair drier", "cellphone": "cell phone",
}

_NAME_TO_ID = {name: cid for cid, name in COCO_LABELS.items()}


def canonical(name: str) -> str:
    """Merge synonyms: ``canonical("couch") == "sofa"``."""
    key = name.strip().lower()
    return SYNONYMS.get(key, key)


def class_name(coco_id: int) -> str:
    """Canonical class name of a COCO id (``"class_<id>"`` for an id outside the map)."""
    name = COCO_LABELS.get(int(coco_id))
    return canonical(name) if name else f"class_{int(coco_id)}"


def coco_id(name: str) -> int:
    """COCO id of a (canonical or synonym) class name; 0 when it is not a COCO class."""
    name = canonical(name)
    if name in _NAME_TO_ID:
        return _NAME_TO_ID[name]
    for cid, raw in COCO_LABELS.items():
        if canonical(raw) == name:
            return cid
    return 0


def keep_class(name: str, classes: tuple[str, ...] | list[str]) -> bool:
    """True when ``name`` is in the configured class list (an empty list keeps everything)."""
    if not classes:
        return True
    return canonical(name) in {canonical(c) for c in classes}
