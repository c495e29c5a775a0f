"""Evaluate a floorplan against synthetic ground truth (``<scene>/gt/floorplan.json``, ``gt/objects.json``).

The predicted plan is brought into the GT frame with ``gt_from_floor = gt_from_world · floor_from_world⁻¹``
(``gt_from_world`` from ``geometry/alignment.json``, SE(3) or Sim(3)); the GT floor frame is z up at
z = ``floor_height``, so a predicted floor point (x, y, 0) maps to GT (x', y', ·) and its 2D position is
(x', y').  Metrics (all in ``floorplan/metrics.json``):

- ``room_iou``: IoU of the union of predicted rooms with the union of GT rooms;
  ``rooms[]``: per GT room, the predicted room matched one-to-one by IoU (Hungarian) and its IoU;
  ``room_iou_matched_mean``: their mean, an unmatched GT room counting 0.
- ``wall_precision`` / ``wall_recall`` / ``wall_f1``: length-weighted.  Both sets of segments are
  sampled every ``eval_sample_m``; a sample matches when a segment of the other set lies within
  ``eval_wall_dist_m`` and its direction within ``eval_wall_angle_deg``.
- ``object_footprint_iou_mean``: GT and predicted footprints of the same class (COCO id when both have
  one, else the canonical class name, synonyms merged: couch = sofa) matched one-to-one by polygon IoU
  (Hungarian, IoU > 0); mean IoU of the matched pairs.  ``object_footprint_iou_mean_all_gt`` counts
  unmatched GT objects as 0; ``object_footprint_recall`` = matched GT / GT.
- ``up_error_deg``, ``floor_height_error_m``: our gravity alignment against the GT floor.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from shapely.geometry import Polygon
from shapely.ops import unary_union

from gasmap.core.transforms import invert_sim3
from gasmap.errors import InputError
from gasmap.floorplan.plan import Floorplan
from gasmap.io import read_json
from gasmap.semantics.labels import canonical

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# readers

def _segment(w, where: str, path: Path) -> np.ndarray:
    if isinstance(w, dict):
        for a, b in (("start", "end"), ("p0", "p1"), ("a", "b")):
            if a in w and b in w:
                w = [w[a], w[b]]
                break
        else:
            w = w.get("segment", w.get("points"))
    try:
        seg = np.asarray(w, dtype=np.float64)
    except (ValueError, TypeError):
        seg = np.zeros(0)
    if seg.shape == (4,):
        seg = seg.reshape(2, 2)
    if seg.ndim != 2 or seg.shape[0] != 2 or seg.shape[1] not in (2, 3) or not np.all(np.isfinite(seg)):
        raise InputError(f"{where}: expected a segment [[x, y], [x, y]] (or start/end)", path)
    return seg[:, :2]


def _polygon(p, where: str, path: Path) -> Polygon:
    if isinstance(p, dict):
        p = p.get("polygon", p.get("footprint", p.get("points")))
    try:
        xy = np.asarray(p, dtype=np.float64)
    except (ValueError, TypeError):
        xy = np.zeros(0)
    if xy.ndim != 2 or xy.shape[1] not in (2, 3) or len(xy) < 3 or not np.all(np.isfinite(xy)):
        raise InputError(f"{where}: expected a polygon of at least 3 [x, y] points", path)
    poly = Polygon(xy[:, :2])
    return poly if poly.is_valid else poly.buffer(0)


def read_gt_floorplan(path: str | Path) -> dict:
    """GT floorplan: ``{"rooms": [Polygon], "walls": [2×2], "floor_height": float}`` (z-up GT only)."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise InputError("expected a JSON object with rooms and walls", path)
    up = np.asarray(data.get("up", [0, 0, 1]), dtype=np.float64)
    if isinstance(data.get("up"), str):
        up = {"z": [0, 0, 1], "+z": [0, 0, 1]}.get(data["up"].lower(), [np.nan] * 3)
        up = np.asarray(up, dtype=np.float64)
    if up.shape != (3,) or not np.all(np.isfinite(up)) or abs(up[2]) < 0.999 * np.linalg.norm(up):
        raise InputError(f"up axis {data.get('up')!r}: only z-up ground truth is supported", path)
    rooms = [_polygon(r, f"rooms[{i}]", path) for i, r in enumerate(data.get("rooms", []))]
    walls = [_segment(w, f"walls[{i}]", path) for i, w in enumerate(data.get("walls", []))]
    fh = data.get("floor_height", data.get("floor_z", 0.0))
    return {"rooms": rooms, "walls": walls, "floor_height": float(fh or 0.0)}


