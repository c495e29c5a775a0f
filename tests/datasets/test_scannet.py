import numpy as np
import pytest

from gasmap.datasets import detect_layout, open_sequence
from gasmap.datasets.scannet import ScanNetSequence
from gasmap.errors import InputError

from dsfix import pose, write_color, write_matrix, write_u16


def gradient_color():
    """16×12 colour whose INTER_AREA resize to 8×6 is exactly 10·x + 20 in every channel."""
    img = np.zeros((12, 16, 3), np.uint8)
    for x in range(16):
        img[:, x] = 10 * (x // 2) + 20
    return img


def make_scannet(root, n=3, fx_depth=8.0, bad_pose=None):
    for i in range(n):
        write_color(root / "color" / f"{i}.png", gradient_color())
        write_u16(root / "depth" / f"{i}.png", np.full((6, 8), 1234))
        if i == bad_pose:
            (root / "pose").mkdir(parents=True, exist_ok=True)
            (root / "pose" / f"{i}.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4) + "\n")
        else:
            write_matrix(root / "pose" / f"{i}.txt", pose(i))
    Kc = np.eye(4)
    Kc[:3, :3] = [[16, 0, 7.5], [0, 16, 5.5], [0, 0, 1]]
    Kd = np.eye(4)
    Kd[:3, :3] = [[fx_depth, 0, 3.5], [0, fx_depth, 2.5], [0, 0, 1]]
    write_matrix(root / "intrinsic" / "intrinsic_color.txt", Kc)
    write_matrix(root / "intrinsic" / "intrinsic_depth.txt", Kd)
    return root


def test_scannet_registration_identity(tmp_path):
    root = make_scannet(tmp_path / "scene0000_00")
    assert detect_layout(root) == "scannet"
    seq = open_sequence(root)
    assert isinstance(seq, ScanNetSequence) and len(seq) == 3 and seq.has_depth and seq.has_gt_poses
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (8.0, 8.0, 3.5, 2.5, 8, 6)
    f = seq[1]
    assert f.color.shape == (6, 8, 3) and f.depth_m.shape == (6, 8)
    assert f.depth_m[3, 3] == pytest.approx(1.234)
    # scaled colour K == depth K: the warp is the identity, colour is the plain resize
    np.testing.assert_array_equal(f.color[:, :, 0], np.tile(10 * np.arange(8) + 20, (6, 1)))
    np.testing.assert_allclose(f.world_from_cam, pose(1), atol=1e-8)
    assert seq.validate() == []


def test_scannet_registration_warp(tmp_path):
    # depth camera with half the focal length sees twice the field: depth pixel u -> colour' pixel 2u - 3.5
    seq = ScanNetSequence(make_scannet(tmp_path / "s", n=1, fx_depth=4.0))
    row = seq[0].color[2, :, 0].astype(int)
    assert row[3] == 45 and row[4] == 65          # 10 * (2.5, 4.5) + 20, bilinear
    assert row[0] == 0                             # outside the colour field of view


def test_scannet_invalid_pose_is_a_warning(tmp_path):
    seq = ScanNetSequence(make_scannet(tmp_path / "s", n=3, bad_pose=1))
    assert seq.infos[1].world_from_cam is None and seq.infos[2].world_from_cam is not None
    assert not seq.has_gt_poses and seq.gt_world_from_cam() is None
    assert seq.valid_pose_mask().tolist() == [True, False, True]
    assert any("1 of 3 poses are invalid" in w for w in seq.validate())


def test_scannet_bad_inputs(tmp_path):
    root = make_scannet(tmp_path / "a")
    (root / "depth" / "2.png").unlink()
    with pytest.raises(InputError, match=r"3 colour vs 2 depth files \(depth/2.png missing\)"):
        ScanNetSequence(root)
    root = make_scannet(tmp_path / "b")
    (root / "intrinsic" / "intrinsic_color.txt").write_text("16 0 7.5 0\n0 16 5.5 0\n0 0 1\n0 0 0 1\n")
    with pytest.raises(InputError, match=r"intrinsic_color.txt:3: expected 4 numbers, got 3"):
        ScanNetSequence(root)
    root = make_scannet(tmp_path / "c")
    write_u16(root / "depth" / "1.png", np.zeros((5, 8)))
    with pytest.raises(InputError, match=r"depth/1.png: depth is 8x5, other depth images are 8x6"):
        ScanNetSequence(root).validate()
