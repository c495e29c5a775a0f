"""The seeded plane RANSAC of gasmap.floorplan.gravity: finds planes among outliers, one after another,
and gives the same result for the same input whatever the thread count."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from gasmap.floorplan import gravity


def plane_points(rng, normal, offset, n, size=4.0, noise=0.005):
    """``n`` points on ``normal · p + offset = 0`` (a size×size patch around the foot of the origin),
    with Gaussian noise along the normal."""
    normal = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    e1 = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    uv = rng.uniform(-size / 2, size / 2, (n, 2))
    return -offset * normal + uv @ np.array([e1, e2]) + rng.normal(0, noise, (n, 1)) * normal


def angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(abs(a @ b), -1, 1))))


@pytest.fixture
def scene():
    """A tilted plane (2000 points), a vertical one (1200 points) and 2500 outliers in a 5 m cube."""
    rng = np.random.default_rng(11)
    n1, d1 = np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0]), -0.4
    n2, d2 = np.array([1.0, 0.2, 0.0]) / np.linalg.norm([1.0, 0.2, 0.0]), 1.5
    pts = np.concatenate([plane_points(rng, n1, d1, 2000), plane_points(rng, n2, d2, 1200),
                          rng.uniform(-2.5, 2.5, (2500, 3))])
    return pts, (n1, d1), (n2, d2)


def test_ransac_plane_finds_known_plane_among_outliers(scene):
    pts, (n1, d1), _ = scene
    n, d, inl = gravity.ransac_plane(pts, 0.02, 1000, seed=0)
    if n @ n1 < 0:
        n, d = -n, -d
    assert angle_deg(n, n1) < 0.3
    assert d == pytest.approx(d1, abs=0.003)
    assert inl.dtype == bool and inl.shape == (len(pts),)
    assert inl[:2000].mean() > 0.99              # the plane's own points (±4 sigma of noise inside ±2 cm)
    assert inl[3200:].sum() < 0.03 * 2500        # and few of the outliers (a ±2 cm slab of a 5 m cube)
    np.testing.assert_array_equal(inl, np.abs(pts @ n + d) <= 0.02)


def test_segment_planes_finds_second_plane_after_first(scene):
    pts, (n1, d1), (n2, d2) = scene
    found = gravity.segment_planes(pts, 0.02, 1000, min_points=300, max_planes=2)
    assert len(found) == 2
    for (plane, inliers), (n_true, d_true), count in zip(found, [(n1, d1), (n2, d2)], [2000, 1200]):
        sign = 1.0 if plane.normal @ n_true > 0 else -1.0
        assert angle_deg(plane.normal, n_true) < 0.3
        assert sign * plane.offset == pytest.approx(d_true, abs=0.003)
        assert count <= plane.inliers < count + 100
        assert len(inliers) == plane.inliers
    # accept() rejects the first (near-horizontal) plane: it is still removed, the wall is the one returned
    walls = gravity.segment_planes(pts, 0.02, 1000, min_points=300, max_planes=2,
                                   accept=lambda n: abs(float(n[2])) < 0.2)
    assert len(walls) == 1 and angle_deg(walls[0][0].normal, n2) < 0.3


def test_ransac_is_repeatable_and_follows_the_seed(scene):
    pts = scene[0]
    a = gravity.ransac_plane(pts, 0.02, 500, seed=3)
    b = gravity.ransac_plane(pts, 0.02, 500, seed=3)
    assert a[0].tobytes() == b[0].tobytes() and a[1] == b[1]
    np.testing.assert_array_equal(a[2], b[2])
    # a Generator continues its own stream: the same as the seed it was made from
    c = gravity.ransac_plane(pts, 0.02, 500, seed=np.random.default_rng(3))
    assert c[0].tobytes() == a[0].tobytes()
    first = gravity.segment_planes(pts, 0.02, 300, min_points=200, max_planes=3, max_sample=2000, seed=4)
    again = gravity.segment_planes(pts, 0.02, 300, min_points=200, max_planes=3, max_sample=2000, seed=4)
    assert [p.to_list() for p, _ in first] == [p.to_list() for p, _ in again]
    assert all(np.array_equal(x, y) for (_, x), (_, y) in zip(first, again))


def test_one_iteration_is_the_plane_of_the_first_sample(scene):
    """``iterations=1``: the hypothesis is the plane through the first 3 indices the seeded generator
    draws, and the result its least-squares refit on that plane's inliers."""
    pts = scene[0]
    idx = np.random.default_rng(7).integers(0, len(pts), size=(1, 3))[0]
    p0, p1, p2 = pts[idx]
    n = np.cross(p1 - p0, p2 - p0)
    n /= np.linalg.norm(n)
    inl0 = np.abs((pts - p0) @ n) <= 0.02
    n_exp, d_exp = gravity.fit_plane_lsq(pts[inl0])
    n_got, d_got, _ = gravity.ransac_plane(pts, 0.02, 1, seed=7)
    np.testing.assert_allclose(n_got, n_exp, atol=1e-9)
    assert d_got == pytest.approx(d_exp, abs=1e-9)


