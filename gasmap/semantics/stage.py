"""The semantics stage: keyframes -> 2D detections -> box-prompted masks -> world points -> fused 3D
instances (GAS), plus evaluation against synthetic ground truth.

``python -m gasmap.semantics --scene SCENE_JSON --geometry GEOMETRY_DIR -o OUT --conf SEMANTICS_JSON``

Outputs (``OUT/``): ``objects.json``, ``instances.ply`` (points coloured by instance),
``objects/obj_NNNN.ply``, ``overlays/kf_NNNNNN.png``, ``metrics.json``.

The "up" direction: the GT floorplan's ``up`` (brought into the map frame with
``geometry/alignment.json``) when the scene has one, else the mean of the keyframe cameras' −y axes
(:func:`gasmap.semantics.boxes.estimate_up`).

Depth (``semantics.depth_source``): for an RGB-D scene the masks are lifted with the sequence's own
depth, checked against the keyframe's (same size, same scale), with the keyframe's pose: the keyframe
depth has lost ``geometry.conf_percentile`` of its pixels to the fusion's confidence filter, oblique
surfaces such as table tops first, and a box whose object lost its depth is segmented as whatever lies
behind it (synthetic seed 23 through the workflow: P/R@0.25 0.45/0.50 -> 0.80/0.80).

Per keyframe, observations are fused largest first, and one that would land on an instance (of any
class) this keyframe already observed is skipped (logged): an object is detected once per frame, so it
is an occluder's pixels segmented in an occluded neighbour's box.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np

from gasmap.core.transforms import invert_sim3
from gasmap.errors import ConfigError, InputError
from gasmap.io import atomic_path, list_keyframes, read_json, read_keyframe, staged_dir, write_json, write_ply
from gasmap.progress import progress
from gasmap.scenes import SceneSpec
from gasmap.semantics.boxes import estimate_up, extend_to_floor, gravity_box, plane_basis
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.detectors import get_detector, resolve_detector_name
from gasmap.semantics.floor import estimate_floor, sample_points
from gasmap.semantics.fusion import InstanceMap, Observation
from gasmap.semantics.labels import keep_class
from gasmap.semantics.lift import lift_mask
from gasmap.semantics.overlays import instance_color, write_overlay
from gasmap.semantics.segmenters import box_pixels, depth_edges, get_segmenter
from gasmap.semantics.support import DepthView, supported_by_evidence

log = logging.getLogger(__name__)


def select_keyframes(frame_indices: Sequence[int], frame_step: int) -> list[int]:
    """Positions of the keyframes to process: the first, then each one at least ``frame_step`` frames
    after the last one taken (GAS processes every 10th frame; keyframes may already be sparser)."""
    chosen, last = [], None
    for pos, fi in enumerate(frame_indices):
        if last is None or fi - last >= frame_step:
            chosen.append(pos)
            last = fi
    return chosen


def _gt_paths(scene: SceneSpec | None) -> tuple[Path | None, Path | None]:
    if scene is None:
        return None, None
    gt = Path(scene.path) / "gt"
    objs, plan = gt / "objects.json", gt / "floorplan.json"
    return (objs if objs.is_file() else None), (plan if plan.is_file() else None)


def _open_sequence(scene: SceneSpec | None, needed: bool):
    if scene is None:
        if needed:
            raise ConfigError("semantics: detector auto/gt needs --scene")
        return None
    try:
        return scene.open()
    except (ImportError, InputError) as exc:
        if needed:
            raise
        log.warning("cannot open scene %s (%s); continuing without it", scene.path, exc)
        return None


class _LastFrame:
    """A sequence that keeps its last decoded frame: the ``gt`` detector (masks) and the sensor depth read
    the same keyframe's frame, which is then decoded once.  Everything else is the sequence's own."""

    def __init__(self, sequence):
        self._sequence = sequence
        self._last: tuple[int, object] | None = None

    def __getitem__(self, index: int):
        if self._last is None or self._last[0] != index:
            self._last = (index, self._sequence[index])
        return self._last[1]

    def __len__(self) -> int:
        return len(self._sequence)

    def __getattr__(self, name: str):
        return getattr(self._sequence, name)


def _use_sensor_depth(depth_source: str, scene: SceneSpec | None, sequence) -> bool:
    """Whether masks are lifted with the sequence's own depth (see ``semantics.depth_source``)."""
    if depth_source == "keyframe":
        return False
    has = sequence is not None and sequence.has_depth
    if depth_source == "sensor":
        if not has:
            raise ConfigError("semantics.depth_source=sensor needs a sequence with depth "
                              "(use depth_source=keyframe or auto)")
        return True
    return has and (scene is None or scene.modality == "rgbd")