def read_gt_objects(path: str | Path) -> list[dict]:
    """GT objects with a floor footprint ``polygon`` (the file's ``footprint``, or from the oriented box):
    :func:`gasmap.semantics.evaluate.read_gt_objects` without requiring the box."""
    from gasmap.semantics.evaluate import read_gt_objects as read_objects
    return read_objects(path, require_box=False)


# ----------------------------------------------------------------------------------------------
# geometry helpers

def iou(a, b) -> float:
    """IoU of two shapely geometries (0 when both are empty)."""
    union = a.union(b).area
    return float(a.intersection(b).area / union) if union > 0 else 0.0


def match_polygons(pred: list, gt: list, allowed: np.ndarray | None = None) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """IoU matrix (P×G) and the one-to-one matching maximising total IoU (pairs with IoU > 0 only)."""
    M = np.zeros((len(pred), len(gt)))
    for i, p in enumerate(pred):
        for j, g in enumerate(gt):
            if (allowed is None or allowed[i, j]) and p.intersects(g):
                M[i, j] = iou(p, g)
    if M.size == 0:
        return M, []
    rows, cols = linear_sum_assignment(-M)
    return M, [(int(i), int(j)) for i, j in zip(rows, cols) if M[i, j] > 0]


def _sample_segment(seg: np.ndarray, step: float) -> np.ndarray:
    L = float(np.linalg.norm(seg[1] - seg[0]))
    n = max(int(np.ceil(L / step)), 1)
    t = (np.arange(n) + 0.5) / n
    return seg[0] + t[:, None] * (seg[1] - seg[0])


def _point_segment_dist(P: np.ndarray, seg: np.ndarray) -> np.ndarray:
    a, b = seg
    ab = b - a
    L2 = float(ab @ ab)
    t = np.zeros(len(P)) if L2 < 1e-18 else np.clip((P - a) @ ab / L2, 0, 1)
    return np.linalg.norm(P - (a + t[:, None] * ab), axis=1)


def matched_length(src: list[np.ndarray], dst: list[np.ndarray], dist_m: float, angle_deg: float,
                   step: float) -> tuple[float, float]:
    """(matched length, total length) of segments ``src`` against ``dst`` (2×2 arrays)."""
    total = matched = 0.0
    cos_tol = np.cos(np.radians(angle_deg))
    dirs = []
    for d in dst:
        v = d[1] - d[0]
        dirs.append(v / max(np.linalg.norm(v), 1e-12))
    for s in src:
        v = s[1] - s[0]
        L = float(np.linalg.norm(v))
        if L <= 0:
            continue
        u = v / L
        P = _sample_segment(s, step)
        ok = np.zeros(len(P), dtype=bool)
        for d, du in zip(dst, dirs):
            if abs(float(u @ du)) >= cos_tol:
                ok |= _point_segment_dist(P, d) <= dist_m
        total += L
        matched += L * ok.mean()
    return matched, total


def gt_from_floor(plan: Floorplan, gt_from_world: np.ndarray) -> np.ndarray:
    """4×4 (similarity) taking floor-frame points of ``plan`` into the GT frame."""
    return np.asarray(gt_from_world, dtype=np.float64) @ invert_sim3(plan.floor_from_world)


