import json

import numpy as np
import pytest

from gasmap.datasets._common import (check_rigid, depth_to_m, read_intrinsics_json, read_K_file,
                                     read_pose)
from gasmap.errors import InputError

from dsfix import pose, write_matrix


def test_depth_to_m_hand_values():
    raw = np.array([[0, 1000, 65535], [5000, 1, 2500]], np.uint16)
    d = depth_to_m(raw, 1000.0, invalid=(0, 65535))
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, [[0, 1.0, 0], [5.0, 0.001, 2.5]], rtol=1e-6)
    assert depth_to_m(raw, 5000.0)[1, 0] == pytest.approx(1.0)        # TUM
    assert depth_to_m(raw, 6553.5)[0, 2] == pytest.approx(10.0)       # Replica: 65535 is 10 m, not invalid


def test_pose_with_few_digits_is_orthonormalised(tmp_path):
    T = pose(3)
    T[:3, :3] = np.round(T[:3, :3], 4)
    M = check_rigid(T, "x")
    np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(M, pose(3), atol=1e-4)
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(InputError, match="not a rigid transform"):
        check_rigid(mirrored, "x")
    p = write_matrix(tmp_path / "p.txt", T)
    np.testing.assert_allclose(read_pose(p), M)
    (tmp_path / "lost.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4))
    assert read_pose(tmp_path / "lost.txt", allow_invalid=True) is None
    with pytest.raises(InputError, match="non-finite"):
        read_pose(tmp_path / "lost.txt")


def test_K_files(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_array_equal(read_K_file(write_matrix(tmp_path / "k3.txt", K)), K)
    K4 = np.eye(4)
    K4[:3, :3] = K
    np.testing.assert_array_equal(read_K_file(write_matrix(tmp_path / "k4.txt", K4)), K)   # ScanNet 4x4
    bad = K.copy()
    bad[2] = [0, 0, 2]
    with pytest.raises(InputError, match="not a pinhole matrix"):
        read_K_file(write_matrix(tmp_path / "bad.txt", bad))


def test_intrinsics_json_forms(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"camera": {"fx": 1, "fy": 2, "cx": 3, "cy": 4, "w": 8, "h": 6}}))
    K, size = read_intrinsics_json(tmp_path / "a.json")
    assert K.tolist() == [[1, 0, 3], [0, 2, 4], [0, 0, 1]] and size == (8, 6)
    (tmp_path / "b.json").write_text(json.dumps({"K": [[5, 0, 1], [0, 5, 2], [0, 0, 1]]}))
    K, size = read_intrinsics_json(tmp_path / "b.json")
    assert K[0, 0] == 5 and size is None
    (tmp_path / "c.json").write_text(json.dumps({"fx": "a", "fy": 1, "cx": 1, "cy": 1}))
    with pytest.raises(InputError, match="c.json: intrinsics values must be numbers"):
        read_intrinsics_json(tmp_path / "c.json")
