"""``gasmap run``: the one-sequence front door writes its sheet and config, then plans the workflow."""

import subprocess
import sys

import cv2
import numpy as np
import yaml


def image_folder(tmp_path):
    folder = tmp_path / "walk"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:04d}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    return folder


def gasmap(*args):
    return subprocess.run([sys.executable, "-m", "gasmap", *args], capture_output=True, text=True, timeout=300)


def test_dry_run_writes_sheet_and_resolved_config(tmp_path):
    out = tmp_path / "walk_out"
    proc = gasmap("run", str(image_folder(tmp_path)), "-o", str(out), "--modality", "mono",
                  "--intrinsics", "50,50,32,24,64,48", "--set", "subsample.stride=1", "--dry-run", "--cores", "1")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    sheet = (out / ".gasmap" / "scenes.tsv").read_text().splitlines()
    assert sheet[0].split("\t") == ["scene", "path", "layout", "modality", "intrinsics"]
    row = sheet[1].split("\t")
    assert row[0] == "walk_out" and row[2] == "images" and row[3] == "mono"
    assert [float(v) for v in row[4].split(",")] == [50, 50, 32, 24, 64, 48]
    conf = yaml.safe_load((out / ".gasmap" / "config" / "config.yaml").read_text())
    assert conf["subsample"]["stride"] == 1
    assert conf["results"] == str(tmp_path)
    for rule in ("subsample", "geometry", "semantics", "floorplan", "report"):
        assert rule in proc.stdout + proc.stderr
    assert not (out / "geometry").exists()           # a dry run writes no stage output


def test_unknown_key_is_one_line_before_any_job(tmp_path):
    out = tmp_path / "walk_out"
    proc = gasmap("run", str(image_folder(tmp_path)), "-o", str(out), "--modality", "mono",
                  "--set", "geometry.no_such_key=1")
    assert proc.returncode == 1
    assert "no_such_key" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (out / ".gasmap").exists()


def test_rgbd_without_depth_names_the_fix(tmp_path):
    proc = gasmap("run", str(image_folder(tmp_path)), "-o", str(tmp_path / "o"), "--modality", "rgbd")
    assert proc.returncode == 1 and "--modality mono" in proc.stderr
