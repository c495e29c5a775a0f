"""COLMAP text model writer/reader and the pycolmap version check."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.transforms import make_T
from gasmap.errors import DependencyError, InputError
from gasmap.geometry import colmap


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    return np.stack([make_T(R[i], rng.normal(size=3)) for i in range(n)])


def test_write_text_model_round_trip_through_pycolmap(tmp_path):
    K = np.array([[525.0, 0, 319.5], [0, 526.0, 239.5], [0, 0, 1]])
    poses = _poses(4)
    names = [f"kf_{i:06d}.png" for i in range(4)]
    xyz = np.array([[0.0, 0.0, 1.0], [1.0, 2.0, 3.0], [np.nan, 0, 0]])
    rgb = np.array([[255, 0, 0], [0, 128, 255], [1, 2, 3]], dtype=np.uint8)
    colmap.write_text_model(tmp_path / "m", K, poses, names, 640, 480, xyz, rgb)
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]

    model = colmap.read_text_model(tmp_path / "m")
    assert model.image_names == names
    np.testing.assert_allclose(model.cam_from_world, poses, atol=1e-12)
    np.testing.assert_allclose(model.K, np.broadcast_to(K, (4, 3, 3)), atol=1e-12)
    assert model.camera_models == ["PINHOLE"] * 4
    assert model.width.tolist() == [640] * 4 and model.height.tolist() == [480] * 4
    # the NaN point is dropped; the others keep position and colour
    np.testing.assert_allclose(model.points_xyz, xyz[:2], atol=1e-7)
    assert model.points_rgb.tolist() == rgb[:2].tolist()
    assert model.track_length.tolist() == [0, 0]


def test_write_text_model_quaternion_order_is_wxyz_of_cam_from_world(tmp_path):
    # 90° about z, camera centre at (1, 0, 0): cam_from_world = [R | -R c]
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    c = np.array([1.0, 0.0, 0.0])
    T = make_T(R, -R @ c)
    colmap.write_text_model(tmp_path, np.diag([500.0, 500.0, 1.0]) + np.array([[0, 0, 320], [0, 0, 240], [0, 0, 0]]),
                            T[None], ["a.png"], 640, 480)
    line = [ln for ln in (tmp_path / "images.txt").read_text().splitlines() if ln and not ln.startswith("#")][0]
    vals = line.split()
    qw, qx, qy, qz = map(float, vals[1:5])
    tx, ty, tz = map(float, vals[5:8])
    s = np.sqrt(0.5)
    np.testing.assert_allclose([qw, qx, qy, qz], [s, 0, 0, s], atol=1e-12)
    np.testing.assert_allclose([tx, ty, tz], [0.0, -1.0, 0.0], atol=1e-12)  # -R c = -(0, 1, 0)
    assert vals[8:] == ["1", "a.png"]
    cam = [ln for ln in (tmp_path / "cameras.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert cam == ["1 PINHOLE 640 480 500 500 320 240"]


def test_write_text_model_one_camera_per_distinct_K(tmp_path):
    K1 = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    K2 = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    colmap.write_text_model(tmp_path, np.stack([K1, K2, K1]), _poses(3), ["a", "b", "c"], 640, 480)
    model = colmap.read_text_model(tmp_path)
    np.testing.assert_allclose(model.K[:, 0, 0], [500, 600, 500])
    cams = [ln for ln in (tmp_path / "cameras.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(cams) == 2


@pytest.mark.parametrize("bad", ["shape", "names", "space", "pose", "K"])
def test_write_text_model_rejects_bad_input(tmp_path, bad):
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    poses, names = _poses(2), ["a.png", "b.png"]
    if bad == "shape":
        poses = poses[:1]
    elif bad == "names":
        names = ["a.png", "a.png"]
    elif bad == "space":
        names = ["a b.png", "c.png"]
    elif bad == "pose":
        poses = poses.copy()
        poses[1, 0, 0] = np.nan
    elif bad == "K":
        K = np.zeros((3, 3))
    with pytest.raises(InputError):
        colmap.write_text_model(tmp_path / "m", K, poses, names, 640, 480)
    assert not (tmp_path / "m" / "images.txt").exists()


def test_read_text_model_malformed(tmp_path):
    with pytest.raises(InputError, match="not found"):
        colmap.read_text_model(tmp_path / "missing")
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n")
    with pytest.raises(InputError, match="not a COLMAP model"):
        colmap.read_text_model(tmp_path)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 7 a.png\n\n")  # camera 7 does not exist
    (tmp_path / "points3D.txt").write_text("")
    with pytest.raises(InputError, match="pycolmap cannot read"):
        colmap.read_text_model(tmp_path)


@pytest.mark.parametrize("version, ok", [("4.2.1", True), ("4.0.0", True), ("3.11.1", False),
                                         ("5.0.0", False), ("dev", False)])
def test_pycolmap_version_check(version, ok):
    if ok:
        colmap.check_pycolmap_version(version)
    else:
        with pytest.raises(DependencyError, match=r"pip install pycolmap==4\.2\.1"):
            colmap.check_pycolmap_version(version)


def test_installed_pycolmap_passes_the_check():
    pycolmap = colmap.require_pycolmap()
    assert pycolmap.__version__.startswith("4.")
