"""Overlay PNGs of detections and masks (for looking at what the stage saw)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gasmap.io import atomic_path


def instance_color(k: int) -> np.ndarray:
    """A distinct RGB uint8 colour per index (matplotlib tab20, cycled)."""
    from matplotlib import colormaps
    rgb = colormaps["tab20"](k % 20)[:3]
    return (np.array(rgb) * 255).astype(np.uint8)


def draw_overlay(color: np.ndarray, detections, masks, labels: list[str] | None = None) -> np.ndarray:
    """RGB image with masks tinted and boxes/labels drawn; ``labels`` default to "class score"."""
    import cv2
    img = color.astype(np.float32).copy()
    for k, m in enumerate(masks):
        if m is None or not m.any():
            continue
        img[m] = 0.45 * img[m] + 0.55 * instance_color(k).astype(np.float32)
    img = np.clip(img, 0, 255).astype(np.uint8)
    bgr = np.ascontiguousarray(img[:, :, ::-1])
    for k, det in enumerate(detections):
        c = tuple(int(v) for v in instance_color(k)[::-1])
        x0, y0, x1, y1 = (int(round(v)) for v in det.box_xyxy)
        cv2.rectangle(bgr, (x0, y0), (x1 - 1, y1 - 1), c, 2)
        text = labels[k] if labels else f"{det.class_name} {det.score:.2f}"
        cv2.putText(bgr, text, (x0 + 2, max(12, y0 + 14)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(bgr, text, (x0 + 2, max(12, y0 + 14)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return bgr[:, :, ::-1]


def write_overlay(path: str | Path, color, detections, masks, labels=None) -> Path:
    import cv2
    img = draw_overlay(color, detections, masks, labels)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(img[:, :, ::-1])):
            raise OSError(f"cannot write {path}")
    return Path(path)
