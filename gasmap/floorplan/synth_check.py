"""Check the floorplan stage alone on a synthetic scene: oracle geometry and semantics from its GT.

    python -m gasmap.floorplan.synth_check SCENE_DIR -o OUT [--stride 3] [--tilt-deg 8] [--depth-noise-m 0.01]

Builds what the geometry and semantics stages would hand over, from the scene's ground truth: the
GT depth of every ``stride``-th frame back-projected with the GT poses (``gasmap.core.camera.backproject``),
voxel-deduplicated (Open3D) into ``OUT/geometry/map.ply``; ``cam_from_world.npz``; one PLY per GT
instance from the GT instance masks (eroded by 2 px so that mask edges do not bleed onto the wall)
into ``OUT/semantics/``.  With ``--tilt-deg`` the whole world is rotated by that angle about a random
horizontal axis, turned by a random yaw and shifted, and ``alignment.json`` holds ``gt_from_world``,
so gravity alignment and the evaluation's frame change are exercised.  Then the floorplan stage runs
into ``OUT/floorplan`` (metrics against the scene's GT) and the headline numbers are printed.

This measures the floorplan stage with perfect inputs (an upper bound for the full pipeline); the full
pipeline's numbers come from the workflow's own ``results/{scene}/floorplan/metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from gasmap.core.camera import backproject
from gasmap.core.transforms import invert, make_T, transform_points
from gasmap.errors import InputError
from gasmap.floorplan.config import FloorplanConfig
from gasmap.io import read_json, write_json
from gasmap.progress import progress
from gasmap.scenes import SceneSpec

log = logging.getLogger(__name__)


def _write_ply(path: Path, pts: np.ndarray) -> None:
    import open3d as o3d
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(pts, np.float32).reshape(-1, 3)))
    pc.point["confidence"] = o3d.core.Tensor(np.ones((len(pts), 1), np.float32))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.t.io.write_point_cloud(str(path), pc):
        raise OSError(f"cannot write {path}")


def _voxel(pts: np.ndarray, voxel_m: float) -> np.ndarray:
    from gasmap.floorplan.gravity import thin
    return thin(pts, voxel_m) if len(pts) else pts


def build_oracle_inputs(scene_dir: Path, out: Path, stride: int = 3, tilt_deg: float = 0.0,
                        depth_noise_m: float = 0.0, seed: int = 0, map_voxel_m: float = 0.02) -> tuple[Path, Path]:
    """Write ``out/geometry`` and ``out/semantics`` from the GT of ``scene_dir``; returns both folders."""
    from scipy import ndimage
    from scipy.spatial.transform import Rotation

    from gasmap.datasets import open_sequence
    seq = open_sequence(scene_dir, "replica")
    if not seq.has_depth or not seq.has_gt_poses or not seq.has_masks:
        raise InputError("needs depth, GT poses and gt/masks", scene_dir, fix="use a `gasmap synth` scene")
    gt_objects = read_json(scene_dir / "gt" / "objects.json")
    by_id = {int(o["id"]): o for o in gt_objects.get("objects", [])}
    rng = np.random.default_rng(seed)
    if tilt_deg > 0:
        axis = np.r_[rng.normal(size=2), 0.0]
        R = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix() @ \
            Rotation.from_rotvec(np.radians(tilt_deg) * axis / np.linalg.norm(axis)).as_matrix()
        world_from_gt = make_T(R, rng.uniform(-2, 2, 3))
    else:
        world_from_gt = np.eye(4)
    K = seq.intrinsics.K
    chunks, obj_chunks, cams = [], {}, []
    for k in progress(range(0, len(seq), stride), desc="oracle"):
        f = seq[k]
        depth = f.depth_m.astype(np.float32)
        if depth_noise_m > 0:
            depth = np.where(depth > 0, depth + rng.normal(0, depth_noise_m, depth.shape).astype(np.float32), 0)
        world_from_cam = world_from_gt @ f.world_from_cam
        cams.append(invert(world_from_cam))
        pts, pix = backproject(depth, K, stride=2)
        chunks.append(transform_points(world_from_cam, pts))
        inst = f.instance_mask.reshape(-1)
        for oid in np.unique(inst):
            if oid == 0 or int(oid) not in by_id:
                continue
            m = ndimage.binary_erosion(f.instance_mask == oid, iterations=2)
            p, _ = backproject(depth, K, mask=m)
            if len(p):
                obj_chunks.setdefault(int(oid), []).append(transform_points(world_from_cam, p))
    geo, sem = out / "geometry", out / "semantics"
    geo.mkdir(parents=True, exist_ok=True)
    _write_ply(geo / "map.ply", _voxel(np.concatenate(chunks), map_voxel_m))
    np.savez(geo / "cam_from_world.npz", cam_from_world=np.array(cams),
             timestamps=np.arange(len(cams), dtype=float), frame_index=np.arange(0, len(seq), stride))
    write_json(geo / "alignment.json", {"gt_from_world_se3": invert(world_from_gt), "metric": True,
                                        "note": "oracle inputs from GT (gasmap.floorplan.synth_check)"})
    records = []
    for k, (oid, parts) in enumerate(sorted(obj_chunks.items())):
        rel = f"objects/obj_{k:04d}.ply"
        _write_ply(sem / rel, _voxel(np.concatenate(parts), 0.01))
        o = by_id[oid]
        records.append({"id": k, "gt_id": oid, "class": o.get("class"), "coco_id": o.get("coco_id"), "score": 1.0,
                        "points_file": rel})
    write_json(sem / "objects.json", {"objects": records, "note": "oracle instances from GT masks"})
    return geo, sem


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gasmap.floorplan.synth_check", description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path, help="a `gasmap synth` scene folder")
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--stride", type=int, default=3, help="use every N-th frame")
    parser.add_argument("--tilt-deg", type=float, default=0.0, help="tilt the world by this much (random axis)")
    parser.add_argument("--depth-noise-m", type=float, default=0.0, help="Gaussian depth noise (std, metres)")
    parser.add_argument("--seed", type=int, default=0)
    from gasmap.cli import add_conf_argument, conf_from_args
    add_conf_argument(parser, "floorplan")
    args = parser.parse_args(argv)
    conf: FloorplanConfig = conf_from_args(args, "floorplan")
    from gasmap.floorplan.stage import run
    geo, sem = build_oracle_inputs(args.scene, args.out, args.stride, args.tilt_deg, args.depth_noise_m, args.seed)
    run(SceneSpec(args.scene.name, str(args.scene)), geo, sem, args.out / "floorplan", conf)
    m = read_json(args.out / "floorplan" / "metrics.json")
    keys = ("room_iou", "room_iou_matched_mean", "rooms_pred", "rooms_gt", "wall_precision", "wall_recall",
            "object_footprint_iou_mean", "object_footprint_iou_mean_all_gt", "object_footprint_recall",
            "up_error_deg", "floor_height_error_m")
    print(json.dumps({k: m.get(k) for k in keys}))
    return 0


if __name__ == "__main__":
    from gasmap.cli import entry
    entry(main, prog="gasmap floorplan.synth_check")