def _apply_2d(T: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Floor-frame (x, y) at z = 0 -> GT (x, y) through the 4×4 ``T``."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    P = np.c_[xy, np.zeros(len(xy))]
    return (P @ T[:3, :3].T + T[:3, 3])[:, :2]


def _map_poly(T: np.ndarray, poly: Polygon) -> Polygon:
    return Polygon(_apply_2d(T, np.asarray(poly.exterior.coords)))


# ----------------------------------------------------------------------------------------------

def evaluate(plan: Floorplan, gt_plan: dict, gt_objects: list[dict] | None, gt_from_world: np.ndarray, conf) -> dict:
    """Metrics of ``plan`` against GT (see the module docstring)."""
    T = gt_from_floor(plan, gt_from_world)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R = T[:3, :3] / s
    up_gt = R @ np.array([0.0, 0.0, 1.0])
    out: dict = {"up_error_deg": float(np.degrees(np.arccos(np.clip(up_gt[2], -1, 1)))),
                 "floor_scale_to_gt": s}
    pred_rooms = [_map_poly(T, p) for p in plan.rooms]
    # floor height error at the middle of the predicted rooms (the floor-frame origin without rooms)
    ref = np.array(unary_union(plan.rooms).centroid.coords[0]) if plan.rooms else np.zeros(2)
    z_floor = float((T[:3, :3] @ np.array([ref[0], ref[1], 0.0]) + T[:3, 3])[2])
    out["floor_height_error_m"] = float(abs(z_floor - gt_plan["floor_height"]))

    gt_rooms = gt_plan["rooms"]
    if gt_rooms:
        gu = unary_union(gt_rooms)
        pu = unary_union(pred_rooms) if pred_rooms else Polygon()
        out["room_iou"] = iou(pu, gu)
        M, pairs = match_polygons(pred_rooms, gt_rooms)
        per = [{"gt": j, "pred": None, "iou": 0.0, "gt_area_m2": round(float(g.area), 4)}
               for j, g in enumerate(gt_rooms)]
        for i, j in pairs:
            per[j].update(pred=i, iou=float(M[i, j]))
        out["rooms"] = per
        out["room_iou_matched_mean"] = float(np.mean([r["iou"] for r in per]))
    else:
        out["room_iou"] = None
        out["room_iou_matched_mean"] = None
    out["rooms_pred"] = len(pred_rooms)
    out["rooms_gt"] = len(gt_rooms)

    pred_walls = [_apply_2d(T, np.stack([w.start, w.end])) for w in plan.walls]
    gt_walls = gt_plan["walls"]
    if gt_walls:
        mp, tp = matched_length(pred_walls, gt_walls, conf.eval_wall_dist_m, conf.eval_wall_angle_deg,
                                conf.eval_sample_m)
        mg, tg = matched_length(gt_walls, pred_walls, conf.eval_wall_dist_m, conf.eval_wall_angle_deg,
                                conf.eval_sample_m)
        prec = mp / tp if tp > 0 else 0.0
        rec = mg / tg if tg > 0 else 0.0
        out.update(wall_precision=prec, wall_recall=rec,
                   wall_f1=2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0,
                   wall_length_pred_m=tp, wall_length_gt_m=tg)
    else:
        out.update(wall_precision=None, wall_recall=None, wall_f1=None)

    if gt_objects is not None:
        pred_objs = [_map_poly(T, o.polygon) for o in plan.objects]
        allowed = np.zeros((len(plan.objects), len(gt_objects)), dtype=bool)
        for i, o in enumerate(plan.objects):
            for j, g in enumerate(gt_objects):
                if o.coco_id and g["coco_id"]:
                    allowed[i, j] = int(o.coco_id) == int(g["coco_id"])
                else:
                    allowed[i, j] = canonical(o.cls) == g["class"]
        M, pairs = match_polygons(pred_objs, [g["polygon"] for g in gt_objects], allowed)
        ious = [float(M[i, j]) for i, j in pairs]
        out["object_footprint_iou_mean"] = float(np.mean(ious)) if ious else (0.0 if gt_objects else None)
        out["object_footprint_iou_mean_all_gt"] = (float(np.sum(ious) / len(gt_objects)) if gt_objects else None)
        out["object_footprint_recall"] = len(pairs) / len(gt_objects) if gt_objects else None
        out["object_footprint_precision"] = len(pairs) / len(plan.objects) if plan.objects else None
        out["objects_matched"] = [{"pred": plan.objects[i].id, "gt": gt_objects[j]["id"],
                                   "class": gt_objects[j]["class"] or plan.objects[i].cls, "iou": float(M[i, j])}
                                  for i, j in pairs]
        out["objects_gt"] = len(gt_objects)
        out["objects_pred"] = len(plan.objects)
    return out