def _draws_after(gen_used, m, sizes):
    """Whether ``gen_used`` is where a fresh seed-0 generator is after drawing index batches ``sizes``."""
    ref = np.random.default_rng(0)
    for k in sizes:
        ref.integers(0, m, size=(k, 3))
    return gen_used.integers(0, 1 << 62) == ref.integers(0, 1 << 62)


def test_stopping_rule():
    """All points on one plane (inlier ratio 1): one batch is enough.  A plane of 20% of the points: the
    rule asks for ~1150 hypotheses, so exactly ``iterations`` are drawn (256 + 256 + 88)."""
    rng = np.random.default_rng(2)
    flat = np.c_[rng.uniform(0, 3, (500, 2)), np.zeros(500)]
    gen = np.random.default_rng(0)
    n, d, inl = gravity.ransac_plane(flat, 0.01, 600, seed=gen, batch=256)
    assert inl.all() and abs(n[2]) == pytest.approx(1.0) and d == pytest.approx(0.0, abs=1e-12)
    assert _draws_after(gen, 500, [256])
    sparse = np.concatenate([flat[:400], rng.uniform(-3, 3, (1600, 3))])
    gen = np.random.default_rng(0)
    n, d, inl = gravity.ransac_plane(sparse, 0.01, 600, seed=gen, batch=256)
    assert inl[:400].all() and inl.sum() < 450 and abs(n[2]) == pytest.approx(1.0, abs=1e-6)
    assert _draws_after(gen, 2000, [256, 256, 88])


def test_degenerate_input():
    assert gravity.ransac_plane(np.zeros((2, 3)), 0.01, 100) is None
    line = np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 3.0])
    assert gravity.ransac_plane(line, 0.01, 100) is None            # every sample collinear
    assert gravity.ransac_plane(np.ones((20, 3)), 0.01, 100) is None   # every sample one point
    assert gravity.segment_planes(line, 0.01, 100, min_points=3, max_planes=3) == []


_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from gasmap.floorplan import gravity
    rng = np.random.default_rng(21)
    pts = np.concatenate([np.c_[rng.uniform(0, 6, (20000, 2)), rng.normal(0, 0.01, 20000)],
                          np.c_[rng.uniform(0, 6, 12000), rng.normal(3, 0.01, 12000), rng.uniform(0, 2.5, 12000)],
                          rng.uniform(0, 6, (8000, 3))])
    found = gravity.segment_planes(pts, 0.03, 400, min_points=100, max_planes=4, max_sample=15000)
    json.dump([[float(v).hex() for v in p.to_list()] + [p.inliers] for p, _ in found], sys.stdout)
""")


def test_independent_of_thread_count():
    outputs = []
    for threads in ("1", "2"):
        env = {**os.environ, "OMP_NUM_THREADS": threads, "OPENBLAS_NUM_THREADS": threads}
        res = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, check=True)
        outputs.append(json.loads(res.stdout))
    assert len(outputs[0]) >= 2          # the floor and the wall at least
    assert outputs[0] == outputs[1]
