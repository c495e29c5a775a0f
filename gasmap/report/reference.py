"""The reconstruction reference a scene is scored against, chosen the same way for every method.

* A scene with a GT mesh (``<scene>/gt/mesh.ply``, the synthetic scenes): the mesh surface the keyframes
  see (:func:`gasmap.eval.recon.visible_mesh_reference`).
* A real RGB-D scene with GT poses: GT depth of the same keyframes fused with the GT poses
  (:func:`gasmap.eval.recon.fused_depth_reference`).
* Anything else (monocular without GT mesh, no GT poses): no reference; the caller reports "n/a" with
  :attr:`Reference.reason`.

The baseline stage and the report both build it through :func:`build_reference`, so gasmap, the ORB
baseline and the coverage maps of the report use one definition.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence as Seq

import numpy as np

from gasmap.datasets.base import Sequence

log = logging.getLogger(__name__)

#: voxel of the fused-depth reference (metres) and max depth used (matches the geometry fusion range)
FUSED_VOXEL_M = 0.01
FUSED_MAX_DEPTH_M = 6.0


@dataclass
class Reference:
    """Reference points (M×3, GT world frame) and a one-line description, or ``points=None`` and a reason."""

    points: np.ndarray | None
    kind: str          # "visible_gt_mesh" | "fused_gt_depth" | "none"
    description: str
    reason: str = ""

    @property
    def available(self) -> bool:
        return self.points is not None and len(self.points) > 0


def gt_views(seq: Sequence, indices: Seq[int]) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(K, world_from_cam_gt, depth_m_gt)`` per keyframe (frames decoded one at a time)."""
    for i in indices:
        frame = seq[int(i)]
        intr = frame.intrinsics or seq.intrinsics
        if frame.depth_m is None or frame.world_from_cam is None or intr is None:
            continue
        K = intr.K
        H, W = frame.depth_m.shape
        if (intr.width, intr.height) != (W, H):
            K = intr.scaled(W, H).K
        yield K, frame.world_from_cam, frame.depth_m


def build_reference(seq: Sequence, indices: Seq[int]) -> Reference:
    """The reference for the keyframes ``indices`` of ``seq`` (see the module docstring)."""
    from gasmap.eval.recon import fused_depth_reference, visible_mesh_reference

    mesh = Path(seq.root) / "gt" / "mesh.ply"
    if not seq.has_gt_poses:
        return Reference(None, "none", "", "the sequence has no ground-truth poses")
    if not seq.has_depth:
        return Reference(None, "none", "", "the sequence has neither a GT mesh nor GT depth")
    if mesh.is_file():
        pts = visible_mesh_reference(mesh, gt_views(seq, indices))
        return Reference(pts, "visible_gt_mesh",
                         f"GT mesh {mesh.name} sampled at 1 cm, restricted to the surface the {len(indices)} "
                         f"keyframes see")
    pts = fused_depth_reference(gt_views(seq, indices), voxel_m=FUSED_VOXEL_M, max_depth_m=FUSED_MAX_DEPTH_M)
    return Reference(pts, "fused_gt_depth",
                     f"GT depth of the {len(indices)} keyframes fused with the GT poses "
                     f"({FUSED_VOXEL_M * 100:.0f} cm voxels, depth <= {FUSED_MAX_DEPTH_M:g} m)")


def save_reference(path: str | Path, ref: Reference) -> Path:
    """Cache a reference as ``.npz`` (points, kind, description, reason)."""
    from gasmap.io import atomic_path
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, points=ref.points if ref.points is not None else np.zeros((0, 3)),
                                kind=np.array(ref.kind), description=np.array(ref.description),
                                reason=np.array(ref.reason))
    return Path(path)


def load_reference(path: str | Path) -> Reference:
    from gasmap.errors import InputError
    path = Path(path)
    if not path.is_file():
        raise InputError("reference file not found", path, fix="re-run the baseline stage")
    try:
        with np.load(path) as z:
            pts = z["points"]
            return Reference(pts if len(pts) else None, str(z["kind"]), str(z["description"]), str(z["reason"]))
    except (KeyError, ValueError, OSError) as exc:
        raise InputError(f"not a reference cache ({exc})", path, fix="delete it and re-run the baseline stage") from None


def pose_alignment(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray, with_scale: bool) -> np.ndarray:
    """``gt_from_world`` (4×4, SE(3) or Sim(3)) for bringing a *map* into the GT frame.

    Umeyama on the camera centres **and** on one point along each camera axis per keyframe (at the
    trajectory's extent, at least 0.5 m; for Sim(3) each trajectory in its own units).  Position-only
    alignment (what ATE uses) leaves the rotation about a short, nearly straight path almost free: on the
    SUN3D fragment-2 slice it is off by 12°, which moves points 3 m away by 60 cm and would make every
    reconstruction metric measure the alignment instead of the map.  Using the camera axes fixes that
    rotation from the poses themselves, the same way for every method.
    """
    from gasmap.core.transforms import sim3_matrix, umeyama

    est = np.asarray(est_world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
    gt = np.asarray(gt_world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
    if len(est) != len(gt) or len(est) < 2:
        raise ValueError(f"pose_alignment needs >= 2 associated poses, got {len(est)} and {len(gt)}")

    def extent(p):
        c = p[:, :3, 3]
        return float(np.linalg.norm(c - c.mean(0), axis=1).max())

    def augmented(p, length):
        c = p[:, :3, 3]
        return np.concatenate([c] + [c + length * p[:, :3, k] for k in range(3)])

    L_gt = max(extent(gt), 0.5)
    L_est = L_gt if not with_scale else (L_gt * extent(est) / extent(gt) if extent(gt) > 1e-9 else L_gt)
    s, R, t = umeyama(augmented(est, L_est), augmented(gt, L_gt), with_scale=with_scale)
    return sim3_matrix(s, R, t)
