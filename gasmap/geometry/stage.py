"""The geometry stage: frames.csv -> poses, keyframe store, dense map, COLMAP model, metrics.

``python -m gasmap.geometry --scene SCENE_JSON --frames frames.csv -o OUT --conf GEOMETRY_JSON``

Pipeline: :class:`~gasmap.geometry.engine.TripletEngine` (front end: windows, chaining, scale, ICP,
failures) -> :func:`~gasmap.geometry.loop.close_loops` (loop edges + Open3D pose graph) ->
:func:`~gasmap.geometry.fusion.fuse` (keyframe store with refined poses, TSDF mesh, deduplicated map, GLB)
-> evaluation against ground truth where the sequence has it.

Outputs in OUT (written through :func:`gasmap.io.staged_dir`: all or nothing): ``trajectory.tum``
(world_from_cam per keyframe), ``cam_from_world.npz`` (``cam_from_world`` K×4×4, ``timestamps``,
``frame_index``), ``keyframes/kf_NNNNNN.npz``, ``mesh.ply``, ``map.ply``, ``map.glb``, ``colmap/`` (text
model), ``windows.csv`` (per-window diagnostics), ``alignment.json`` (with GT: ``gt_from_world`` SE(3)
and Sim(3)), ``metrics.json``, ``config.json`` (the resolved geometry config), and for diagnosis
``trajectory_before_loop.tum`` and ``loops.json`` (verified loop edges).

Intrinsics: the sequence's (dataset, calibration file, scene sheet); for ``mono_mvs`` on a sequence
without any, pycolmap's self-calibration on the first ``colmap.self_calibration_images`` keyframes
(:func:`self_calibrate_keyframes`), and where that fails the predictor's own estimate on its first window.
``metrics.json`` reports the camera used and where it came from (``intrinsics``).

Sequence rate: the RGB-D front end handles the GAS default ``subsample.stride: 10`` (SUN3D 10-30 cm and up
to ~12 deg between keyframes) through its SIFT + PnP candidate pose (:mod:`gasmap.geometry.rgbd`); a
pair it cannot place is reported as a dropped frame or a new segment, never silently wrong.

Timing (metrics.json): ``seconds`` (wall) and ``cpu_seconds`` (process CPU, all threads) per part;
``keyframes_per_s`` is over the stage's wall time (front end, loop closure, fusion, COLMAP export, including
importing Open3D; not the evaluation), ``keyframes_per_cpu_s`` over its CPU time, the number to compare
on a shared machine.

Evaluation (metrics.json): ATE/RPE after and before loop closure (:mod:`gasmap.eval.trajectory`); the map
(``map.ply``) brought into the GT frame with ``gt_from_world`` (SE(3) for metric predictors, Sim(3)
otherwise) and compared with a reference (:mod:`gasmap.eval.recon`): the visible part of
``<scene>/gt/mesh.ply`` when the scene has one (synthetic), else GT depth fused with GT poses over the same
keyframes; ``recon_reference`` names which.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence as Seq

import numpy as np

from gasmap.core.transforms import invert, transform_points
from gasmap.errors import InputError
from gasmap.io import staged_dir, write_json, write_tum
from gasmap.scenes import SceneSpec

log = logging.getLogger(__name__)


def set_threads(n: int) -> None:
    """OpenMP threads of Open3D (``geometry.num_threads``): ``n > 0`` forces them; 0 keeps
    ``OMP_NUM_THREADS`` (Snakemake sets it to the rule's ``threads``), else Open3D's default (all cores).
    Only effective before Open3D is first imported.

    NumPy's BLAS runs on one thread here: the stage's matrix products are tall and thin (N×3 points
    times a 3×3 rotation), where OpenBLAS's threads cost far more than they give — measured 14 ms CPU
    per 77k-point transform with 2 threads vs 1.7 ms with one, and the fusion of 20 keyframes 3.5 vs
    2.2 CPU s — and the second core is better used by Open3D's threads and the keyframe writer thread."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"   # BLAS libraries loaded from now on (scipy's, Open3D's)
    try:                                        # and those loaded already (NumPy's)
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=1, user_api="blas")
    except ImportError:   # threadpoolctl is pinned in requirements.txt; without it NumPy keeps its default
        pass
    if "open3d" in sys.modules:
        if n > 0 and os.environ.get("OMP_NUM_THREADS") != str(n):
            log.warning("geometry.num_threads=%d ignored: Open3D was imported already", n)
        return
    if n > 0:
        os.environ["OMP_NUM_THREADS"] = str(int(n))


