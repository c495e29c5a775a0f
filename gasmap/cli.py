"""The ``gasmap`` command and the one error boundary every stage's ``__main__`` goes through.

``gasmap <command> ...`` dispatches to the module that owns the command; each module has a
``main(argv)`` that parses its own arguments, so ``python -m gasmap.<stage>`` (what the Snakemake
rules call) and ``gasmap <stage>`` are the same code.  Known errors (:class:`GasmapError`) become one
line on stderr and exit code 1; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from pathlib import Path
from typing import Callable, Sequence

from gasmap.errors import GasmapError

#: command -> ("module:function" taking argv, help).  ``python -m <module>`` runs the same function.
COMMANDS: dict[str, tuple[str, str]] = {
    "inspect": ("gasmap.datasets.inspect:main", "validate a sequence and print what it holds"),
    "synth": ("gasmap.synth.generate:main", "generate a synthetic indoor scene with full ground truth"),
    "run": ("gasmap.runner:main", "run the whole workflow on one sequence"),
    "subsample": ("gasmap.subsample:main", "stage: pick the frames to process (frames.csv)"),
    "geometry": ("gasmap.geometry.stage:main", "stage: triplet SLAM, loop closure, dense map"),
    "colmap": ("gasmap.geometry.colmap:main", "stage: pycolmap SfM check of the geometry"),
    "semantics": ("gasmap.semantics.stage:main", "stage: detection, segmentation, 3D instance fusion"),
    "floorplan": ("gasmap.floorplan.stage:main", "stage: 2D semantic floorplan"),
    "baseline": ("gasmap.baselines.stage:main", "stage: ORB-style sparse baseline"),
    "report": ("gasmap.report.stage:main", "stage: benchmark report"),
    "summary": ("gasmap.report.summary:main", "dataset-level summary across scenes"),
}


def setup_logging() -> None:
    level = os.environ.get("GASMAP_LOG", "INFO").upper()
    logging.basicConfig(level=getattr(logging, level, logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")


def entry(main: Callable[[Sequence[str] | None], object], argv: Sequence[str] | None = None,
          prog: str = "gasmap") -> None:
    """Run ``main(argv)`` behind the error boundary and exit with its status."""
    setup_logging()
    try:
        rc = main(argv)
    except GasmapError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(int(rc or 0))


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="gasmap", description="Semantic mapping of indoor sequences.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        sys.exit(0)
    if argv[0] == "--version":
        from gasmap import __version__
        print(__version__)
        sys.exit(0)
    command = argv[0]
    if command not in COMMANDS:
        parser.print_usage(sys.stderr)
        print(f"gasmap: error: unknown command {command!r} (commands: {', '.join(COMMANDS)})", file=sys.stderr)
        sys.exit(1)
    module_name, func = COMMANDS[command][0].split(":")
    entry(getattr(importlib.import_module(module_name), func), argv[1:], prog=f"gasmap {command}")


SCENE_HELP = "scene spec as JSON text or a JSON file (scene, path, layout, modality, intrinsics)"


def stage_args(argv: Sequence[str] | None, prog: str, doc: str, section: str,
               inputs: dict[str, str], output_help: str = "output folder", scene_required: bool = True):
    """The command line every workflow stage shares, parsed: ``--scene``, the stage's input paths
    (``inputs``: flag -> help; a help ending in "(optional)" makes the flag optional), ``-o/--output``
    and ``--conf``/``--set`` for its own config section.  Returns ``(args, conf)``; input paths and the
    output are :class:`~pathlib.Path` objects (``None`` for an omitted optional input)."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.strip().splitlines()[0])
    parser.add_argument("--scene", required=scene_required, help=SCENE_HELP)
    for flag, help_text in inputs.items():
        parser.add_argument(flag, type=Path, required=not help_text.endswith("(optional)"), help=help_text)
    parser.add_argument("-o", "--output", "--out", dest="output", required=True, type=Path, help=output_help)
    add_conf_argument(parser, section)
    args = parser.parse_args(argv)
    return args, conf_from_args(args, section)


def add_conf_argument(parser: argparse.ArgumentParser, section: str) -> None:
    """``--conf JSON`` (the stage's own config section, as the Snakemake rule passes it) and
    ``--set key=value`` overrides within that section."""
    parser.add_argument("--conf", default="{}", help=f"the '{section}' config section as JSON")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override one key of the '{section}' section (repeatable)")


def conf_from_args(args: argparse.Namespace, section: str):
    """Parse ``--conf``/``--set`` into the stage's typed config object."""
    import json

    from gasmap import config
    from gasmap.errors import ConfigError
    try:
        raw = json.loads(args.conf) if args.conf.strip() else {}
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--conf: not valid JSON ({exc})") from None
    wrapped = {section: raw}
    for assignment in args.overrides:
        key = assignment if assignment.startswith(section + ".") else f"{section}.{assignment}"
        config.set_dotted(wrapped, key)
    return config.parse_section(section, wrapped[section])


if __name__ == "__main__":  # pragma: no cover
    main()
