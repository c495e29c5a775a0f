"""Benchmark of the pycolmap helpers in :mod:`gasmap.geometry.colmap`.

    .venv/bin/python bench/bench_colmap.py SCENE [SCENE ...] [--stride 5] [--mapper incremental|global]
        [--threads 2] [--self-calibrate] [--ba-images 0] [-o results.json]

For each scene (any layout gasmap reads; it needs GT poses): ``run_sfm`` on every ``stride``-th frame
with the scene's intrinsics fixed — registered ratio, Sim(3) ATE RMSE against GT, mean reprojection
error, seconds per step; with ``--self-calibrate`` also ``self_calibrate`` on the same frames (focal
length error against the known K).  ``--ba-images N`` times ``bundle_adjust`` on a synthetic problem of
N images (0 = skip).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time

import numpy as np

from gasmap.core.transforms import invert, make_T
from gasmap.datasets import open_sequence
from gasmap.errors import InputError
from gasmap.eval.trajectory import trajectory_metrics
from gasmap.geometry import colmap
from gasmap.geometry.config import ColmapConfig

log = logging.getLogger("bench_colmap")


def bench_scene(path: str, stride: int, conf: ColmapConfig, self_cal: bool) -> dict:
    seq = open_sequence(path)
    infos = seq.infos[::stride]
    if not seq.has_gt_poses or seq.intrinsics is None or any(i.color_path is None for i in infos):
        return {"scene": path, "skipped": "needs GT poses, intrinsics and image files"}
    paths = [i.color_path for i in infos]
    out: dict = {"scene": path, "frames": len(paths)}
    with tempfile.TemporaryDirectory() as tmp:
        res = colmap.run_sfm(paths, seq.intrinsics.K, tmp, conf)
    reg = res.registered
    out.update({k: res.stats.get(k) for k in ("num_registered", "registered_ratio", "mean_reprojection_error_px",
                                              "num_points3D", "mapper", "extract_s", "match_s", "map_s",
                                              "runtime_s", "failure")})
    if reg.sum() >= 3:
        est = np.stack([invert(T) for T in res.cam_from_world[reg]])
        gt = np.stack([i.world_from_cam for i, r in zip(infos, reg) if r])
        out["ate_sim3_rmse_m"] = trajectory_metrics(est, gt)["ate_sim3_rmse_m"]
    if self_cal:
        t0 = time.perf_counter()
        try:
            K = colmap.self_calibrate(paths, conf=conf)
            f_true = float(np.mean([seq.intrinsics.fx, seq.intrinsics.fy]))
            out["self_calibration_f_px"] = float(K[0, 0])
            out["self_calibration_f_rel_error"] = float(abs(K[0, 0] - f_true) / f_true)
        except InputError as exc:
            out["self_calibration_failure"] = str(exc)
        out["self_calibration_s"] = time.perf_counter() - t0
    return out


def bench_ba(n_images: int, threads: int, seed: int = 0) -> dict:
    """A forward-moving camera over a synthetic point field; 0.5 px noise, poses perturbed by 1 cm."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = rng.uniform([-5, -5, 6], [5 + 0.1 * n_images, 5, 12], size=(15 * n_images, 3))
    poses = np.stack([make_T(np.eye(3), [-0.1 * i, 0, 0]) for i in range(n_images)])
    obs = []
    for i, T in enumerate(poses):
        pc = X @ T[:3, :3].T + T[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * 500 + [320, 240]
        vis = np.flatnonzero((uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480))
        obs.append(np.column_stack([np.full(len(vis), i), vis, uv[vis] + rng.normal(scale=0.5, size=(len(vis), 2))]))
    obs = np.concatenate(obs)
    noisy = poses.copy()
    noisy[2:, :3, 3] += rng.normal(scale=0.01, size=(n_images - 2, 3))
    t0 = time.perf_counter()
    res = colmap.bundle_adjust(K, noisy, obs, X + rng.normal(scale=0.02, size=X.shape), num_threads=threads)
    return {"ba_images": n_images, "ba_observations": int(len(obs)), "ba_seconds": time.perf_counter() - t0,
            **{f"ba_{k}": v for k, v in res.stats.items()}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*", help="scene folders with GT poses")
    parser.add_argument("--stride", type=int, default=5)
    parser.add_argument("--mapper", choices=("incremental", "global"), default="incremental")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--self-calibrate", action="store_true")
    parser.add_argument("--ba-images", type=int, default=0)
    parser.add_argument("-o", "--output", help="write the results as JSON")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    conf = ColmapConfig(mapper=args.mapper, num_threads=args.threads)
    results = [bench_scene(s, args.stride, conf, args.self_calibrate) for s in args.scenes]
    if args.ba_images:
        results.append(bench_ba(args.ba_images, args.threads))
    text = json.dumps(results, indent=2, default=float)
    print(text)
    if args.output:
        with open(args.output, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