@contextmanager
def timed(name: str, seconds: dict, cpu: dict):
    """Record the block's wall seconds in ``seconds[name]`` and its process CPU seconds (all threads:
    comparable on a shared machine) in ``cpu[name]``."""
    t0, c0 = time.perf_counter(), time.process_time()
    yield
    seconds[name] = time.perf_counter() - t0
    cpu[name] = time.process_time() - c0


def _peak_rss_mb() -> float:
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def resolve_predictor(conf, modality: str, has_depth: bool) -> str:
    """``auto`` -> ``rgbd`` for RGB-D scenes; for monocular ones ``vggt`` when its package imports and
    weights are configured, else ``mono_mvs``."""
    name = conf.predictor
    if name == "auto":
        if modality == "rgbd":
            name = "rgbd"
        else:
            name = "mono_mvs"
            if conf.vggt.weights:
                try:
                    import vggt  # noqa: F401
                    name = "vggt"
                except ImportError:
                    log.info("vggt weights configured but the vggt package is not importable: using mono_mvs")
    if name == "rgbd" and not has_depth:
        raise InputError("geometry.predictor rgbd needs depth, but the sequence has none",
                         fix="set the scene's modality to mono (or geometry.predictor to mono_mvs)")
    return name


def _select(seq, rows, frames_csv: Path):
    infos = []
    for lineno, row in enumerate(rows, 2):
        i = row["index"]
        if not 0 <= i < len(seq):
            raise InputError(f"frame index {i} outside the sequence's {len(seq)} frames", frames_csv, lineno,
                             "re-run the subsample stage for this scene")
        info = seq.infos[i]
        if row["frame_id"] and str(row["frame_id"]) != str(info.frame_id):
            raise InputError(f"frame {i} is {info.frame_id!r} in the sequence but {row['frame_id']!r} here",
                             frames_csv, lineno, "frames.csv belongs to another sequence: re-run subsample")
        infos.append(info)
    idx = [i.index for i in infos]
    if len(set(idx)) != len(idx) or idx != sorted(idx):
        raise InputError("frame indices must be strictly increasing", frames_csv,
                         fix="re-run the subsample stage")
    return infos


def _gt_views(seq, infos, max_depth_m):
    for info in infos:
        fr = seq.load(info)
        if fr.depth_m is None or info.world_from_cam is None:
            continue
        K = (fr.intrinsics or seq.intrinsics).K
        d = np.where(fr.depth_m <= max_depth_m, fr.depth_m, 0).astype(np.float32)
        yield K, info.world_from_cam, d


