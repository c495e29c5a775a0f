"""The Snakemake workflow: lint-clean, a dry run over the default sheet, and validation before any job."""

import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]


def snakemake(args, cwd):
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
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
