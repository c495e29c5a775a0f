import json

import numpy as np
import pytest
from shapely.geometry import box

from gasmap.core.transforms import make_T
from gasmap.errors import InputError
from gasmap.floorplan.config import FloorplanConfig
from gasmap.floorplan.evaluate import (evaluate, matched_length, read_gt_floorplan,
                                       read_gt_objects)
from gasmap.floorplan.footprints import ObjectFootprint
from gasmap.floorplan.plan import Floorplan
from gasmap.floorplan.walls import WallSegment


def test_wall_precision_recall_hand_computed():
    pred = [np.array([[0.0, 0.0], [2.0, 0.0]])]
    gt = [np.array([[0.0, 0.05], [1.0, 0.05]])]
    m, t = matched_length(pred, gt, 0.15, 10, 0.01)
    # matched: x up to 1 + sqrt(0.15² - 0.05²) (within 0.15 m of the GT end point)
    assert t == pytest.approx(2.0) and m / t == pytest.approx((1 + np.sqrt(0.15**2 - 0.05**2)) / 2, abs=0.01)
    m, t = matched_length(gt, pred, 0.15, 10, 0.01)
    assert m / t == pytest.approx(1.0)
    perpendicular = [np.array([[0.5, -0.5], [0.5, 0.5]])]
    assert matched_length(perpendicular, gt, 0.15, 10, 0.01)[0] == 0.0


def _plan(shift=(0.0, 0.0)):
    n = np.array([0.0, 1.0])
    return Floorplan(
        floor_from_world=make_T(np.eye(3), [shift[0], shift[1], 0.0]),
        rooms=[box(0, 0, 4, 4), box(4, 0, 6, 4)],
        walls=[WallSegment(np.array([0.0, 0.0]), np.array([6.0, 0.0]), n, 2.5, 1)],
        objects=[ObjectFootprint(0, "chair", box(1, 1, 1.5, 1.5), (0, 0.9), coco_id=62),
                 ObjectFootprint(1, "bed", box(4.5, 1, 5.5, 3), (0, 0.5), coco_id=65)])


def test_evaluate_rooms_walls_objects():
    gt_plan = {"rooms": [box(0, 0, 4, 4), box(4, 0, 6, 4)],
               "walls": [np.array([[0.0, 0.0], [6.0, 0.0]]), np.array([[0.0, 0.0], [0.0, 4.0]])],
               "floor_height": 0.0}
    gt_objs = [{"id": "a", "class": "chair", "coco_id": 62, "polygon": box(1, 1, 1.5, 2.0)},  # IoU 0.5
               {"id": "b", "class": "sofa", "coco_id": 63, "polygon": box(4.5, 1, 5.5, 3)}]  # class differs
    m = evaluate(_plan(), gt_plan, gt_objs, np.eye(4), FloorplanConfig())
    assert m["room_iou"] == pytest.approx(1.0)
    assert [r["iou"] for r in m["rooms"]] == pytest.approx([1.0, 1.0])
    assert m["wall_precision"] == pytest.approx(1.0)
    assert m["wall_recall"] == pytest.approx(0.6, abs=0.01)  # 6 of 10 m
    assert m["object_footprint_iou_mean"] == pytest.approx(0.5)
    assert m["object_footprint_iou_mean_all_gt"] == pytest.approx(0.25)
    assert m["object_footprint_recall"] == pytest.approx(0.5)
    assert m["up_error_deg"] == pytest.approx(0.0, abs=1e-9)


def test_evaluate_goes_through_the_transforms():
    """floor_from_world shifts by (+1, 0); gt_from_world is the identity, so predictions land 1 m to the
    left in GT: the first room [0,4]² becomes [-1,3]×[0,4], IoU with [0,4]² = 12/20."""
    gt_plan = {"rooms": [box(0, 0, 4, 4)], "walls": [], "floor_height": 0.0}
    plan = _plan(shift=(1.0, 0.0))
    plan.rooms = plan.rooms[:1]
    m = evaluate(plan, gt_plan, None, np.eye(4), FloorplanConfig())
    assert m["room_iou"] == pytest.approx(12 / 20)
    assert m["wall_precision"] is None
    assert "object_footprint_iou_mean" not in m


def test_readers(tmp_path):
    f = tmp_path / "floorplan.json"
    f.write_text(json.dumps({"rooms": [[[0, 0], [1, 0], [1, 1]]], "walls": [{"start": [0, 0], "end": [1, 0]},
                                                                          [[0, 0], [0, 1]]], "up": [0, 0, 1]}))
    gt = read_gt_floorplan(f)
    assert gt["rooms"][0].area == pytest.approx(0.5) and len(gt["walls"]) == 2
    f.write_text(json.dumps({"rooms": [[[0, 0], [1, 0]]], "walls": []}))
    with pytest.raises(InputError, match=r"rooms\[0\]"):
        read_gt_floorplan(f)
    f.write_text(json.dumps({"rooms": [], "walls": [], "up": [0, 1, 0]}))
    with pytest.raises(InputError, match="z-up"):
        read_gt_floorplan(f)

    o = tmp_path / "objects.json"
    o.write_text(json.dumps({"objects": [
        {"id": 1, "class": "Chair", "coco_id": 62, "footprint": [[0, 0], [1, 0], [1, 1], [0, 1]]},
        {"id": 2, "class": "bed", "center": [2, 2, 0.25], "extent": [2, 1, 0.5], "R": np.eye(3).tolist()}]}))
    objs = read_gt_objects(o)
    assert objs[0]["class"] == "chair" and objs[0]["polygon"].area == pytest.approx(1.0)
    assert objs[1]["polygon"].bounds == pytest.approx((1.0, 1.5, 3.0, 2.5))
    o.write_text(json.dumps({"objects": [{"id": 1, "class": "chair"}]}))
    with pytest.raises(InputError, match="footprint"):
        read_gt_objects(o)
