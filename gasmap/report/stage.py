"""Stage ``report``: the per-scene benchmark report, gasmap vs the ORB-style baseline vs pycolmap.

``python -m gasmap.report --scene SCENE_JSON --results RESULTS_SCENE_DIR -o OUT [--conf REPORT_JSON]``
writes

* ``OUT/report.html`` — self-contained (figures and images base64-embedded, no external assets);
* ``OUT/metrics.json`` — ``{"scene", "gasmap": {...}, "orb_baseline": {...}, "colmap": {...},
  "semantics": {...}, "floorplan": {...}, "reference": {...}, "runtime": {...}, "na_reasons": {...}}``;
  ``gasmap`` and ``orb_baseline`` hold exactly the keys of :data:`COMPARED_KEYS` (the names of
  ``geometry/metrics.json``), ``null`` where a value is missing and ``na_reasons[method][key]`` says why;
* ``OUT/summary.csv`` — one row per method with the compared metrics;
* ``OUT/trajectory.png``, ``OUT/completion.png``, ``OUT/runtime.png`` — the figures, also as files (for
  ``report(...)`` entries with the captions in ``workflow/report/``).

Trajectory metrics, rates and failure counts are taken from the stages' own ``metrics.json`` (gasmap:
``geometry/``, baseline: ``baseline/``).  The reconstruction metrics are recomputed here for every method
the same way, so that the comparison is like for like: one reference (:mod:`gasmap.report.reference`),
one alignment procedure (:func:`gasmap.eval.trajectory.pose_alignment`, camera centres and axes; Sim(3)
for monocular scenes and for COLMAP), one threshold.  The stages' own values are kept under
``stage_reported_recon``; where the report cannot recompute (no dataset, no GT), the stage's value is
shown and a note says so.  The report also computes map density (points per m² of the floor the
reference covers) and the top-down coverage maps.  A missing part (no GT, stage skipped, unreadable
file) becomes "n/a" with its reason; it never stops the report.
"""

from __future__ import annotations

import csv
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence as Seq

import numpy as np

from gasmap.cli import stage_args
from gasmap.core.transforms import invert, transform_points
from gasmap.errors import GasmapError, InputError
from gasmap.io import atomic_path, read_json, read_tum, staged_dir, write_json
from gasmap.report import html
from gasmap.report.config import ReportConfig
from gasmap.scenes import SceneSpec

log = logging.getLogger(__name__)

METHODS = ("gasmap", "orb_baseline", "colmap")
#: metrics compared side by side; the same names as geometry/metrics.json
COMPARED_KEYS = ("ate_rmse_m", "ate_sim3_rmse_m", "sim3_scale", "rpe_trans_m", "rpe_rot_deg",
                 "recon_accuracy_m", "recon_completion_m", "recon_completion_ratio_5cm", "keyframes_per_s",
                 "tracking_failures", "points", "map_density_pts_per_m2")
RECON_KEYS = ("recon_accuracy_m", "recon_completion_m", "recon_completion_ratio_5cm")
LABEL = {"gasmap": "gasmap", "orb_baseline": "ORB baseline", "colmap": "COLMAP"}
COLMAP_KEYS = ("colmap_registered_ratio", "colmap_agreement_ate_m", "colmap_ate_sim3_rmse_m",
               "colmap_num_registered", "colmap_mean_reprojection_error_px", "recon_accuracy_m",
               "recon_completion_m", "recon_completion_ratio_5cm", "points", "map_density_pts_per_m2",
               "colmap_runtime_s")
SYNTHETIC_NOTE = ("The synthetic demo scene uses oracle (gt) detections because its furniture is not "
                  "photographic (procedural boxes and cylinders with synthetic textures), so a COCO detector "
                  "has little to recognise. Semantic numbers on it measure segmentation, lifting, fusion and "
                  "the floorplan, not detection.")


@dataclass
class MethodData:
    """What the report knows about one method's geometry (all optional)."""

    name: str
    metrics: dict | None = None
    reason: str = ""                                 # why metrics is None
    frame_index: np.ndarray | None = None            # sequence index of each pose
    world_from_cam: np.ndarray | None = None         # K×4×4, the method's own world
    gt_from_world: np.ndarray | None = None          # 4×4 (SE(3) or Sim(3)) alignment into the GT frame
    alignment: str = ""
    points: np.ndarray | None = None                 # map points, the method's own world
    points_reason: str = ""
    na: dict[str, str] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# Loading (every loader returns data or a reason; nothing raises past it)

