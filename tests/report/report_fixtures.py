"""Fixture scenes and results folders for the report tests.

``make_scene`` writes a tiny Replica-layout RGB-D sequence (a camera sliding along a textured wall and
floor, 6 frames of 96×72).  ``make_results`` writes fake but well-formed stage outputs for it: a gasmap
map (dense back-projection, in a world frame offset from GT by a known transform), an ORB baseline map
(sparse, 1 cm noise), COLMAP metrics, semantics (objects, one overlay) and a floorplan image; the
trajectory/recon metrics in them are computed with the real :mod:`gasmap.eval` functions.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from gasmap.core.camera import backproject
from gasmap.core.transforms import invert, make_T, transform_points
from gasmap.eval.recon import fused_depth_reference, recon_metrics
from gasmap.eval.trajectory import trajectory_metrics
from gasmap.io import write_json, write_tum

W, H, F = 96, 72, 80.0
N_FRAMES = 6
#: the fake gasmap world frame: gt_from_world (a rigid offset the alignment must undo)
GT_FROM_WORLD = make_T(cv2.Rodrigues(np.array([0.0, 0.3, 0.0]))[0], [0.5, -0.2, 0.1])


def _pose(i: int) -> np.ndarray:
    """Camera i: at x = 0.1·i, 1.2 m above the floor (GT z up), looking along +y, tilted down 20°."""
    tilt = np.radians(20)
    # OpenCV camera axes in the world: x right, y down, z forward
    fwd = np.array([0.0, np.cos(tilt), -np.sin(tilt)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd], 1)
    return make_T(R, [0.1 * i, 0.0, 1.2])


def _depth(T: np.ndarray) -> np.ndarray:
    """Ray-cast a wall at y = 2.5 and a floor at z = 0."""
    K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u, float)], -1) @ T[:3, :3].T
    c = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = (2.5 - c[1]) / rays[..., 1]
        t_floor = (0.0 - c[2]) / rays[..., 2]
    t = np.where((t_floor > 0) & (t_floor < t_wall), t_floor, t_wall)
    # z-depth = t because rays have z = 1 in the camera frame
    return np.where(np.isfinite(t) & (t > 0), t, 0).astype(np.float32)


def make_scene(root: Path, with_mesh: bool = False) -> Path:
    (root / "results").mkdir(parents=True)
    rng = np.random.default_rng(0)
    poses = []
    for i in range(N_FRAMES):
        T = _pose(i)
        poses.append(T)
        img = (rng.random((H, W, 3)) * 255).astype(np.uint8)
        cv2.imwrite(str(root / "results" / f"frame{i:06d}.jpg"), img)
        cv2.imwrite(str(root / "results" / f"depth{i:06d}.png"), np.round(_depth(T) * 6553.5).astype(np.uint16))
    (root / "traj.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in T.ravel()) for T in poses) + "\n")
    (root / "cam_params.json").write_text(json.dumps({"camera": {"w": W, "h": H, "fx": F, "fy": F, "cx": W / 2 - 0.5,
                                                                 "cy": H / 2 - 0.5, "scale": 6553.5}}))
    if with_mesh:
        import trimesh
        wall = trimesh.creation.box(extents=[4, 0.01, 3], transform=make_T(np.eye(3), [0.25, 2.5, 1.5]))
        floor = trimesh.creation.box(extents=[4, 3, 0.01], transform=make_T(np.eye(3), [0.25, 1.25, 0.0]))
        (root / "gt").mkdir()
        trimesh.util.concatenate([wall, floor]).export(root / "gt" / "mesh.ply")
        (root / "gt" / "objects.json").write_text(json.dumps({"objects": []}))
    return root


def _views(seq):
    for i in range(len(seq)):
        f = seq[i]
        yield f.intrinsics.K if f.intrinsics else seq.intrinsics.K, f.world_from_cam, f.depth_m


def _write_method(folder: Path, seq, frames, stride: int, noise_m: float, ply_name: str, extra: dict,
                  ref: np.ndarray, rng) -> None:
    from gasmap.baselines.stage import write_points_ply

    folder.mkdir(parents=True)
    world_from_gt = invert(GT_FROM_WORLD)
    gt = np.stack([i.world_from_cam for i in seq.infos])
    est = np.stack([world_from_gt @ T for T in gt])
    est[:, :3, 3] += rng.normal(0, 0.005, (len(est), 3))
    stamps = np.array([r.timestamp for r in seq.infos])
    write_tum(folder / "trajectory.tum", stamps, est)
    with open(folder / "cam_from_world.npz", "wb") as fh:
        np.savez(fh, cam_from_world=np.stack([invert(T) for T in est]), timestamps=stamps,
                 frame_index=np.arange(len(est)))
    pts = []
    for i in range(len(seq)):
        f = seq[i]
        p, _ = backproject(f.depth_m, seq.intrinsics.K, stride=stride)
        pts.append(transform_points(est[i], p.astype(np.float64)))
    pts = np.concatenate(pts) + rng.normal(0, noise_m, (sum(len(p) for p in pts), 3))
    write_points_ply(folder / ply_name, pts, np.full((len(pts), 3), 128, np.uint8))
    tm = trajectory_metrics(est, gt, stamps)
    rm = recon_metrics(transform_points(np.array(tm["gt_from_world_se3"]), pts), ref)
    write_json(folder / "metrics.json", {**tm, **rm, "recon_alignment": "gt_from_world_se3",
                                         "points": len(pts), **extra})


def make_results(results: Path, scene_root: Path, scene: str = "fixture") -> tuple[Path, dict]:
    """Write results/{scene}/ for a scene made by :func:`make_scene`; returns (folder, scene spec dict)."""
    from gasmap.scenes import SceneSpec
    from gasmap.subsample import write_frames_csv

    spec = SceneSpec(scene, str(scene_root), "replica", "rgbd")
    seq = spec.open()
    out = results / scene
    out.mkdir(parents=True)
    write_frames_csv(out / "frames.csv", seq.infos)
    rng = np.random.default_rng(1)
    ref = fused_depth_reference(_views(seq), voxel_m=0.01, max_depth_m=6.0)
    _write_method(out / "geometry", seq, None, 1, 0.002, "map.ply",
                  {"keyframes_per_s": 2.5, "tracking_failures": 0, "time_predictor_s": 4.0, "time_icp_s": 1.5,
                   "time_fusion_s": 0.7}, ref, rng)
    _write_method(out / "baseline", seq, None, 12, 0.01, "sparse_map.ply",
                  {"keyframes_per_s": 9.0, "tracking_failures": 1, "lost_frames": 1, "tracked_keyframes": 6,
                   "num_keyframes": 6, "time_features_s": 0.2, "time_local_ba_s": 0.4, "na_reasons": {}}, ref, rng)
    (out / "colmap").mkdir()
    write_json(out / "colmap" / "metrics.json", {"colmap_registered_ratio": 0.5, "colmap_agreement_ate_m": 0.012,
                                                 "colmap_ate_sim3_rmse_m": 0.02, "colmap_num_registered": 3,
                                                 "colmap_runtime_s": 3.0, "colmap_extract_s": 1.0,
                                                 "colmap_match_s": 1.0, "colmap_map_s": 1.0})
    (out / "semantics" / "overlays").mkdir(parents=True)
    img = np.zeros((60, 80, 3), np.uint8)
    cv2.rectangle(img, (10, 10), (50, 40), (0, 255, 0), 2)
    cv2.imwrite(str(out / "semantics" / "overlays" / "kf_000000.png"), img)
    write_json(out / "semantics" / "metrics.json", {"detector": "gt", "segmenter": "box", "num_instances": 2,
                                                    "runtime_s": 1.25})
    write_json(out / "semantics" / "objects.json", {"objects": [
        {"id": 0, "class": "chair", "score": 0.91, "observations": 4, "num_points": 321,
         "obb": {"center": [0.1, 2.0, 0.4], "extent": [0.5, 0.5, 0.9], "R": np.eye(3).tolist()}},
        {"id": 1, "class": "dining table", "score": 0.77, "observations": 3, "num_points": 1200,
         "obb": {"center": [0.6, 2.1, 0.35], "extent": [1.2, 0.8, 0.7], "R": np.eye(3).tolist()}}]})
    (out / "floorplan").mkdir()
    cv2.imwrite(str(out / "floorplan" / "floorplan.png"), np.full((50, 70, 3), 200, np.uint8))
    write_json(out / "floorplan" / "metrics.json", {"num_rooms": 1, "num_walls": 4, "runtime_s": 0.5})
    return out, spec.to_dict()
