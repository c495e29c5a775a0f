"""Floor plane of the map, for a better "up" and for removing floor pixels from object masks.

The rough up direction comes from the cameras (:func:`gasmap.semantics.boxes.estimate_up`); it is
biased by the cameras' common pitch (a camera looking down at a table tilts its −y axis forward).
The floor fixes that: Open3D RANSAC planes are peeled off a sparse sample of the keyframes' points,
and the lowest large plane whose normal is within ``max_tilt_deg`` of the rough up is the floor.
Its normal becomes "up" and its height lets the segmenter mark floor pixels as background (a chair's
legs stand on the floor; without this the floor around them joins the chair's depth band).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gasmap.core.camera import backproject
from gasmap.core.transforms import transform_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Floor:
    """Floor plane ``up · p = height_m`` (``up`` unit, pointing away from the floor)."""

    up: np.ndarray
    height_m: float
    inlier_ratio: float

    def heights(self, points_world: np.ndarray) -> np.ndarray:
        """Signed height above the floor of N×3 world points."""
        return np.asarray(points_world, np.float64) @ self.up - self.height_m

    def pixel_mask(self, depth_m: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
                   tol_m: float) -> np.ndarray:
        """H×W bool: pixels whose 3D point lies on (within ``tol_m``) or below the floor."""
        H, W = depth_m.shape
        pts, idx = backproject(depth_m, K)
        h = self.heights(transform_points(world_from_cam, pts.astype(np.float64)))
        out = np.zeros(H * W, dtype=bool)
        out[idx[h < tol_m]] = True
        return out.reshape(H, W)


def estimate_floor(samples: list[np.ndarray], up_rough: np.ndarray, max_tilt_deg: float = 30.0,
                   dist_m: float = 0.02, min_ratio: float = 0.05, max_planes: int = 6,
                   seed: int = 0) -> Floor | None:
    """Floor plane from world point samples (list of N_i×3 arrays), or None when no plane qualifies."""
    import open3d as o3d
    pts = np.concatenate([s for s in samples if len(s)], axis=0) if samples else np.zeros((0, 3))
    if len(pts) < 500:
        return None
    up_rough = np.asarray(up_rough, np.float64) / np.linalg.norm(up_rough)
    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    total = len(pts)
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    best = None
    for _ in range(max_planes):
        if len(pcd.points) < 200:
            break
        (a, b, c, d), inliers = pcd.segment_plane(distance_threshold=dist_m, ransac_n=3, num_iterations=500)
        n = np.array([a, b, c])
        norm = np.linalg.norm(n)
        n, d = n / norm, d / norm
        ratio = len(inliers) / total
        if ratio < min_ratio:
            break
        if n @ up_rough < 0:
            n, d = -n, -d
        if n @ up_rough >= cos_tilt:
            height = -d  # plane n·p + d = 0  ->  n·p = -d
            # the floor is the lowest such plane: most of the other points are above it
            above = np.mean(pts @ n - height > -dist_m)
            if above > 0.9 and (best is None or height < best.height_m):
                best = Floor(n, float(height), float(ratio))
        pcd = pcd.select_by_index(inliers, invert=True)
    if best is not None:
        tilt = np.degrees(np.arccos(np.clip(best.up @ up_rough, -1, 1)))
        log.info("floor: up %s, height %.3f m, %.0f%% of sampled points, %.1f° from the camera estimate",
                 np.round(best.up, 3).tolist(), best.height_m, 100 * best.inlier_ratio, tilt)
    return best


def sample_points(depth_m: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray, stride: int = 8,
                  max_depth_m: float = 8.0) -> np.ndarray:
    """Sparse world points of one keyframe (every ``stride``-th pixel)."""
    d = np.where(depth_m < max_depth_m, depth_m, 0).astype(np.float32)
    pts, _ = backproject(d, K, stride=stride)
    return transform_points(world_from_cam, pts.astype(np.float64))
