"""Evaluation against GT boxes: matching, precision/recall, duplicates, merges, malformed GT files."""

import json

import numpy as np
import pytest

from gasmap.core.transforms import make_T
from gasmap.errors import InputError
from gasmap.semantics.evaluate import evaluate, read_gt_objects


def solid(center, extent, n=3000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5, 0.5, (n, 3)) * extent + center


GT = [
    {"id": 1, "class": "chair", "center": np.array([0.0, 0.0, 0.5]), "extent": np.array([0.5, 0.5, 1.0]),
     "R": np.eye(3)},
    {"id": 2, "class": "chair", "center": np.array([2.0, 0.0, 0.5]), "extent": np.array([0.5, 0.5, 1.0]),
     "R": np.eye(3)},
    {"id": 3, "class": "sofa", "center": np.array([0.0, 3.0, 0.4]), "extent": np.array([2.0, 1.0, 0.8]),
     "R": np.eye(3)},
]


def test_precision_recall_duplicates_merges():
    preds = [
        solid([0.0, 0.0, 0.5], [0.5, 0.5, 1.0]),          # chair 1, exact
        solid([-0.5, 3.0, 0.4], [1.0, 1.0, 0.8]),         # left half of the sofa (IoU 0.5)
        solid([0.5, 3.0, 0.4], [1.0, 1.0, 0.8], seed=1),  # right half of the sofa (a duplicate)
        solid([5.0, 5.0, 0.5], [0.5, 0.5, 1.0]),          # a chair where there is none
    ]
    classes = ["chair", "sofa", "sofa", "chair"]
    ev = evaluate(preds, classes, [dict(g) for g in GT], np.eye(4))
    # at IoU 0.25: chair 1 and one sofa half match -> P = 2/4, R = 2/3
    assert ev["precision_iou25"] == pytest.approx(0.5)
    assert ev["recall_iou25"] == pytest.approx(2 / 3)
    # at IoU 0.5 the sofa halves sit right at 0.5 minus sampling noise: only the chair is sure
    assert ev["recall_iou50"] >= 1 / 3 - 1e-9
    assert ev["duplicates"] == 1 and ev["merges"] == 0
    assert ev["per_class"]["chair"]["recall_iou25"] == pytest.approx(0.5)
    assert ev["per_class"]["sofa"]["precision_iou25"] == pytest.approx(0.5)


def test_under_segmentation_and_alignment():
    # one prediction covering both chairs (a blob) -> a merge; expressed in a map frame shifted by 1 m
    gt_from_world = make_T(np.eye(3), [1.0, 0.0, 0.0])
    blob = solid([1.0 - 1.0, 0.0, 0.5], [2.6, 0.6, 1.0])
    ev = evaluate([blob], ["chair"], [dict(g) for g in GT], gt_from_world)
    assert ev["merges"] == 1
    assert ev["precision_iou25"] == 0.0      # IoU with either chair is 0.25 / 1.56 = 0.16
    # the same chair in the map frame matches once aligned
    ev = evaluate([solid([-1.0, 0.0, 0.5], [0.5, 0.5, 1.0])], ["chair"], [dict(g) for g in GT], gt_from_world)
    assert ev["precision_iou50"] == 1.0 and ev["recall_iou50"] == pytest.approx(1 / 3)


def test_class_must_match():
    ev = evaluate([solid([0.0, 0.0, 0.5], [0.5, 0.5, 1.0])], ["sofa"], [dict(g) for g in GT], np.eye(4))
    assert ev["precision_iou25"] == 0.0 and ev["recall_iou25"] == 0.0


def test_malformed_gt_and_alignment(tmp_path):
    p = tmp_path / "objects.json"
    p.write_text(json.dumps({"objects": [{"id": 1, "class": "chair", "center": [0, 0], "extent": [1, 1, 1]}]}))
    with pytest.raises(InputError, match="objects.json"):
        read_gt_objects(p)
    p.write_text(json.dumps({"objects": [{"id": 1, "center": [0, 0, 0], "extent": [1, 1, 1]}]}))
    with pytest.raises(InputError, match="class"):
        read_gt_objects(p)
    p.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_gt_objects(p)
    p.write_text(json.dumps({"objects": [{"id": 7, "coco_id": 63, "center": [0, 0, 0], "extent": [1, 1, 1]}]}))
    assert read_gt_objects(p)[0]["class"] == "sofa"
