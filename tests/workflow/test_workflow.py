"""The Snakemake workflow: lint-clean, a dry run over the default sheet, and validation before any job."""

import os
import subprocess
import sys
from pathlib import Path

import yaml

from gasmap.runner import interpreter_first

REPO = Path(__file__).resolve().parents[2]


def snakemake(args, cwd):
    env = dict(os.environ)
    interpreter_first(env)
    return subprocess.run([sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
                           "--directory", str(cwd), *args], capture_output=True, text=True, env=env, timeout=300)


def write_config(tmp_path, sheet_rows, **overrides):
    sheet = tmp_path / "scenes.tsv"
    sheet.write_text("scene\tpath\tlayout\tmodality\tintrinsics\n" + "".join(r + "\n" for r in sheet_rows))
    conf = yaml.safe_load((REPO / "config/config.yaml").read_text())
    conf["scenes"] = str(sheet)
    conf["results"] = str(tmp_path / "results")
    for key, value in overrides.items():
        section, name = key.split("__")
        conf.setdefault(section, {})[name] = value
    cfg = tmp_path / "config.yaml"
    cfg.write_text(yaml.safe_dump(conf))
    return cfg


def test_lint_is_clean():
    proc = subprocess.run([sys.executable, "-m", "snakemake", "--lint"], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Congratulations" in proc.stdout + proc.stderr


def test_dry_run_plans_every_stage(tmp_path):
    cfg = write_config(tmp_path, ["demo\tresources/synth/seed0\treplica\trgbd\t",
                                  "other\tresources/synth/seed3\treplica\tmono\t"])
    proc = snakemake(["--configfile", str(cfg), "-n"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout + proc.stderr
    for rule in ("synth", "subsample", "geometry", "colmap", "semantics", "floorplan", "baseline", "report",
                 "summary"):
        assert f"rule {rule}:" in out, rule
    # two synthetic scenes -> two synth jobs, one summary
    assert out.count("rule synth:") == 2 and out.count("rule summary:") == 1


def test_the_baseline_of_an_uncalibrated_image_folder_waits_for_the_geometry_stages_camera(tmp_path):
    images = tmp_path / "imgs"
    images.mkdir()
    for i in range(3):
        (images / f"{i:03d}.png").write_bytes(b"")
    cfg = write_config(tmp_path, [f"plain\t{images}\t\tmono\t",
                                  f"calibrated\t{images}\timages\tmono\t500,500,320,240,640,480"])
    proc = snakemake(["--configfile", str(cfg), "-n", "-p"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    baseline = [line for line in (proc.stdout + proc.stderr).splitlines() if "python -m gasmap.baselines" in line]
    assert len(baseline) == 2
    plain = next(line for line in baseline if '"scene": "plain"' in line)
    calibrated = next(line for line in baseline if '"scene": "calibrated"' in line)
    assert "--geometry" in plain and "plain/geometry/metrics.json" in plain
    assert "--geometry" not in calibrated


def test_unknown_config_key_stops_before_any_job(tmp_path):
    cfg = write_config(tmp_path, ["demo\tresources/synth/seed0\treplica\trgbd\t"], geometry__windw=3)
    proc = snakemake(["--configfile", str(cfg), "-n"], tmp_path)
    assert proc.returncode != 0
    assert "windw" in proc.stdout + proc.stderr


def test_bad_scene_sheet_stops_before_any_job(tmp_path):
    cfg = write_config(tmp_path, ["demo\tresources/synth/seed0\tnolayout\trgbd\t"])
    proc = snakemake(["--configfile", str(cfg), "-n"], tmp_path)
    assert proc.returncode != 0
    assert "nolayout" in proc.stdout + proc.stderr


def test_profiles_parse():
    for name in ("local", "slurm"):
        data = yaml.safe_load((REPO / "profiles" / name / "config.yaml").read_text())
        assert isinstance(data, dict) and data
    slurm = yaml.safe_load((REPO / "profiles/slurm/config.yaml").read_text())
    assert slurm["executor"] == "slurm"
    assert "geometry" in slurm["set-resources"]


def test_jobs_run_with_the_interpreter_that_runs_snakemake(tmp_path):
    """`.venv/bin/snakemake ...` without an activated venv (the README's command): the jobs' `python` is the
    venv's, not whatever python comes first on PATH (here: a system python without gasmap's dependencies,
    or none)."""
    import cv2
    import numpy as np
    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(images / f"{i:03d}.png"), (rng.random((48, 64, 3)) * 255).astype(np.uint8))
    cfg = write_config(tmp_path, [f"tiny\t{images}\timages\tmono\t50,50,31.5,23.5,64,48"], subsample__stride=1)
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    venv_bin = Path(sys.executable).parent.resolve()
    env["PATH"] = os.pathsep.join(d for d in os.environ.get("PATH", "").split(os.pathsep)
                                  if d and Path(d).resolve() != venv_bin)
    proc = subprocess.run([sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
                           "--directory", str(tmp_path), "--configfile", str(cfg), "--cores", "1",
                           str(tmp_path / "results/tiny/frames.csv")], capture_output=True, text=True, env=env,
                          timeout=300)
    log = tmp_path / "results/tiny/logs/subsample.log"
    assert proc.returncode == 0, proc.stderr[-3000:] + (log.read_text() if log.is_file() else "")
    assert len((tmp_path / "results/tiny/frames.csv").read_text().splitlines()) == 4   # header + 3 frames
