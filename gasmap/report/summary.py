"""Dataset-level summary across scenes.

``python -m gasmap.report.summary REPORT_METRICS_JSON... -o OUT_DIR`` reads the ``report/metrics.json``
of every scene and writes ``OUT_DIR/summary.csv`` (one row per scene and method, the compared metrics of
:data:`gasmap.report.stage.COMPARED_KEYS` (for COLMAP its Sim(3) ATE and map metrics), plus a ``mean`` row per method over the scenes where the value
exists, with the count) and ``OUT_DIR/summary.html`` (the same table, the completion-ratio bar chart
per scene, and the gasmap/ORB completion ratio factor per scene).
"""

from __future__ import annotations

import argparse
import csv
import logging
from pathlib import Path
from typing import Sequence as Seq

import numpy as np

from gasmap.errors import InputError
from gasmap.io import atomic_path, read_json, staged_dir
from gasmap.report import html
from gasmap.report.stage import COMPARED_KEYS, _fmt

log = logging.getLogger(__name__)

SUMMARY_METHODS = ("gasmap", "orb_baseline", "colmap")
#: the COLMAP columns that share a name with the compared metrics
COLMAP_SHARED = ("recon_accuracy_m", "recon_completion_m", "recon_completion_ratio_5cm", "points",
                 "map_density_pts_per_m2")
#: compared metrics that COLMAP's report section holds under another name
COLMAP_RENAMED = {"ate_sim3_rmse_m": "colmap_ate_sim3_rmse_m"}


def read_report_metrics(path: str | Path) -> dict:
    """One scene's ``report/metrics.json``, checked for the keys the summary needs."""
    data = read_json(path)
    if not isinstance(data, dict) or "scene" not in data or "gasmap" not in data or "orb_baseline" not in data:
        raise InputError("not a report metrics.json (needs 'scene', 'gasmap' and 'orb_baseline')", path,
                         fix="pass the report/metrics.json files written by `python -m gasmap.report`")
    for m in ("gasmap", "orb_baseline"):
        if not isinstance(data[m], dict):
            raise InputError(f"'{m}' must be an object of metrics", path)
    return data


def summarize(reports: list[dict]) -> list[dict]:
    """Rows ``{"scene", "method", <COMPARED_KEYS>...}`` per scene and method, then ``mean`` rows."""
    rows = []
    for rep in reports:
        for m in SUMMARY_METHODS:
            vals = rep.get(m) or {}
            if m == "colmap":
                row = {k: vals.get(COLMAP_RENAMED.get(k, k)) if k in COLMAP_SHARED or k in COLMAP_RENAMED
                       else None for k in COMPARED_KEYS}
            else:
                row = {k: vals.get(k) for k in COMPARED_KEYS}
            rows.append({"scene": rep["scene"], "method": m, **row})
    for m in SUMMARY_METHODS:
        mean = {"scene": "mean", "method": m}
        for k in COMPARED_KEYS:
            v = [r[k] for r in rows if r["method"] == m and r["scene"] != "mean"
                 and isinstance(r[k], (int, float)) and np.isfinite(r[k])]
            mean[k] = float(np.mean(v)) if v else None
            mean[f"{k}__n"] = len(v)
        rows.append(mean)
    return rows


def run(report_paths: Seq[str | Path], out: str | Path) -> Path:
    if not report_paths:
        raise InputError("no report metrics.json given", fix="pass one results/{scene}/report/metrics.json per scene")
    from gasmap.report import figures

    reports = [read_report_metrics(p) for p in report_paths]
    scenes = [r["scene"] for r in reports]
    dup = sorted({s for s in scenes if scenes.count(s) > 1})
    if dup:
        raise InputError(f"scene {dup[0]!r} appears twice", report_paths[scenes.index(dup[0])],
                         fix="pass each scene's report once")
    rows = summarize(reports)
    ratios = {m: [(r.get(m) or {}).get("recon_completion_ratio_5cm") for r in reports] for m in SUMMARY_METHODS}
    accuracy = {m: [(r.get(m) or {}).get("recon_accuracy_m") for r in reports] for m in SUMMARY_METHODS}
    png = figures.summary_figure(scenes, ratios, accuracy=accuracy)

    page = html.Page("gasmap dataset summary")
    page.h1(f"gasmap dataset summary ({len(reports)} scenes)")
    page.p("Per scene and method, the metrics of each scene report (same names as geometry/metrics.json). "
           "The mean row averages the scenes where the value exists (n in brackets).")
    page.figure(png, "Left: completion ratio at 5 cm per scene (gasmap's factor over the ORB baseline above each "
                     "scene). Right: accuracy, the mean distance of each map's points to the scene's reference.")
    factor_rows = []
    for rep in reports:
        g = (rep.get("gasmap") or {}).get("recon_completion_ratio_5cm")
        o = (rep.get("orb_baseline") or {}).get("recon_completion_ratio_5cm")
        ref = (rep.get("reference") or {}).get("description") or "n/a"
        factor = f"{g / o:.2f}×" if isinstance(g, (int, float)) and isinstance(o, (int, float)) and o > 0 else "n/a"
        factor_rows.append([rep["scene"], _fmt(g, "ratio"), _fmt(o, "ratio"), factor, ref])
    page.h2("Completion ratio: gasmap over ORB baseline")
    page.table(["scene", "gasmap", "ORB baseline", "gasmap / ORB", "reference"], factor_rows)
    page.h2("All metrics")
    header = ["scene", "method"] + list(COMPARED_KEYS)
    body = []
    for r in rows:
        cells = [r["scene"], r["method"]]
        for k in COMPARED_KEYS:
            s = _fmt(r[k], k)
            if r["scene"] == "mean":
                s += f" (n={r[f'{k}__n']})"
            cells.append(s)
        body.append(cells)
    page.table(header, body)

    with staged_dir(out) as tmp:
        with atomic_path(tmp / "summary.csv") as p:
            with open(p, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(header)
                for r in rows:
                    w.writerow([r["scene"], r["method"]] + ["" if r[k] is None else r[k] for k in COMPARED_KEYS])
        (tmp / "summary.html").write_text(page.render(), encoding="utf-8")
    log.info("summary of %d scenes written to %s", len(reports), out)
    return Path(out)


def main(argv: Seq[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gasmap summary", description=__doc__.splitlines()[0])
    parser.add_argument("reports", nargs="+", type=Path, help="results/{scene}/report/metrics.json files")
    parser.add_argument("-o", "--output", required=True, type=Path, help="output folder")
    args = parser.parse_args(argv)
    run(args.reports, args.output)
    return 0


if __name__ == "__main__":
    from gasmap.cli import entry
    entry(main, prog="gasmap summary")
