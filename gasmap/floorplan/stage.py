"""The floorplan stage: geometry (map, cameras) + semantics (objects) -> 2D semantic floorplan.

    python -m gasmap.floorplan --scene SCENE_JSON --geometry GEOMETRY_DIR --semantics SEMANTICS_DIR \\
        -o OUT --conf FLOORPLAN_JSON

Inputs: ``GEOMETRY_DIR/map.ply`` (points, optional ``confidence``), ``cam_from_world.npz`` (or
``trajectory.tum``), optional ``alignment.json``; ``SEMANTICS_DIR/objects.json`` with per-object PLYs.
Outputs (``OUT/``, written through a staged folder): ``floorplan.json``, ``floorplan.png``,
``floorplan.svg``, ``occupancy.npz``, ``metrics.json`` (with the GT evaluation when
``<scene>/gt/floorplan.json`` exists).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from gasmap.cli import stage_args
from gasmap.config import to_dict
from gasmap.core.transforms import invert, transform_points
from gasmap.errors import InputError
from gasmap.floorplan import gravity
from gasmap.floorplan.config import FloorplanConfig
from gasmap.floorplan.footprints import object_footprint
from gasmap.floorplan.occupancy import Grid, occupancy_grid
from gasmap.floorplan.plan import Floorplan, write_floorplan
from gasmap.floorplan.rooms import extract_rooms
from gasmap.floorplan.visibility import visible_space
from gasmap.floorplan.walls import dominant_yaw, extract_walls
from gasmap.io import read_json, read_tum, staged_dir, write_json
from gasmap.progress import progress
from gasmap.scenes import SceneSpec

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# inputs

def read_points(path: str | Path, conf_percentile: float = 0.0) -> np.ndarray:
    """N×3 float64 points of a PLY (Open3D tensor reader, so the ``confidence`` attribute is seen).

    With ``conf_percentile`` > 0 points below that percentile of ``confidence`` are dropped (a map
    without the attribute is kept whole).
    """
    import open3d as o3d
    path = Path(path)
    if not path.is_file():
        raise InputError("point cloud not found", path, fix="re-run the stage that writes it")
    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point:
        return np.zeros((0, 3))
    pts = pcd.point.positions.numpy().astype(np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(pts), axis=1)
    if conf_percentile > 0 and "confidence" in pcd.point and len(pts):
        c = pcd.point["confidence"].numpy().reshape(-1).astype(np.float64)
        ok &= c >= np.percentile(c[np.isfinite(c)], conf_percentile)
    return pts[ok]


def read_cameras(geometry_dir: Path) -> np.ndarray:
    """K×4×4 ``cam_from_world`` from ``cam_from_world.npz`` (else ``trajectory.tum``)."""
    npz = geometry_dir / "cam_from_world.npz"
    if npz.is_file():
        try:
            with np.load(npz) as z:
                T = np.asarray(z["cam_from_world"], dtype=np.float64)
        except (KeyError, ValueError, OSError) as exc:
            raise InputError(f"cannot read cam_from_world ({exc})", npz, fix="re-run the geometry stage") from None
        if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"cam_from_world has shape {T.shape}, expected K×4×4 finite", npz,
                             fix="re-run the geometry stage")
        return T
    tum = geometry_dir / "trajectory.tum"
    if tum.is_file():
        _, world_from_cam = read_tum(tum)
        return np.array([invert(T) for T in world_from_cam]).reshape(-1, 4, 4)
    raise InputError("no camera poses (cam_from_world.npz or trajectory.tum)", geometry_dir,
                     fix="re-run the geometry stage")


def read_objects(semantics_dir: Path) -> list[dict]:
    path = semantics_dir / "objects.json"
    data = read_json(path)
    objs = data.get("objects") if isinstance(data, dict) else None
    if not isinstance(objs, list):
        raise InputError("expected {\"objects\": [...]}", path, fix="re-run the semantics stage")
    for k, o in enumerate(objs):
        if not isinstance(o, dict) or "points_file" not in o:
            raise InputError(f"objects[{k}] has no points_file", path, fix="re-run the semantics stage")
    return objs


def camera_hfov(geometry_dir: Path) -> float | None:
    """Horizontal field of view (degrees) from the first keyframe's K and image width; None without keyframes."""
    from gasmap.io import read_keyframe
    kfs = sorted((geometry_dir / "keyframes").glob("kf_*.npz"))
    if not kfs:
        return None
    kf = read_keyframe(kfs[0])
    return float(np.degrees(2 * np.arctan2(kf.depth_m.shape[1] / 2, kf.K[0, 0])))


