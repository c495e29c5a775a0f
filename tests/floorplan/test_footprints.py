import numpy as np
import pytest
from shapely.geometry import box

from gasmap.floorplan.config import FloorplanConfig
from gasmap.floorplan.footprints import footprint_polygon, object_footprint

from fp_fixtures import box_points


def test_footprint_hull_of_known_box():
    """A 1.0 × 0.6 m table, 0.75 m high: the footprint is its rectangle (hull of the points, not the cells)."""
    pts = box_points(1.0, 2.0, 2.5, 3.1, 0.0, 0.75)
    poly = footprint_polygon(pts, 0.05, 0.05, 0.1)
    truth = box(1.0, 2.5, 2.0, 3.1)
    assert poly.area == pytest.approx(0.6, abs=0.01)
    assert poly.intersection(truth).area / poly.union(truth).area > 0.98


def test_footprint_ignores_stray_points():
    """A few points leaked 1 m away (a mask touching the wall) do not stretch the hull."""
    rng = np.random.default_rng(0)
    pts = box_points(0.0, 0.5, 0.0, 0.5, 0.0, 0.45)
    stray = np.c_[rng.uniform(1.5, 1.6, (5, 2)), rng.uniform(0, 1, 5)]
    for threshold in (0.1, FloorplanConfig().footprint_threshold):
        poly = footprint_polygon(np.vstack([pts, stray]), 0.05, 0.05, threshold)
        assert poly.bounds == pytest.approx((0.0, 0.0, 0.5, 0.5), abs=1e-9)


def test_sparse_legs_stay_in_the_footprint():
    """A chair seen mostly from the seat: 40 points on each leg against 4000 on the seat and back; the
    legs' corners still bound the footprint at the default threshold."""
    rng = np.random.default_rng(1)
    seat = np.c_[rng.uniform(0.05, 0.45, (4000, 2)), rng.uniform(0.45, 0.9, 4000)]
    legs = np.concatenate([np.c_[rng.uniform(x, x + 0.04, (40, 1)), rng.uniform(y, y + 0.04, (40, 1)),
                                 rng.uniform(0, 0.45, 40)] for x in (0.0, 0.46) for y in (0.0, 0.46)])
    poly = footprint_polygon(np.vstack([seat, legs]), 0.05, 0.05, FloorplanConfig().footprint_threshold)
    assert poly.bounds == pytest.approx((0.0, 0.0, 0.5, 0.5), abs=0.01)


def test_degenerate_objects():
    conf = FloorplanConfig()
    line = np.c_[np.linspace(0, 1, 50), np.zeros(50), np.linspace(0, 1, 50)]
    assert footprint_polygon(line, 0.05, 0.05, 0.1) is None
    assert footprint_polygon(np.zeros((2, 3)), 0.05, 0.05, 0.1) is None
    few = box_points(0, 0.5, 0, 0.5, 0, 0.5)[:5]
    assert object_footprint({"id": 1, "class": "chair"}, few, conf) is None


def test_object_footprint_record():
    conf = FloorplanConfig()
    pts = box_points(0.0, 0.5, 0.0, 0.4, 0.0, 0.9)
    fp = object_footprint({"id": 7, "class": "chair", "coco_id": 62, "score": 0.8}, pts, conf)
    d = fp.to_dict()
    assert (d["id"], d["class"], d["coco_id"], d["score"]) == (7, "chair", 62, 0.8)
    assert d["area_m2"] == pytest.approx(0.2, abs=0.005)
    assert d["height_range"][0] == pytest.approx(0.0, abs=0.02)
    assert d["height_range"][1] == pytest.approx(0.9, abs=0.02)
