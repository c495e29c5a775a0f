"""Stage ``baseline``: the ORB-style sparse baseline on the same keyframes as gasmap.

``python -m gasmap.baselines --scene SCENE_JSON --frames frames.csv -o OUT [--conf JSON]
[--geometry geometry/metrics.json]`` writes

* ``OUT/trajectory.tum`` — ``world_from_cam`` of every tracked keyframe (lost keyframes are absent);
* ``OUT/cam_from_world.npz`` — ``cam_from_world`` K×4×4, ``timestamps``, ``frame_index`` (tracked ones);
* ``OUT/sparse_map.ply`` — the map points (xyz + colour, baseline world frame);
* ``OUT/metrics.json`` — the trajectory and reconstruction metrics under the same names as
  ``geometry/metrics.json`` (``ate_rmse_m``, ``ate_sim3_rmse_m``, ``sim3_scale``, ``rpe_trans_m``,
  ``rpe_rot_deg``, ``recon_accuracy_m``, ``recon_completion_m``, ``recon_completion_ratio_5cm``,
  ``keyframes_per_s``) plus ``tracking_failures``, ``lost_frames``, ``points`` (the map after ORB-SLAM's
  fusing and culling, see :mod:`gasmap.baselines.orb`), ``points_culled``, ``points_fused``,
  ``points_pending_cull`` and per-part seconds.
  A metric that cannot be computed is ``null`` and ``na_reasons[metric]`` says why.

Intrinsics: the sequence's (dataset, calibration file or scene sheet); a sequence without them (a plain
image folder or video) takes the camera the geometry stage built the map with (``--geometry``: its
``metrics.json``, ``intrinsics``: pycolmap's self-calibration on the first keyframes), so both methods
work with the same camera.  ``metrics.json`` records which (``intrinsics_source``).

Trajectory metrics use the tracked keyframes only (``tracked_ratio`` says how many those are).  The sparse
map is scored against the reference of :mod:`gasmap.report.reference` after the pose-aware alignment of
:func:`gasmap.eval.trajectory.pose_alignment` (camera centres and orientations: ``gt_from_world_se3_pose``
for RGB-D, ``gt_from_world_sim3_pose`` for monocular, whose scale is arbitrary), as the geometry stage does.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Sequence as Seq

import numpy as np

from gasmap.baselines.orb import Tracker
from gasmap.cli import stage_args
from gasmap.core.camera import Intrinsics
from gasmap.core.transforms import invert, transform_points
from gasmap.errors import InputError
from gasmap.io import atomic_path, read_json, staged_dir, write_json, write_ply, write_tum
from gasmap.progress import progress
from gasmap.report.config import BaselineConfig
from gasmap.scenes import SceneSpec

log = logging.getLogger(__name__)

TRAJECTORY_KEYS = ("ate_rmse_m", "ate_sim3_rmse_m", "sim3_scale", "rpe_trans_m", "rpe_rot_deg")
RECON_KEYS = ("recon_accuracy_m", "recon_completion_m", "recon_completion_ratio_5cm")


def write_points_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> Path:
    """Write an N×3 point cloud (optional N×3 uint8 colour) as binary PLY through Open3D; with no points, a
    PLY of 0 vertices (:func:`gasmap.io.write_ply`: Open3D refuses to write one, and a baseline that tracked
    nothing has no points)."""
    import open3d as o3d
    if len(np.asarray(xyz).reshape(-1, 3)) == 0:
        return write_ply(path, np.zeros((0, 3)), np.zeros((0, 3)))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64).reshape(-1, 3)))
    if rgb is not None and len(rgb):
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=np.float64).reshape(-1, 3) / 255.0)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
            raise InputError("Open3D could not write the point cloud", path)
    return Path(path)


def _camera_K(frame, seq, geometry_metrics: Path | None) -> tuple[np.ndarray, str]:
    """The keyframes' 3×3 K and where it came from: the sequence's, else the geometry stage's."""
    intr = frame.intrinsics or seq.intrinsics
    if intr is not None:
        source = seq.describe_intrinsics()
    elif geometry_metrics is not None:
        rec = read_json(geometry_metrics).get("intrinsics") or {}
        if "fx" not in rec:
            raise InputError(f"no camera intrinsics for this sequence, and the geometry stage reports none "
                             f"({rec.get('source', 'no intrinsics record')})", geometry_metrics,
                             fix="give 'fx,fy,cx,cy,width,height' in the intrinsics column of the scene sheet")
        intr = Intrinsics(rec["fx"], rec["fy"], rec["cx"], rec["cy"], int(rec["width"]), int(rec["height"]))
        source = f"geometry stage: {rec['source']}"
    else:
        raise InputError("no camera intrinsics for this sequence", seq.root,
                         fix="give 'fx,fy,cx,cy,width,height' in the intrinsics column of the scene sheet, "
                             "or pass --geometry with the geometry stage's metrics.json")
    H, W = frame.color.shape[:2]
    if (intr.width, intr.height) != (W, H):
        intr = intr.scaled(W, H)
    return intr.K, source