def _try_json(path: Path) -> tuple[dict | None, str]:
    if not path.is_file():
        return None, f"{path.parent.name}/{path.name} not found (stage skipped or not run)"
    try:
        data = read_json(path)
    except GasmapError as exc:
        return None, f"unreadable: {exc}"
    if not isinstance(data, dict):
        return None, f"{path}: expected a JSON object"
    return data, ""


def _read_ply_points(path: Path) -> tuple[np.ndarray | None, str]:
    if not path.is_file():
        return None, f"{path.parent.name}/{path.name} not found"
    import open3d as o3d
    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points, dtype=np.float64)
    if len(pts) == 0:
        return None, f"{path.name} holds no points"
    return pts, ""


def _read_poses(folder: Path, frames: list[dict]) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """``(frame_index, world_from_cam)`` from ``cam_from_world.npz`` or, failing that, ``trajectory.tum``."""
    npz = folder / "cam_from_world.npz"
    if npz.is_file():
        try:
            with np.load(npz) as z:
                T = np.asarray(z["cam_from_world"], dtype=np.float64).reshape(-1, 4, 4)
                idx = np.asarray(z["frame_index"], dtype=np.int64).reshape(-1)
            if len(T) == len(idx):
                ok = np.all(np.isfinite(T), axis=(1, 2))
                return idx[ok], np.array([invert(t) for t in T[ok]]).reshape(-1, 4, 4), ""
        except (KeyError, ValueError, OSError) as exc:
            log.warning("%s: %s; falling back to trajectory.tum", npz, exc)
    tum = folder / "trajectory.tum"
    try:
        stamps, poses = read_tum(tum)
    except GasmapError as exc:
        return None, None, str(exc)
    by_ts = {round(r["timestamp"], 4): r["index"] for r in frames}
    idx = [by_ts.get(round(float(s), 4)) for s in stamps]
    keep = [i for i, v in enumerate(idx) if v is not None]
    if not keep:
        return None, None, f"{tum}: no timestamp matches frames.csv"
    return np.array([idx[i] for i in keep]), poses[keep], ""


def load_method(name: str, results: Path, frames: list[dict]) -> MethodData:
    """Metrics, poses and map of gasmap (``geometry/``) or the ORB baseline (``baseline/``)."""
    folder = results / {"gasmap": "geometry", "orb_baseline": "baseline"}[name]
    md = MethodData(name)
    md.metrics, md.reason = _try_json(folder / "metrics.json")
    if md.metrics is None:
        return md
    md.frame_index, md.world_from_cam, reason = _read_poses(folder, frames)
    if md.frame_index is None:
        md.na["trajectory"] = reason
    ply = folder / ("map.ply" if name == "gasmap" else "sparse_map.ply")
    md.points, md.points_reason = _read_ply_points(ply)
    return md


def load_colmap(results: Path) -> MethodData:
    """COLMAP's metrics, and its sparse model (``colmap/sfm``) with the registered cameras' poses."""
    md = MethodData("colmap")
    md.metrics, md.reason = _try_json(results / "colmap" / "metrics.json")
    if md.metrics is None:
        return md
    if md.metrics.get("colmap_skipped"):
        md.reason = "the colmap stage was skipped (geometry.colmap_check is false)"
        md.metrics = None
        return md
    sfm = results / "colmap" / "sfm"
    names_csv = sfm / "image_names.csv"
    if not names_csv.is_file():
        md.points_reason = md.na["trajectory"] = "colmap/sfm has no model (SfM failed or registered nothing)"
        return md
    try:
        from gasmap.geometry.colmap import read_text_model
        model = read_text_model(sfm)
        with open(names_csv, newline="") as fh:
            rows = {r["sfm_name"]: int(r["frame_index"]) for r in csv.DictReader(fh)}
    except (GasmapError, KeyError, ValueError) as exc:
        md.points_reason = md.na["trajectory"] = f"cannot read the COLMAP model ({exc})"
        return md
    ok = [i for i, n in enumerate(model.image_names) if n in rows and np.all(np.isfinite(model.cam_from_world[i]))]
    md.frame_index = np.array([rows[model.image_names[i]] for i in ok], dtype=np.int64)
    md.world_from_cam = np.array([invert(model.cam_from_world[i]) for i in ok]).reshape(-1, 4, 4)
    md.points = model.points_xyz if len(model.points_xyz) else None
    md.points_reason = "" if md.points is not None else "the COLMAP model has no 3D points"
    order = np.argsort(md.frame_index)
    md.frame_index, md.world_from_cam = md.frame_index[order], md.world_from_cam[order]
    return md