def evaluate(seq, scene: SceneSpec, kf_infos, est_before, est_after, metric: bool, map_xyz, conf,
             segments=None) -> tuple[dict, dict]:
    """Trajectory and reconstruction metrics against ground truth; returns ``(metrics, alignment)``.

    With several segments (tracking was lost) the whole-trajectory ATE charges the unknown jumps between
    segments; ``ate_rmse_per_segment_m`` aligns each segment (>= 3 keyframes) on its own and combines
    them (RMSE weighted by keyframes)."""
    from gasmap.eval.recon import fused_depth_reference, recon_metrics, visible_mesh_reference
    from gasmap.eval.trajectory import trajectory_metrics

    out: dict = {}
    if len(kf_infos) < 3 or any(i.world_from_cam is None for i in kf_infos):
        return {"gt": False}, {}
    gt = np.stack([i.world_from_cam for i in kf_infos])
    ts = np.array([i.timestamp for i in kf_infos])
    after = trajectory_metrics(est_after, gt, ts)
    before = trajectory_metrics(est_before, gt, ts)
    for k in ("ate_rmse_m", "ate_sim3_rmse_m", "sim3_scale", "rpe_trans_m", "rpe_rot_deg", "rpe_trans_sim3_m"):
        out[k] = after[k]
    out["ate_rmse_before_loop_m"] = before["ate_rmse_m"]
    out["ate_sim3_rmse_before_loop_m"] = before["ate_sim3_rmse_m"]
    out["alignment_method"] = after["alignment_method"]
    if segments is not None and len(set(segments)) > 1:
        segs = np.asarray(segments)
        sq, n_used, used = 0.0, 0, 0
        for sid in sorted(set(segs.tolist())):
            sel = np.flatnonzero(segs == sid)
            if len(sel) < 3:
                continue
            mseg = trajectory_metrics(est_after[sel], gt[sel], ts[sel])
            sq += len(sel) * mseg["ate_rmse_m"] ** 2
            n_used += len(sel)
            used += 1
        out["ate_rmse_per_segment_m"] = float(np.sqrt(sq / n_used)) if n_used else float("nan")
        out["ate_segments_evaluated"] = used
    alignment = {"gt_from_world_se3": after["gt_from_world_se3_pose"],
                 "gt_from_world_sim3": after["gt_from_world_sim3_pose"],
                 "ate_gt_from_world_se3": after["gt_from_world_se3"],
                 "ate_gt_from_world_sim3": after["gt_from_world_sim3"],
                 "sim3_scale": after["sim3_scale"], "num_poses": after["num_poses"],
                 "metric": bool(metric),
                 "note": "p_gt = gt_from_world @ p_world.  gt_from_world_*: camera centres + orientations "
                         "(use these for maps/objects: se3 for metric predictors, sim3 otherwise); "
                         "ate_*: centres only, as the ATE uses"}
    T = np.array(after["gt_from_world_se3_pose"] if metric else after["gt_from_world_sim3_pose"])
    out["recon_alignment"] = "se3" if metric else "sim3"
    mesh = Path(scene.path) / "gt" / "mesh.ply"
    try:
        if mesh.is_file():
            ref = visible_mesh_reference(mesh, _gt_views(seq, kf_infos, conf.max_depth_m), spacing_m=0.01,
                                         max_depth_m=conf.max_depth_m)
            out["recon_reference"] = "gt_mesh_visible_from_keyframes"
        elif seq.has_depth:
            ref = fused_depth_reference(_gt_views(seq, kf_infos, conf.max_depth_m), voxel_m=0.02)
            out["recon_reference"] = "gt_depth_fused_with_gt_poses"
        else:
            ref = None
            out["recon_reference"] = "none"
        if ref is not None and len(map_xyz):
            rm = recon_metrics(transform_points(T, map_xyz), ref, threshold_m=0.05)
            out.update(rm)
    except InputError as exc:
        log.warning("reconstruction evaluation skipped: %s", exc)
        out["recon_reference"] = f"failed: {exc}"
    out["gt"] = True
    return out, alignment


