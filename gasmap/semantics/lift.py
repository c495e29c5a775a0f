"""Lift a 2D mask to world points: ``P = world_from_cam · [d · K⁻¹ [u, v, 1]ᵀ, 1]ᵀ``.

The mask is first eroded at depth discontinuities (mixed pixels on an object's silhouette belong
half to the object, half to what is behind it), then back-projected with
:func:`gasmap.core.camera.backproject`; statistical outliers are dropped (Open3D) and, optionally,
only the largest DBSCAN cluster is kept, so a lamp does not bleed into the table behind it.
"""

from __future__ import annotations

import logging

import numpy as np

from gasmap.core.camera import backproject
from gasmap.core.transforms import transform_points
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.segmenters import depth_edges

log = logging.getLogger(__name__)


def erode_at_depth_edges(mask: np.ndarray, depth_m: np.ndarray, rel: float, radius_px: int,
                         edges: np.ndarray | None = None) -> np.ndarray:
    """``mask`` without the pixels within ``radius_px`` of a depth discontinuity."""
    import cv2
    if edges is None:
        edges = depth_edges(depth_m, rel)
    if radius_px > 0:
        k = 2 * radius_px + 1
        edges = cv2.dilate(edges.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    return mask.astype(bool) & ~edges


def clean_points(points: np.ndarray, conf: SemanticsConfig) -> np.ndarray:
    """Down-sample to voxel_size/4, remove statistical outliers and keep the largest cluster."""
    import open3d as o3d
    if len(points) == 0:
        return points.astype(np.float32)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    ds = conf.voxel_size_m / 4
    pcd = pcd.voxel_down_sample(ds)
    if len(pcd.points) > conf.outlier_neighbors + 1:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=conf.outlier_neighbors, std_ratio=conf.outlier_std)
    if conf.keep_largest_cluster and len(pcd.points) >= 20:
        labels = np.asarray(pcd.cluster_dbscan(eps=max(3 * ds, conf.voxel_size_m / 2), min_points=5))
        if labels.size and labels.max() >= 0:
            counts = np.bincount(labels[labels >= 0])
            pcd = pcd.select_by_index(np.flatnonzero(labels == int(np.argmax(counts))))
    return np.asarray(pcd.points, dtype=np.float32)


def lift_mask(mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
              conf: SemanticsConfig, edges: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """World points (N×3 float32) of the masked pixels, and a reason string when N == 0.

    ``mask``/``depth_m``: H×W; ``K``: 3×3; ``world_from_cam``: 4×4 (OpenCV camera).
    ``edges``: precomputed :func:`depth_edges` of ``depth_m`` (shared by all masks of a frame).
    """
    if mask.shape != depth_m.shape:
        return np.zeros((0, 3), np.float32), f"mask {mask.shape} and depth {depth_m.shape} differ in size"
    if not mask.any():
        return np.zeros((0, 3), np.float32), "empty mask"
    d = np.where(np.isfinite(depth_m) & (depth_m < conf.max_depth_m), depth_m, 0.0).astype(np.float32)
    m = mask.astype(bool) & (d > 0)
    if not m.any():
        return np.zeros((0, 3), np.float32), "no valid depth inside the mask"
    m = erode_at_depth_edges(m, d, conf.depth_edge_rel, conf.edge_erode_px, edges)
    if not m.any():
        return np.zeros((0, 3), np.float32), "mask vanished after erosion at depth edges"
    pts_cam, _ = backproject(d, K, m)
    pts = transform_points(np.asarray(world_from_cam, dtype=np.float64), pts_cam.astype(np.float64))
    pts = clean_points(pts, conf)
    if len(pts) < conf.min_points:
        return np.zeros((0, 3), np.float32), f"only {len(pts)} 3D points after cleaning (min_points {conf.min_points})"
    # a sliver along an occluder's silhouette lies on a line: no object surface is one-dimensional
    spread = np.linalg.svd(pts - pts.mean(0), compute_uv=False) / np.sqrt(len(pts))
    if spread[1] < conf.voxel_size_m / 4:
        return np.zeros((0, 3), np.float32), "degenerate observation (points on a line)"
    return pts, ""
