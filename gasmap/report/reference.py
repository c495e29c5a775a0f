"""The reconstruction reference a scene is scored against, chosen the same way for every method.

* A scene with a GT mesh (``<scene>/gt/mesh.ply``, the synthetic scenes): the mesh surface the keyframes
  see (:func:`gasmap.eval.recon.visible_mesh_reference`).
* A real RGB-D scene with GT poses: GT depth of the same keyframes fused with the GT poses
  (:func:`gasmap.eval.recon.fused_depth_reference`).
* Anything else (monocular without GT mesh, no GT poses): no reference; the caller reports "n/a" with
  :attr:`Reference.reason`.

The baseline stage and the report both build it through :func:`build_reference`, with the same
parameters as the geometry stage's own evaluation (2 cm voxels for fused depth, 1 cm mesh samples,
``geometry.max_depth_m``), so gasmap, the ORB baseline and the coverage maps use one definition.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence as Seq

import numpy as np

from gasmap.datasets.base import Sequence

log = logging.getLogger(__name__)

#: voxel of the fused-depth reference (metres), mesh sample spacing and default max depth: the values the
#: geometry stage's own evaluation uses (gasmap/geometry/stage.py), so all methods face one reference
FUSED_VOXEL_M = 0.02
MESH_SPACING_M = 0.01
DEFAULT_MAX_DEPTH_M = 6.0


@dataclass
class Reference:
    """Reference points (M×3, GT world frame) and a one-line description, or ``points=None`` and a reason."""

    points: np.ndarray | None
    kind: str          # "gt_mesh_visible_from_keyframes" | "gt_depth_fused_with_gt_poses" | "none"
    description: str
    reason: str = ""

    @property
    def available(self) -> bool:
        return self.points is not None and len(self.points) > 0


def gt_views(seq: Sequence, indices: Seq[int], max_depth_m: float = DEFAULT_MAX_DEPTH_M
             ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(K, world_from_cam_gt, depth_m_gt)`` per keyframe, depth beyond ``max_depth_m`` dropped
    (frames decoded one at a time)."""
    for i in indices:
        frame = seq[int(i)]
        intr = frame.intrinsics or seq.intrinsics
        if frame.depth_m is None or frame.world_from_cam is None or intr is None:
            continue
        K = intr.K
        H, W = frame.depth_m.shape
        if (intr.width, intr.height) != (W, H):
            K = intr.scaled(W, H).K
        d = np.where(frame.depth_m <= max_depth_m, frame.depth_m, 0).astype(np.float32)
        yield K, frame.world_from_cam, d


def build_reference(seq: Sequence, indices: Seq[int], max_depth_m: float = DEFAULT_MAX_DEPTH_M) -> Reference:
    """The reference for the keyframes ``indices`` of ``seq`` (see the module docstring).

    ``max_depth_m``: GT depth beyond it is not part of the reference (``geometry.max_depth_m``)."""
    from gasmap.eval.recon import fused_depth_reference, visible_mesh_reference

    mesh = Path(seq.root) / "gt" / "mesh.ply"
    if not seq.has_gt_poses:
        return Reference(None, "none", "", "the sequence has no ground-truth poses")
    if not seq.has_depth:
        return Reference(None, "none", "", "the sequence has neither a GT mesh nor GT depth")
    if mesh.is_file():
        pts = visible_mesh_reference(mesh, gt_views(seq, indices, max_depth_m), spacing_m=MESH_SPACING_M,
                                     max_depth_m=max_depth_m)
        return Reference(pts, "gt_mesh_visible_from_keyframes",
                         f"GT mesh {mesh.name} sampled every {MESH_SPACING_M * 100:.0f} cm, restricted to the "
                         f"surface the {len(indices)} keyframes see (depth <= {max_depth_m:g} m)")
    pts = fused_depth_reference(gt_views(seq, indices, max_depth_m), voxel_m=FUSED_VOXEL_M)
    return Reference(pts, "gt_depth_fused_with_gt_poses",
                     f"GT depth of the {len(indices)} keyframes fused with the GT poses "
                     f"({FUSED_VOXEL_M * 100:.0f} cm voxels, depth <= {max_depth_m:g} m)")