def gt_paths(scene: SceneSpec | None) -> tuple[Path | None, Path | None]:
    """``(gt/floorplan.json, gt/objects.json)`` of a scene, each None when absent."""
    if scene is None:
        return None, None
    gt = Path(scene.path) / "gt"
    plan, objs = gt / "floorplan.json", gt / "objects.json"
    return (plan if plan.is_file() else None), (objs if objs.is_file() else None)


# ----------------------------------------------------------------------------------------------

def build_floorplan(points_world: np.ndarray, cam_from_world: np.ndarray, conf: FloorplanConfig,
                    objects: list[tuple[dict, np.ndarray]] | None = None, scale: float = 1.0,
                    hfov_deg: float | None = None):
    """The whole floorplan from arrays: returns ``(Floorplan, Occupancy, info dict)``.

    ``points_world``: N×3 map points; ``cam_from_world``: K×4×4; ``objects``: ``(record, points N×3 world)``
    pairs; ``scale``: map units -> metres (from a Sim(3) alignment), folded into ``floor_from_world``;
    ``hfov_deg``: the cameras' horizontal field of view (default ``conf.camera_hfov_deg``).
    Raises InputError when the map is empty or the cameras give no up direction.
    """
    warnings: list[str] = []
    if len(points_world) == 0:
        raise InputError("the map has no points", fix="check the geometry stage output (map.ply)")
    S = np.diag([scale, scale, scale, 1.0])
    pts = np.asarray(points_world, dtype=np.float64) * scale
    centres = gravity.camera_centres(cam_from_world) * scale
    try:
        up_cams = gravity.up_from_cameras(cam_from_world)
    except ValueError as exc:
        raise InputError(f"cannot estimate the up direction: {exc}", fix="check cam_from_world.npz") from None
    try:
        fit = gravity.fit_floor(pts, up_cams, centres, conf)
    except ValueError as exc:
        raise InputError(str(exc), fix="lower floorplan.min_floor_points or set floorplan.require_floor=false") \
            from None
    if fit.floor_source != "ransac":
        warnings.append("no floor plane found: floor placed at the 1st percentile of point heights")
    T0 = gravity.floor_from_world_transform(fit.floor)
    thinned = transform_points(T0, gravity.thin(pts, conf.ransac_voxel_m))
    walls = extract_walls(thinned, conf, fit.ceiling_height_m)
    yaw = 0.0
    if conf.align_to_walls and walls:
        yaw = dominant_yaw(walls)
    Ty = gravity.yaw_transform(-yaw)
    T = Ty @ T0
    T2 = np.eye(3)
    T2[:2, :2] = Ty[:2, :2]
    walls = [w.transformed(T2) for w in walls]
    if not walls:
        warnings.append("no walls found")
    pf = transform_points(T, pts)
    try:
        grid = Grid.around(pf[:, :2], conf.resolution_m)
    except ValueError as exc:
        raise InputError(f"{exc}: the map is too large for this resolution",
                         fix="raise floorplan.resolution_m or clean the map") from None
    occ = occupancy_grid(pf, grid, conf, fit.ceiling_height_m)
    # cameras in the floor frame: cam_from_floor = cam_from_scaled_world · (T)⁻¹, the scale acting on t only
    cams_scaled = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 4, 4).copy()
    cams_scaled[:, :3, 3] *= scale
    cam_from_floor = cams_scaled @ invert(T)
    visible = None
    if conf.carve_free_space:
        visible = visible_space(transform_points(T, gravity.thin(pts, conf.ransac_voxel_m)), cam_from_floor, grid,
                                hfov_deg or conf.camera_hfov_deg, conf)
    rooms = extract_rooms(occ, walls, conf, visible)
    if not rooms:
        warnings.append("no rooms found (no enclosed free space)")
    floor_from_world = T @ S
    footprints, skipped = [], []
    for rec, opts in progress(objects or [], desc="footprints", total=len(objects or [])):
        fp = object_footprint(rec, transform_points(floor_from_world, opts), conf) if len(opts) else None
        if fp is None:
            skipped.append(rec.get("id"))
        else:
            footprints.append(fp)
    cam_xy = transform_points(T, centres)[:, :2]
    plan = Floorplan(floor_from_world=floor_from_world, rooms=rooms, walls=walls, objects=footprints,
                     camera_path=cam_xy, up_world=fit.up, floor_plane_world=fit.floor.to_list(),
                     floor_source=fit.floor_source, ceiling_height_m=fit.ceiling_height_m,
                     resolution_m=conf.resolution_m, warnings=warnings)
    info = {"map_points": int(len(pts)), "floor_source": fit.floor_source, "floor_inliers": fit.floor.inliers,
            "ceiling_found": fit.ceiling is not None, "ceiling_height_m": fit.ceiling_height_m,
            "up_refine_angle_deg": fit.refine_angle_deg, "yaw_to_walls_deg": float(np.degrees(yaw)),
            "map_scale": scale, "num_rooms": len(rooms), "room_areas_m2": [round(r.area, 3) for r in rooms],
            "num_walls": len(walls), "wall_length_m": float(sum(w.length for w in walls)),
            "num_objects": len(footprints), "objects_skipped": skipped,
            "free_area_m2": float((occ.state == 1).sum() * conf.resolution_m ** 2),
            "visible_area_m2": None if visible is None else float(visible.sum() * conf.resolution_m ** 2),
            "hfov_deg": hfov_deg or conf.camera_hfov_deg, "warnings": warnings}
    return plan, occ, info


