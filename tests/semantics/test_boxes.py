"""Gravity-aligned boxes, footprints, up estimation and upright box IoU."""

import numpy as np
import pytest

from gasmap.errors import InputError
from gasmap.semantics.boxes import (box_footprint, estimate_up, gravity_box, plane_basis, upright_iou)
from gasmap.semantics.floor import Floor, estimate_floor

from sem_fixtures import look_at, yaw_R


def cuboid_surface(center, extent, yaw, n=6000, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.5, 0.5, (n, 3))
    ax = rng.integers(0, 3, n)
    p[np.arange(n), ax] = np.sign(p[np.arange(n), ax]) * 0.5
    return (p * extent) @ yaw_R(yaw).T + center


def test_gravity_box_of_a_rotated_cuboid():
    pts = cuboid_surface([2.0, -1.0, 0.45], np.array([1.2, 0.6, 0.9]), 0.5)
    b = gravity_box(pts, [0, 0, 1])
    np.testing.assert_allclose(b["center"], [2.0, -1.0, 0.45], atol=0.01)
    np.testing.assert_allclose(sorted(b["extent"][:2]), [0.6, 1.2], atol=0.01)
    assert b["extent"][2] == pytest.approx(0.9, abs=0.01)
    R = b["R"]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0, 0, 1])
    long_axis = R[:, int(np.argmax(b["extent"][:2]))]
    assert abs(long_axis @ [np.cos(0.5), np.sin(0.5), 0]) == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(b["height_range"], [0.0, 0.9], atol=0.01)
    # the footprint hull has the area of the 1.2 × 0.6 rectangle
    from shapely.geometry import Polygon
    assert Polygon(b["footprint"]).area == pytest.approx(0.72, rel=0.02)


def test_upright_iou_by_hand():
    # two unit cubes, the second shifted 0.5 m in x: intersection 0.5, union 1.5
    fa = box_footprint([0, 0, 0.5], [1, 1, 1], np.eye(3), [0, 0, 1])
    fb = box_footprint([0.5, 0, 0.5], [1, 1, 1], np.eye(3), [0, 0, 1])
    iou, inter, va, vb = upright_iou(fa, [0, 1], fb, [0, 1])
    assert iou == pytest.approx(1 / 3) and inter == pytest.approx(0.5) and va == pytest.approx(1.0)
    # shifted up by half its height as well: intersection 0.25, union 1.75
    iou, *_ = upright_iou(fa, [0, 1], fb, [0.5, 1.5])
    assert iou == pytest.approx(0.25 / 1.75)
    assert upright_iou(fa, [0, 1], fb, [2, 3])[0] == 0.0


def test_plane_basis_and_up_from_cameras():
    e1, e2 = plane_basis([0, 0, 1])
    np.testing.assert_allclose(e1, [1, 0, 0])
    np.testing.assert_allclose(e2, [0, 1, 0])
    e1, e2 = plane_basis([1, 0, 0])
    np.testing.assert_allclose(np.cross(e1, e2), [1, 0, 0], atol=1e-12)
    # level cameras looking in several directions: -y axes are exactly +z
    poses = [look_at([0, 0, 1.5], [np.cos(a), np.sin(a), 1.5]) for a in np.linspace(0, 6, 7)]
    np.testing.assert_allclose(estimate_up(np.stack(poses)), [0, 0, 1], atol=1e-9)
    # cameras pitched 20° down: the estimate is biased by the pitch (the floor plane corrects it)
    poses = [look_at([0, 0, 1.5], [np.cos(a), np.sin(a), 1.5 - np.tan(np.radians(20))]) for a in [0.0]]
    assert np.degrees(np.arccos(estimate_up(np.stack(poses)) @ [0, 0, 1])) == pytest.approx(20, abs=1e-6)
    with pytest.raises(InputError):
        estimate_up(np.zeros((0, 4, 4)))


def test_floor_plane_found_below_a_table():
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-3, 3, (4000, 2)), rng.normal(0, 0.005, 4000)]
    table = np.c_[rng.uniform(-0.5, 0.5, (1500, 2)), 0.75 + rng.normal(0, 0.005, 1500)]
    wall = np.c_[rng.uniform(-3, 3, 1500), np.full(1500, 3.0), rng.uniform(0, 2.5, 1500)]
    tilted_up = np.array([0.0, -np.sin(np.radians(20)), np.cos(np.radians(20))])
    f = estimate_floor([floor, table, wall], tilted_up, np.array([[0.0, 0.0, 1.5]]))
    assert f is not None
    assert abs(f.up @ [0, 0, 1]) == pytest.approx(1.0, abs=1e-3)
    assert f.height_m == pytest.approx(0.0, abs=0.01)
    assert estimate_floor([floor[:100]], [0, 0, 1]) is None


def test_floor_noise_and_tolerance():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-3, 3, (20000, 2))
    for sigma in (0.002, 0.01):
        floor = np.c_[xy, rng.normal(0.0, sigma, len(xy))]
        f = estimate_floor([floor], [0, 0, 1], np.array([[0.0, 0.0, 1.5]]))
        assert f.noise_m == pytest.approx(sigma, rel=0.15)
    # 3 sigma within [1 cm, 4 cm]: a 2 mm floor -> 1 cm (a 3 cm stand base stays), a 1 cm floor -> 3 cm,
    # a 2 cm floor -> the 4 cm cap; sigmas 0 -> the fixed tolerance
    tol = [Floor(np.array([0, 0, 1.0]), 0.0, 1.0, s).tolerance(0.04, 3.0, 0.01) for s in (0.002, 0.01, 0.02)]
    assert tol == pytest.approx([0.01, 0.03, 0.04])
    assert Floor(np.array([0, 0, 1.0]), 0.0, 1.0, 0.002).tolerance(0.04, 0.0, 0.01) == 0.04
