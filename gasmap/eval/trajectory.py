"""Trajectory metrics (ATE, RPE) through evo.

Both trajectories are ``world_from_cam`` 4×4 poses (OpenCV camera), one per keyframe, already
associated (same length, same order).  The estimate lives in its own world frame; the metrics align it to
the ground truth first:

- ``ate_rmse_m``: RMSE of camera-centre error after the least-squares rigid (SE(3)) alignment
  ``gt_from_world`` (Umeyama without scale).
- ``ate_sim3_rmse_m``: the same after a similarity (Sim(3)) alignment; ``sim3_scale`` is its scale
  (``p_gt ≈ s R p_world + t``).  For a metric estimate ``sim3_scale`` should be close to 1.
- ``rpe_trans_m`` / ``rpe_rot_deg``: RMSE of the relative-pose error between consecutive keyframes
  (evo RPE, delta = 1 frame, on the estimate as it is; RPE does not depend on a rigid alignment).
  ``rpe_trans_sim3_m`` is the translational RPE after the Sim(3) scale correction (for up-to-scale
  predictors).

When the camera centres are degenerate (a straight or very short path, where evo's Umeyama refuses),
the alignment also uses the camera axes (``alignment_method`` says which was used).

The alignments are returned as 4×4 matrices: ``gt_from_world_se3`` and ``gt_from_world_sim3``
(``[sR t; 0 1]``) are the ones the ATE uses (camera centres, as evo does); ``gt_from_world_se3_pose`` /
``gt_from_world_sim3_pose`` also use the camera orientations (:func:`pose_alignment`) and are the ones to
bring maps and objects into the GT frame (a centres-only rotation is ill-determined on short paths).
"""

from __future__ import annotations

import copy
import logging

import numpy as np

from gasmap.core.transforms import is_rigid, make_T, sim3_matrix, umeyama

log = logging.getLogger(__name__)


def _as_poses(name: str, poses) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected N×4×4 poses, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: poses contain nan/inf")
    return arr


def trajectory_metrics(est_world_from_cam, gt_world_from_cam, timestamps=None) -> dict:
    """ATE (SE(3)/Sim(3)) and RPE of an estimated trajectory against ground truth.

    ``est_world_from_cam``, ``gt_world_from_cam``: N×4×4 (N >= 3, associated pose by pose).
    ``timestamps``: N seconds (default 0..N-1).  Returns a dict of floats plus the 4×4 alignment
    matrices ``gt_from_world_se3`` / ``gt_from_world_sim3`` (nested lists) and ``num_poses``.
    """
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    est = _as_poses("est_world_from_cam", est_world_from_cam)
    gt = _as_poses("gt_world_from_cam", gt_world_from_cam)
    if len(est) != len(gt):
        raise ValueError(f"trajectory_metrics: {len(est)} estimated poses but {len(gt)} ground-truth poses")
    if len(est) < 3:
        raise ValueError(f"trajectory_metrics: needs at least 3 poses to align, got {len(est)}")
    for name, arr in (("est_world_from_cam", est), ("gt_world_from_cam", gt)):
        bad = [i for i, T in enumerate(arr) if not is_rigid(T, tol=1e-3)]
        if bad:
            raise ValueError(f"{name}: pose {bad[0]} is not a rigid transform")
    ts = np.arange(len(est), dtype=np.float64) if timestamps is None else np.asarray(timestamps, np.float64)
    if ts.shape != (len(est),):
        raise ValueError(f"trajectory_metrics: {len(ts)} timestamps for {len(est)} poses")

    traj_gt = PoseTrajectory3D(poses_se3=list(gt), timestamps=ts)
    traj_est = PoseTrajectory3D(poses_se3=list(est), timestamps=ts)

    def ape(traj):
        m = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
        m.process_data((traj_gt, traj))
        return float(m.get_statistic(evo_metrics.StatisticsType.rmse))

    T_se3, method = _align(traj_est, traj_gt, est, gt, with_scale=False)
    se3 = copy.deepcopy(traj_est)
    se3.transform(T_se3)
    ate = ape(se3)

    T_sim3, _ = _align(traj_est, traj_gt, est, gt, with_scale=True)
    s = float(np.cbrt(np.linalg.det(T_sim3[:3, :3])))
    sim3 = copy.deepcopy(traj_est)
    sim3.scale(s)
    T_rigid_after_scale = T_sim3.copy()
    T_rigid_after_scale[:3, :3] /= s
    sim3.transform(T_rigid_after_scale)
    ate_sim3 = ape(sim3)

    def rpe(traj, relation):
        m = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
        m.process_data((traj_gt, traj))
        return float(m.get_statistic(evo_metrics.StatisticsType.rmse))

    rpe_t = rpe(traj_est, evo_metrics.PoseRelation.translation_part)
    rpe_r = rpe(traj_est, evo_metrics.PoseRelation.rotation_angle_deg)
    rpe_t_sim3 = rpe(sim3, evo_metrics.PoseRelation.translation_part)
    return {
        "ate_rmse_m": ate,
        "ate_sim3_rmse_m": ate_sim3,
        "sim3_scale": float(s),
        "rpe_trans_m": rpe_t,
        "rpe_rot_deg": rpe_r,
        "rpe_trans_sim3_m": rpe_t_sim3,
        "num_poses": int(len(est)),
        "alignment_method": method,
        "gt_from_world_se3": T_se3.tolist(),
        "gt_from_world_sim3": T_sim3.tolist(),
        "gt_from_world_se3_pose": pose_alignment(est, gt, False).tolist(),
        "gt_from_world_sim3_pose": pose_alignment(est, gt, True).tolist(),
    }


