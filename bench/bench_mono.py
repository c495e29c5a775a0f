"""Benchmark of the monocular predictor ``mono_mvs`` on sequences with ground truth.

    .venv/bin/python bench/bench_mono.py SCENE [SCENE ...] [--stride 10] [--max-keyframes 30] [--sharpest-of 5]
        [--sharpness-gain 1.25]
        [--features disk_lightglue] [--no-engine] [--no-sfm] [--sfm-repeats 3] [--engine-seeds 3]
        [--no-depth-consistency] [--no-ba-scores]
        [--set mono.key=value ...] [-o results.json]

For each scene (any layout gasmap reads; it needs GT poses, GT depth is used only for the depth
metrics and is never given to the predictor), on the keyframes the workflow's subsample stage picks for a
mono scene (every ``--stride``-th frame, moved to a sharper neighbour where it is blurred):

* per window of 3 consecutive keyframes: seconds (features / matching / pose / stereo split),
  depth AbsRel and δ<1.25 after per-frame median scaling and after one scale per window (the median
  GT/predicted depth ratio over the window's three frames), rotation error and translation direction
  error of every frame relative to the window's first frame, and the window's scale consistency
  (|t_02| / |t_01| predicted over GT, 1 = consistent);
* the whole sequence through the triplet engine: Sim(3) ATE RMSE of the keyframe trajectory, and
  ``match_store_mb_per_keyframe``: what the predictor keeps for the global BA until the sequence ends
  (features and matches; the part of its memory that grows with the sequence), and
  ``match_store_peak_mb_per_keyframe``: the most it held, just before a segment's global BA (with the
  keypoints kept for a detection at a lower contrast, which go after it);
* pycolmap SfM (``colmap.run_sfm``) on the same keyframes with the same K (a fixed PINHOLE camera, no
  distortion refined: the same model as ours): Sim(3) ATE RMSE; both on only the keyframes both placed
  (``engine_on_sfm_keyframes``, ``sfm_on_common_keyframes``); the distance between the two trajectories
  (``engine_vs_sfm``, metres) and how much of their error against GT they share (``residual_correlation``,
  see :func:`sfm_summary`); with ``--sfm-repeats N`` pycolmap runs N times and its ATE's
  min/median/max is reported (``sfm_ate_sim3_rmse_m_stats``), since it varies from run to run; the
  engine is deterministic, but how much its result owes to RANSAC's sampling is measured the same way
  with ``--engine-seeds N`` (``geometry.mono.ransac_seed`` 0..N-1, ``engine_ate_sim3_rmse_m_stats``);
* when the scene has sensor depth, ``depth_consistency``: a GT-pose-free yardstick
  (:func:`gasmap.eval.depth_consistency.depth_consistency`: how well each trajectory explains the sensor
  depth of every overlapping keyframe pair, each trajectory at the scale that fits the depth best) for the
  engine's trajectory, pycolmap's (per run) and the dataset's own poses, all on the keyframes both
  image-only solutions placed; ``score`` lower is better.  It compares the two image-only solutions
  without trusting the dataset's poses; those are scored too, but where they were themselves fitted with
  the depth (SUN3D's RGB-D SfM) their score is not an independent check.  The full JSON keeps every
  trajectory (``trajectories``);
* ``relative_rotation_vs_dataset``: for the engine and each pycolmap run, the RMS difference of every
  keyframe pair's relative rotation from the dataset's, and the ratio of their rotation angles;
* ``relative_rotation_engine_vs_sfm``: the same between the engine and each pycolmap run (the keyframes
  both placed): far below both runs' ``relative_rotation_vs_dataset``, the dataset's own poses limit
  what the ATE can tell the two apart by;
* ``engine.ba_observations`` (off with ``--no-ba-scores``): per segment, the observations of its global BA
  scored against the scene's ground truth (:func:`ba_observation_scores`): their GT-depth transfer error,
  and where the same adjustment started from the GT poses ends (its Sim(3) ATE): when that is the
  pipeline's own ATE, the observations bound the result, not the chain or the solver.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gasmap.config import from_dict, set_dotted, to_dict
from gasmap.core.transforms import invert, rotation_angle_deg, umeyama
from gasmap.datasets import open_sequence
from gasmap.errors import GasmapError, PredictorFailure
from gasmap.eval.depth_consistency import depth_consistency
from gasmap.geometry.config import GeometryConfig
from gasmap.geometry.predictor import get_predictor
from gasmap.subsample import keyframes
from gasmap.subsample_config import SubsampleConfig

log = logging.getLogger("bench_mono")


def sim3_residuals(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray):
    """Camera centres after the Sim(3) fit (Umeyama, scale estimated) minus GT's: ``(N×3 m, scale)``."""
    a, b = est_world_from_cam[:, :3, 3], gt_world_from_cam[:, :3, 3]
    s, R, t = umeyama(a, b, with_scale=True)
    return (a @ R.T) * s + t - b, s