def run(spec: SceneSpec, frames_csv: str | Path, out: str | Path, conf: BaselineConfig,
        geometry_metrics: str | Path | None = None) -> Path:
    """Track the keyframes of ``frames_csv`` with the ORB baseline and write ``out`` (see the module doc);
    ``geometry_metrics``: the geometry stage's metrics.json, for a sequence without intrinsics."""
    from gasmap.subsample import read_frames_csv

    t_start = time.perf_counter()
    rows = read_frames_csv(frames_csv)
    seq = spec.open()
    n = len(seq)
    for r in rows:
        if not 0 <= r["index"] < n:
            raise InputError(f"frame index {r['index']} outside the sequence ({n} frames)", frames_csv,
                             fix="re-run the subsample stage for this scene")
    mode = spec.modality
    if mode == "rgbd" and not seq.has_depth:
        raise InputError("scene modality is rgbd but the sequence has no depth images", spec.path,
                         fix="set modality to mono in the scene sheet")
    indices = [r["index"] for r in rows]
    timestamps = np.array([r["timestamp"] for r in rows])

    tracker: Tracker | None = None
    t_load = 0.0
    t_loop = time.perf_counter()
    for pos, idx in enumerate(progress(indices, desc="baseline", total=len(indices))):
        t0 = time.perf_counter()
        frame = seq[idx]
        t_load += time.perf_counter() - t0
        if tracker is None:
            K, K_source = _camera_K(frame, seq, Path(geometry_metrics) if geometry_metrics else None)
            tracker = Tracker(K, mode, conf)
        tracker.track(pos, frame.color, frame.depth_m if mode == "rgbd" else None)
    t_loop = time.perf_counter() - t_loop

    poses = tracker.poses()
    tracked = sorted(poses)
    cam_from_world = np.array([poses[p] for p in tracked]).reshape(-1, 4, 4)
    world_from_cam = np.array([invert(T) for T in cam_from_world]).reshape(-1, 4, 4)
    xyz, rgb = tracker.map_points()
    st = tracker.stats

    metrics: dict = {"method": "orb_baseline", "modality": mode, "num_keyframes": len(indices),
                     "tracked_keyframes": len(tracked), "tracked_ratio": len(tracked) / len(indices),
                     "tracking_failures": st.tracking_failures, "lost_frames": st.lost_frames,
                     "relocalizations": st.relocalizations, "reinitializations": st.reinitializations,
                     "segments": st.segments, "local_ba_runs": st.ba_runs, "points": int(len(xyz)),
                     "points_culled": st.culled_points, "points_fused": st.fused_points,
                     "points_pending_cull": tracker.points_pending_cull,
                     "median_inliers": float(np.median(st.inliers)) if st.inliers else None,
                     "keyframes_per_s": len(indices) / t_loop if t_loop > 0 else None,
                     "intrinsics": {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
                                    "cy": float(K[1, 2])},
                     "intrinsics_source": K_source}
    na: dict[str, str] = {}
    t_eval = time.perf_counter()
    gt_from_world = _trajectory_eval(seq, indices, tracked, world_from_cam, timestamps, mode, metrics, na)
    _recon_eval(seq, indices, xyz, gt_from_world, metrics, na)
    t_eval = time.perf_counter() - t_eval
    metrics.update({"time_load_s": t_load, "time_features_s": st.time_features_s,
                    "time_tracking_s": st.time_tracking_s - st.time_ba_s - st.time_mapping_s,
                    "time_mapping_s": st.time_mapping_s, "time_local_ba_s": st.time_ba_s,
                    "time_eval_s": t_eval, "time_total_s": time.perf_counter() - t_start})
    metrics["na_reasons"] = na
    metrics["config"] = {f: getattr(conf, f) for f in conf.__dataclass_fields__}
    log.info("baseline: %d/%d keyframes tracked, %d failures, %d points, ATE %s", len(tracked), len(indices),
             st.tracking_failures, len(xyz), metrics.get("ate_rmse_m"))

    with staged_dir(out) as tmp:
        write_tum(tmp / "trajectory.tum", timestamps[tracked], world_from_cam)
        with open(tmp / "cam_from_world.npz", "wb") as fh:
            np.savez(fh, cam_from_world=cam_from_world, timestamps=timestamps[tracked],
                     frame_index=np.array(indices, dtype=np.int64)[tracked])
        write_points_ply(tmp / "sparse_map.ply", xyz, rgb)
        write_json(tmp / "metrics.json", metrics)
    return Path(out)


