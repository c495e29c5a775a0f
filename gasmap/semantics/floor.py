"""Floor plane of the map, for a better "up" and for removing floor pixels from object masks.

The rough up direction comes from the cameras (:func:`gasmap.semantics.boxes.estimate_up`); it is
biased by the cameras' common pitch (a camera looking down at a table tilts its −y axis forward).
The floor fixes that: the floorplan stage's plane fit (:func:`gasmap.floorplan.gravity.fit_floor`,
Open3D RANSAC on near-horizontal points) runs on a sparse sample of the keyframes' points.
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
    #: robust spread (1.4826 × MAD, metres) of the sampled points' heights near the plane: depth noise
    #: plus pose error, what a pixel on the floor may stray above it
    noise_m: float = 0.0

    def tolerance(self, max_tol_m: float, sigmas: float, min_tol_m: float) -> float:
        """Height below which a pixel is floor: ``sigmas`` × :attr:`noise_m`, within
        [``min_tol_m``, ``max_tol_m``] (``sigmas`` 0: ``max_tol_m``).  A thin part standing on the floor
        (a 3 cm TV stand base) is real geometry once it is clearly above the floor's own spread."""
        if sigmas <= 0:
            return max_tol_m
        return float(min(max_tol_m, max(min_tol_m, sigmas * self.noise_m)))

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


def estimate_floor(samples: list[np.ndarray], up_rough: np.ndarray, cam_centres: np.ndarray | None = None,
                   max_tilt_deg: float = 30.0, dist_m: float = 0.02, min_points: int = 200) -> Floor | None:
    """Floor plane from world point samples (list of N_i×3 arrays), or None when no plane qualifies.

    The plane fit is the floorplan stage's (:func:`gasmap.floorplan.gravity.fit_floor`: RANSAC on the
    points whose normal is within ``max_tilt_deg`` of ``up_rough``, the largest such plane below the
    cameras); ``cam_centres`` (K×3 world) give the camera height, else the median point height does.
    """
    from gasmap.floorplan.config import FloorplanConfig
    from gasmap.floorplan.gravity import fit_floor
    pts = np.concatenate([s for s in samples if len(s)], axis=0) if samples else np.zeros((0, 3))
    if len(pts) < 500:
        return None
    up_rough = np.asarray(up_rough, np.float64) / np.linalg.norm(up_rough)
    conf = FloorplanConfig(plane_dist_m=dist_m, max_up_tilt_deg=max_tilt_deg, min_floor_points=min_points)
    centres = np.zeros((0, 3)) if cam_centres is None else np.asarray(cam_centres, np.float64).reshape(-1, 3)
    fit = fit_floor(pts, up_rough, centres, conf)
    if fit.floor_source != "ransac":
        return None
    n, height = fit.floor.normal, -fit.floor.offset
    # the floor is the lowest large plane: most of the other points are above it
    if np.mean(pts @ n - height > -2 * dist_m) < 0.9:
        log.info("floor: the plane at %.3f m has more than 10%% of the points below it; no floor", height)
        return None
    r = pts @ n - height
    near = r[np.abs(r) < 2 * dist_m]
    noise = float(1.4826 * np.median(np.abs(near - np.median(near)))) if len(near) else 0.0
    best = Floor(n, float(height), float(fit.floor.inliers / max(1, len(pts))), noise)
    tilt = np.degrees(np.arccos(np.clip(best.up @ up_rough, -1, 1)))
    log.info("floor: up %s, height %.3f m, %d inliers, height spread %.1f mm, %.1f° from the camera estimate",
             np.round(best.up, 3).tolist(), best.height_m, fit.floor.inliers, 1000 * noise, tilt)
    return best


def sample_points(depth_m: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray, stride: int = 8,
                  max_depth_m: float = 8.0) -> np.ndarray:
    """Sparse world points of one keyframe (every ``stride``-th pixel)."""
    d = np.where(depth_m < max_depth_m, depth_m, 0).astype(np.float32)
    pts, _ = backproject(d, K, stride=stride)
    return transform_points(world_from_cam, pts.astype(np.float64))