# ----------------------------------------------------------------------------------------------

def _stage_dir(name: str) -> str:
    return {"gasmap": "geometry", "orb_baseline": "baseline", "colmap": "colmap"}[name]


def _method_alignment(md: MethodData, gt_all: dict | None, with_scale: bool) -> tuple[np.ndarray | None, str]:
    """:func:`~gasmap.report.reference.pose_alignment` of a method's poses to GT, or ``(None, reason)``."""
    from gasmap.eval.trajectory import pose_alignment
    if gt_all is None:
        return None, "no ground-truth poses"
    if md.world_from_cam is None or md.frame_index is None:
        return None, md.na.get("trajectory") or "no trajectory"
    keep = [k for k, i in enumerate(md.frame_index) if int(i) in gt_all]
    if len(keep) < 3:
        return None, f"only {len(keep)} poses with ground truth (3 needed to align)"
    gt = np.stack([gt_all[int(md.frame_index[k])] for k in keep])
    try:
        return pose_alignment(md.world_from_cam[keep], gt, with_scale), ""
    except ValueError as exc:
        return None, f"alignment failed ({exc})"


def floor_area_m2(ref_points: np.ndarray, up: np.ndarray, cell_m: float) -> float:
    """Area of the floor the reference covers: occupied ``cell_m`` cells of its top-down projection."""
    from gasmap.report.figures import top_down
    xy = top_down(ref_points, up)
    cells = np.unique(np.floor(xy / cell_m).astype(np.int64), axis=0)
    return float(len(cells) * cell_m ** 2)


def coverage(ref_points: np.ndarray, pred_gt: np.ndarray, threshold_m: float) -> np.ndarray:
    """Boolean per reference point: is a predicted point (GT frame) within ``threshold_m``?"""
    from scipy.spatial import cKDTree
    d, _ = cKDTree(pred_gt).query(ref_points, k=1, distance_upper_bound=threshold_m * 1.0001, workers=1)
    return d <= threshold_m