def run(scene: SceneSpec, frames_csv: str | Path, out: str | Path, conf) -> Path:
    """Run the geometry stage on the frames of ``frames_csv``; returns ``out``."""
    from gasmap.geometry.engine import TripletEngine, write_windows_csv
    from gasmap.geometry.fusion import fuse
    from gasmap.geometry.loop import LoopWorker, close_loops, global_descriptor, view_points
    from gasmap.geometry.predictor import get_predictor
    from gasmap.config import to_dict
    from gasmap.subsample import read_frames_csv

    set_threads(conf.num_threads)
    out = Path(out)
    frames_csv = Path(frames_csv)
    t_start, c_start = time.perf_counter(), time.process_time()
    seq = scene.open()
    rows = read_frames_csv(frames_csv)
    infos = _select(seq, rows, frames_csv)
    if len(infos) < 2:
        raise InputError(f"{len(infos)} frame(s) listed; the geometry stage needs at least 2", frames_csv,
                         fix="lower subsample.stride")
    name = resolve_predictor(conf, scene.modality, seq.has_depth)
    predictor = get_predictor(name, conf)
    # colour-only predictors take the colour camera's intrinsics (7-Scenes: 525 px, not the depth camera's 585)
    intr = seq.intrinsics if getattr(predictor, "needs_depth", False) else seq.color_intrinsics()
    K = intr.K if intr is not None else None
    K_source = seq.describe_intrinsics() if K is not None else ""
    seconds: dict[str, float] = {}
    cpu: dict[str, float] = {}   # process CPU seconds (all threads): comparable on a shared machine
    refit_rel = conf.mono.refit_focal_rel
    if K is None and getattr(predictor, "wants_intrinsics", False):
        with timed("self_calibration", seconds, cpu):
            K, K_source = self_calibrate_keyframes(seq, infos, conf.colmap)
        if K is not None and conf.mono.refit_focal_rel > 0:   # an estimate: trust the global BA's sooner
            refit_rel = conf.mono.refit_focal_rel_self_calibrated
    log.info("geometry: %s, %d keyframes, predictor %s", scene.scene, len(infos), name)

    with staged_dir(out) as tmp:
        work = tmp / "_work"
        descriptors: list[np.ndarray] = []
        views: list[tuple] = []   # per keyframe: sparse depth points, K, size (loop.min_view_overlap)
        # loop.background: metric predictors' keyframes are final when placed, so loops can be searched
        # meanwhile, in a worker
        worker = (LoopWorker(conf) if conf.loop_closure and conf.loop.background
                  and getattr(predictor, "metric", True) else None)
        sent = [0]

        def on_keyframe(fr, rec, depth, K_):
            if not conf.loop_closure:   # descriptors and views serve the loop search only
                return
            descriptors.append(global_descriptor(fr.color))
            views.append((view_points(depth, K_), np.asarray(K_, np.float64), depth.shape[::-1]))
            if worker is not None:
                worker.add(rec.path, rec.world_from_cam, rec.segment, descriptors[-1],
                           engine.edges[sent[0]:], views[-1])
                sent[0] = len(engine.edges)

        def fetch(i):     # frames between keyframes, for bridge keyframes (geometry.bridge_depth)
            return seq[i] if 0 <= i < len(seq) else None

        engine = TripletEngine(predictor, conf, work / "keyframes", K, on_keyframe=on_keyframe, fetch=fetch)
        with timed("frontend", seconds, cpu):
            res = engine.run((seq.load(i) for i in infos), total=len(infos))
        # up-to-scale predictors estimate the focal length in their global refinement (mono_mvs on long
        # enough segments); one far from K's means K is off (e.g. nominal defaults): run again with it
        focal_check = res.focal_check()
        K_refit = res.refit_K(K, refit_rel) if (worker is None and not res.metric) else None
        if K_refit is not None:
            log.warning("geometry: the global refinement puts the focal length at %.1f px, not %.1f (%+.1f %%); "
                        "running the sequence again with it (pass calibrated intrinsics to avoid this)",
                        K_refit[0, 0], K[0, 0], 100 * (K_refit[0, 0] / K[0, 0] - 1))
            descriptors.clear()
            views.clear()
            shutil.rmtree(work / "keyframes", ignore_errors=True)
            predictor = get_predictor(name, conf)
            engine = TripletEngine(predictor, conf, work / "keyframes", K_refit, on_keyframe=on_keyframe,
                                   fetch=fetch)
            with timed("frontend_refit", seconds, cpu):
                res = engine.run((seq.load(i) for i in infos), total=len(infos))
            K = K_refit
            focal_check["refit_focal_px"] = float(K[0, 0])
            K_source += "; focal length refit by the global refinement"
        rss = {"frontend": _peak_rss_mb()}
        seconds.update({f"frontend_{k}": v for k, v in res.seconds.items()})
        before = np.stack([k.world_from_cam for k in res.keyframes])

        loop_info: dict = {"loop_closure": bool(conf.loop_closure)}
        after = before
        with timed("loop_closure", seconds, cpu):
            if conf.loop_closure:
                after, li = close_loops(res.keyframes, res.edges, np.stack(descriptors), conf,
                                        found=worker.result() if worker is not None else None, views=views)
                if "worker_cpu_s" in li:   # the worker's own CPU time counts towards the stage's
                    cpu["loop_worker"] = li.pop("worker_cpu_s")
                loop_info.update(li)
                loop_info["loop_background"] = worker is not None
        rss["loop_closure"] = _peak_rss_mb()

        with timed("fusion", seconds, cpu):
            fused = fuse([k.path for k in res.keyframes], after, tmp, conf)
        rss["fusion"] = _peak_rss_mb()
        shutil.rmtree(work, ignore_errors=True)

        cam_from_world = np.stack([invert(T) for T in after])
        stamps = np.array([k.timestamp for k in res.keyframes])
        frame_index = np.array([k.frame_index for k in res.keyframes], dtype=np.int64)
        write_tum(tmp / "trajectory.tum", stamps, after)
        write_tum(tmp / "trajectory_before_loop.tum", stamps, before)
        np.savez(tmp / "cam_from_world.npz", cam_from_world=cam_from_world, timestamps=stamps,
                 frame_index=frame_index)
        write_windows_csv(tmp / "windows.csv", res.windows)

        with timed("colmap_export", seconds, cpu):
            colmap_status = _write_colmap(tmp / "colmap", seq, infos, res.keyframes, cam_from_world, fused, K)
        seconds["total_geometry"] = time.perf_counter() - t_start
        cpu["total_geometry"] = time.process_time() - c_start + cpu.get("loop_worker", 0.0)

        kf_infos = [seq.infos[k.frame_index] for k in res.keyframes]
        t0 = time.perf_counter()
        evaluation, alignment = evaluate(seq, scene, kf_infos, before, after, res.metric, fused.map_xyz, conf,
                                         [k.segment for k in res.keyframes])
        seconds["evaluation"] = time.perf_counter() - t0
        rss["evaluation"] = _peak_rss_mb()
        if alignment:
            write_json(tmp / "alignment.json", alignment)

        n_kf = len(res.keyframes)
        metrics = {
            "scene": scene.scene, "predictor": name, "metric": res.metric,
            "frames_listed": len(infos), "keyframes": n_kf,
            "keyframes_per_s": n_kf / max(seconds["total_geometry"], 1e-9),
            "frontend_keyframes_per_s": n_kf / max(seconds["frontend"], 1e-9),
            "keyframes_per_cpu_s": n_kf / max(cpu["total_geometry"], 1e-9),
            "frontend_keyframes_per_cpu_s": n_kf / max(cpu["frontend"], 1e-9),
            "failures": res.failures,
            "dropped": sum(1 for w in res.windows if w.status == "dropped"),
            "relocalised": sum(1 for w in res.windows if w.status == "relocalised"),
            "bridge_keyframes": sum(1 for w in res.windows if w.status == "bridge"),
            "weak_windows": sum(1 for w in res.windows if w.weak),
            "icp_rejected": sum(1 for w in res.windows if w.icp_status == "rejected"),
            "segments": res.segments,
            "intrinsics": intrinsics_record(K, K_source, fused, predictor),
            **({"focal_check": focal_check} if focal_check else {}),
            **({"global_refinement": res.refinement} if res.refinement else {}),
            "map_points": fused.map_points, "mesh_vertices": fused.mesh_vertices,
            "mesh_triangles": fused.mesh_triangles, "colmap_export": colmap_status,
            **{k: v for k, v in loop_info.items() if k != "loops"},
            **evaluation,
            "seconds": seconds,
            "cpu_seconds": cpu,
            "peak_rss_mb_after": rss,
        }
        if hasattr(predictor, "stats"):
            metrics["predictor_stats"] = dict(predictor.stats)
        write_json(tmp / "metrics.json", metrics)
        if loop_info.get("loops"):
            write_json(tmp / "loops.json", loop_info["loops"])
        write_json(tmp / "config.json", to_dict(conf))
    log.info("geometry: %d keyframes, %.2f keyframes/s%s", n_kf, metrics["keyframes_per_s"],
             f", ATE {metrics['ate_rmse_m'] * 100:.2f} cm" if "ate_rmse_m" in metrics else "")
    return out


