import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.camera import Intrinsics, backproject, lift_keypoints, project
from gasmap.core.transforms import (R_to_quat_wxyz, invert, invert_sim3, is_rigid, make_T, quat_wxyz_to_R,
                                    relative_motion, sim3_matrix, transform_points, umeyama)


def _random_T(rng):
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))


def test_invert_composes_to_identity():
    rng = np.random.default_rng(0)
    T = _random_T(rng)
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-12)
    S = sim3_matrix(2.5, T[:3, :3], T[:3, 3])
    np.testing.assert_allclose(S @ invert_sim3(S), np.eye(4), atol=1e-12)


def test_rotation_about_z_by_hand():
    # 90 deg about z maps x to y; translation (1, 2, 3)
    T = make_T(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), [1, 2, 3])
    np.testing.assert_allclose(transform_points(T, np.array([[1.0, 0, 0]])), [[1, 3, 3]])
    t, r = relative_motion(np.eye(4), T)
    assert t == pytest.approx(np.sqrt(14))
    assert r == pytest.approx(90.0)


def test_quaternion_round_trip_and_order():
    q = np.array([np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)])  # 45 deg about z, wxyz
    R = quat_wxyz_to_R(q)
    np.testing.assert_allclose(R[:2, :2], [[np.sqrt(0.5), -np.sqrt(0.5)], [np.sqrt(0.5), np.sqrt(0.5)]], atol=1e-12)
    np.testing.assert_allclose(R_to_quat_wxyz(R), q, atol=1e-12)


def test_is_rigid_rejects_bad_matrices():
    assert is_rigid(np.eye(4))
    bad = np.eye(4)
    bad[0, 0] = 2
    assert not is_rigid(bad)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    assert not is_rigid(nan)
    refl = np.diag([1.0, 1, -1, 1])
    assert not is_rigid(refl)


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    R = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    dst = 0.7 * src @ R.T + [1, -2, 0.5]
    s, R_est, t = umeyama(src, dst)
    assert s == pytest.approx(0.7)
    np.testing.assert_allclose(R_est, R, atol=1e-10)
    np.testing.assert_allclose(t, [1, -2, 0.5], atol=1e-10)
    s1, _, _ = umeyama(src, dst, with_scale=False)
    assert s1 == 1.0
    with pytest.raises(ValueError):
        umeyama(src[:2], dst[:2])


def test_backproject_pixel_by_hand_and_project_back():
    K = np.array([[500.0, 0, 2], [0, 500.0, 1], [0, 0, 1]])
    depth = np.zeros((3, 5), np.float32)
    depth[1, 4] = 2.0                       # pixel (u=4, v=1) at 2 m
    pts, idx = backproject(depth, K)
    np.testing.assert_allclose(pts, [[(4 - 2) / 500 * 2, 0.0, 2.0]], atol=1e-7)
    assert idx.tolist() == [1 * 5 + 4]
    uv, z = project(pts.astype(np.float64), K)
    np.testing.assert_allclose(uv, [[4, 1]], atol=1e-6)
    assert z[0] == pytest.approx(2.0)


def test_intrinsics_scaling_keeps_pixel_centres():
    intr = Intrinsics(500, 500, 319.5, 239.5, 640, 480)   # principal point at the image centre
    half = intr.scaled(320, 240)
    assert half.fx == 250 and half.cx == pytest.approx(159.5) and half.cy == pytest.approx(119.5)
    np.testing.assert_allclose(Intrinsics.from_K(intr.K, 640, 480).K, intr.K)


def test_lift_keypoints_by_hand():
    K = np.array([[100.0, 0, 10], [0, 100.0, 5], [0, 0, 1]])
    depth = np.zeros((12, 22), np.float32)
    depth[5, 10] = 2.0      # the principal point
    depth[7, 20] = 4.0
    uv = np.array([[10.2, 4.8], [19.6, 7.4], [0.0, 0.0]])      # nearest pixels (10, 5), (20, 7), (0, 0)
    pts = lift_keypoints(uv, depth, K)
    np.testing.assert_allclose(pts[0], [0.2 / 100 * 2, -0.2 / 100 * 2, 2.0])
    np.testing.assert_allclose(pts[1], [9.6 / 100 * 4, 2.4 / 100 * 4, 4.0])
    assert np.all(np.isnan(pts[2]))                          # no depth there
    uv_back, z = project(pts[:2], K)
    np.testing.assert_allclose(uv_back, uv[:2])
    np.testing.assert_allclose(z, [2.0, 4.0])
