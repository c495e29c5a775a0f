"""Support prior from free-space evidence: a column seen empty, seen occupied, or not seen."""

import numpy as np

from gasmap.semantics.support import DepthView, column_samples, free_space_evidence, supported_by_evidence

UP = np.array([0.0, 0.0, 1.0])
# a camera at (0, -3, 0.6) looking along +y (OpenCV: x right, y down = -z world, z forward = +y world)
R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
CAM_FROM_WORLD = np.eye(4)
CAM_FROM_WORLD[:3, :3] = R
CAM_FROM_WORLD[:3, 3] = -R @ np.array([0.0, -3.0, 0.6])
K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])


def _screen(rng=np.random.default_rng(0)):
    """A 1 m × 5 cm × 0.6 m slab from 0.8 m to 1.4 m above the floor (z = 0): a TV seen without its stand."""
    return np.c_[rng.uniform(-0.5, 0.5, 2000), rng.uniform(0, 0.05, 2000), rng.uniform(0.8, 1.4, 2000)]


def test_column_samples_fill_the_gap_under_the_footprint():
    s = column_samples(_screen(), UP, 0.0, 0.05, 0.05)
    assert s[:, 2].min() >= 0.05 - 1e-9 and s[:, 2].max() <= 0.75 + 1e-6
    assert -0.53 <= s[:, 0].min() < -0.45 and 0.45 < s[:, 0].max() <= 0.53
    assert len(column_samples(_screen(), UP, 0.78, 0.05, 0.05)) == 0    # no gap under it


def test_free_space_evidence():
    samples = column_samples(_screen(), UP, 0.0, 0.05, 0.05)
    wall = DepthView(np.full((120, 160), 6.0, np.float32), K, CAM_FROM_WORLD)     # rays end 3 m behind
    stand = DepthView(np.full((120, 160), 3.02, np.float32), K, CAM_FROM_WORLD)   # rays end in the column
    unseen = DepthView(np.zeros((120, 160), np.float32), K, CAM_FROM_WORLD)
    assert free_space_evidence(samples, [wall], 0.025) == (1.0, 1.0)
    assert free_space_evidence(samples, [stand], 0.025) == (1.0, 0.0)
    assert free_space_evidence(samples, [unseen], 0.025) == (0.0, 0.0)
    assert not supported_by_evidence(_screen(), UP, 0.0, [wall], 0.05)[0]   # hangs on the wall
    assert supported_by_evidence(_screen(), UP, 0.0, [stand], 0.05)[0]
    assert supported_by_evidence(_screen(), UP, 0.0, [unseen], 0.05)[0]     # no evidence against a stand
    assert supported_by_evidence(_screen(), UP, 0.0, [], 0.05)[0]


def test_depth_view_scales_the_intrinsics():
    depth = np.arange(480 * 640, dtype=np.float32).reshape(480, 640)
    v = DepthView.from_keyframe(depth, np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), np.eye(4))
    assert v.depth_m.shape == (120, 160) and v.depth_m[10, 20] == depth[40, 80]
    np.testing.assert_allclose(v.K, [[125, 0, 80], [0, 125, 60], [0, 0, 1]])
