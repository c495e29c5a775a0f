import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.datasets import detect_layout, open_sequence
from gasmap.datasets.tum import TUMSequence, associate, freiburg_camera
from gasmap.errors import InputError

from dsfix import color_image, write_color, write_u16


def make_tum(root):
    """rgb at 1.0, 2.0, 3.0; depth at 1.005, 2.03 (too far), 2.99; GT at 0.99 / 1.01 and 2.98 / 3.02."""
    rgb, depth = [1.0, 2.0, 3.0], [1.005, 2.03, 2.99]
    lines_rgb, lines_depth = ["# color images"], ["# depth maps"]
    for i, t in enumerate(rgb):
        write_color(root / "rgb" / f"{t:.6f}.png", color_image(i))
        lines_rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
    for i, t in enumerate(depth):
        write_u16(root / "depth" / f"{t:.6f}.png", np.full((6, 8), 5000 * (i + 1)))
        lines_depth.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines_rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(lines_depth) + "\n")
    q20 = Rotation.from_euler("z", 20, degrees=True).as_quat()   # x y z w
    (root / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        "0.990000 0 0 0 0 0 0 1\n"
        f"1.010000 0.2 0 0 {q20[0]} {q20[1]} {q20[2]} {q20[3]}\n"
        "2.980000 1 2 3 0 0 0 1\n"
        "3.020000 1 2 4 0 0 0 1\n")
    return root