def self_calibrate_keyframes(seq, infos, colmap_conf) -> tuple[np.ndarray | None, str]:
    """Intrinsics of an uncalibrated sequence for an up-to-scale predictor: pycolmap self-calibration
    (:func:`gasmap.geometry.colmap.self_calibrate`) on the first ``colmap.self_calibration_images``
    keyframes, one SIMPLE_PINHOLE camera: the pinhole model gasmap uses.  pycolmap gets the keyframes as
    the adapter decodes them (video frames, EXIF orientation applied), written to a scratch folder.
    COLMAP's default SIMPLE_RADIAL lets its distortion term absorb part of the focal length: on the
    first 17-20 keyframes, SIMPLE_PINHOLE / SIMPLE_RADIAL were off by -0.5 /
    -7.8 % (SUN3D fragment 1), -1.9 / -5.3 % (fragment 2), -1.0 / -0.9 % (TUM fr3, of fx), -0.0 / -1.0 %
    and -0.3 / -0.4 % (synthetic handheld seeds 5, 7).  ``(None, "")`` where it fails or the images
    differ in size: the predictor then estimates them on its first window, from 3 views (704 px on TUM
    fr3, true 535.4/539.2)."""
    import tempfile

    import cv2

    from gasmap.errors import DependencyError
    from gasmap.geometry import colmap

    with tempfile.TemporaryDirectory(prefix="gasmap_calib_") as tmp:
        paths, sizes = [], set()
        for info in infos[: colmap_conf.self_calibration_images]:
            color = seq.load(info).color
            sizes.add(color.shape[:2])
            paths.append(Path(tmp) / f"{len(paths):06d}.png")
            cv2.imwrite(str(paths[-1]), color[:, :, ::-1])
        if len(sizes) != 1:
            log.warning("geometry: no intrinsics, and the first %d keyframes differ in size (%s): the predictor "
                        "estimates them", len(paths), sorted(str(s) for s in sizes))
            return None, ""
        try:
            K = colmap.self_calibrate(paths, Path(tmp) / "sfm", colmap_conf, camera_model="SIMPLE_PINHOLE")
        except (InputError, DependencyError) as exc:
            log.warning("geometry: no intrinsics, and self-calibration on the first keyframes failed (%s): "
                        "the predictor estimates them", exc)
            return None, ""
    return np.asarray(K, np.float64), f"self-calibrated by pycolmap on the first {len(paths)} keyframes"


