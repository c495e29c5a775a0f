"""Evaluate fused instances against ``<scene>/gt/objects.json``.

Predictions are brought into the GT frame with ``geometry/alignment.json`` (``gt_from_world``, SE(3)
or Sim(3)), their gravity-aligned boxes recomputed there (GT up axis), and matched one-to-one to GT
objects of the same class by **upright oriented-box IoU** (footprint-polygon IoU × height overlap,
:func:`gasmap.semantics.boxes.upright_iou`; exact for yaw-only boxes, which is how the GT and our
boxes are built), greedily by decreasing IoU.

- ``precision_iouXX`` = matched predictions / predictions; ``recall_iouXX`` = matched GT / GT.
- ``duplicates`` (over-segmentation): for each GT object, the predictions of its class that lie mostly
  inside it (intersection ≥ 50 % of the prediction's volume), minus one, summed.
- ``merges`` (under-segmentation): predictions that cover ≥ 50 % of the volume of two or more GT objects.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from gasmap.core.transforms import transform_points
from gasmap.errors import InputError
from gasmap.io import read_json
from gasmap.semantics.boxes import box_corners, box_footprint, box_height_range, gravity_box, upright_iou
from gasmap.semantics.labels import canonical, class_name

log = logging.getLogger(__name__)

IOU_THRESHOLDS = (0.25, 0.5)


def read_gt_objects(path: str | Path, require_box: bool = True) -> list[dict]:
    """Read ``gt/objects.json`` strictly (the one reader for semantics and floorplan evaluation).

    Each object needs ``class`` (or ``coco_id``) and, with ``require_box``, the oriented box ``center``
    (3), ``extent`` (3) and ``R`` (3×3, default identity); without it a ``footprint`` polygon may take the
    box's place.  Returns per object ``{"id", "class"`` (canonical name, synonyms merged), ``"coco_id"``
    (int or None), ``"center"``, ``"extent"``, ``"R"`` (None without a box), ``"polygon"`` (shapely floor
    footprint in GT ``[x, y]``: the file's ``footprint``, else the box's projection along z)``}``.
    """
    from shapely.geometry import MultiPoint, Polygon
    path = Path(path)
    data = read_json(path)
    objs = data.get("objects") if isinstance(data, dict) else data
    if not isinstance(objs, list):
        raise InputError("expected {\"objects\": [...]} or a list of objects", path)
    out = []
    for k, o in enumerate(objs):
        if not isinstance(o, dict):
            raise InputError(f"object #{k} is not a mapping", path)
        if "class" in o:
            name = canonical(str(o["class"]))
        elif "coco_id" in o:
            name = class_name(int(o["coco_id"]))
        else:
            raise InputError(f"object #{k}: needs 'class' or 'coco_id'", path)
        center = extent = R = None
        if "center" in o or "extent" in o or require_box or o.get("footprint") is None:
            try:
                center = np.asarray(o["center"], dtype=np.float64).reshape(3)
                extent = np.asarray(o["extent"], dtype=np.float64).reshape(3)
                R = np.asarray(o.get("R", np.eye(3)), dtype=np.float64).reshape(3, 3)
            except (KeyError, ValueError, TypeError) as exc:
                if require_box or o.get("footprint") is None:
                    raise InputError(f"object #{k}: needs center (3 numbers), extent (3 numbers) and R (3×3)"
                                     f"{'' if require_box else ' or a footprint polygon'} ({exc})", path) from None
                center = extent = R = None
        if o.get("footprint") is not None:
            try:
                xy = np.asarray(o["footprint"], dtype=np.float64)
            except (ValueError, TypeError):
                xy = np.zeros(0)
            if xy.ndim != 2 or xy.shape[1] not in (2, 3) or len(xy) < 3 or not np.all(np.isfinite(xy)):
                raise InputError(f"object #{k}: footprint must be a polygon of at least 3 [x, y] points", path)
            poly = Polygon(xy[:, :2])
            poly = poly if poly.is_valid else poly.buffer(0)
        else:
            poly = MultiPoint(box_corners(center, extent, R)[:, :2]).convex_hull
        coco = o.get("coco_id")
        out.append({"id": o.get("id", k), "class": name, "coco_id": int(coco) if coco is not None else None,
                    "center": center, "extent": extent, "R": R, "polygon": poly})
    return out


def match(pred: list[dict], gt: list[dict], thr: float, iou: np.ndarray) -> list[tuple[int, int]]:
    """Greedy one-to-one same-class matching with IoU ≥ ``thr``; ``iou``: P×G (0 across classes)."""
    pairs = [(iou[i, j], i, j) for i, j in zip(*np.nonzero(iou >= thr))]
    pairs.sort(key=lambda t: -t[0])
    used_p, used_g, out = set(), set(), []
    for _, i, j in pairs:
        if i in used_p or j in used_g:
            continue
        used_p.add(i)
        used_g.add(j)
        out.append((int(i), int(j)))
    return out


def evaluate(instances_points: list[np.ndarray], instance_classes: list[str], gt: list[dict],
             gt_from_world: np.ndarray, up_gt: np.ndarray = np.array([0.0, 0.0, 1.0]),
             supported: list[bool] | None = None, floor_height_gt: float = 0.0) -> dict:
    """Metrics of predicted instances (world points + class) against GT objects (see module doc).

    ``supported``: per instance, whether its box reaches down to the floor (at ``floor_height_gt`` along
    ``up_gt``), as the stage writes it (:func:`gasmap.semantics.boxes.extend_to_floor`).
    """
    from gasmap.semantics.boxes import extend_to_floor
    up_gt = np.asarray(up_gt, dtype=np.float64)
    pred = []
    for k, (pts, cls) in enumerate(zip(instances_points, instance_classes)):
        b = gravity_box(transform_points(gt_from_world, np.asarray(pts, np.float64)), up_gt)
        if supported is not None and supported[k]:
            b = extend_to_floor(b, floor_height_gt, up_gt)
        pred.append({"class": canonical(cls), "footprint": b["footprint"], "height_range": b["height_range"]})
    for g in gt:
        g["footprint"] = box_footprint(g["center"], g["extent"], g["R"], up_gt)
        g["height_range"] = box_height_range(g["center"], g["extent"], g["R"], up_gt)
    P, G = len(pred), len(gt)
    iou = np.zeros((P, G))
    inter = np.zeros((P, G))
    vol_p = np.zeros(P)
    vol_g = np.zeros(G)
    for i, p in enumerate(pred):
        for j, g in enumerate(gt):
            v, it, va, vb = upright_iou(p["footprint"], p["height_range"], g["footprint"], g["height_range"])
            inter[i, j], vol_p[i], vol_g[j] = it, va, vb
            if p["class"] == g["class"]:
                iou[i, j] = v
    out: dict = {"num_pred": P, "num_gt": G, "matching": "upright oriented-box IoU, same class, greedy 1:1"}
    classes = sorted({g["class"] for g in gt} | {p["class"] for p in pred})
    per_class: dict = {c: {} for c in classes}
    for thr in IOU_THRESHOLDS:
        tag = f"iou{int(round(thr * 100))}"
        m = match(pred, gt, thr, iou)
        out[f"precision_{tag}"] = len(m) / P if P else 0.0
        out[f"recall_{tag}"] = len(m) / G if G else 0.0
        for c in classes:
            pc = [i for i, p in enumerate(pred) if p["class"] == c]
            gc = [j for j, g in enumerate(gt) if g["class"] == c]
            tp = sum(1 for i, j in m if pred[i]["class"] == c)
            per_class[c].update({"num_pred": len(pc), "num_gt": len(gc),
                                 f"precision_{tag}": tp / len(pc) if pc else None,
                                 f"recall_{tag}": tp / len(gc) if gc else None})
        if thr == 0.25:
            out["mean_iou_matched_iou25"] = float(np.mean([iou[i, j] for i, j in m])) if m else 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inside_g = np.where(vol_p[:, None] > 0, inter / vol_p[:, None], 0.0)   # share of pred inside gt
        covers_g = np.where(vol_g[None, :] > 0, inter / vol_g[None, :], 0.0)   # share of gt covered
    same = np.array([[p["class"] == g["class"] for g in gt] for p in pred], dtype=bool).reshape(P, G)
    dup = 0
    for j in range(G):
        dup += max(0, int(np.count_nonzero(same[:, j] & (inside_g[:, j] >= 0.5))) - 1)
    merges = int(np.count_nonzero((covers_g >= 0.5).sum(axis=1) >= 2)) if G else 0
    out["duplicates"] = dup
    out["merges"] = merges
    out["per_class"] = per_class
    return out
