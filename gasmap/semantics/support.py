"""Support prior from free-space evidence: is the gap under an object seen empty?

An object of a class that may stand on the floor or hang on a wall (a TV on a stand or on the wall) is
often seen without its lower part (a TV's pole and stand base out of view when the camera is close).
Its box is extended down to the floor unless the column between its lowest point and the floor is
*observed as free space*: the keyframes' rays pass through it and end beyond it.  A column that no
keyframe saw, or that ends on surfaces inside it, is not evidence against a support.

The column is sampled on a grid inside the object's floor footprint (convex hull) every
``spacing_m`` in the plane and in height, and each sample is projected into the processed keyframes'
depth (kept at a reduced resolution during the stage, :class:`DepthView`).  Written by hand: it is a
ray-termination test of a few thousand points, not a TSDF or an occupancy map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gasmap.core.camera import project
from gasmap.core.transforms import transform_points
from gasmap.semantics.boxes import plane_basis


@dataclass(frozen=True)
class DepthView:
    """One keyframe's depth at a reduced resolution: ``depth_m`` h×w (0 = none), ``K`` 3×3 for that
    resolution, ``cam_from_world`` 4×4 (OpenCV camera)."""

    depth_m: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray

    @classmethod
    def from_keyframe(cls, depth_m: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                      stride: int = 4) -> "DepthView":
        """Every ``stride``-th pixel of ``depth_m``; the intrinsics scaled to match (pixel ``i`` of the
        reduced image is pixel ``stride·i`` of the full one)."""
        S = np.diag([1.0 / stride, 1.0 / stride, 1.0])
        d = np.asarray(depth_m, np.float32)[::stride, ::stride]
        return cls(np.where(np.isfinite(d), d, 0.0).astype(np.float32), S @ np.asarray(K, np.float64),
                   np.asarray(cam_from_world, np.float64))


def column_samples(points: np.ndarray, up: np.ndarray, floor_h: float, spacing_m: float,
                   clearance_m: float) -> np.ndarray:
    """World points (M×3) on a grid filling the column under ``points`` (N×3 world): inside the convex
    hull of their floor projection, from ``clearance_m`` above the floor to ``clearance_m`` below their
    lowest point.  Empty when that column is shorter than ``spacing_m``."""
    import shapely
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    e1, e2 = plane_basis(up)
    xy = np.stack([points @ e1, points @ e2], 1)
    h0, h1 = floor_h + clearance_m, float((points @ up).min()) - clearance_m
    if h1 - h0 < spacing_m:
        return np.zeros((0, 3))
    hull = shapely.MultiPoint(xy).convex_hull
    lo, hi = xy.min(0), xy.max(0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1e-9, spacing_m), np.arange(lo[1], hi[1] + 1e-9, spacing_m))
    gx, gy = gx.ravel(), gy.ravel()
    inside = shapely.contains_xy(hull.buffer(spacing_m / 2), gx, gy)
    gx, gy = gx[inside], gy[inside]
    hs = np.arange(h0, h1 + 1e-9, spacing_m)
    g = np.repeat(np.stack([gx, gy], 1), len(hs), 0)
    h = np.tile(hs, len(gx))
    return g[:, :1] * e1 + g[:, 1:] * e2 + h[:, None] * up


def free_space_evidence(samples: np.ndarray, views: list[DepthView], tol_m: float,
                        min_depth_m: float = 0.1) -> tuple[float, float]:
    """``(observed, free)``: the fraction of ``samples`` (M×3 world) that some view saw (a ray through
    the sample's pixel ended near it or beyond it), and the fraction of the observed ones seen as free
    space (more views' rays ended beyond it, by more than ``tol_m``, than near it)."""
    if len(samples) == 0:
        return 0.0, 0.0
    free = np.zeros(len(samples), np.int32)
    hit = np.zeros(len(samples), np.int32)
    for v in views:
        p = transform_points(v.cam_from_world, samples)
        z = p[:, 2]
        ok = z > min_depth_m
        uv, _ = project(p[ok], v.K)
        u = np.round(uv[:, 0]).astype(np.int64)
        w = np.round(uv[:, 1]).astype(np.int64)
        H, W = v.depth_m.shape
        inimg = (u >= 0) & (u < W) & (w >= 0) & (w < H)
        idx = np.flatnonzero(ok)[inimg]
        d = v.depth_m[w[inimg], u[inimg]]
        has = d > 0
        idx, d, zi = idx[has], d[has], z[idx[has]]
        free[idx[d > zi + tol_m]] += 1
        hit[idx[np.abs(d - zi) <= tol_m]] += 1
    observed = (free + hit) > 0
    if not observed.any():
        return 0.0, 0.0
    return float(observed.mean()), float((free[observed] > hit[observed]).mean())


def supported_by_evidence(points: np.ndarray, up: np.ndarray, floor_h: float, views: list[DepthView],
                          spacing_m: float, min_observed: float = 0.5, max_free: float = 0.8) -> tuple[bool, dict]:
    """Whether an object (its N×3 world ``points``) may be extended down to the floor: not when at least
    ``min_observed`` of the column under it was seen and more than ``max_free`` of that was free space.
    Also returns the evidence (``column_samples``, ``observed``, ``free``) for the objects file."""
    samples = column_samples(points, up, floor_h, spacing_m, spacing_m)
    observed, free = free_space_evidence(samples, views, spacing_m / 2)
    ok = not (observed >= min_observed and free > max_free)
    return ok, {"column_samples": int(len(samples)), "observed": round(observed, 3), "free": round(free, 3)}
