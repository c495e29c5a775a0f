"""Tiny fixture writers for the dataset adapter tests (8×6 images written into tmp_path)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

W, H = 8, 6


def color_image(seed: int, w: int = W, h: int = H) -> np.ndarray:
    """Deterministic H×W×3 uint8 RGB image."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def write_color(path: Path, rgb: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def write_u16(path: Path, raw: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), raw.astype(np.uint16))
    return path


def depth_raw(seed: int, w: int = W, h: int = H) -> np.ndarray:
    """uint16 depth with a few zeros; values 1000..5000."""
    rng = np.random.default_rng(100 + seed)
    raw = rng.integers(1000, 5000, (h, w)).astype(np.uint16)
    raw[0, 0] = 0
    return raw


def pose(i: int) -> np.ndarray:
    """A rigid camera-to-world pose: rotation about z by 10°·i, translation (0.1 i, -0.2, 1.5)."""
    a = np.radians(10.0 * i)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [0.1 * i, -0.2, 1.5]
    return T


def write_matrix(path: Path, M: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:.9f}" for v in row) for row in M) + "\n")
    return path
