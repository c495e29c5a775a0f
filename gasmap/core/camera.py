"""Pinhole camera model and back-projection."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, for an image of ``width``×``height``.

    Pixel centres are at integer coordinates (OpenCV convention): pixel (u, v) covers
    [u-0.5, u+0.5] × [v-0.5, v+0.5].
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera resized to ``width``×``height`` (pixel-centre aware)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          int(width), int(height))

    def to_list(self) -> list[float]:
        return [self.fx, self.fy, self.cx, self.cy, self.width, self.height]


def backproject(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None,
                stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth map to camera-frame points ``d · K⁻¹ [u, v, 1]ᵀ``.

    Returns ``(points_cam N×3 float32, pixel_index N (flat index into the H×W image))`` for pixels with
    finite depth > 0 (and inside ``mask`` when given).
    """
    H, W = depth_m.shape
    vs, us = np.mgrid[0:H:stride, 0:W:stride]
    d = depth_m[::stride, ::stride]
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        valid &= mask[::stride, ::stride].astype(bool)
    u, v, z = us[valid].astype(np.float64), vs[valid].astype(np.float64), d[valid].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    pts = np.stack([x, y, z], axis=1).astype(np.float32)
    return pts, (vs[valid] * W + us[valid]).astype(np.int64)


def lift_keypoints(uv: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Keypoints (M×2 pixels) lifted to camera points (M×3, metres) with the depth at their nearest pixel;
    rows without depth (0) are NaN."""
    H, W = depth_m.shape
    z = depth_m[np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1),
                np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)].astype(np.float64)
    z = np.where(z > 0, z, np.nan)
    return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame N×3 points to pixels; returns ``(uv N×2, depth N)``."""
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * points_cam[:, 0] / z + K[0, 2]
        v = K[1, 1] * points_cam[:, 1] / z + K[1, 2]
    return np.stack([u, v], axis=1), z