def sensor_depth(sequence, kf, max_rel_diff: float = 0.01) -> tuple[np.ndarray | None, str]:
    """The sensor depth (H×W metres) of keyframe ``kf``'s frame, or ``(None, reason)`` when it cannot
    stand in for the keyframe's depth: another size, or a scale that disagrees with the keyframe's own
    (median relative difference over pixels valid in both above ``max_rel_diff``)."""
    frame = sequence[kf.frame_index]
    d = frame.depth_m
    if d is None:
        return None, "the frame has no sensor depth"
    d = np.asarray(d, np.float32)
    if d.shape != kf.depth_m.shape:
        return None, f"sensor depth {d.shape} and keyframe depth {kf.depth_m.shape} differ in size"
    both = (d > 0) & (kf.depth_m > 0) & np.isfinite(d) & np.isfinite(kf.depth_m)
    if both.sum() < 100:
        return None, "too few pixels valid in both sensor and keyframe depth to check the scale"
    rel = float(np.median(np.abs(d[both] - kf.depth_m[both]) / kf.depth_m[both]))
    if rel > max_rel_diff:
        return None, f"sensor depth differs from the keyframe depth by {100 * rel:.1f}% (median)"
    return np.where(np.isfinite(d), d, 0.0).astype(np.float32), ""