def _map_distances(pred_gt: np.ndarray, ref_points: np.ndarray, up: np.ndarray, max_points: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Top-down ``(xy M×2, distance to the nearest reference point M)`` of a map (GT frame), at most
    ``max_points`` of them (a fixed random subset) for drawing."""
    from scipy.spatial import cKDTree

    from gasmap.report.figures import top_down
    pred = pred_gt[np.all(np.isfinite(pred_gt), axis=1)]
    if len(pred) > max_points:
        pred = pred[np.sort(np.random.default_rng(0).choice(len(pred), max_points, replace=False))]
    d, _ = cKDTree(ref_points).query(pred, k=1, workers=1)
    return top_down(pred, up), d


def _fmt(v, key: str = "") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return f"{int(v):,}"
    if isinstance(v, float):
        if not np.isfinite(v):
            return "n/a"
        if "ratio" in key:
            return f"{100 * v:.1f} %"
        if key.endswith("_m"):
            return f"{v:.3f} m" if abs(v) >= 0.01 or v == 0 else f"{1000 * v:.1f} mm"
        if key.endswith("_deg"):
            return f"{v:.2f}°"
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


def _times(metrics: dict | None, prefix_ok=("time_",)) -> dict[str, float]:
    """Per-part seconds of a stage: numeric keys ``time_*_s`` / ``*_seconds`` / ``*_time_s`` (not rates)."""
    out = {}
    for k, v in (metrics or {}).items():
        if isinstance(v, dict) and k in ("timings", "times", "seconds", "stage_seconds", "timing_s"):
            out.update({f"{kk}": float(vv) for kk, vv in v.items() if isinstance(vv, (int, float))})
            continue
        if not isinstance(v, (int, float)) or isinstance(v, bool) or k.endswith("_per_s"):
            continue
        if (k.startswith(prefix_ok) and k.endswith("_s")) or k.endswith("_seconds") or k in ("runtime_s",):
            out[k] = float(v)
    # a total, or a part that has sub-parts (``frontend`` beside ``frontend_predict``), would count twice
    return {k: v for k, v in out.items()
            if "total" not in k and not any(o != k and o.startswith(k + "_") for o in out)}


def run(spec: SceneSpec, results: str | Path, out: str | Path, conf: ReportConfig) -> Path:
    """Build the report of one scene from its results folder (see the module docstring)."""
    from gasmap.report import figures
    from gasmap.report.reference import DEFAULT_MAX_DEPTH_M, Reference, build_reference

    t0 = time.perf_counter()
    results = Path(results)
    if not results.is_dir():
        raise InputError("results folder not found", results,
                         fix="pass results/{scene} (the folder holding frames.csv, geometry/, baseline/ ...)")
    na: dict[str, dict[str, str]] = {m: {} for m in METHODS}
    notes: list[str] = []

    # --- keyframes, sequence, GT ---------------------------------------------------------------
    frames: list[dict] = []
    frames_reason = ""
    try:
        from gasmap.subsample import read_frames_csv
        frames = read_frames_csv(results / "frames.csv")
    except GasmapError as exc:
        frames_reason = str(exc)
    seq, seq_reason = None, ""
    try:
        seq = spec.open()
    except GasmapError as exc:
        seq_reason = f"cannot open the sequence ({exc})"
    indices = [r["index"] for r in frames]
    gt_all = None
    if seq is not None and seq.has_gt_poses and indices and max(indices) < len(seq):
        gt_all = {i: seq.infos[i].world_from_cam for i in indices}
    gt_reason = (seq_reason or frames_reason or ("the sequence has no ground-truth poses" if gt_all is None else ""))

    methods = {"gasmap": load_method("gasmap", results, frames),
               "orb_baseline": load_method("orb_baseline", results, frames)}
    methods["colmap"] = load_colmap(results)
    if not conf.baseline and methods["orb_baseline"].metrics is None:
        methods["orb_baseline"].reason = "the baseline is switched off (report.baseline: false)"

    # --- up direction (GT frame): the GT floorplan's, else the GT cameras' mean −y axis -------
    plan, _ = _try_json(Path(spec.path) / "gt" / "floorplan.json")
    up, up_source = np.array([0.0, 0.0, 1.0]), "default +z"
    gt_poses = np.stack([gt_all[i] for i in indices]) if gt_all else None
    if gt_poses is not None:
        from gasmap.semantics.boxes import estimate_up
        try:
            up, up_source = estimate_up(gt_poses), "mean −y axis of the GT cameras"
        except GasmapError:
            pass
    if plan is not None and isinstance(plan.get("up"), list) and len(plan["up"]) == 3:
        up, up_source = np.asarray(plan["up"], dtype=np.float64), "gt/floorplan.json"

    # --- the reference ----------------------------------------------------------------------
    ref = Reference(None, "none", "", gt_reason)
    if seq is not None and indices and not gt_reason:
        try:
            geo_conf, _ = _try_json(results / "geometry" / "config.json")
            max_depth = (geo_conf or {}).get("max_depth_m")
            ref = build_reference(seq, indices, float(max_depth) if isinstance(max_depth, (int, float))
                                  else DEFAULT_MAX_DEPTH_M)
        except (GasmapError, ValueError) as exc:
            ref = Reference(None, "none", "", f"cannot build the reference ({exc})")
    if ref.available and gt_poses is not None and up_source.startswith("mean"):
        # refine the camera up by the floor plane of the reference (the floorplan stage's RANSAC)
        from gasmap.floorplan.config import FloorplanConfig
        from gasmap.floorplan.gravity import fit_floor
        try:
            fit = fit_floor(ref.points, up, gt_poses[:, :3, 3], FloorplanConfig())
            if fit.floor_source == "ransac":
                up, up_source = fit.up, "floor plane of the reference (RANSAC), oriented by the GT cameras"
        except ValueError as exc:
            log.info("no floor plane in the reference (%s); keeping the camera up", exc)
    floor_area = floor_area_m2(ref.points, up, conf.floor_cell_m) if ref.available else None
    ref_xy = figures.top_down(ref.points, up) if ref.available else None
    sub = None                 # the coverage maps draw at most coverage_max_points (the metrics use all)
    if ref.available and len(ref.points) > conf.coverage_max_points:
        sub = np.sort(np.random.default_rng(0).choice(len(ref.points), conf.coverage_max_points, replace=False))

    # --- per-method values -------------------------------------------------------------------
    table: dict[str, dict] = {}
    cov_maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    dist_maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}     # map points top-down, distance to the reference
    tracks: dict[str, np.ndarray] = {}
    track_notes: dict[str, str] = {}
    stage_recon: dict[str, dict] = {}
    for name, md in methods.items():
        keys = COMPARED_KEYS if name != "colmap" else COLMAP_KEYS
        row = {k: None for k in keys}
        table[name] = row
        if md.metrics is None:
            for k in keys:
                na[name][k] = md.reason
            continue
        stage_na = md.metrics.get("na_reasons") or {}
        if name == "gasmap" and "tracking_failures" not in md.metrics and isinstance(md.metrics.get("failures"), int):
            # the geometry stage counts windows its predictor failed on as "failures"
            md.metrics = dict(md.metrics, tracking_failures=md.metrics["failures"])
        for k in keys:
            if k in ("points", "map_density_pts_per_m2"):
                continue
            v = md.metrics.get(k)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
                row[k] = v
            else:
                na[name][k] = stage_na.get(k) or (
                    f"{_stage_dir(name)}/metrics.json has no '{k}'" if k not in md.metrics
                    else "the stage reported no value")
        stage_recon[name] = {k: md.metrics.get(k) for k in RECON_KEYS}
        if md.points is not None:
            row["points"] = int(len(md.points))
            if floor_area:
                row["map_density_pts_per_m2"] = len(md.points) / floor_area
            else:
                na[name]["map_density_pts_per_m2"] = "no reference floor area (" + (ref.reason or "n/a") + ")"
        else:
            na[name]["points"] = na[name]["map_density_pts_per_m2"] = md.points_reason or "no map"
        # One alignment procedure for every method (camera centres + axes), one reference, one threshold.
        with_scale = spec.modality == "mono" or name == "colmap"
        T, why = _method_alignment(md, gt_all, with_scale)
        if T is None:
            md.alignment = ""
            reason = why
        else:
            md.gt_from_world = T
            md.alignment = "sim3 (centres + orientations)" if with_scale else "se3 (centres + orientations)"
            tracks[name] = transform_points(T, md.world_from_cam[:, :3, 3])
            track_notes[name] = "Sim(3)" if with_scale else "SE(3)"
            reason = ref.reason if not ref.available else (md.points_reason if md.points is None else "")
        if not reason:
            from gasmap.eval.recon import recon_metrics
            pred = transform_points(T, md.points)
            rm = recon_metrics(pred, ref.points, conf.coverage_threshold_m)
            for k in RECON_KEYS:
                row[k] = rm[k]
                na[name].pop(k, None)
            cov = coverage(ref.points, pred, conf.coverage_threshold_m)
            cov_maps[name] = (ref_xy, cov) if sub is None else (ref_xy[sub], cov[sub])
            dist_maps[name] = _map_distances(pred, ref.points, up, conf.coverage_max_points)
        else:
            for k in RECON_KEYS:
                if row.get(k) is not None:
                    notes.append(f"{LABEL[name]}: {k} is the stage's own value (the report could not recompute "
                                 f"it: {reason}).")
                else:
                    na[name][k] = na[name].get(k) if name != "colmap" and na[name].get(k) else reason

    intr = (methods["gasmap"].metrics or {}).get("intrinsics") or {}
    if "fx" in intr:   # where the camera came from: a self-calibrated one is an estimate, not a given
        notes.append(f"Camera: fx {intr['fx']:.1f}, fy {intr['fy']:.1f}, cx {intr['cx']:.1f}, cy {intr['cy']:.1f} px "
                     f"({intr['width']}×{intr['height']}), {intr['source']}.")

    # --- semantics / floorplan ---------------------------------------------------------------
    sem, sem_reason = _try_json(results / "semantics" / "metrics.json")
    objs, objs_reason = _try_json(results / "semantics" / "objects.json")
    fp_metrics, fp_reason = _try_json(results / "floorplan" / "metrics.json")
    synthetic = (Path(spec.path) / "gt" / "objects.json").is_file()
    oracle = bool(sem and str(sem.get("detector", "")).lower() in ("gt", "oracle"))
    if synthetic or oracle:
        notes.append(SYNTHETIC_NOTE)

    # --- figures -----------------------------------------------------------------------------
    figs: dict[str, bytes | None] = {}
    fig_reason: dict[str, str] = {}
    if gt_poses is not None:
        figs["trajectory"] = figures.trajectory_figure(gt_poses[:, :3, 3], tracks, up, track_notes, conf.figure_dpi)
    else:
        fig_reason["trajectory"] = gt_reason
    ratios = {n: table[n].get("recon_completion_ratio_5cm") for n in METHODS}
    cov_reasons = {n: (na[n].get("recon_completion_ratio_5cm") or methods[n].points_reason or methods[n].reason
                       or "no GT alignment") for n in METHODS}
    if cov_maps or any(v is not None for v in ratios.values()):
        figs["completion"] = figures.completion_figure(
            ratios, cov_reasons, cov_maps, conf.coverage_threshold_m,
            ref.description or f"none ({ref.reason})", conf.figure_dpi,
            accuracy={n: table[n].get("recon_accuracy_m") for n in METHODS}, distances=dist_maps)
    else:
        fig_reason["completion"] = f"no completion ratio for any method ({ref.reason or 'no maps'})"
    runtime = {"gasmap": _times(methods["gasmap"].metrics), "orb_baseline": _times(methods["orb_baseline"].metrics)}
    if methods["colmap"].metrics:
        runtime["colmap"] = {k: float(v) for k, v in methods["colmap"].metrics.items()
                             if k in ("colmap_extract_s", "colmap_match_s", "colmap_map_s")
                             and isinstance(v, (int, float)) and np.isfinite(v)}
    if sem:
        runtime["semantics"] = ({"runtime_s": float(sem["runtime_s"])}
                                if isinstance(sem.get("runtime_s"), (int, float)) else {})
    if fp_metrics:
        runtime["floorplan"] = ({"runtime_s": float(fp_metrics["runtime_s"])}
                                if isinstance(fp_metrics.get("runtime_s"), (int, float)) else {})
    runtime_nonempty = {k: v for k, v in runtime.items() if v}
    if runtime_nonempty:
        figs["runtime"] = figures.runtime_figure(runtime_nonempty, conf.figure_dpi)

    # --- metrics.json ------------------------------------------------------------------------
    out_metrics = {
        "scene": spec.scene, "modality": spec.modality, "num_keyframes": len(indices),
        "gasmap": {k: table["gasmap"][k] for k in COMPARED_KEYS},
        "orb_baseline": {k: table["orb_baseline"][k] for k in COMPARED_KEYS},
        "colmap": {k: table["colmap"][k] for k in COLMAP_KEYS},
        "stage_reported_recon": stage_recon,
        "semantics": _semantics_summary(sem, objs) if sem or objs else {"available": False, "reason": sem_reason},
        "floorplan": _floorplan_summary(fp_metrics) if fp_metrics else {"available": False, "reason": fp_reason},
        "reference": {"kind": ref.kind, "description": ref.description, "reason": ref.reason,
                      "num_points": int(len(ref.points)) if ref.available else 0,
                      "floor_area_m2": floor_area, "floor_cell_m": conf.floor_cell_m,
                      "threshold_m": conf.coverage_threshold_m},
        "alignment": {n: methods[n].alignment or None for n in METHODS},
        "up": up.tolist(), "up_source": up_source,
        "runtime": runtime,
        "na_reasons": {n: {k: v for k, v in na[n].items() if v} for n in METHODS},
        "notes": notes,
    }
    page = _html_page(spec, out_metrics, table, na, figs, fig_reason, results, objs, objs_reason, fp_reason,
                      methods, ref)
    with staged_dir(out) as tmp:
        (tmp / "report.html").write_text(page, encoding="utf-8")
        write_json(tmp / "metrics.json", out_metrics)
        _write_summary_csv(tmp / "summary.csv", spec.scene, table)
        for name, png in figs.items():          # the figures also as files, for `snakemake --report`
            if png is not None:
                (tmp / f"{name}.png").write_bytes(png)
    log.info("report for %s written to %s (%.1f s)", spec.scene, out, time.perf_counter() - t0)
    return Path(out)


def _semantics_summary(sem: dict | None, objs: dict | None) -> dict:
    out: dict = {"available": True}
    for k in ("detector", "segmenter", "num_instances", "keyframes_processed", "detections",
              "precision_iou25", "recall_iou25", "precision_iou50", "recall_iou50", "duplicates", "merges",
              "runtime_s"):
        if sem and k in sem:
            out[k] = sem[k]
    if objs is not None and isinstance(objs.get("objects"), list):
        out["num_objects"] = len(objs["objects"])
        out["instances_per_class"] = {}
        for o in objs["objects"]:
            c = str(o.get("class", "?"))
            out["instances_per_class"][c] = out["instances_per_class"].get(c, 0) + 1
    return out


def _floorplan_summary(fp: dict) -> dict:
    out = {"available": True}
    for k, v in fp.items():
        if isinstance(v, (int, float, str, bool)) or v is None:
            out[k] = v
    return out


def _write_summary_csv(path: Path, scene: str, table: dict[str, dict]) -> None:
    keys = list(COMPARED_KEYS)
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["scene", "method"] + keys)
            for name in METHODS:
                row = table.get(name, {})
                w.writerow([scene, name] + ["" if row.get(k) is None else row.get(k) for k in keys])


# ----------------------------------------------------------------------------------------------
# HTML

METRIC_LABELS = {
    "ate_rmse_m": "ATE RMSE (SE(3) aligned)", "ate_sim3_rmse_m": "ATE RMSE (Sim(3) aligned)",
    "sim3_scale": "Sim(3) scale", "rpe_trans_m": "RPE translation (per keyframe)",
    "rpe_rot_deg": "RPE rotation (per keyframe)", "recon_accuracy_m": "Reconstruction accuracy (map → ref)",
    "recon_completion_m": "Reconstruction completion (ref → map)",
    "recon_completion_ratio_5cm": "Completion ratio at 5 cm", "keyframes_per_s": "Keyframes per second",
    "tracking_failures": "Tracking failures", "points": "Map points",
    "map_density_pts_per_m2": "Map density (points per m² of floor)",
    "colmap_registered_ratio": "Registered keyframes", "colmap_agreement_ate_m": "Agreement with gasmap (Sim(3) ATE)",
    "colmap_ate_sim3_rmse_m": "ATE RMSE vs GT (Sim(3))", "colmap_num_registered": "Registered images",
    "colmap_mean_reprojection_error_px": "Mean reprojection error (px)", "colmap_runtime_s": "Runtime (s)",
}


def _html_page(spec, m, table, na, figs, fig_reason, results, objs, objs_reason, fp_reason, methods, ref) -> str:
    from gasmap.report.figures import LABELS
    h = html.Page(f"gasmap report — {spec.scene}")
    h.h1(f"gasmap benchmark report: {spec.scene}")
    h.p(f"Sequence <code>{html.esc(spec.path)}</code> ({html.esc(spec.layout)}, {html.esc(spec.modality)}), "
        f"{m['num_keyframes']} keyframes. Results folder <code>{html.esc(str(results))}</code>.", raw=True)
    for note in m["notes"]:
        h.note(note)

    h.h2("At a glance: how much of the scene each map reconstructs, and how accurately")
    h.figure(figs.get("completion"),
             f"Top: completion (share of reference points within {m['reference']['threshold_m'] * 100:.0f} cm "
             "of the map; higher is better) and accuracy (mean distance of the map's points to the reference; "
             "lower is better). Below, one row per method, all on the same floor-plane axes: the reference "
             "seen from above, green where the method's map covers it and red where it misses, and the "
             "method's own map points over the reference (grey), coloured by their distance to it.",
             fig_reason.get("completion"))

    h.h2("Trajectory and reconstruction, side by side")
    ref_text = (f"Reconstruction metrics use one reference for all methods: {ref.description}; "
                f"{m['reference']['num_points']:,} points; a reference point is covered when a map point lies "
                f"within {m['reference']['threshold_m'] * 100:.0f} cm."
                if ref.available else f"No reconstruction reference: {ref.reason}.")
    h.p(ref_text)
    h.p("Every map is brought into the GT frame by the same procedure, a least-squares fit of its camera "
        "centres and camera axes to the GT poses (SE(3) for RGB-D, Sim(3) for monocular scenes and COLMAP), "
        "and scored by the report itself (the stages' own values are in metrics.json under "
        "stage_reported_recon). ATE/RPE are the stages' own evo numbers (position-only alignment). "
        f"Map density divides the map's points by the floor area the reference covers "
        f"({_fmt(m['reference']['floor_area_m2'], 'x')} m², {m['reference']['floor_cell_m'] * 100:.0f} cm cells; "
        f"up direction: {m['up_source']}).")
    rows = []
    for k in COMPARED_KEYS:
        cells = []
        for name in ("gasmap", "orb_baseline"):
            v = table[name].get(k)
            cells.append(_fmt(v, k) if v is not None else html.na(na[name].get(k, "not available")))
        rows.append([METRIC_LABELS.get(k, k) + f" <small><code>{k}</code></small>"] + cells)
    h.table(["metric", LABELS["gasmap"], LABELS["orb_baseline"]], rows, raw=True)
    for name in ("gasmap", "orb_baseline"):
        md = methods[name]
        if md.metrics is None:
            h.note(f"{LABELS[name]}: n/a — {md.reason}")
    ob = methods["orb_baseline"].metrics or {}
    if ob:
        h.p(f"ORB baseline: {ob.get('tracked_keyframes', 'n/a')} of {ob.get('num_keyframes', 'n/a')} keyframes "
            f"tracked, {ob.get('tracking_failures', 'n/a')} tracking failures, {ob.get('lost_frames', 'n/a')} lost "
            f"keyframes, {ob.get('reinitializations', 'n/a')} re-initialisations; trajectory metrics use the tracked "
            "keyframes only.")
        if isinstance(ob.get("points_culled"), int):
            h.p(f"Its map is what ORB-SLAM keeps: {_fmt(ob.get('points'), 'n')} map points, one per landmark "
                f"({_fmt(ob.get('points_fused'), 'n')} duplicates fused), after culling "
                f"{_fmt(ob.get('points_culled'), 'n')} new points that fewer than 3 keyframes observed or that "
                "were found in fewer than 25 % of the keyframes that should see them; "
                f"{_fmt(ob.get('points_pending_cull'), 'n')} of the kept points come from the last two keyframes "
                "and were not tested yet, as in ORB-SLAM at the end of a sequence.")

    h.h3("Camera paths over ground truth")
    h.figure(figs.get("trajectory"), "Top-down camera paths, each aligned to GT with its own alignment.",
             fig_reason.get("trajectory"))
    h.h2("COLMAP (pycolmap SfM on the same keyframes)")
    if methods["colmap"].metrics is None:
        h.p(html.na(methods["colmap"].reason), raw=True)
    crow = [] if methods["colmap"].metrics is None else None
    if crow is None:
        crow = []
        for k in COLMAP_KEYS:
            v = table["colmap"].get(k)
            crow.append([METRIC_LABELS.get(k, k) + f" <small><code>{k}</code></small>",
                         _fmt(v, k) if v is not None else html.na(na["colmap"].get(k, "not available"))])
        h.table(["metric", LABELS["colmap"]], crow, raw=True)

    h.h2("Runtime")
    rt_rows = []
    for name, parts in m["runtime"].items():
        for part, sec in parts.items():
            rt_rows.append([LABELS.get(name, name), part, f"{sec:.2f}"])
    if rt_rows:
        h.figure(figs.get("runtime"), "Seconds per stage part.")
        h.table(["stage", "part", "seconds"], rt_rows)
    else:
        h.p(html.na("no stage reported its timings"), raw=True)

    h.h2("Floorplan")
    h.image_file(results / "floorplan" / "floorplan.png", "Semantic floorplan (floorplan stage).",
                 fp_reason or "floorplan/floorplan.png not found")
    if m["floorplan"].get("available"):
        h.kv({k: v for k, v in m["floorplan"].items() if k != "available"})

    h.h2("Detections and objects")
    overlays = sorted((results / "semantics" / "overlays").glob("*.png"))
    if overlays:
        for p in overlays[:6]:
            h.image_file(p, p.name, max_width=480)
    else:
        h.p(html.na("no detection overlays (semantics/overlays/ is empty or missing)"), raw=True)
    sem = m["semantics"]
    if sem.get("available"):
        h.kv({k: v for k, v in sem.items() if k not in ("available", "instances_per_class")})
    if objs is not None and isinstance(objs.get("objects"), list) and objs["objects"]:
        orows = []
        for o in objs["objects"]:
            obb = o.get("obb") or {}
            ext = obb.get("extent")
            cen = obb.get("center")
            orows.append([o.get("id", ""), o.get("class", ""), _fmt(o.get("score"), "score"),
                          o.get("observations", ""), _fmt(o.get("num_points"), "n"),
                          " × ".join(f"{float(e):.2f}" for e in ext) if ext else "n/a",
                          ", ".join(f"{float(c):.2f}" for c in cen) if cen else "n/a"])
        h.table(["id", "class", "score", "observations", "points", "extent (m)", "centre (m)"], orows)
    else:
        h.p(html.na(objs_reason or "no objects found"), raw=True)
    return h.render()


def main(argv: Seq[str] | None = None) -> int:
    args, conf = stage_args(argv, "gasmap report", __doc__, "report", {"--results": "results/{scene} folder"},
                            output_help="output folder (report/)")
    run(SceneSpec.from_json(args.scene), args.results, args.output, conf)
    return 0