def _align(traj_est, traj_gt, est: np.ndarray, gt: np.ndarray, with_scale: bool) -> tuple[np.ndarray, str]:
    """``gt_from_world`` (SE(3) or Sim(3)) by evo's Umeyama on camera centres.

    A straight-line (or too short) path makes the centres rank-deficient and evo refuses; then the
    centres are augmented with one point along each camera axis at a distance of the trajectory's extent
    (for Sim(3) measured in each trajectory's own units so the augmentation is scale-consistent; for SE(3)
    the GT's extent for both) and aligned
    with :func:`gasmap.core.transforms.umeyama`.
    """
    from evo.core.geometry import GeometryException

    try:
        tmp = copy.deepcopy(traj_est)
        r, t, s = tmp.align(traj_gt, correct_scale=with_scale)
        return (sim3_matrix(float(s), r, t) if with_scale else make_T(r, t)), "evo_umeyama_positions"
    except GeometryException:
        pass

    log.info("trajectory is degenerate for position-only alignment; aligned camera centres + axes")
    return pose_alignment(est, gt, with_scale), "umeyama_positions_and_axes"


def pose_alignment(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray, with_scale: bool,
                   axis_length_m: float = 1.0) -> np.ndarray:
    """``gt_from_world`` from camera centres **and** orientations (Umeyama on the centres plus one point
    ``axis_length_m`` along each camera axis; for Sim(3) the estimate's axis length is divided by the
    position-only scale so the augmentation does not bias it).

    Position-only alignment leaves the rotation about a short or straight path poorly determined: a 1°
    error there moves a wall 3 m away by 5 cm, which would be charged to the reconstruction.  Use this one
    to bring maps into the GT frame."""
    est = np.asarray(est_world_from_cam, dtype=np.float64)
    gt = np.asarray(gt_world_from_cam, dtype=np.float64)
    L_gt = float(axis_length_m)
    L_est = L_gt
    if with_scale:
        c_e, c_g = est[:, :3, 3], gt[:, :3, 3]
        spread_e = float(np.sqrt(((c_e - c_e.mean(0)) ** 2).sum(1).mean()))
        spread_g = float(np.sqrt(((c_g - c_g.mean(0)) ** 2).sum(1).mean()))
        if spread_e > 1e-9 and spread_g > 1e-9:
            L_est = L_gt * spread_e / spread_g

    def augmented(poses, length):
        c = poses[:, :3, 3]
        return np.concatenate([c] + [c + length * poses[:, :3, k] for k in range(3)])

    s, R, t = umeyama(augmented(est, L_est), augmented(gt, L_gt), with_scale=with_scale)
    return sim3_matrix(s, R, t)


def associate_by_frame(est_frame_index, gt_world_from_cam_by_index) -> np.ndarray:
    """GT poses for the estimated keyframes: ``gt_world_from_cam_by_index`` is the sequence's N×4×4
    GT, ``est_frame_index`` the sequence index of each keyframe."""
    idx = np.asarray(est_frame_index, dtype=np.int64)
    gt = np.asarray(gt_world_from_cam_by_index)
    if idx.size and (idx.min() < 0 or idx.max() >= len(gt)):
        raise ValueError(f"frame index {int(idx.max())} outside the {len(gt)} ground-truth poses")
    return gt[idx]
