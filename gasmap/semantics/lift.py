"""Lift a 2D mask to world points: ``P = world_from_cam · [d · K⁻¹ [u, v, 1]ᵀ, 1]ᵀ``.

The mask is first eroded at depth discontinuities (mixed pixels on an object's silhouette belong
half to the object, half to what is behind it), then back-projected with
:func:`gasmap.core.camera.backproject`; statistical outliers are dropped (Open3D) and, optionally,
only the large DBSCAN clusters are kept, so a lamp does not bleed into the table behind it.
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
    """Down-sample to voxel_size/4, remove statistical outliers and keep the large clusters."""
    return _clean(points, conf)[0]


def _clean(points: np.ndarray, conf: SemanticsConfig) -> tuple[np.ndarray, int]:
    """:func:`clean_points` and the size of the largest cluster (all points when not clustering)."""
    import open3d as o3d
    if len(points) == 0:
        return points.astype(np.float32), 0
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    ds = conf.voxel_size_m / 4
    pcd = pcd.voxel_down_sample(ds)
    if len(pcd.points) > conf.outlier_neighbors + 1:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=conf.outlier_neighbors, std_ratio=conf.outlier_std)
    if conf.keep_largest_cluster and len(pcd.points) >= 20:
        # keep the largest DBSCAN cluster and those at least cluster_keep_ratio of its size: a pot under a
        # plant or the legs under a seat are separate clusters that belong to the object; stray
        # background seen past the silhouette is small
        labels = np.asarray(pcd.cluster_dbscan(eps=max(3 * ds, conf.voxel_size_m / 2), min_points=5))
        if labels.size and labels.max() >= 0:
            counts = np.bincount(labels[labels >= 0])
            keep = np.flatnonzero(counts >= conf.cluster_keep_ratio * counts.max())
            pcd = pcd.select_by_index(np.flatnonzero(np.isin(labels, keep)))
            return np.asarray(pcd.points, dtype=np.float32), int(counts.max())
    return np.asarray(pcd.points, dtype=np.float32), len(pcd.points)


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
    pts, largest = _clean(pts, conf)
    if largest < conf.min_points:
        return np.zeros((0, 3), np.float32), (f"only {largest} 3D points in the largest cluster after "
                                              f"cleaning (min_points {conf.min_points})")
    # a sliver along an occluder's silhouette is a strip: its second principal spread (the std) is that
    # of a band narrower than ~1.4 voxels (std of a uniform band of width w is w/√12); such a strip cannot
    # be told from a silhouette artefact at this voxel size
    spread = np.linalg.svd(pts - pts.mean(0), compute_uv=False) / np.sqrt(len(pts))
    if spread[1] < conf.voxel_size_m / 2.5:
        return np.zeros((0, 3), np.float32), "degenerate observation (a thin strip)"
    return pts, ""
