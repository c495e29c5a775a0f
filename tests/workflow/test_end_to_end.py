"""A tiny synthetic scene through the whole workflow with `gasmap run`-equivalent Snakemake calls:
every stage runs, every declared output exists and parses, and a config change re-runs only the
stages it concerns (file-level caching)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from gasmap.runner import interpreter_first

REPO = Path(__file__).resolve().parents[2]

TINY = {
    "synth": {"rooms": 1, "num_objects": 6, "frames": 80, "width": 160, "height": 120},
    "subsample": {"stride": 4},
}


def _env():
    env = dict(os.environ)
    interpreter_first(env)
    env.setdefault("EGL_PLATFORM", "surfaceless")
    env.setdefault("MPLBACKEND", "Agg")
    return env


def _snakemake(work, cfg, *extra):
    return subprocess.run([sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
                           "--directory", str(work), "--configfile", str(cfg), "--cores", "2", *extra],
                          capture_output=True, text=True, env=_env(), timeout=1800)


@pytest.fixture(scope="module")
def workflow_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("e2e")
    (work / "scenes.tsv").write_text("scene\tpath\tlayout\tmodality\tintrinsics\n"
                                     "tiny\tresources/synth/seed7\treplica\trgbd\t\n")
    conf = yaml.safe_load((REPO / "config/config.yaml").read_text())
    conf["scenes"] = "scenes.tsv"
    conf["results"] = "results"
    for section, values in TINY.items():
        conf[section].update(values)
    cfg = work / "config.yaml"
    cfg.write_text(yaml.safe_dump(conf))
    proc = _snakemake(work, cfg)
    if proc.returncode != 0:
        logs = "\n".join(f"== {p}\n{p.read_text()[-3000:]}" for p in sorted((work / "results/tiny/logs").glob("*.log")))
        pytest.fail(f"workflow failed:\n{proc.stderr[-4000:]}\n{logs}")
    return work, cfg, conf


def test_every_stage_writes_its_outputs(workflow_run):
    work, _, _ = workflow_run
    res = work / "results" / "tiny"
    for rel in ["frames.csv", "geometry/trajectory.tum", "geometry/cam_from_world.npz", "geometry/mesh.ply",
                "geometry/map.ply", "geometry/metrics.json", "colmap/metrics.json", "semantics/objects.json",
                "semantics/metrics.json", "floorplan/floorplan.png", "floorplan/floorplan.json",
                "floorplan/metrics.json", "baseline/trajectory.tum", "baseline/metrics.json",
                "report/report.html", "report/metrics.json", "report/summary.csv"]:
        assert (res / rel).is_file() and (res / rel).stat().st_size > 0, rel
    assert (work / "results/summary/summary.html").is_file()
    frames = (res / "frames.csv").read_text().splitlines()
    assert len(frames) == 1 + 80 // 4
    metrics = json.loads((res / "report/metrics.json").read_text())
    assert "gasmap" in metrics and "orb_baseline" in metrics
    geo = json.loads((res / "geometry/metrics.json").read_text())
    assert geo["keyframes"] >= 1 and "ate_rmse_m" in geo
    html = (res / "report/report.html").read_text()
    assert "data:image/png;base64" in html


def test_config_change_reruns_only_downstream_stages(workflow_run):
    work, cfg, conf = workflow_run
    conf["floorplan"]["resolution_m"] = conf["floorplan"]["resolution_m"] * 2
    cfg2 = work / "config2.yaml"
    cfg2.write_text(yaml.safe_dump(conf))
    proc = _snakemake(work, cfg2, "-n")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout + proc.stderr
    assert "rule floorplan:" in out and "rule report:" in out
    for upstream in ("synth", "subsample", "geometry", "semantics", "colmap", "baseline"):
        assert f"rule {upstream}:" not in out, upstream