def _trajectory_eval(seq, indices, tracked, world_from_cam, timestamps, mode, metrics, na) -> np.ndarray | None:
    """Fill the trajectory metrics; returns ``gt_from_world`` (SE(3) for RGB-D, Sim(3) for mono) or None."""
    from gasmap.eval.trajectory import trajectory_metrics

    for k in TRAJECTORY_KEYS:
        metrics[k] = None
    if not seq.has_gt_poses:
        reason = "the sequence has no ground-truth poses"
    elif len(tracked) < 3:
        reason = f"only {len(tracked)} keyframes tracked (3 needed to align)"
    else:
        gt = np.stack([seq.infos[indices[p]].world_from_cam for p in tracked])
        try:
            tm = trajectory_metrics(world_from_cam, gt, timestamps[tracked])
        except ValueError as exc:
            reason = f"trajectory evaluation failed: {exc}"
        else:
            metrics.update(tm)
            # maps go into the GT frame with the pose-aware alignment (centres + orientations), as gasmap's
            key = "gt_from_world_sim3_pose" if mode == "mono" else "gt_from_world_se3_pose"
            metrics["recon_alignment"] = "sim3" if mode == "mono" else "se3"
            return np.array(tm[key])
    for k in TRAJECTORY_KEYS:
        na[k] = reason
    return None


def _recon_eval(seq, indices, xyz, gt_from_world, metrics, na) -> None:
    from gasmap.eval.recon import recon_metrics
    from gasmap.report.reference import build_reference

    for k in RECON_KEYS:
        metrics[k] = None
    reason = ""
    if gt_from_world is None:
        reason = "no GT alignment of the trajectory (" + (na.get("ate_rmse_m") or "unknown") + ")"
    elif len(xyz) == 0:
        reason = "the sparse map is empty"
    else:
        ref = build_reference(seq, indices)
        if not ref.available:
            reason = ref.reason
        else:
            metrics.update(recon_metrics(transform_points(gt_from_world, xyz), ref.points))
            metrics["recon_reference"] = ref.kind
            metrics["recon_reference_description"] = ref.description
            return
    for k in RECON_KEYS:
        na[k] = reason


def main(argv: Seq[str] | None = None) -> int:
    args, conf = stage_args(argv, "gasmap baseline", __doc__, "baseline",
                            {"--frames": "frames.csv of the subsample stage",
                             "--geometry": "the geometry stage's metrics.json: its intrinsics serve a sequence "
                                           "without any (optional)"},
                            output_help="output folder (baseline/)")
    run(SceneSpec.from_json(args.scene), args.frames, args.output, conf, args.geometry)
    return 0
