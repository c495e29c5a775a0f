import json

import numpy as np
import pytest

from gasmap.datasets import detect_layout, open_sequence
from gasmap.datasets.replica import ReplicaSequence, read_traj, write_traj
from gasmap.errors import InputError

from dsfix import color_image, depth_raw, pose, write_color, write_u16


def make_replica(root, n=3, cam=True, masks=True, ext="png"):
    res = root / "results"
    for i in range(n):
        write_color(res / f"frame{i:06d}.{ext}", color_image(i))
        write_u16(res / f"depth{i:06d}.png", depth_raw(i))
        if masks:
            write_u16(root / "gt" / "masks" / f"instance{i:06d}.png", np.full((6, 8), i + 1))
            write_u16(root / "gt" / "masks" / f"class{i:06d}.png", np.full((6, 8), 62))
    write_traj(root / "traj.txt", [pose(i) for i in range(n)])
    if cam:
        (root / "cam_params.json").write_text(json.dumps(
            {"camera": {"w": 8, "h": 6, "fx": 4.0, "fy": 5.0, "cx": 3.5, "cy": 2.5, "scale": 6553.5}}))
    return root


def test_replica_values(tmp_path):
    root = make_replica(tmp_path / "room0")
    assert detect_layout(root) == "replica"
    seq = open_sequence(root)
    assert isinstance(seq, ReplicaSequence) and len(seq) == 3
    assert seq.has_depth and seq.has_gt_poses and seq.has_masks
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (4.0, 5.0, 3.5, 2.5, 8, 6)
    f = seq[1]
    assert f.color.dtype == np.uint8 and f.color.shape == (6, 8, 3)
    np.testing.assert_array_equal(f.color, color_image(1))           # PNG: lossless, RGB order kept
    raw = depth_raw(1)
    assert f.depth_m.dtype == np.float32
    assert f.depth_m[0, 0] == 0.0
    assert f.depth_m[2, 3] == pytest.approx(raw[2, 3] / 6553.5, rel=1e-6)
    np.testing.assert_allclose(f.world_from_cam, pose(1), atol=1e-9)
    assert f.timestamp == pytest.approx(1 / 30)
    assert f.instance_mask.dtype == np.int32 and int(f.instance_mask[0, 0]) == 2
    assert int(f.semantic_mask[5, 7]) == 62
    assert seq.validate() == []


def test_traj_round_trip_and_row_major(tmp_path):
    T = pose(2)
    write_traj(tmp_path / "traj.txt", [T])
    line = (tmp_path / "traj.txt").read_text().split()
    assert float(line[3]) == pytest.approx(0.2)      # row-major: 4th number is t_x
    assert float(line[12]) == 0.0 and float(line[15]) == 1.0
    np.testing.assert_allclose(read_traj(tmp_path / "traj.txt")[0], T, atol=1e-9)


def test_replica_defaults_without_cam_params(tmp_path):
    root = tmp_path / "office0"
    write_color(root / "results" / "frame000000.jpg", np.zeros((680, 1200, 3), np.uint8))
    seq = ReplicaSequence(root)
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (600.0, 600.0, 599.5, 339.5, 1200, 680)
    assert not seq.has_depth and not seq.has_gt_poses and not seq.has_masks
    # cam_params.json in the parent folder (as NICE-SLAM ships Replica) is found too
    (tmp_path / "cam_params.json").write_text(json.dumps(
        {"camera": {"w": 1200, "h": 680, "fx": 610.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}}))
    assert ReplicaSequence(root).intrinsics.fx == 610.0


def test_replica_bad_inputs(tmp_path):
    root = make_replica(tmp_path / "a", n=3)
    (root / "results" / "depth000002.png").unlink()
    with pytest.raises(InputError, match="depth000002.png missing"):
        ReplicaSequence(root)
    root = make_replica(tmp_path / "b", n=3)
    lines = (root / "traj.txt").read_text().splitlines()
    (root / "traj.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(InputError, match="2 poses for 3 frames"):
        ReplicaSequence(root)
    (root / "traj.txt").write_text("\n".join(lines[:2] + ["1 0 0 0 0 1 0 0 0 0 1 0 0 0 nan 1"]) + "\n")
    with pytest.raises(InputError, match=r"traj.txt:3: non-finite"):
        ReplicaSequence(root)
    (root / "traj.txt").write_text("\n".join(lines[:2] + ["2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"]) + "\n")
    with pytest.raises(InputError, match=r"traj.txt:3: pose is not a rigid"):
        ReplicaSequence(root)
    root = make_replica(tmp_path / "c", n=2)
    (root / "gt" / "masks" / "class000001.png").unlink()
    with pytest.raises(InputError, match="class000001.png missing"):
        ReplicaSequence(root)
    root = make_replica(tmp_path / "d", n=2)
    write_u16(root / "results" / "depth000001.png", np.zeros((3, 4)))
    with pytest.raises(InputError, match=r"depth000001.png: depth is 4x3 but the colour image is 8x6"):
        ReplicaSequence(root).validate()


@pytest.mark.slow
def test_replica_reads_gasmap_synth(tmp_path):
    from gasmap.errors import ConfigError
    from gasmap.synth.generate import main as synth
    try:
        synth([str(tmp_path / "syn"), "--seed", "1", "--frames", "4", "--objects", "6", "--width", "80",
               "--height", "60"])
    except ConfigError as exc:   # the generator is another area's; this test is about reading its output
        pytest.skip(f"gasmap synth could not build the scene: {exc}")
    seq = open_sequence(tmp_path / "syn")
    assert seq.layout == "replica" and len(seq) == 4
    assert seq.has_depth and seq.has_gt_poses and seq.has_masks and seq.validate(decode=True) == []
    f = seq[0]
    assert f.depth_m.shape == (60, 80) and f.instance_mask.shape == (60, 80) and f.instance_mask.max() > 0