def intrinsics_record(K, source: str, fused, predictor) -> dict:
    """metrics.json's ``intrinsics``: the pinhole camera the map was built with and where it came from
    (the dataset, the scene sheet, pycolmap's self-calibration, or the predictor's own estimate, the
    median over the keyframes)."""
    if K is None:
        Ks = [np.asarray(k) for k in fused.keyframe_K]
        if not Ks:
            return {"source": "none"}
        K = np.median(np.stack(Ks), axis=0)
        source = f"estimated by the {predictor.name} predictor"
    W, H = fused.image_size
    return {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
            "width": int(W), "height": int(H), "source": source}


def _write_colmap(folder: Path, seq, infos, keyframes, cam_from_world, fused, K) -> str:
    """Our result as a COLMAP text model (gasmap.geometry.colmap.write_text_model)."""
    try:
        from gasmap.geometry.colmap import write_text_model
    except ImportError as exc:
        log.warning("COLMAP export skipped: %s", exc)
        return f"skipped: {exc}"
    names = []
    for k in keyframes:
        info = seq.infos[k.frame_index]
        names.append(info.color_path.name if info.color_path is not None else f"{k.frame_id}.png")
    if len(set(names)) != len(names):
        names = [f"{k.kf:06d}_{n}" for k, n in zip(keyframes, names)]
    W, H = fused.image_size
    xyz, rgb = fused.map_xyz, fused.map_rgb
    if len(xyz) > 200_000:
        sel = np.random.default_rng(0).choice(len(xyz), 200_000, replace=False)
        xyz, rgb = xyz[sel], rgb[sel]
    write_text_model(folder, fused.keyframe_K, cam_from_world, names, W, H, xyz, rgb)
    return "ok"


def main(argv: Seq[str] | None = None) -> int:
    from gasmap.cli import stage_args

    args, conf = stage_args(argv, "gasmap geometry", __doc__, "geometry",
                            {"--frames": "frames.csv from the subsample stage"})
    set_threads(conf.num_threads)
    run(SceneSpec.from_json(args.scene), args.frames, args.output, conf)
    return 0
