import numpy as np
import pytest

from gasmap.floorplan import gravity
from gasmap.floorplan.config import FloorplanConfig
from gasmap.floorplan.walls import WallSegment, dominant_yaw, extract_walls, merge_collinear, runs

from fp_fixtures import CEILING, DOOR, two_room_points


def test_runs_bridges_small_gaps():
    m = np.array([1, 1, 0, 1, 0, 0, 0, 1], dtype=bool)
    assert runs(m, bridge=1) == [(0, 3), (7, 7)]
    assert runs(m, bridge=3) == [(0, 7)]
    assert runs(m, bridge=0) == [(0, 1), (3, 3), (7, 7)]
    assert runs(np.zeros(4, dtype=bool), 2) == []


def _key(w):
    a, b = sorted([tuple(np.round(w.start, 2)), tuple(np.round(w.end, 2))])
    return a, b


def test_walls_of_two_rooms_with_door():
    """Hand-computed: outer walls x = 0, x = 7, y = 0, y = 4 (y walls run through both rooms: the
    interior wall's 10 cm is bridged), interior faces x = 3.95 and 4.05 split at the door y ∈ [1.0, 1.9]."""
    conf = FloorplanConfig()
    pts = gravity.thin(two_room_points(), conf.ransac_voxel_m)
    walls = extract_walls(pts, conf, ceiling_height_m=CEILING)
    expected = [((0, 0), (0, 4)), ((7, 0), (7, 4)), ((0, 0), (7, 0)), ((0, 4), (7, 4)),
                ((3.95, 0), (3.95, DOOR[0])), ((3.95, DOOR[1]), (3.95, 4)),
                ((4.05, 0), (4.05, DOOR[0])), ((4.05, DOOR[1]), (4.05, 4))]
    assert len(walls) == len(expected)
    got = [np.array(_key(w)) for w in walls]
    for exp in expected:
        exp = np.array(sorted(exp), dtype=float)
        err = min(np.abs(g - exp).max() for g in got)
        assert err < 0.08, f"no wall near {exp.tolist()} (closest off by {err:.3f} m)"
    for w in walls:
        assert w.height_m == pytest.approx(CEILING - 2 * conf.plane_dist_m, abs=0.1)


def test_short_or_low_vertical_planes_are_not_walls():
    """A 0.6 m high box side is a vertical plane but not a wall (min_wall_height_m = 1.0)."""
    conf = FloorplanConfig()
    xs = np.arange(0, 2, 0.02)
    zs = np.arange(0.1, 0.7, 0.02)
    X, Z = np.meshgrid(xs, zs)
    low = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)
    assert extract_walls(low, conf) == []
    assert extract_walls(np.zeros((0, 3)), conf) == []


def test_merge_collinear_and_dominant_yaw():
    n = np.array([0.0, 1.0])
    a = WallSegment(np.array([0.0, 0.0]), np.array([1.0, 0.0]), n, 2.0, 10)
    b = WallSegment(np.array([1.1, 0.01]), np.array([2.0, 0.01]), n, 2.0, 10)
    c = WallSegment(np.array([0.0, 0.5]), np.array([2.0, 0.5]), n, 2.0, 10)  # parallel, 0.5 m away
    merged = merge_collinear([a, b, c], angle_deg=5, offset_m=0.06, gap_m=0.2)
    assert len(merged) == 2
    longest = max(merged, key=lambda w: w.length)
    assert longest.length == pytest.approx(2.0, abs=1e-9)
    yaw = np.radians(20)
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    walls = [WallSegment(rot @ w.start, rot @ w.end, rot @ w.normal, 2.0, 1) for w in (a, c)]
    walls.append(WallSegment(rot @ np.array([0, 0.0]), rot @ np.array([0, 3.0]), rot @ np.array([1.0, 0]), 2.0, 1))
    assert np.degrees(dominant_yaw(walls)) == pytest.approx(20.0, abs=1e-6)
    assert dominant_yaw([]) == 0.0
