"""The bad-input battery: every malformed input gives exit code 1 and one stderr line naming the file,
never a traceback.  Runs the real CLI (``python -m gasmap.datasets.inspect``) as a subprocess."""

import json
import subprocess
import sys

import numpy as np
import pytest

from dsfix import color_image, pose, write_color, write_matrix, write_u16
from test_replica import make_replica
from test_sun3d import make_sun3d
from test_tum import make_tum


def inspect_cli(*args):
    return subprocess.run([sys.executable, "-m", "gasmap.datasets.inspect", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def _missing(tmp):
    return [tmp / "nope"], "nope"


def _empty(tmp):
    (tmp / "empty").mkdir()
    return [tmp / "empty"], "empty: folder is empty"


def _unknown_content(tmp):
    (tmp / "misc").mkdir()
    (tmp / "misc" / "notes.txt").write_text("hello\n")
    return [tmp / "misc"], "misc: no known dataset layout recognised"


def _unknown_layout(tmp):
    make_sun3d(tmp / "s")
    return [tmp / "s", "--layout", "kitti"], "unknown layout 'kitti'"


def _forced_wrong_layout(tmp):
    write_color(tmp / "imgs" / "a.png", color_image(0))
    return [tmp / "imgs", "--layout", "replica"], "imgs: no results/ folder"


def _count_mismatch(tmp):
    root = make_sun3d(tmp / "s")
    (root / "frame-000009.depth.png").unlink()
    return [root], "3 colour vs 2 depth files (frame-000009.depth.png missing)"


def _unreadable_image(tmp):
    write_color(tmp / "imgs" / "a.png", color_image(0))
    (tmp / "imgs" / "b.png").write_bytes(b"\x89PNG garbage")
    return [tmp / "imgs"], "b.png: cannot read image header"


def _wrong_size_depth(tmp):
    root = make_replica(tmp / "r", n=2)
    write_u16(root / "results" / "depth000001.png", np.zeros((3, 4)))
    return [root], "depth000001.png: depth is 4x3 but the colour image is 8x6"


def _depth_not_uint16(tmp):
    root = make_sun3d(tmp / "s")
    write_color(root / "frame-000008.depth.png", color_image(1))
    return [root], "frame-000008.depth.png: depth must be a 16-bit"


def _malformed_pose(tmp):
    root = make_sun3d(tmp / "s")
    (root / "frame-000008.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n")
    return [root], "frame-000008.pose.txt:3: not a number"


def _non_rigid_pose(tmp):
    root = make_sun3d(tmp / "s")
    write_matrix(root / "frame-000007.pose.txt", np.diag([2.0, 1, 1, 1]))
    return [root], "frame-000007.pose.txt: pose is not a rigid transform"


def _zero_rotation_pose(tmp):
    root = make_replica(tmp / "r", n=2)
    (root / "traj.txt").write_text(" ".join(["0"] * 15 + ["1"]) + "\n" + " ".join(["nan"] * 16) + "\n")
    return [root], "traj.txt:1: pose is not a rigid"


def _non_finite_pose_line2(tmp):
    root = make_replica(tmp / "r", n=2)
    good = " ".join(f"{v:g}" for v in pose(0).reshape(16))
    (root / "traj.txt").write_text(good + "\n" + " ".join(["inf"] * 16) + "\n")
    return [root], "traj.txt:2: non-finite pose"


def _malformed_intrinsics(tmp):
    root = make_sun3d(tmp / "base" / "s")
    (tmp / "base" / "camera-intrinsics.txt").write_text("570 0 320\n0 570\n0 0 1\n")
    return [root], "camera-intrinsics.txt:2: expected 3 numbers, got 2"


def _malformed_cam_params(tmp):
    root = make_replica(tmp / "r", n=1)
    (root / "cam_params.json").write_text('{"camera": {"w": 8,, }}')
    return [root], "cam_params.json:1: not valid JSON"


def _malformed_timestamps(tmp):
    root = make_tum(tmp / "fr3_x")
    (root / "depth.txt").write_text("# depth\n1.005 depth/1.005000.png\n1,010 depth/1.010000.png\n")
    return [root], "depth.txt:3: timestamp '1,010' is not a number"


def _missing_listed_image(tmp):
    root = make_tum(tmp / "fr3_y")
    (root / "rgb" / "1.000000.png").unlink()
    return [root], "1.000000.png: image file not found"


def _seven_scenes_scene(tmp):
    make_sun3d(tmp / "chess" / "seq-01", K=False)
    make_sun3d(tmp / "chess" / "seq-02", K=False)
    return [tmp / "chess"], "pass one sequence folder"


def _corrupt_video(tmp):
    (tmp / "clip.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 64)
    return [tmp / "clip.mp4"], "clip.mp4:"


def _bad_intrinsics_override(tmp):
    root = make_sun3d(tmp / "s")
    return [root, "--intrinsics", "500,500,320"], "--intrinsics: expected 'fx,fy,cx,cy,width,height'"


CASES = [_missing, _empty, _unknown_content, _unknown_layout, _forced_wrong_layout, _count_mismatch,
         _unreadable_image, _wrong_size_depth, _depth_not_uint16, _malformed_pose, _non_rigid_pose,
         _zero_rotation_pose, _non_finite_pose_line2, _malformed_intrinsics, _malformed_cam_params,
         _malformed_timestamps, _missing_listed_image, _seven_scenes_scene, _corrupt_video,
         _bad_intrinsics_override]


@pytest.mark.parametrize("case", CASES, ids=[c.__name__.strip("_") for c in CASES])
def test_bad_input_is_one_line(tmp_path, case):
    args, expected = case(tmp_path)
    proc = inspect_cli(*args)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("gasmap inspect: error: ")
    assert expected in lines[0]
    assert proc.stdout == ""


def test_good_input_json(tmp_path):
    root = make_replica(tmp_path / "room0", n=2)
    proc = inspect_cli(root, "--json")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["layout"] == "replica" and s["frames"] == 2
    assert s["has_depth"] and s["has_gt_poses"] and s["has_masks"]
    assert (s["width"], s["height"]) == (8, 6)
    assert s["intrinsics"] == {"fx": 4.0, "fy": 5.0, "cx": 3.5, "cy": 2.5, "width": 8, "height": 6}
    assert s["depth_per_metre"] == 6553.5 and s["warnings"] == []


def test_reflected_pose_is_refused(tmp_path):
    root = make_sun3d(tmp_path / "s")
    write_matrix(root / "frame-000008.pose.txt", np.diag([1.0, 1.0, -1.0, 1.0]))
    proc = inspect_cli(root)
    assert proc.returncode == 1 and "frame-000008.pose.txt: pose is not a rigid transform" in proc.stderr