def run(scene: SceneSpec | None, geometry_dir: str | Path, out: str | Path,
        conf: SemanticsConfig = SemanticsConfig(), sequence=None) -> Path:
    """Run the semantics stage on ``geometry_dir/keyframes``; returns ``out``.

    ``scene``: the scene (for ``gt``/``auto`` detection, GT objects and the GT up axis); ``sequence``:
    an already opened sequence (tests), else opened from ``scene`` when needed.
    """
    geometry_dir, out = Path(geometry_dir), Path(out)
    kf_paths = list_keyframes(geometry_dir / "keyframes")
    if not kf_paths:
        raise InputError("no keyframes (kf_*.npz)", geometry_dir / "keyframes", fix="re-run the geometry stage")
    t_start = time.perf_counter()
    needs_seq = conf.detector in ("gt", "auto") or conf.depth_source != "keyframe"
    if sequence is None and needs_seq:
        sequence = _open_sequence(scene, conf.detector == "gt" or conf.depth_source == "sensor")
    if sequence is not None:
        sequence = _LastFrame(sequence)
    use_sensor = _use_sensor_depth(conf.depth_source, scene, sequence)
    det_name = resolve_detector_name(conf.detector, sequence)
    detector = get_detector(det_name, conf, sequence)
    segmenter = get_segmenter(conf.segmenter, conf)
    log.info("semantics: detector %s, segmenter %s, %d keyframes", det_name, conf.segmenter, len(kf_paths))

    # keyframe metadata first (poses for "up", frame indices for selection) — cheap, one pass
    metas, samples = [], []
    sample_every = max(1, len(kf_paths) // 20)
    for k, p in enumerate(kf_paths):
        kf = read_keyframe(p)
        metas.append((p, kf.frame_index, kf.world_from_cam))
        if conf.floor and k % sample_every == 0:
            samples.append(sample_points(kf.depth_m, kf.K, kf.world_from_cam, max_depth_m=conf.max_depth_m))
    chosen = select_keyframes([m[1] for m in metas], conf.frame_step)

    gt_objects_path, gt_plan_path = _gt_paths(scene)
    align_path = geometry_dir / "alignment.json"
    gt_from_world = None
    alignment_note = "none"
    if align_path.is_file():
        from gasmap.io import read_alignment
        gt_from_world, kind = read_alignment(align_path)
        alignment_note = f"{align_path} ({kind})"
    if gt_from_world is None and (gt_objects_path or gt_plan_path):
        gt_from_world = np.eye(4)
        alignment_note = "identity (no geometry/alignment.json: the map is assumed to be in the GT frame)"
        log.warning("semantics: %s", alignment_note)
    up_source = "cameras (mean of -y axes)"
    if gt_plan_path is not None:
        plan = read_json(gt_plan_path)
        up_gt = np.asarray(plan.get("up", [0, 0, 1]), dtype=np.float64)
        world_from_gt = invert_sim3(gt_from_world)
        up = world_from_gt[:3, :3] @ up_gt
        up /= np.linalg.norm(up)
        up_source = f"{gt_plan_path} via alignment"
    else:
        up = estimate_up(np.stack([m[2] for m in metas]))
    cam_centres = np.stack([m[2][:3, 3] for m in metas])
    floor = estimate_floor(samples, up, cam_centres) if conf.floor else None
    if floor is not None and gt_plan_path is None:
        up = floor.up
        up_source = "floor plane (RANSAC), seeded by the cameras' mean -y axis"
    log.info("semantics: up = %s (%s)", np.round(up, 3).tolist(), up_source)
    floor_tol = floor.tolerance(conf.floor_tol_m, conf.floor_tol_sigmas, conf.floor_tol_min_m) \
        if floor is not None else None

    imap = InstanceMap(conf.voxel_size_m, conf.merge_criterion,
                       conf.merge_iou if conf.merge_criterion == "iou" else conf.merge_overlap,
                       conf.merge_contact_voxels)
    skipped: Counter = Counter()
    depth_notes: Counter = Counter()
    t_det = t_seg = t_lift = t_fuse = 0.0
    n_det = n_obs = n_frames_nodet = 0
    per_frame = []
    views: list[DepthView] = []     # the processed keyframes' depth, for the support evidence
    with staged_dir(out) as tmp:
        overlays_written = 0
        for pos in progress(chosen, desc="semantics", total=len(chosen)):
            kf = read_keyframe(metas[pos][0])
            if kf.depth_m.shape != kf.color.shape[:2]:
                raise InputError(f"depth {kf.depth_m.shape} and colour {kf.color.shape[:2]} differ in size",
                                 metas[pos][0], fix="re-run the geometry stage")
            if use_sensor:
                depth, note = sensor_depth(sequence, kf)
                if depth is None:
                    depth_notes[note] += 1
                    log.info("keyframe %d: keyframe depth kept: %s", kf.kf, note)
                else:
                    kf.depth_m = depth
                    depth_notes["sensor"] += 1
            if conf.support_evidence_classes:
                views.append(DepthView.from_keyframe(kf.depth_m, kf.K, kf.cam_from_world))
            t0 = time.perf_counter()
            dets = detector.detect(kf.color, kf.frame_index)
            t1 = time.perf_counter()
            t_det += t1 - t0
            if not dets:
                n_frames_nodet += 1
                log.info("keyframe %d (frame %d): no detections, skipped", kf.kf, kf.frame_index)
                per_frame.append({"kf": kf.kf, "frame_index": kf.frame_index, "detections": 0})
                continue
            n_det += len(dets)
            world_from_cam = kf.world_from_cam
            floor_px = floor.pixel_mask(kf.depth_m, kf.K, world_from_cam, floor_tol) \
                if floor is not None else None
            masks = segmenter.segment(kf.color, kf.depth_m, dets, floor_px)
            t2 = time.perf_counter()
            t_seg += t2 - t1
            edges = depth_edges(kf.depth_m, conf.depth_edge_rel)
            labels = [""] * len(dets)
            lifted = []
            for k, (det, mask) in enumerate(zip(dets, masks)):
                t3 = time.perf_counter()
                if floor_px is not None:
                    mask = mask & ~floor_px
                x0, y0, x1, y1 = box_pixels(det.box_xyxy, mask.shape[1], mask.shape[0])
                box_area = max(1, (x1 - x0) * (y1 - y0))
                if mask.sum() < conf.min_mask_fraction * box_area:
                    pts, reason = np.zeros((0, 3)), "mask covers too little of its box (occluded)"
                else:
                    pts, reason = lift_mask(mask, kf.depth_m, kf.K, world_from_cam, conf, edges, up)
                t_lift += time.perf_counter() - t3
                if reason:
                    skipped["too few 3D points" if reason.startswith("only") else reason] += 1
                    log.info("keyframe %d: %s %.2f skipped: %s", kf.kf, det.class_name, det.score, reason)
                    labels[k] = f"{det.class_name} {det.score:.2f} (skipped)"
                else:
                    lifted.append((k, det, pts))
            # largest observation first: one object is detected once per frame, so a second observation
            # of this frame landing on an instance this frame already observed is an occluder's pixels
            # segmented in an occluded neighbour's box (a plant behind a plant, a chair behind a table),
            # not a view of that instance.  (The segmenter gives nearer boxes their pixels first, so a
            # cup on a table keeps its pixels and does not land on the table.)
            order = sorted(lifted, key=lambda t: -len(t[2]))
            t4 = time.perf_counter()
            fused = imap.add_frame([Observation(pts, det.class_name, det.coco_id, det.score, kf.kf)
                                    for _, det, pts in order], exclusive=True)
            t_fuse += time.perf_counter() - t4
            for (k, det, _), res in zip(order, fused):
                if res.instance_id is None:
                    reason = "lands on an instance already observed in this keyframe"
                    skipped[reason] += 1
                    log.info("keyframe %d: %s %.2f skipped: %s (#%d)", kf.kf, det.class_name, det.score, reason,
                             res.duplicate_of)
                    labels[k] = f"{det.class_name} {det.score:.2f} (duplicate)"
                else:
                    n_obs += 1
                    labels[k] = f"{det.class_name} {det.score:.2f} -> #{res.instance_id}"
            per_frame.append({"kf": kf.kf, "frame_index": kf.frame_index, "detections": len(dets)})
            if overlays_written < conf.overlays:
                write_overlay(tmp / "overlays" / f"kf_{kf.kf:06d}.png", kf.color, dets, masks, labels)
                overlays_written += 1

        t5 = time.perf_counter()
        online_instances = len(imap.instances)
        final_merges = imap.merge_oversplit() if conf.final_merge else 0
        pruned = imap.prune(conf.min_observations)
        t_fuse += time.perf_counter() - t5
        floor_h = None
        if floor is not None and float(floor.up @ up) > np.cos(np.radians(5)):
            floor_h = floor.height_m * float(floor.up @ up)
        supported, evidence = floor_supported(imap.instances, up, floor_h, conf, views)
        objects = _write_objects(tmp, imap, up, det_name, conf, supported, floor_h, evidence)

        metrics = {
            "detector": det_name, "segmenter": conf.segmenter, "merge_criterion": conf.merge_criterion,
            "merge_threshold": imap.threshold, "voxel_size_m": conf.voxel_size_m,
            "keyframes_total": len(kf_paths), "keyframes_processed": len(chosen),
            "keyframes_without_detections": n_frames_nodet, "detections": n_det,
            "observations_fused": n_obs, "observations_skipped": dict(skipped),
            "depth_source": "sensor" if use_sensor else "keyframe", "depth_per_keyframe": dict(depth_notes),
            "instances_before_final_pass": online_instances, "final_pass_merges": final_merges, "instances_pruned": pruned,
            "num_instances": len(objects), "instances_per_class": dict(Counter(o["class"] for o in objects)),
            "up": up, "up_source": up_source,
            "floor_height_m": floor.height_m if floor is not None else None,
            "floor_noise_m": floor.noise_m if floor is not None else None, "floor_tol_m": floor_tol,
            "detector_ms_per_frame": 1000 * t_det / max(1, len(chosen)),
            "segmenter_ms_per_object": 1000 * t_seg / max(1, n_det),
            "lift_ms_per_object": 1000 * t_lift / max(1, n_det),
            "fusion_ms_per_frame": 1000 * t_fuse / max(1, len(chosen)),
            "runtime_s": time.perf_counter() - t_start,
            "frames": per_frame,
        }
        if gt_objects_path is not None:
            from gasmap.semantics.evaluate import evaluate, read_gt_objects
            gt = read_gt_objects(gt_objects_path)
            up_gt = np.asarray(read_json(gt_plan_path).get("up", [0, 0, 1]), np.float64) if gt_plan_path \
                else np.array([0.0, 0.0, 1.0])
            plan = read_json(gt_plan_path) if gt_plan_path else {}
            floor_gt = float(plan.get("floor_height", 0.0))
            pts_list, cls_list = [i.points for i in imap.instances], [i.class_name for i in imap.instances]
            ev = evaluate(pts_list, cls_list, gt, gt_from_world, up_gt, supported, floor_gt)
            raw_ev = evaluate(pts_list, cls_list, read_gt_objects(gt_objects_path), gt_from_world, up_gt)
            ev["points_only"] = {k: raw_ev[k] for k in ("precision_iou25", "recall_iou25", "precision_iou50",
                                                          "recall_iou50", "duplicates", "merges")}
            ev["gt_objects"] = str(gt_objects_path)
            ev["alignment"] = alignment_note
            metrics["eval"] = ev
            for key in ("precision_iou25", "recall_iou25", "precision_iou50", "recall_iou50",
                        "duplicates", "merges"):
                metrics[key] = ev[key]
            log.info("semantics eval: P/R@0.25 %.3f/%.3f, P/R@0.5 %.3f/%.3f, duplicates %d, merges %d",
                     ev["precision_iou25"], ev["recall_iou25"], ev["precision_iou50"], ev["recall_iou50"],
                     ev["duplicates"], ev["merges"])
        write_json(tmp / "metrics.json", metrics)
    log.info("semantics: %d instances from %d observations (%d keyframes) -> %s",
             len(objects), n_obs, len(chosen), out)
    return out


def floor_supported(instances: list, up: np.ndarray, floor_h: float | None, conf: SemanticsConfig,
                    views: list[DepthView] | None = None, rest_tol_m: float = 0.1,
                    rest_overlap: float = 0.3) -> tuple[list[bool], list[dict | None]]:
    """Per instance: whether its box is extended down to the floor (``floor_h`` along ``up``), and the
    free-space evidence that decided it (None where none was needed).

    A ``floor_supported_classes`` instance whose lowest point is less than ``floor_support_gap_m`` above
    the floor, unless it rests on another instance: one whose top lies within ``rest_tol_m`` of its
    bottom under at least ``rest_overlap`` of its footprint (a plant on a table keeps its own bottom).
    A ``support_evidence_classes`` instance (a TV: on a stand or on the wall) likewise, and only when
    ``views`` (the keyframes' depth) do not show the column under it as free space
    (:func:`gasmap.semantics.support.supported_by_evidence`).
    """
    from shapely.geometry import MultiPoint
    evidence: list[dict | None] = [None] * len(instances)
    if floor_h is None or (conf.floor_supported_classes == () and conf.support_evidence_classes == ()):
        return [False] * len(instances), evidence
    e1, e2 = plane_basis(up)
    hulls, lo, hi = [], [], []
    for inst in instances:
        h = inst.points @ up
        lo.append(float(h.min()))
        hi.append(float(h.max()))
        hulls.append(MultiPoint(np.stack([inst.points @ e1, inst.points @ e2], 1)).convex_hull)
    out = []
    for k, inst in enumerate(instances):
        prior = keep_class(inst.class_name, conf.floor_supported_classes)
        by_evidence = not prior and bool(conf.support_evidence_classes) and views is not None and \
            keep_class(inst.class_name, conf.support_evidence_classes)
        ok = (prior or by_evidence) and lo[k] - floor_h < conf.floor_support_gap_m
        if ok and hulls[k].area > 0:
            for j in range(len(instances)):
                if j != k and abs(hi[j] - lo[k]) <= rest_tol_m and \
                        hulls[k].intersection(hulls[j]).area >= rest_overlap * hulls[k].area:
                    ok = False
                    break
        if ok and by_evidence:
            ok, evidence[k] = supported_by_evidence(inst.points, up, floor_h, views, conf.voxel_size_m)
        out.append(bool(ok))
    return out, evidence


def _write_objects(tmp: Path, imap: InstanceMap, up: np.ndarray, det_name: str, conf: SemanticsConfig,
                   supported: list[bool], floor_h: float | None, evidence: list[dict | None]) -> list:
    e1, e2 = plane_basis(up)
    objects, all_pts, all_col = [], [], []
    for k, inst in enumerate(imap.instances):
        raw = gravity_box(inst.points, up)
        b = extend_to_floor(raw, floor_h, up) if supported[k] else raw
        rel = f"objects/obj_{k:04d}.ply"
        col = np.tile(instance_color(k), (len(inst.points), 1))
        write_ply(tmp / rel, inst.points, col)
        all_pts.append(inst.points)
        all_col.append(col)
        objects.append({
            "id": k, "class": inst.class_name, "coco_id": inst.coco_id, "score": inst.score,
            "observations": inst.observations, "num_points": int(len(inst.points)), "voxels": int(len(inst.keys)),
            "aabb": {"min": b["aabb_min"], "max": b["aabb_max"]},
            "obb": {"center": b["center"], "extent": b["extent"], "R": b["R"]},
            "footprint": b["footprint"], "height_range": b["height_range"], "points_file": rel,
            "floor_supported": bool(supported[k]), "points_height_range": raw["height_range"],
            "support_evidence": evidence[k],
            "class_votes": {c: round(s, 4) for c, s in sorted(inst.class_scores.items(), key=lambda t: -t[1])},
        })
    if all_pts:
        write_ply(tmp / "instances.ply", np.concatenate(all_pts), np.concatenate(all_col))
    else:
        write_ply(tmp / "instances.ply", np.zeros((0, 3)), np.zeros((0, 3)))
    write_json(tmp / "objects.json", {
        "objects": objects, "up": up, "footprint_basis": [e1, e2],
        "footprint_note": "footprint and obb are gravity-aligned; footprint = [p·e1, p·e2] with footprint_basis",
        "voxel_size_m": conf.voxel_size_m, "detector": det_name, "segmenter": conf.segmenter,
    })
    return objects


def main(argv: Sequence[str] | None = None) -> int:
    from gasmap.cli import stage_args
    args, conf = stage_args(argv, "gasmap semantics", __doc__, "semantics",
                            {"--geometry": "geometry stage output folder"})
    run(SceneSpec.from_json(args.scene), args.geometry, args.output, conf)
    return 0
