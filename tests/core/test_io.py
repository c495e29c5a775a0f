import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.transforms import make_T
from gasmap.errors import InputError
from gasmap.io import (Keyframe, atomic_path, list_keyframes, read_json, read_keyframe, read_matrix, read_tum,
                       staged_dir, write_json, write_keyframe, write_tum)


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    poses = np.stack([make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3)) for _ in range(5)])
    stamps = np.arange(5) * 0.1 + 1000.0
    write_tum(tmp_path / "t.tum", stamps, poses)
    s2, p2 = read_tum(tmp_path / "t.tum")
    np.testing.assert_allclose(s2, stamps)
    np.testing.assert_allclose(p2, poses, atol=1e-8)


def test_tum_by_hand(tmp_path):
    # identity rotation written as qx qy qz qw = 0 0 0 1, translation 1 2 3
    (tmp_path / "a.txt").write_text("# comment\n5.0 1 2 3 0 0 0 1\n")
    stamps, poses = read_tum(tmp_path / "a.txt")
    assert stamps.tolist() == [5.0]
    np.testing.assert_allclose(poses[0], make_T(np.eye(3), [1, 2, 3]))


@pytest.mark.parametrize("line,msg", [("1 2 3", "expected 8 numbers"), ("1 2 3 4 5 6 7 x", "not a number"),
                                      ("1 2 3 4 0 0 0 0", "zero quaternion"), ("1 nan 3 4 0 0 0 1", "non-finite")])
def test_tum_malformed_lines_name_file_and_line(tmp_path, line, msg):
    f = tmp_path / "bad.txt"
    f.write_text("0 0 0 0 0 0 0 1\n" + line + "\n")
    with pytest.raises(InputError, match=msg) as info:
        read_tum(f)
    assert f"{f}:2" in str(info.value)


def test_read_matrix_checks_shape_and_rigidity(tmp_path):
    f = tmp_path / "pose.txt"
    f.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    np.testing.assert_allclose(read_matrix(f, (4, 4), rigid=True), np.eye(4))
    f.write_text("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match=r"pose.txt:2: expected 4 numbers"):
        read_matrix(f, (4, 4))
    f.write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="not a rigid transform"):
        read_matrix(f, (4, 4), rigid=True)
    f.write_text("1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n")   # a mirror, not a rotation
    with pytest.raises(InputError, match="not a rigid transform"):
        read_matrix(f, (4, 4), rigid=True)
    f.write_text("1 0 0 0\n0 1 0 0\n0 0 1 inf\n0 0 0 1\n")
    with pytest.raises(InputError, match="non-finite"):
        read_matrix(f, (4, 4), rigid=True)


def test_keyframe_round_trip(tmp_path):
    kf = Keyframe(kf=3, frame_index=30, frame_id="frame000030", timestamp=1.5,
                  color=np.full((4, 5, 3), 7, np.uint8), depth_m=np.linspace(0, 2, 20, dtype=np.float32).reshape(4, 5),
                  conf=np.ones((4, 5), np.float32), K=np.eye(3), cam_from_world=make_T(np.eye(3), [1, 0, 0]))
    write_keyframe(tmp_path / "kfs", kf)
    [path] = list_keyframes(tmp_path / "kfs")
    back = read_keyframe(path)
    assert (back.kf, back.frame_index, back.frame_id, back.timestamp) == (3, 30, "frame000030", 1.5)
    np.testing.assert_array_equal(back.color, kf.color)
    np.testing.assert_array_equal(back.depth_m, kf.depth_m)
    np.testing.assert_allclose(back.world_from_cam[:3, 3], [-1, 0, 0])


def test_json_writes_nan_as_null(tmp_path):
    write_json(tmp_path / "m.json", {"a": float("nan"), "b": np.float32(1.5), "c": np.arange(2)})
    assert read_json(tmp_path / "m.json") == {"a": None, "b": 1.5, "c": [0, 1]}
    (tmp_path / "bad.json").write_text("{\n  'a': 1\n}")
    with pytest.raises(InputError, match="bad.json:2"):
        read_json(tmp_path / "bad.json")


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with atomic_path(target) as tmp:
        tmp.write_text("whole")
    assert target.read_text() == "whole"
    assert target.stat().st_mode & 0o044 == 0o044, "results must be readable by the group and others"


def test_staged_dir_replaces_on_success_and_keeps_old_on_failure(tmp_path):
    out = tmp_path / "geometry"
    with staged_dir(out) as tmp:
        (tmp / "a.txt").write_text("1")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "b.txt").write_text("2")
    assert (out / "a.txt").read_text() == "1" and (out / "sub" / "b.txt").read_text() == "2"
    with pytest.raises(RuntimeError):
        with staged_dir(out) as tmp:
            (tmp / "a.txt").write_text("partial")
            raise RuntimeError("stage failed")
    assert (out / "a.txt").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["geometry"]


def test_read_alignment_picks_the_transform_for_the_map_kind(tmp_path):
    import json

    from gasmap.io import read_alignment
    p = tmp_path / "alignment.json"
    S = np.diag([2.0, 2.0, 2.0, 1.0])
    both = {"gt_from_world_se3": np.eye(4).tolist(), "gt_from_world_sim3": S.tolist()}
    p.write_text(json.dumps({**both, "metric": True}))
    T, kind = read_alignment(p)
    assert kind == "se3" and np.allclose(T, np.eye(4))
    p.write_text(json.dumps({**both, "metric": False}))
    T, kind = read_alignment(p)
    assert kind == "sim3" and np.allclose(T, S)
    p.write_text(json.dumps({"gt_from_world_sim3": (2 * np.eye(4)).tolist()}))
    with pytest.raises(InputError, match="last row"):
        read_alignment(p)            # 2·I has last row 0 0 0 2
    p.write_text(json.dumps({"gt_from_world_se3": [1, 2, 3]}))
    with pytest.raises(InputError, match="4×4"):
        read_alignment(p)
    p.write_text(json.dumps({"scale": 1.0}))
    with pytest.raises(InputError, match="re-run the geometry stage"):
        read_alignment(p)
