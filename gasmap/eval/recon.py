"""Reconstruction metrics and the reference point sets they are measured against.

``recon_metrics(pred, ref)`` compares two point sets *in the same frame* (bring the prediction into the GT
frame first, with ``gt_from_world`` from :func:`gasmap.eval.trajectory.trajectory_metrics`):

- ``recon_accuracy_m``: mean distance from each predicted point to its nearest reference point;
- ``recon_completion_m``: mean distance from each reference point to its nearest predicted point;
- ``recon_completion_ratio_5cm``: fraction of reference points within ``threshold_m`` (5 cm) of the
  prediction (the key is named after the default threshold; ``threshold_m`` is returned too);
- ``recon_precision_ratio_5cm``: fraction of predicted points within ``threshold_m`` of the reference.

Reference sets (what "complete" means):

- Synthetic scenes (:func:`visible_mesh_reference`): the GT mesh ``<scene>/gt/mesh.ply`` sampled uniformly
  by area, **restricted to the surface the keyframes actually see**: a sample is kept when it projects
  inside at least one keyframe's GT depth image and its depth agrees with the GT depth there (within
  ``max(tol_m, tol_rel·z)``), i.e. it is the first surface along that ray.  Without this, ceiling, floor
  under furniture and the backs of objects (never observed) would count as "missed" and completion would
  measure the camera path, not the method.
- Real RGB-D data (:func:`fused_depth_reference`): GT depth of the same keyframes back-projected with the
  GT poses, voxel-downsampled (1 cm by default; the stage uses 2 cm).  It inherits the sensor noise, so accuracy against it has a
  floor of about the depth noise (≈1 cm at 2–3 m for Kinect-class sensors).

Nearest neighbours come from :class:`scipy.spatial.cKDTree`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable

import numpy as np
from scipy.spatial import cKDTree

from gasmap.core.camera import backproject, project
from gasmap.core.transforms import invert, transform_points
from gasmap.errors import InputError

log = logging.getLogger(__name__)


def _points(name: str, pts) -> np.ndarray:
    arr = np.asarray(pts, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected N×3 points, got shape {arr.shape}")
    arr = arr[np.all(np.isfinite(arr), axis=1)]
    if len(arr) == 0:
        raise ValueError(f"{name}: no finite points")
    return arr


def recon_metrics(pred_points, ref_points, threshold_m: float = 0.05) -> dict:
    """Accuracy / completion of ``pred_points`` (N×3) against ``ref_points`` (M×3), same frame, metres."""
    pred = _points("pred_points", pred_points)
    ref = _points("ref_points", ref_points)
    if threshold_m <= 0:
        raise ValueError("threshold_m must be positive")
    d_pred, _ = cKDTree(ref).query(pred, k=1, workers=1)
    d_ref, _ = cKDTree(pred).query(ref, k=1, workers=1)
    return {
        "recon_accuracy_m": float(d_pred.mean()),
        "recon_completion_m": float(d_ref.mean()),
        "recon_completion_ratio_5cm": float((d_ref <= threshold_m).mean()),
        "recon_precision_ratio_5cm": float((d_pred <= threshold_m).mean()),
        "recon_threshold_m": float(threshold_m),
        "recon_num_pred": int(len(pred)),
        "recon_num_ref": int(len(ref)),
    }


def sample_mesh(mesh_path: str | Path, spacing_m: float = 0.01, max_points: int = 2_000_000,
                seed: int = 0) -> np.ndarray:
    """Sample a mesh uniformly by area, about one point per ``spacing_m``² (capped at ``max_points``)."""
    import trimesh

    mesh_path = Path(mesh_path)
    if not mesh_path.is_file():
        raise InputError("GT mesh not found", mesh_path, fix="re-generate the scene (gasmap synth) or omit recon eval")
    try:
        mesh = trimesh.load(mesh_path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on bad files
        raise InputError(f"cannot read mesh ({exc})", mesh_path) from None
    if len(mesh.faces) == 0:
        raise InputError("mesh has no faces", mesh_path)
    n = int(min(max_points, max(1000, mesh.area / spacing_m ** 2)))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def visible_mask(points_world: np.ndarray, views: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 tol_m: float = 0.03, tol_rel: float = 0.02, max_depth_m: float | None = None) -> np.ndarray:
    """Which world points are seen (first surface along the ray) by at least one view.

    ``views`` yields ``(K 3×3, world_from_cam 4×4, depth_m H×W)`` with GT depth (0 = invalid); it is
    consumed once, so a generator keeps memory flat.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    seen = np.zeros(len(pts), dtype=bool)
    for K, world_from_cam, depth in views:
        H, W = depth.shape
        pc = transform_points(invert(world_from_cam), pts)
        uv, z = project(pc, K)
        ok = z > 1e-6
        u = np.round(uv[:, 0]).astype(np.int64, copy=False) if ok.any() else None
        if u is None:
            continue
        v = np.round(uv[:, 1]).astype(np.int64)
        ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
        idx = np.flatnonzero(ok)
        d = depth[v[idx], u[idx]].astype(np.float64)
        good = d > 0
        if max_depth_m is not None:
            good &= d <= max_depth_m
        good &= np.abs(z[idx] - d) <= np.maximum(tol_m, tol_rel * d)
        seen[idx[good]] = True
    return seen


def visible_mesh_reference(mesh_path: str | Path, views, spacing_m: float = 0.01, tol_m: float = 0.03,
                           tol_rel: float = 0.02, max_depth_m: float | None = None, seed: int = 0) -> np.ndarray:
    """GT mesh samples that the keyframes see (see the module docstring).  Returns M×3, GT frame."""
    pts = sample_mesh(mesh_path, spacing_m=spacing_m, seed=seed)
    keep = visible_mask(pts, views, tol_m=tol_m, tol_rel=tol_rel, max_depth_m=max_depth_m)
    log.info("visible GT reference: %d of %d mesh samples seen by the keyframes", int(keep.sum()), len(pts))
    if not keep.any():
        raise InputError("no GT mesh sample is visible from the keyframes (wrong GT poses or mesh frame?)",
                         mesh_path)
    return pts[keep]


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point (the centroid) per occupied ``voxel_m`` voxel."""
    if len(points) == 0:
        return points.reshape(0, 3)
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(counts), 3))
    np.add.at(out, inv, points)
    return out / counts[:, None]


def fused_depth_reference(views, voxel_m: float = 0.01, max_depth_m: float | None = None,
                          stride: int = 2) -> np.ndarray:
    """Reference for real RGB-D data: GT depth back-projected with GT poses, voxel-downsampled.

    ``views`` yields ``(K, world_from_cam_gt, depth_m_gt)``; points are merged per view into a running
    voxel set so memory grows with the scene surface, not with the number of views.
    """
    acc = np.zeros((0, 3))
    for K, world_from_cam, depth in views:
        d = depth if max_depth_m is None else np.where(depth <= max_depth_m, depth, 0)
        pts, _ = backproject(d, K, stride=stride)
        if len(pts) == 0:
            continue
        acc = voxel_downsample(np.concatenate([acc, transform_points(world_from_cam, pts.astype(np.float64))]),
                               voxel_m)
    if len(acc) == 0:
        raise ValueError("fused_depth_reference: no valid GT depth in any view")
    return acc
