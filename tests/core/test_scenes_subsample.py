import subprocess
import sys

import numpy as np
import pytest

from gasmap.core.transforms import make_T
from gasmap.datasets.base import FrameInfo
from gasmap.errors import ConfigError, InputError
from gasmap.scenes import SceneSpec, read_scenes
from gasmap.subsample import read_frames_csv, select, write_frames_csv
from gasmap.subsample_config import SubsampleConfig


def _sheet(tmp_path, body):
    p = tmp_path / "scenes.tsv"
    p.write_text("scene\tpath\tlayout\tmodality\tintrinsics\n" + body)
    return p


def test_read_scenes(tmp_path):
    p = _sheet(tmp_path, "a\tdata/a\tsun3d\trgbd\t\n# comment\nb\t/abs/b\t\tmono\t500,500,320,240,640,480\n")
    a, b = read_scenes(p, base=tmp_path)
    assert a == SceneSpec("a", str(tmp_path / "data/a"), "sun3d", "rgbd", None)
    assert b.layout == "auto" and b.modality == "mono"
    assert b.camera().K[0, 2] == 320 and b.camera().width == 640
    assert SceneSpec.from_json(b.to_json()) == b


@pytest.mark.parametrize("body,msg", [
    ("a\tp\tbogus\trgbd\t\n", "scenes.tsv:2: unknown layout 'bogus'"),
    ("a\tp\t\tstereo\t\n", "modality must be rgbd or mono"),
    ("a\tp\t\t\t\na\tq\t\t\t\n", "scenes.tsv:3: duplicate scene id 'a'"),
    ("a b\tp\t\t\t\n", "may hold only"),
    ("a\tp\t\t\t1,2,3\n", "fx,fy,cx,cy,width,height"),
    ("", "no scenes listed"),
])
def test_bad_scene_sheets_name_the_line(tmp_path, body, msg):
    with pytest.raises(ConfigError, match=msg):
        read_scenes(_sheet(tmp_path, body))


def test_scene_sheet_header_checked(tmp_path):
    p = tmp_path / "s.tsv"
    p.write_text("scene\tpth\nx\ty\n")
    with pytest.raises(ConfigError, match="lacks column 'path'"):
        read_scenes(p)


def _infos(n, step_m=0.01):
    return [FrameInfo(i, f"f{i}", i / 30, None, None, make_T(np.eye(3), [i * step_m, 0, 0])) for i in range(n)]


def test_select_stride_start_and_cap():
    infos = _infos(35)
    assert [i.index for i in select(infos, SubsampleConfig(stride=10))] == [0, 10, 20, 30]
    assert [i.index for i in select(infos, SubsampleConfig(stride=10, start=5, max_frames=2))] == [5, 15]


def test_select_motion_keyframes():
    infos = _infos(50, step_m=0.01)          # 1 cm per frame
    kept = select(infos, SubsampleConfig(stride=1, min_translation_m=0.095, min_rotation_deg=90))
    # a frame is kept once the camera moved at least 9.5 cm (10 frames) since the last kept one
    assert [i.index for i in kept] == [0, 10, 20, 30, 40]


def test_frames_csv_round_trip_and_errors(tmp_path):
    infos = _infos(3)
    write_frames_csv(tmp_path / "frames.csv", infos)
    rows = read_frames_csv(tmp_path / "frames.csv")
    assert [r["index"] for r in rows] == [0, 1, 2] and rows[1]["timestamp"] == pytest.approx(1 / 30, abs=1e-6)
    (tmp_path / "bad.csv").write_text("index,frame_id,timestamp,source_path\nx,f,0,\n")
    with pytest.raises(InputError, match="bad.csv:2"):
        read_frames_csv(tmp_path / "bad.csv")


def test_cli_turns_known_errors_into_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "gasmap", "subsample", "--scene", "{not json", "-o",
                           str(tmp_path / "f.csv")], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "--scene" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "gasmap", "nosuchcommand"], capture_output=True, text=True)
    assert proc.returncode == 1 and "unknown command" in proc.stderr


def test_scene_json_from_text_or_file(tmp_path):
    spec = SceneSpec("s", "/data/s", "tum", "mono", None)
    (tmp_path / "scene.json").write_text(spec.to_json())
    assert SceneSpec.from_json(str(tmp_path / "scene.json")) == spec
    assert SceneSpec.from_json(spec.to_json()) == spec
    for bad in ('{"scene": "x"}', "[1, 2]", "{oops"):
        with pytest.raises(ConfigError, match="--scene"):
            SceneSpec.from_json(bad)
