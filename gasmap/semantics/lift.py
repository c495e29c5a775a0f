"""Lift a 2D mask to world points: ``P = world_from_cam · [d · K⁻¹ [u, v, 1]ᵀ, 1]ᵀ``.

The mask is first eroded at depth discontinuities (mixed pixels on an object's silhouette belong
half to the object, half to what is behind it), then back-projected with
:func:`gasmap.core.camera.backproject`; statistical outliers are dropped (Open3D) and, optionally,
only the large DBSCAN clusters are kept, so a lamp does not bleed into the table behind it.

A smaller cluster is kept too when it is a part of the object (a TV's pole 4.5 cm behind its screen,
beyond the 3.75 cm DBSCAN radius): the image links it to a kept cluster (their pixels lie in one
4-connected region of the mask that no depth step larger than ``semantics.cluster_link_step_m`` cuts:
not background seen past the silhouette, a wall 20 cm behind), and it stands under or within the kept
clusters' floor footprint, not above their top (the wall 2 cm behind a couch continues its back in
the image but rises above it).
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


def clean_points(points: np.ndarray, conf: SemanticsConfig, regions: np.ndarray | None = None,
                 up: np.ndarray | None = None) -> np.ndarray:
    """Down-sample to voxel_size/4, remove statistical outliers and keep the large clusters.

    ``regions``: per point of ``points`` (N ints), the image region its pixel lies in (see
    :func:`link_regions`); with ``up`` (unit, world), a smaller cluster that is a part of the kept ones
    is kept too (:func:`_linked_clusters`).
    """
    return _clean(points, conf, regions, up)[0]


def link_regions(mask: np.ndarray, depth_m: np.ndarray, step_m: float) -> np.ndarray:
    """H×W int32: the 4-connected regions of ``mask`` that no depth step larger than ``step_m`` (metres,
    between 4-neighbours, or a valid/invalid transition) cuts; 0 outside them (the step pixels included)."""
    import cv2
    region = mask.astype(bool) & ~depth_edges(depth_m, 0.0, step_m)
    return cv2.connectedComponents(region.astype(np.uint8), connectivity=4)[1]


def _linked_clusters(labels: np.ndarray, keep: np.ndarray, down_pts: np.ndarray, points: np.ndarray,
                     regions: np.ndarray, up: np.ndarray, margin_m: float, tol_m: float) -> np.ndarray:
    """``keep`` (cluster ids of ``labels``, per point of ``down_pts``) plus the smaller clusters that are
    parts of the same object, to a fixed point.  A cluster joins when

    - its pixels share an image region with a kept cluster's (no large depth step between them: not
      background seen past the silhouette), and
    - it is a part under or within the kept clusters, not beside or above them: either it lies wholly
      below their bottom (within ``margin_m``) with some of its points inside their floor footprint
      (convex hull, grown by ``margin_m``) -- a TV's pole and stand base under the screen, legs under a
      seat --, or most of its points project inside that footprint grown by only ``tol_m`` and none
      lies more than ``tol_m`` above their top (the wall 2 cm behind a couch or a toilet continues it
      without a step in the image, but stands beside it or rises above it), or it is flat (its height
      spread, 5-95 %, under a quarter of its horizontal one), touches the grown footprint and is not
      above their top (a chair's seat behind the back panel it was seen through; a wall is vertical).

    Each input point of ``points`` (with its ``regions`` id) takes the cluster of its nearest
    down-sampled point within ``margin_m``; points and ``up`` are in the world frame.
    """
    import shapely
    from scipy.spatial import cKDTree

    from gasmap.semantics.boxes import plane_basis
    dist, nn = cKDTree(down_pts).query(points, distance_upper_bound=margin_m)
    ok = np.isfinite(dist) & (regions > 0)
    lab, reg = labels[nn[ok]], regions[ok]
    ok = lab >= 0
    n_reg = int(regions.max()) + 1
    key = np.unique(lab[ok].astype(np.int64) * n_reg + reg[ok])
    pairs = np.stack([key // n_reg, key % n_reg], 1)                # (cluster, region) sharing pixels
    e1, e2 = plane_basis(up)
    xy = np.stack([down_pts @ e1, down_pts @ e2], 1)
    h = down_pts @ up
    kept = np.zeros(labels.max() + 1, dtype=bool)
    kept[keep] = True
    rejected = np.zeros_like(kept)
    while True:
        reached = np.unique(pairs[kept[pairs[:, 0]], 1])
        cand = np.unique(pairs[np.isin(pairs[:, 1], reached), 0])
        cand = cand[~kept[cand] & ~rejected[cand]]
        if len(cand) == 0:
            return np.flatnonzero(kept)
        inside = np.isin(labels, np.flatnonzero(kept))
        hull = _hull(xy[inside])
        under, within = hull.buffer(margin_m), hull.buffer(tol_m)
        top, bottom = h[inside].max() + tol_m, h[inside].min() + margin_m
        for c in cand:
            sel = labels == c
            hc = h[sel].max()
            touch = shapely.contains_xy(under, xy[sel, 0], xy[sel, 1])
            h5, h95 = np.percentile(h[sel], [5, 95])
            flat = h95 - h5 < 0.25 * (np.percentile(xy[sel], 95, axis=0) - np.percentile(xy[sel], 5, axis=0)).max()
            if (hc <= bottom and touch.any()) or \
                    (hc <= top and shapely.contains_xy(within, xy[sel, 0], xy[sel, 1]).mean() >= 0.5) or \
                    (hc <= top and flat and touch.any()):
                kept[c] = True
            else:
                rejected[c] = True


def _hull(xy: np.ndarray):
    """Shapely convex hull of N×2 points (OpenCV's hull first: a shapely MultiPoint of thousands of points
    costs more than the rest of the test)."""
    import cv2
    import shapely
    v = cv2.convexHull(np.asarray(xy, np.float32))[:, 0].astype(np.float64)
    return shapely.Polygon(v) if len(v) >= 3 else shapely.MultiPoint(v).convex_hull


def _clean(points: np.ndarray, conf: SemanticsConfig, regions: np.ndarray | None = None,
           up: np.ndarray | None = None) -> tuple[np.ndarray, int]:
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
        eps = max(3 * ds, conf.voxel_size_m / 2)
        labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=5))
        if labels.size and labels.max() >= 0:
            counts = np.bincount(labels[labels >= 0])
            keep = np.flatnonzero(counts >= conf.cluster_keep_ratio * counts.max())
            if regions is not None and up is not None and len(keep) < len(counts):
                # parts up to two clustering radii from the kept ones (the pole 4.5 cm behind the screen)
                keep = _linked_clusters(labels, keep, np.asarray(pcd.points), points, regions,
                                        np.asarray(up, np.float64), 2 * eps, ds)
            pcd = pcd.select_by_index(np.flatnonzero(np.isin(labels, keep)))
            return np.asarray(pcd.points, dtype=np.float32), int(counts.max())
    return np.asarray(pcd.points, dtype=np.float32), len(pcd.points)


def lift_mask(mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
              conf: SemanticsConfig, edges: np.ndarray | None = None,
              up: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """World points (N×3 float32) of the masked pixels, and a reason string when N == 0.

    ``mask``/``depth_m``: H×W; ``K``: 3×3; ``world_from_cam``: 4×4 (OpenCV camera).
    ``edges``: precomputed :func:`depth_edges` of ``depth_m`` (shared by all masks of a frame).
    ``up``: the world's unit up vector; with it, small clusters that are parts of the object under or
    within it are kept (``semantics.cluster_link_step_m``), without it only the large ones.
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
    regions = None
    if conf.keep_largest_cluster and conf.cluster_link_step_m > 0 and up is not None:
        # regions of the mask before erosion: the eroded pixels at a small step still link its sides;
        # computed in the mask's bounding box (a step at its border is outside the mask either way)
        ys, xs = np.nonzero(mask)
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        regions = np.zeros(d.shape, np.int32)
        regions[y0:y1, x0:x1] = link_regions(mask[y0:y1, x0:x1].astype(bool) & (d[y0:y1, x0:x1] > 0),
                                             d[y0:y1, x0:x1], conf.cluster_link_step_m)
    pts_cam, idx = backproject(d, K, m)
    pts = transform_points(np.asarray(world_from_cam, dtype=np.float64), pts_cam.astype(np.float64))
    pts, largest = _clean(pts, conf, None if regions is None else regions.ravel()[idx], up)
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
