"""``gasmap run PATH -o OUT``: the whole workflow on one sequence.

It writes a one-row scene sheet and the resolved config (defaults, ``--config`` file, ``--set``
overrides) into ``OUT/.gasmap/`` and runs the same Snakemake workflow a ``scenes.tsv`` row would, with
``OUT`` in place of ``results/{scene}``: same rules, same file-level caching (re-running after a
config change re-runs only the stages whose section changed), same outputs.
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Sequence as Seq

import yaml

from gasmap import config as gconfig
from gasmap.errors import ConfigError, GasmapError, InputError
from gasmap.scenes import COLUMNS, parse_intrinsics

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]


def snakefile() -> Path:
    path = REPO / "Snakefile"
    if not path.is_file():
        raise GasmapError(f"workflow not found at {path}: `gasmap run` needs the gasmap source checkout "
                          "(pip install -e .)")
    return path


def prepare(path: Path, out: Path, modality: str, layout: str, intrinsics: str | None,
            config_file: Path | None, overrides: Seq[str]) -> Path:
    """Validate the input and write ``OUT/.gasmap/{scenes.tsv, config/config.yaml}``; return that folder."""
    from gasmap.datasets import open_sequence

    path = path.resolve()
    seq = open_sequence(path, layout or "auto")   # fails early, with the file and the fix
    if modality == "rgbd" and not seq.has_depth:
        raise InputError("sequence has no depth images", path, fix="use --modality mono")
    out = out.resolve()
    scene = out.name
    if not scene or not all(c.isalnum() or c in "-_." for c in scene):
        raise ConfigError(f"-o {out}: the output folder name becomes the scene id and may hold only "
                          "letters, digits, '-', '_' and '.'")
    raw = gconfig.load_raw(config_file)
    for assignment in overrides:
        gconfig.set_dotted(raw, assignment)
    raw.pop("scenes", None)
    raw.pop("results", None)
    gconfig.validate(raw)                          # unknown keys / bad values: one line, before any job
    work = out / ".gasmap"
    (work / "config").mkdir(parents=True, exist_ok=True)
    intr = parse_intrinsics(intrinsics or "", "--intrinsics")
    row = [scene, str(path), seq.layout, modality, ",".join(str(v) for v in intr) if intr else ""]
    (work / "scenes.tsv").write_text("\t".join(COLUMNS) + "\n" + "\t".join(row) + "\n")
    resolved = {"scenes": str(work / "scenes.tsv"), "results": str(out.parent)}
    resolved.update({k: gconfig.to_dict(v) for k, v in gconfig.validate(raw).items()})
    (work / "config" / "config.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))
    return work


def interpreter_first(env=None) -> None:
    """Put the folder of the running interpreter first on ``env``'s PATH (``os.environ`` by default), so
    that the workflow's ``python -m gasmap.<stage>`` jobs run with it: ``.venv/bin/snakemake`` from an
    unactivated venv would otherwise hand them the system python, which imports gasmap from the working
    directory without its dependencies.  ``--use-conda`` jobs put their environment in front of it."""
    env = os.environ if env is None else env
    first = str(Path(sys.executable).parent)
    if env.get("PATH", "").split(os.pathsep)[0] != first:
        env["PATH"] = first + os.pathsep + env.get("PATH", "")


def main(argv: Seq[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gasmap run", description="Run the whole workflow on one sequence.")
    parser.add_argument("path", type=Path, help="sequence folder or video file")
    parser.add_argument("-o", "--output", type=Path, required=True,
                        help="output folder (takes the place of results/{scene}; its name is the scene id)")
    parser.add_argument("--modality", choices=["rgbd", "mono"], default="rgbd")
    parser.add_argument("--layout", default="auto", help="dataset layout (default: detect)")
    parser.add_argument("--intrinsics", help="override: fx,fy,cx,cy,width,height")
    parser.add_argument("--config", type=Path, help="config file (YAML, same sections as config/config.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one config key (repeatable)")
    parser.add_argument("--cores", type=int, default=os.cpu_count() or 1)
    parser.add_argument("-n", "--dry-run", action="store_true", help="show the jobs without running them")
    parser.add_argument("--snakemake-args", default="", help="extra arguments passed to snakemake")
    args = parser.parse_args(argv)

    work = prepare(args.path, args.output, args.modality, args.layout, args.intrinsics, args.config,
                   args.overrides)
    target = args.output.resolve() / "report" / "report.html"
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(snakefile()), "--directory", str(work),
           "--cores", str(args.cores), "--rerun-incomplete", "--show-failed-logs", str(target)]
    if args.dry_run:
        cmd.append("--dry-run")
    cmd += args.snakemake_args.split()
    env = dict(os.environ)
    interpreter_first(env)
    env.setdefault("EGL_PLATFORM", "surfaceless")
    env.setdefault("MPLBACKEND", "Agg")
    log.info("running: %s", " ".join(cmd))
    proc = subprocess.run(cmd, env=env)
    if proc.returncode != 0:
        logs = args.output / "logs"
        where = (f"the logs in {logs}/" if logs.is_dir() else
                 f"Snakemake's message above (no job ran; its log is in {work}/.snakemake/log/)")
        raise GasmapError(f"workflow failed (exit {proc.returncode}); see {where}")
    if not args.dry_run:
        print(f"done: {target}")
    return 0


if __name__ == "__main__":
    from gasmap.cli import entry
    entry(main)