def test_tum_association_gt_and_depth(tmp_path):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg1_xyz")
    assert detect_layout(root) == "tum"
    seq = open_sequence(root)
    assert isinstance(seq, TUMSequence)
    assert [i.frame_id for i in seq.infos] == ["1.000000", "3.000000"]   # 2.0 has no depth within 0.02 s
    assert any("1 of 3 colour frames" in w for w in seq.warnings)
    assert seq.infos[0].depth_path.name == "1.005000.png" and seq.infos[1].depth_path.name == "2.990000.png"
    f = seq[0]
    assert f.depth_m[2, 2] == pytest.approx(1.0)          # 5000 / 5000
    assert seq[1].depth_m[0, 0] == pytest.approx(3.0)     # third depth image, 15000 / 5000
    T0 = f.world_from_cam                                   # halfway: 10° about z, t = (0.1, 0, 0)
    np.testing.assert_allclose(T0[:3, 3], [0.1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(T0[:3, :3], Rotation.from_euler("z", 10, degrees=True).as_matrix(), atol=1e-9)
    # t = 3.0 lies between 2.98 and 3.02 (both within 0.02 s): z = 3.5
    np.testing.assert_allclose(seq[1].world_from_cam[:3, 3], [1, 2, 3.5], atol=1e-9)
    K = seq.dataset_intrinsics()
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (517.3, 516.5, 318.6, 255.3, 640, 480)
    K8 = seq.intrinsics                                    # rescaled to the 8x6 test images
    assert (K8.width, K8.height) == (8, 6)
    assert K8.fx == pytest.approx(517.3 / 80) and K8.cx == pytest.approx((318.6 + 0.5) / 80 - 0.5)
    assert f.intrinsics == K8
    warnings = seq.validate()
    assert any("freiburg1 images are distorted" in w for w in warnings)
    assert any("were rescaled" in w for w in warnings)
    # nearest instead of interpolation: 1.0 is 0.01 from both; the first (0.99) wins the tie
    near = TUMSequence(root, gt="nearest")
    np.testing.assert_allclose(near.infos[0].world_from_cam, np.eye(4), atol=1e-12)
    # a tighter max_difference drops GT and depth pairs
    tight = TUMSequence(root, max_difference=0.008)
    assert [i.frame_id for i in tight.infos] == ["1.000000"] and not tight.has_gt_poses


def test_associate_is_unique_and_greedy():
    a = np.array([1.0, 1.01])
    b = np.array([1.008])
    assert associate(a, b, 0.02) == {1: 0}        # the closer colour frame wins the only depth image
    assert associate(np.array([5.0]), b, 0.02) == {}


def test_freiburg_from_name(tmp_path):
    assert freiburg_camera(tmp_path / "rgbd_dataset_freiburg3_long_office_household") == 3
    assert freiburg_camera(tmp_path / "tum_fr2_desk") == 2
    assert freiburg_camera(tmp_path / "frame12") is None
    assert freiburg_camera(tmp_path / "fr1" / "desk") == 1


def test_tum_folder_without_index(tmp_path):
    root = tmp_path / "scene"
    for i, t in enumerate(["10.5", "9.25", "11"]):
        write_color(root / "rgb" / f"{t}.png", color_image(i))
    assert detect_layout(root) == "tum"
    seq = open_sequence(root)
    assert [i.timestamp for i in seq.infos] == [9.25, 10.5, 11.0]
    assert not seq.has_depth and seq.intrinsics is None
    assert any("no intrinsics known" in w for w in seq.validate())


def test_tum_bad_inputs(tmp_path):
    root = make_tum(tmp_path / "fr3_a")
    (root / "rgb.txt").write_text("1.0 rgb/1.000000.png\nabc rgb/2.000000.png\n")
    with pytest.raises(InputError, match=r"rgb.txt:2: timestamp 'abc' is not a number"):
        TUMSequence(root)
    (root / "rgb.txt").write_text("2.0 rgb/2.000000.png\n1.0 rgb/1.000000.png\n")
    with pytest.raises(InputError, match=r"rgb.txt:2: timestamp 1.0 does not increase"):
        TUMSequence(root)
    (root / "rgb.txt").write_text("1.0 rgb/1.000000.png extra\n")
    with pytest.raises(InputError, match=r"rgb.txt:1: expected 'timestamp filename'"):
        TUMSequence(root)
    root = make_tum(tmp_path / "fr3_b")
    (root / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"groundtruth.txt:1: expected 8 numbers"):
        TUMSequence(root)
    root = make_tum(tmp_path / "fr3_c")
    (root / "rgb" / "3.000000.png").unlink()
    with pytest.raises(InputError, match=r"3.000000.png: image file not found"):
        TUMSequence(root).validate()


def test_tum_real_fr3(shared_data):
    root = shared_data / "tum_fr3_long_office_household_superglue"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    assert detect_layout(root) == "tum"
    seq = open_sequence(root)
    assert len(seq) == 17 and not seq.has_depth and not seq.has_gt_poses
    assert seq.infos[0].timestamp == pytest.approx(1341847980.722988)
    assert seq.infos[0].frame_id == "1341847980.722988"
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (535.4, 539.2, 320.1, 247.6, 640, 480)
    assert seq.validate() == []
    assert seq[16].color.shape == (480, 640, 3)


def test_fr1_undistortion_moves_a_point_to_its_pinhole_pixel(tmp_path):
    import cv2
    from gasmap.datasets.tum import TUM_DISTORTION, TUM_INTRINSICS
    fx, fy, cx, cy = TUM_INTRINSICS[1]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    u0, v0 = 500.0, 400.0                      # ideal (pinhole) pixel, far from the centre
    ray = np.array([[(u0 - cx) / fx, (v0 - cy) / fy, 1.0]])
    (ud, vd), = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, np.array(TUM_DISTORTION[1]))[0][:, 0]
    assert np.hypot(ud - u0, vd - v0) > 5      # the distortion is not negligible there
    root = tmp_path / "rgbd_dataset_freiburg1_desk"
    img = np.zeros((480, 640, 3), np.uint8)
    raw = np.zeros((480, 640), np.uint16)
    iu, iv = int(round(ud)), int(round(vd))
    img[iv - 2:iv + 3, iu - 2:iu + 3] = 255
    raw[iv - 2:iv + 3, iu - 2:iu + 3] = 10000
    write_color(root / "rgb" / "1.000000.png", img)
    write_u16(root / "depth" / "1.000000.png", raw)
    f = TUMSequence(root)[0]
    ys, xs = np.nonzero(f.color[:, :, 0] > 127)
    assert abs(xs.mean() - u0) < 1.5 and abs(ys.mean() - v0) < 1.5
    assert set(np.unique(f.depth_m).tolist()) <= {0.0, 2.0}        # nearest: no blended depth values
    dy, dx = np.nonzero(f.depth_m > 0)
    assert abs(dx.mean() - u0) < 1.5 and abs(dy.mean() - v0) < 1.5
    raw_frame = TUMSequence(root, undistort=False)[0]
    np.testing.assert_array_equal(raw_frame.color, img)
    assert any("not undistorted" in w for w in TUMSequence(root, undistort=False).validate())