def run(scene: SceneSpec | None, geometry_dir: str | Path, semantics_dir: str | Path | None, out: str | Path,
        conf: FloorplanConfig = FloorplanConfig()) -> Path:
    """Run the floorplan stage; returns ``out``."""
    from gasmap.floorplan.evaluate import evaluate, read_gt_floorplan, read_gt_objects
    from gasmap.io import read_alignment
    from gasmap.floorplan.render import render

    t0 = time.perf_counter()
    geometry_dir, out = Path(geometry_dir), Path(out)
    map_path = geometry_dir / "map.ply"
    points = read_points(map_path, conf.map_conf_percentile)
    if len(points) == 0:
        raise InputError("the map has no points", map_path, fix="check the geometry stage")
    cams = read_cameras(geometry_dir)
    align_path = geometry_dir / "alignment.json"
    gt_from_world, align_kind = (read_alignment(align_path) if align_path.is_file() else (None, "none"))
    scale = 1.0
    if gt_from_world is not None and conf.scale_from_alignment:
        scale = float(np.cbrt(np.linalg.det(gt_from_world[:3, :3])))
        if not scale > 0:
            raise InputError("gt_from_world has a non-positive determinant", align_path)
    objects = []
    if semantics_dir is not None:
        semantics_dir = Path(semantics_dir)
        for rec in read_objects(semantics_dir):
            objects.append((rec, read_points(semantics_dir / rec["points_file"])))
    plan, occ, info = build_floorplan(points, cams, conf, objects, scale, camera_hfov(geometry_dir))
    log.info("floorplan: %d rooms, %d walls (%.1f m), %d objects", info["num_rooms"], info["num_walls"],
             info["wall_length_m"], info["num_objects"])
    metrics = {**info, "alignment": align_kind, "config": to_dict(conf)}
    gt_plan_path, gt_obj_path = gt_paths(scene)
    if gt_plan_path is not None:
        if gt_from_world is None:
            gt_from_world = np.eye(4)
            metrics["alignment"] = "identity (no geometry/alignment.json: the map is assumed to be in the GT frame)"
            log.warning("floorplan eval: %s", metrics["alignment"])
        ev = evaluate(plan, read_gt_floorplan(gt_plan_path),
                      read_gt_objects(gt_obj_path) if gt_obj_path else None, gt_from_world, conf)
        metrics.update(ev)
        metrics["gt_floorplan"] = str(gt_plan_path)
        log.info("floorplan eval: room IoU %s, wall P/R %s/%s, object footprint IoU %s",
                 _fmt(ev.get("room_iou")), _fmt(ev.get("wall_precision")), _fmt(ev.get("wall_recall")),
                 _fmt(ev.get("object_footprint_iou_mean")))
    with staged_dir(out) as tmp:
        write_floorplan(tmp / "floorplan.json", plan)
        np.savez_compressed(tmp / "occupancy.npz", state=occ.state, origin=np.array(occ.grid.origin),
                            resolution_m=occ.grid.res)
        render(plan, occ, tmp / "floorplan.png", tmp / "floorplan.svg", title=scene.scene if scene else "")
        metrics["runtime_s"] = time.perf_counter() - t0
        write_json(tmp / "metrics.json", metrics)
    return out


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def main(argv: Sequence[str] | None = None) -> int:
    args, conf = stage_args(argv, "gasmap floorplan", __doc__, "floorplan",
                            {"--geometry": "geometry stage output folder",
                             "--semantics": "semantics stage output folder; omit it for a plan without objects "
                                            "(optional)"}, scene_required=False)
    scene = SceneSpec.from_json(args.scene) if args.scene else None
    run(scene, args.geometry, args.semantics, args.output, conf)
    return 0