def sim3_ate(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray) -> dict:
    """Sim(3)-aligned ATE RMSE (m) of camera centres (Umeyama, scale estimated)."""
    a, b = est_world_from_cam[:, :3, 3], gt_world_from_cam[:, :3, 3]
    if len(a) < 3:
        return {"ate_sim3_rmse_m": None, "n": int(len(a))}
    res, s = sim3_residuals(est_world_from_cam, gt_world_from_cam)
    err = np.linalg.norm(res, axis=1)
    # scale drift: aligned step lengths over GT step lengths, first vs last quarter of the sequence
    step_e = np.linalg.norm(np.diff(a, axis=0), axis=1) * s
    step_g = np.linalg.norm(np.diff(b, axis=0), axis=1)
    ok = step_g > 1e-3
    r = step_e[ok] / step_g[ok]
    q = max(1, len(r) // 4)
    return {"ate_sim3_rmse_m": float(np.sqrt(np.mean(err ** 2))), "ate_sim3_max_m": float(err.max()),
            "sim3_scale": s, "n": int(len(a)), "gt_path_m": float(step_g.sum()),
            "step_scale_first_quarter": float(np.median(r[:q])) if len(r) else None,
            "step_scale_last_quarter": float(np.median(r[-q:])) if len(r) else None}


def depth_metrics(pred: np.ndarray, gt: np.ndarray, scale: float | None) -> dict:
    m = (pred > 0) & (gt > 0) & np.isfinite(gt)
    if m.sum() < 100:
        return {"absrel": None, "delta125": None, "valid": float(m.mean())}
    d, g = pred[m].astype(np.float64), gt[m].astype(np.float64)
    s = float(np.median(g / d)) if scale is None else scale
    d = d * s
    return {"absrel": float(np.mean(np.abs(d - g) / g)),
            "delta125": float(np.mean(np.maximum(d / g, g / d) < 1.25)), "valid": float(m.mean())}


def predictor_chain(windows: list[dict], order: list[int]) -> tuple[list[int], np.ndarray] | None:
    """Chain consecutive 3-frame windows by the predictor alone (no ICP, no loop closure): each new
    frame's pose relative to the window's middle frame, scaled so that the window's first baseline
    equals the already-chained one.  Shows what the predictor's poses support before the engine."""
    wins = {tuple(w["frames"]): np.array(w["cam_from_first"]) for w in windows
            if "cam_from_first" in w and len(w["frames"]) == 3}
    if not wins or tuple(order[:3]) not in wins:
        return None
    c = wins[tuple(order[:3])]
    poses = [np.eye(4), invert(c[1]), invert(c[2])]
    ids = list(order[:3])
    for k in range(1, len(order) - 2):
        key = tuple(order[k:k + 3])
        if key not in wins:
            break
        c = wins[key]
        prev = invert(poses[-1]) @ poses[-2]                   # cam_{k+1} from cam_k, chained scale
        s = np.linalg.norm(prev[:3, 3]) / max(np.linalg.norm(c[1][:3, 3]), 1e-12)
        rel = c[2] @ invert(c[1])                              # cam_{k+2} from cam_{k+1}
        rel[:3, 3] *= s
        poses.append(poses[-1] @ invert(rel))
        ids.append(order[k + 2])
    return ids, np.stack(poses)


def sfm_summary(sfm, gt_T: np.ndarray, frames: list, engine_poses: dict, seconds: float,
                cpu_seconds: float) -> dict:
    """One pycolmap SfM run scored against GT, and against the engine's trajectory on the keyframes
    both placed: ``engine_on_sfm_keyframes`` / ``sfm_on_common_keyframes`` (each vs GT), and
    ``engine_vs_sfm`` (the engine's camera centres Sim(3)-aligned to pycolmap's, after pycolmap's were
    brought into GT's metric frame by their own Sim(3) fit: how far apart the two image-only solutions
    are, in metres, whatever the reference poses' own error); ``residual_correlation``: the correlation of
    the two solutions' residuals against GT (camera centres after each one's own Sim(3) fit, coordinates
    pooled).  Near 1 with ``engine_vs_sfm`` well below either ATE, most of what both ATEs measure is
    error they share, the reference poses' own among it (SUN3D: 0.84-0.99, the two solutions 2-9 mm
    apart, each about 1.2 cm from GT), and a difference between the two ATEs smaller than
    ``engine_vs_sfm`` says little about which is closer to the truth."""
    reg = np.asarray(sfm.registered, bool)
    if reg.sum() < 3:
        return {"registered": int(reg.sum()), "failure": sfm.stats.get("failure"), "seconds": seconds}
    est = np.stack([invert(T) for T in sfm.cam_from_world[reg]])
    out = {**sim3_ate(est, gt_T[reg]), "registered": int(reg.sum()), "seconds": seconds,
           "cpu_seconds_main": cpu_seconds}
    both = [i for i in np.nonzero(reg)[0] if frames[i].index in engine_poses]
    if len(both) >= 3:
        out["engine_on_sfm_keyframes"] = sim3_ate(np.stack([engine_poses[frames[i].index] for i in both]),
                                                  gt_T[both])
        sfm_wfc = np.stack([invert(sfm.cam_from_world[i]) for i in both])
        out["sfm_on_common_keyframes"] = sim3_ate(sfm_wfc, gt_T[both])
        s, R, t = umeyama(sfm_wfc[:, :3, 3], gt_T[both][:, :3, 3], with_scale=True)
        metric = sfm_wfc.copy()
        metric[:, :3, 3] = (sfm_wfc[:, :3, 3] @ R.T) * s + t
        eng_wfc = np.stack([engine_poses[frames[i].index] for i in both])
        out["engine_vs_sfm"] = sim3_ate(eng_wfc, metric)
        r_eng, r_sfm = sim3_residuals(eng_wfc, gt_T[both])[0], sim3_residuals(sfm_wfc, gt_T[both])[0]
        out["residual_correlation"] = float(np.corrcoef(r_eng.ravel(), r_sfm.ravel())[0, 1])
    return out


def relative_rotation_vs(est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray) -> dict:
    """Alignment-free rotation check over every keyframe pair (i, j): ``rms_deg``, the RMS angle between
    the estimated and the reference relative rotations, and ``angle_ratio``, the least-squares ratio of
    their angles (< 1: the estimate turns less than the reference, as a too-long focal length makes a
    fixed-intrinsics solution do)."""
    from scipy.spatial.transform import Rotation

    err, a_est, a_ref = [], [], []
    n = len(est_world_from_cam)
    for i in range(n):
        for j in range(i + 1, n):
            Re = est_world_from_cam[i, :3, :3].T @ est_world_from_cam[j, :3, :3]
            Rr = ref_world_from_cam[i, :3, :3].T @ ref_world_from_cam[j, :3, :3]
            err.append(rotation_angle_deg(Re.T @ Rr))
            a_est.append(np.linalg.norm(Rotation.from_matrix(Re).as_rotvec()))
            a_ref.append(np.linalg.norm(Rotation.from_matrix(Rr).as_rotvec()))
    a_est, a_ref = np.array(a_est), np.array(a_ref)
    return {"rms_deg": float(np.sqrt(np.mean(np.square(err)))) if err else None,
            "angle_ratio": float(a_est @ a_ref / (a_ref @ a_ref)) if len(a_ref) and a_ref @ a_ref > 0 else None,
            "max_ref_angle_deg": float(np.degrees(a_ref.max())) if len(a_ref) else None}


DEPTH_CONSISTENCY_KEYS = ("median_abs_dz_m", "median_rel_dz", "median_abs_p2plane_m", "median_rel_p2plane",
                          "cell_abs_mean_rel", "cell_abs_median_rel", "pair_mean_median_rel_p2plane",
                          "pair_mean_median_abs_dz_m", "inlier_ratio", "pairs",
                          "correction_t_rms_m", "correction_r_rms_deg")


def depth_yardstick(world_from_cam: np.ndarray, depths: list, K: np.ndarray) -> dict:
    """:func:`depth_consistency` of one trajectory, condensed: score, the scale it chose, the pooled
    (both directions) statistics and CPU seconds."""
    c0 = time.process_time()
    r = depth_consistency(world_from_cam, depths, K)
    return {"score": r["score"], "scale": r["scale"], "keyframes": r["keyframes"],
            **{k: r["overall"].get(k) for k in DEPTH_CONSISTENCY_KEYS},
            "forward_score": r["forward"].get("pair_mean_cell_abs_median_rel"), "cpu_seconds": time.process_time() - c0}


def depth_consistency_summary(gt_T: np.ndarray, gt_depth: list, K: np.ndarray, frames: list,
                              engine_poses: dict, sfm_runs: list) -> dict:
    """The yardstick for the engine, each pycolmap run and the dataset poses.  Each comparison uses the
    keyframes that the trajectories in it placed: per pycolmap run, the keyframes both it and the engine
    placed (``sfm_runs``: engine / sfm / dataset_poses on that set); ``engine`` and ``dataset_poses`` at
    the top are on the first run's common keyframes (all the engine placed without pycolmap)."""
    placed = [k for k, f in enumerate(frames) if f.index in engine_poses] if engine_poses else list(range(len(frames)))
    out: dict = {"metric": "mean over keyframe pairs of the median over 32 px cells of |mean relative "
                           "point-to-plane residual|, lower is better"}
    cache: dict = {}

    def on(keep: list[int]) -> dict:
        key = tuple(keep)
        if key not in cache:
            sub = [gt_depth[k] for k in keep]
            cache[key] = {"dataset_poses": depth_yardstick(gt_T[keep], sub, K)}
            if engine_poses:
                cache[key]["engine"] = depth_yardstick(np.stack([engine_poses[frames[k].index] for k in keep]),
                                                       sub, K)
        return cache[key]

    runs = []
    for reg, cfw in sfm_runs:
        keep = [k for k in placed if reg[k]]
        if len(keep) < 2:
            runs.append({"keyframes": len(keep)})
            continue
        sfm = depth_yardstick(np.stack([invert(cfw[k]) for k in keep]), [gt_depth[k] for k in keep], K)
        runs.append({"keyframes": len(keep), "common_keyframes": [frames[k].index for k in keep], "sfm": sfm,
                     **on(keep)})
    first = next((r for r in runs if "sfm" in r), None)
    if first is not None:
        out.update({k: first[k] for k in ("engine", "dataset_poses") if k in first})
        out["sfm"] = first["sfm"]
        out["common_keyframes"] = first["common_keyframes"]
    elif len(placed) >= 2:
        out.update(on(placed))
        out["common_keyframes"] = [frames[k].index for k in placed]
    if len(runs) > 1:
        out["sfm_runs"] = [{k: r[k]["score"] if k in r else None for k in ("engine", "sfm", "dataset_poses")}
                           | {"keyframes": r["keyframes"]} for r in runs]
        sc = [r["sfm"]["score"] for r in runs if "sfm" in r and r["sfm"]["score"] is not None]
        if sc:
            out["sfm_score_stats"] = {"min": float(np.min(sc)), "median": float(np.median(sc)),
                                      "max": float(np.max(sc)), "runs": len(sc)}
    return out


def ba_observation_scores(seq, frame_index: list[int], K: np.ndarray, obs: np.ndarray,
                          loss_scales_px) -> dict:
    """How good the observations of a segment's global BA are, measured against the scene's ground truth
    (``obs``: rows ``(view, point, u, v)``, views numbered as ``frame_index``).

    * ``gt_transfer_px``: each observation with GT depth (not at a depth edge: the 3×3 depth around it
      within 2 %) is lifted to 3D by the GT pose and projected into the track's other views; the distance
      to their observations (median, p90, share beyond 1.5 / 3 px). It scores the matches and their
      localisation without the poses' error in it (clean synthetic scenes: about 0.2 px median).
    * ``from_gt``: the same adjustment (fixed K, Cauchy at each of ``loss_scales_px`` in turn: the global
      BA's passes, one float for one pass) started from the GT poses
      with points triangulated under them: its Sim(3) ATE (``ate_sim3_rmse_m``, the optimum these
      observations lead to) and the robust cost of the GT poses and of that optimum. When the optimum is
      as far from GT as the pipeline's result, the observations, not the start or the solver, bound it."""
    from gasmap.geometry import colmap
    from gasmap.geometry.mono.global_ba import project_observations, robust_cost, triangulate_tracks

    view, point, xy = obs[:, 0].astype(np.int64), obs[:, 1].astype(np.int64), obs[:, 2:4]
    frames = [seq[int(i)] for i in frame_index]
    wfc = np.stack([f.world_from_cam for f in frames])
    cfw = np.stack([invert(T) for T in wfc])
    out: dict = {"observations": int(len(obs)), "points": int(len(np.unique(point)))}
    if all(f.depth_m is not None for f in frames):
        world = np.full((len(obs), 3), np.nan)
        Kinv = np.linalg.inv(K)
        for v, f in enumerate(frames):
            rows = np.nonzero(view == v)[0]
            D = f.depth_m
            u = np.rint(xy[rows]).astype(np.int64)
            inside = (u[:, 0] >= 1) & (u[:, 1] >= 1) & (u[:, 0] < D.shape[1] - 1) & (u[:, 1] < D.shape[0] - 1)
            rows, u = rows[inside], u[inside]
            patch = np.stack([D[u[:, 1] + dy, u[:, 0] + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
            z = D[u[:, 1], u[:, 0]]
            flat = (z > 0) & (patch.min(0) > 0) & (patch.max(0) - patch.min(0) < 0.02 * z)
            rows, z = rows[flat], z[flat]
            pc = z[:, None] * (np.c_[xy[rows], np.ones(len(rows))] @ Kinv.T)
            world[rows] = pc @ wfc[v][:3, :3].T + wfc[v][:3, 3]
        # every ordered pair (a, b) of one point's observations, a with GT depth
        order = np.argsort(point, kind="stable")
        bounds = np.r_[0, np.nonzero(np.diff(point[order]))[0] + 1, len(order)]     # one run per point
        a_idx, b_idx = [], []
        for start, stop in zip(bounds[:-1], bounds[1:]):
            ids = order[start:stop]
            aa, bb = np.meshgrid(ids, ids, indexing="ij")
            off = aa != bb
            a_idx.append(aa[off])
            b_idx.append(bb[off])
        a_idx, b_idx = np.concatenate(a_idx), np.concatenate(b_idx)
        ok = np.isfinite(world[a_idx, 0])
        a_idx, b_idx = a_idx[ok], b_idx[ok]
        uv, z = project_observations(K, cfw, world[a_idx], view[b_idx], np.arange(len(a_idx)))
        err = np.linalg.norm(uv - xy[b_idx], axis=1)[z > 0]
        if len(err):
            out["gt_transfer_px"] = {"pairs": int(len(err)), "median": float(np.median(err)),
                                     "p90": float(np.percentile(err, 90)),
                                     "beyond_1.5px": float(np.mean(err > 1.5)), "beyond_3px": float(np.mean(err > 3))}
    n_points = int(point.max()) + 1
    X = triangulate_tracks(K, cfw, point, view, xy, n_points)
    fine = np.all(np.isfinite(X), axis=1)
    keep = fine[point]
    scales = [float(s) for s in np.atleast_1d(loss_scales_px)]
    scales = scales[:1] + [s for a, s in zip(scales, scales[1:]) if s != a]     # an unchanged scale: one pass
    loss_scale_px = scales[-1]
    if keep.sum() >= 50:
        o = obs[keep]
        poses, pts = cfw, np.where(fine[:, None], X, 0.0)
        for scale in scales:
            res = colmap.bundle_adjust(K, poses, o, pts, loss="cauchy", loss_scale_px=scale, max_iterations=200,
                                       function_tolerance=1e-9)
            if not res.stats["usable"]:
                break
            poses, pts = res.cam_from_world, res.points
        if res.stats["usable"]:
            costs = {}
            for name, c, pts in (("gt_poses", cfw, X), ("optimum", res.cam_from_world, res.points)):
                uv, _ = project_observations(K, c, pts, view[keep], point[keep])
                e = np.linalg.norm(uv - xy[keep], axis=1)
                costs[name] = robust_cost(np.where(np.isfinite(e), e, 1e6), "cauchy", loss_scale_px)
            ate = sim3_ate(np.stack([invert(T) for T in res.cam_from_world]), wfc)
            out["from_gt"] = {"ate_sim3_rmse_m": ate["ate_sim3_rmse_m"],
                              "gt_poses_robust_cost": costs["gt_poses"], "optimum_robust_cost": costs["optimum"]}
    return out


def bench_scene(path: str, args, conf: GeometryConfig) -> dict:
    seq = open_sequence(path, args.layout)
    if not seq.has_gt_poses:
        raise SystemExit(f"{path}: the bench needs GT poses")
    # keyframes as the workflow's subsample stage picks them for a mono scene (--sharpest-of)
    sub = SubsampleConfig(stride=args.stride, sharpest_of=args.sharpest_of, sharpness_gain=args.sharpness_gain)
    idx = [i.index for i in keyframes(seq, sub, "mono")][: args.max_keyframes]
    K = seq.intrinsics.K if seq.intrinsics is not None else None       # the depth's (depth consistency)
    # the colour camera's, for the predictor, the engine and pycolmap (7-Scenes defaults: 525, not the depth's 585)
    color = seq.color_intrinsics()
    K_color = color.K if color is not None else None
    frames, gt_depth = [], []
    for i in idx:
        f = seq[i]
        gt_depth.append(f.depth_m)
        frames.append(dataclasses.replace(f, depth_m=None))     # colour only for the predictor
    gt_T = np.stack([f.world_from_cam for f in frames])
    H, W = frames[0].color.shape[:2]
    pred = get_predictor("mono_mvs", conf)
    pred.keep_ba_observations = not args.no_ba_scores
    pos = {f.index: k for k, f in enumerate(frames)}
    windows: list[dict] = []
    n = conf.window

    def evaluate(win, out, seconds, split):
        w = [pos[f.index] for f in win]
        rec = {"first": win[0].index, "frames": [f.index for f in win], "seconds": seconds, "split": split}
        rot, tdir = [], []
        for j in range(1, len(win)):
            gt = invert(gt_T[w[j]]) @ gt_T[w[0]]
            est = out.cam_from_first[j]
            rot.append(rotation_angle_deg(gt[:3, :3].T @ est[:3, :3]))
            c = est[:3, 3] @ gt[:3, 3] / (np.linalg.norm(est[:3, 3]) * np.linalg.norm(gt[:3, 3]) + 1e-12)
            tdir.append(float(np.degrees(np.arccos(np.clip(c, -1, 1)))))
        rec["rot_err_deg"], rec["tdir_err_deg"] = rot, tdir
        if len(win) >= 3:
            g01 = np.linalg.norm((invert(gt_T[w[1]]) @ gt_T[w[0]])[:3, 3])
            g02 = np.linalg.norm((invert(gt_T[w[2]]) @ gt_T[w[0]])[:3, 3])
            e01, e02 = (np.linalg.norm(out.cam_from_first[k][:3, 3]) for k in (1, 2))
            rec["scale_consistency"] = float((e02 / e01) / (g02 / g01))
        gd = [gt_depth[k] for k in w]
        if all(g is not None for g in gd):
            m = [(out.depth_m[j] > 0) & (gd[j] > 0) for j in range(len(win))]
            ratios = np.concatenate([gd[j][m[j]] / out.depth_m[j][m[j]] for j in range(len(win))])
            s_win = float(np.median(ratios)) if len(ratios) else None
            rec["depth_median_scaled"] = [depth_metrics(out.depth_m[j], gd[j], None) for j in range(len(win))]
            rec["depth_window_scaled"] = [depth_metrics(out.depth_m[j], gd[j], s_win) for j in range(len(win))]
            rec["window_scale"] = s_win
        rec["info"] = {k: out.info[k] for k in ("pairs", "rotation_cycle_deg", "ba_rms_px", "points", "features",
                                                "K_source") if k in out.info}
        rec["cam_from_first"] = out.cam_from_first.tolist()
        windows.append(rec)
        log.info("window %s: %.2f s, rot %s deg, tdir %s deg", rec["frames"], seconds,
                 np.round(rot, 2).tolist(), np.round(tdir, 1).tolist())

    def timed_predict(win, K_, **kw):
        before = dict(pred.seconds)
        t0 = time.perf_counter()
        try:
            out = pred.predict(win, K_, **kw)
        except PredictorFailure as exc:
            if len(win) == n:
                windows.append({"first": win[0].index, "frames": [f.index for f in win], "failure": str(exc)})
            raise
        # the engine's 2-frame re-localisation windows and windows with bridge keyframes are not scored
        if len(win) == n and all(f.index in pos for f in win):
            evaluate(win, out, time.perf_counter() - t0, {k: pred.seconds[k] - before[k] for k in pred.seconds})
        return out

    t_all = time.perf_counter()
    cpu_all = time.process_time()
    engine_poses: dict = {}
    store_peak = [0]        # the match store's bytes before each segment's global BA
    if args.no_engine:
        for w0 in range(0, len(frames) - n + 1):
            try:
                timed_predict(frames[w0:w0 + n], K_color)
            except PredictorFailure:
                pass
    else:
        # the engine's own windows are scored as they are predicted (one pass over the sequence)
        from gasmap.geometry.engine import TripletEngine

        class Scored(type(pred)):
            def __init__(self):  # noqa: D401 - a thin proxy, shares the predictor's state
                self.__dict__ = pred.__dict__

            def predict(self, win, K_, **kw):
                return timed_predict(list(win), K_, **kw)

            def refine_trajectory(self, frame_index, world_from_cam, K_):   # the chain before refinement
                chained.update(zip(frame_index, np.array(world_from_cam)))
                store_peak[0] = max(store_peak[0], pred.match_store.nbytes())
                return super().refine_trajectory(frame_index, world_from_cam, K_)

        chained: dict = {}

        def fetch(i):       # bridge keyframes (geometry.bridge_depth): colour only, as the keyframes
            return dataclasses.replace(seq[i], depth_m=None) if 0 <= i < len(seq) else None

        with tempfile.TemporaryDirectory(prefix="bench_mono_") as tmp:
            t0 = time.perf_counter()
            try:
                res = TripletEngine(Scored(), conf, Path(tmp), K_color, fetch=fetch).run(iter(frames),
                                                                         total=len(frames))
                focal_check = res.focal_check()
                K_refit = res.refit_K(K_color, conf.mono.refit_focal_rel) if not res.metric else None
                if K_refit is not None:     # as the geometry stage does: the sequence again with that focal
                    log.warning("focal estimate %.1f px vs %.1f in use: running again with it", K_refit[0, 0],
                                K_color[0, 0])
                    pred = get_predictor("mono_mvs", conf)
                    pred.keep_ba_observations = not args.no_ba_scores
                    windows.clear()
                    chained.clear()
                    focal_check["refit_focal_px"] = float(K_refit[0, 0])
                    res = TripletEngine(Scored(), conf, Path(tmp) / "refit", K_refit,
                                        fetch=fetch).run(iter(frames), total=len(frames))
                placed = {k.frame_index: k.world_from_cam for k in res.keyframes}
                engine_poses.update(placed)
                keep = [i for i, f in enumerate(frames) if f.index in placed]
                est = np.stack([placed[frames[i].index] for i in keep])
                engine = {**sim3_ate(est, gt_T[keep]), "placed": len(keep), "segments": res.segments,
                          "failures": res.failures, "seconds": time.perf_counter() - t0,
                          # scored on the listed keyframes only (pycolmap's), not on these
                          "bridge_keyframes": [w.new_frame for w in res.windows if w.status == "bridge"],
                          "weak_windows": [w.weak for w in res.windows if w.weak],
                          "window_failures": [w.failure for w in res.windows if w.failure][:5],
                          "refinement": res.refinement, "focal_check": focal_check}
                if res.refinement:
                    keep_c = [i for i in keep if frames[i].index in chained]
                    engine["before_refinement"] = sim3_ate(np.stack([chained[frames[i].index] for i in keep_c]),
                                                           gt_T[keep_c])
            except GasmapError as exc:
                engine = {"error": str(exc)}
    total = time.perf_counter() - t_all
    chain = predictor_chain(windows, [f.index for f in frames])
    cpu_total = time.process_time() - cpu_all
    ok = [w for w in windows if "failure" not in w]

    def mean_of(key, sub):
        vals = [d[sub] for w in ok for d in w.get(key, []) if d.get(sub) is not None]
        return float(np.mean(vals)) if vals else None

    summary = {
        "scene": path, "keyframes": len(frames), "stride": args.stride, "image": [W, H],
        "keyframe_index": [f.index for f in frames],
        "features": pred.matcher.name if ok else conf.mono.features,
        "windows": len(windows), "failed_windows": len(windows) - len(ok),
        "seconds_per_keyframe": total / max(1, len(frames)),
        # CPU seconds (all threads): less sensitive than wall time to other jobs on a shared machine
        "cpu_seconds_per_keyframe": cpu_total / max(1, len(frames)),
        "seconds_split_per_keyframe": {k: v / max(1, len(frames)) for k, v in pred.seconds.items()},
        # what the predictor holds for the global BA until the sequence ends (features, matches)
        "match_store_mb_per_keyframe": pred.match_store.nbytes() / 2**20 / max(1, len(frames)),
        "match_store_peak_mb_per_keyframe": max(store_peak[0], pred.match_store.nbytes()) / 2**20
        / max(1, len(frames)),
        "seconds_per_window": float(np.mean([w["seconds"] for w in ok])) if ok else None,
        "rot_err_deg_mean": float(np.mean([r for w in ok for r in w["rot_err_deg"]])) if ok else None,
        "tdir_err_deg_mean": float(np.mean([r for w in ok for r in w["tdir_err_deg"]])) if ok else None,
        "tdir_err_deg_median": float(np.median([r for w in ok for r in w["tdir_err_deg"]])) if ok else None,
        "scale_consistency_median": float(np.median([w["scale_consistency"] for w in ok if "scale_consistency" in w]))
        if ok and n >= 3 else None,
        "absrel_median_scaled": mean_of("depth_median_scaled", "absrel"),
        "delta125_median_scaled": mean_of("depth_median_scaled", "delta125"),
        "absrel_window_scaled": mean_of("depth_window_scaled", "absrel"),
        "delta125_window_scaled": mean_of("depth_window_scaled", "delta125"),
        "valid_depth_ratio": mean_of("depth_median_scaled", "valid"),
    }
    if chain is not None:
        ids, T = chain
        summary["predictor_chain"] = sim3_ate(T, gt_T[[pos[i] for i in ids]])
    result = {"summary": summary, "windows": windows}

    if not args.no_engine:
        if pred.ba_observations and "error" not in engine:      # after the timing
            engine["ba_observations"] = [
                {"first_frame": int(fi[0]), **ba_observation_scores(seq, fi, K_, obs, scales)}
                for fi, K_, obs, scales in pred.ba_observations]
        summary["engine"] = engine
    sfm_poses: list = []           # (registered N bool, cam_from_world N×4×4) per pycolmap run
    if not args.no_sfm:
        from gasmap.geometry import colmap
        paths = [f.info.color_path for f in frames]
        if all(p is not None for p in paths):
            runs = []
            for rep in range(max(1, args.sfm_repeats)):
                with tempfile.TemporaryDirectory(prefix="bench_mono_sfm_") as tmp:
                    t0, c0 = time.perf_counter(), time.process_time()
                    try:
                        sfm = colmap.run_sfm(paths, K_color, tmp, conf.colmap)
                    except GasmapError as exc:
                        runs.append({"error": str(exc)})
                        continue
                    runs.append(sfm_summary(sfm, gt_T, frames, engine_poses, time.perf_counter() - t0,
                                            time.process_time() - c0))
                    sfm_poses.append((np.asarray(sfm.registered, bool), np.asarray(sfm.cam_from_world)))
            first = runs[0]
            summary["sfm"] = {k: v for k, v in first.items() if k not in ("engine_on_sfm_keyframes",
                                                                          "sfm_on_common_keyframes",
                                                                          "engine_vs_sfm",
                                                                          "residual_correlation")}
            for k in ("engine_on_sfm_keyframes", "sfm_on_common_keyframes", "engine_vs_sfm",
                      "residual_correlation"):
                if k in first:
                    summary[k] = first[k]
            if len(runs) > 1:
                # pycolmap is not deterministic run to run (multi-threaded matching and mapping): the
                # parity claim is against a stated statistic of several runs
                ate = [r["ate_sim3_rmse_m"] for r in runs if r.get("ate_sim3_rmse_m") is not None]
                summary["sfm_runs"] = [{k: r.get(k) for k in ("ate_sim3_rmse_m", "registered", "seconds",
                                                              "cpu_seconds_main", "residual_correlation")}
                                       | {"engine_vs_sfm_m": (r.get("engine_vs_sfm") or {}).get("ate_sim3_rmse_m")}
                                       for r in runs]
                if ate:
                    summary["sfm_ate_sim3_rmse_m_stats"] = spread(ate)
    if engine_poses:
        keep = [k for k, f in enumerate(frames) if f.index in engine_poses]
        summary["relative_rotation_vs_dataset"] = {
            "engine": relative_rotation_vs(np.stack([engine_poses[frames[k].index] for k in keep]), gt_T[keep])}
    if sfm_poses:
        rr = [relative_rotation_vs(np.stack([invert(c[k]) for k in np.nonzero(r)[0]]), gt_T[np.nonzero(r)[0]])
              for r, c in sfm_poses if r.sum() >= 2]
        if rr:
            summary.setdefault("relative_rotation_vs_dataset", {})["sfm_runs"] = rr
        # the engine against each pycolmap run on the keyframes both placed: where the two agree far better
        # than either agrees with the dataset, the dataset's poses, not the estimators, bound the ATE
        # (SUN3D fragment 1 at stride 15: 0.2-0.4 deg between them, 0.5-1.8 deg from the dataset's)
        ve = []
        for r, c in sfm_poses:
            both = [k for k in np.nonzero(r)[0] if frames[k].index in engine_poses]
            if len(both) >= 2:
                ve.append(relative_rotation_vs(np.stack([engine_poses[frames[k].index] for k in both]),
                                               np.stack([invert(c[k]) for k in both])))
        if ve:
            summary["relative_rotation_engine_vs_sfm"] = ve
    # the trajectories themselves (world_from_cam per keyframe; pycolmap's per run, None where it did not
    # register the keyframe), so that other metrics can be computed later without rerunning
    result["trajectories"] = {
        "frame_index": [f.index for f in frames], "dataset_poses": gt_T.tolist(),
        "engine": [engine_poses[f.index].tolist() if f.index in engine_poses else None for f in frames],
        "sfm_runs": [[invert(c).tolist() if r else None for r, c in zip(reg, cfw)] for reg, cfw in sfm_poses]}
    if K is not None and all(d is not None for d in gt_depth) and not args.no_depth_consistency:
        summary["depth_consistency"] = depth_consistency_summary(
            gt_T, gt_depth, K, frames, engine_poses, sfm_poses)
    return result


def spread(values: list[float]) -> dict:
    """min / median / max of several runs' values, and how many."""
    return {"min": float(np.min(values)), "median": float(np.median(values)), "max": float(np.max(values)),
            "runs": len(values)}


def engine_seed_runs(scenes: list[dict], args, raw: dict) -> None:
    """The engine again with ``mono.ransac_seed`` 1..N-1 (engine only); each scene's summary gets
    ``engine_seed_runs`` and ``engine_ate_sim3_rmse_m_stats`` over all N (seed 0 = the main run)."""
    import copy

    quiet = argparse.Namespace(**{**vars(args), "no_sfm": True, "no_depth_consistency": True, "engine_seeds": 1})
    for seed in range(1, args.engine_seeds):
        r = copy.deepcopy(raw)
        r.setdefault("mono", {})["ransac_seed"] = seed
        conf = from_dict(GeometryConfig, r, "geometry")
        for res in scenes:
            e = bench_scene(res["summary"]["scene"], quiet, conf)["summary"].get("engine", {})
            res["summary"].setdefault("engine_seed_runs", []).append(
                {"seed": seed, "ate_sim3_rmse_m": e.get("ate_sim3_rmse_m"), "placed": e.get("placed"),
                 **({"ba_observations": e["ba_observations"]} if "ba_observations" in e else {})})
    for res in scenes:
        s = res["summary"]
        ate = [x for x in [s.get("engine", {}).get("ate_sim3_rmse_m")]
               + [r["ate_sim3_rmse_m"] for r in s.get("engine_seed_runs", [])] if x is not None]
        if ate:
            s["engine_ate_sim3_rmse_m_stats"] = spread(ate)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenes", nargs="+")
    parser.add_argument("--layout", default="auto")
    parser.add_argument("--stride", type=int, default=10, help="keyframe every N frames")
    parser.add_argument("--max-keyframes", type=int, default=30)
    parser.add_argument("--sharpest-of", type=int, default=SubsampleConfig().sharpest_of,
                        help="subsample.sharpest_of (default: the workflow's choice for mono scenes, 5 frames "
                             "around each strided one; 1 = exactly every --stride-th frame)")
    parser.add_argument("--sharpness-gain", type=float, default=SubsampleConfig().sharpness_gain,
                        help="subsample.sharpness_gain (how much sharper a neighbour must be to replace the "
                             "strided frame)")
    parser.add_argument("--features", default=None, help="geometry.mono.features override")
    parser.add_argument("--set", action="append", default=[], help="geometry config override key=value")
    parser.add_argument("--no-ba-scores", action="store_true",
                        help="skip scoring the global BA's observations against ground truth "
                             "(engine.ba_observations: GT-depth transfer error, the BA's optimum from the GT poses)")
    parser.add_argument("--no-engine", action="store_true")
    parser.add_argument("--no-sfm", action="store_true")
    parser.add_argument("--sfm-repeats", type=int, default=1,
                        help="run pycolmap's SfM this many times (it is not deterministic) and report "
                             "min/median/max of its ATE")
    parser.add_argument("--engine-seeds", type=int, default=1,
                        help="run the engine this many times, with geometry.mono.ransac_seed 0..N-1 (the windows' "
                             "RANSAC on the matches in another order), and report min/median/max of its ATE: "
                             "how much of it is RANSAC's luck, to set beside pycolmap's run-to-run spread")
    parser.add_argument("--no-depth-consistency", action="store_true",
                        help="skip the sensor-depth yardstick (computed when the scene has depth)")
    parser.add_argument("-o", "--out", default=None, help="write the full JSON here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    raw: dict = {}
    for s in args.set:
        set_dotted(raw, s)
    if args.features:
        raw.setdefault("mono", {})["features"] = args.features
    conf = from_dict(GeometryConfig, raw, "geometry")
    results = {"config": to_dict(conf), "scenes": [bench_scene(p, args, conf) for p in args.scenes]}
    if args.engine_seeds > 1 and not args.no_engine:
        engine_seed_runs(results["scenes"], args, raw)
    for r in results["scenes"]:
        print(json.dumps(r["summary"], indent=1, default=float))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
