"""``gasmap inspect PATH [--layout L] [--json]``: validate a whole sequence and say what it holds.

Validation is the adapter's :meth:`~gasmap.datasets.base.Sequence.validate` (every file present, every
pose a finite rigid transform, every image header readable, consistent sizes, depth uint16 at the colour
size, matching counts); the first error is one line on stderr and exit code 1 (through
:func:`gasmap.cli.entry`).  ``--json`` prints one JSON object on stdout instead of the text summary.
"""

from __future__ import annotations

import argparse
import inspect as pyinspect
import json
import logging
from typing import Sequence as Seq

from gasmap.datasets import layout_class, open_sequence
from gasmap.datasets._common import IndexedSequence
from gasmap.datasets.base import Sequence
from gasmap.errors import ConfigError, InputError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gasmap inspect", description=__doc__.split("\n\n")[0])
    p.add_argument("path", help="sequence folder or video file")
    p.add_argument("--layout", default="auto",
                   help="force a layout (auto, tum, replica, scannet, sun3d, images, video)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the text summary")
    p.add_argument("--intrinsics", default="", metavar="FX,FY,CX,CY,W,H", help="intrinsics override")
    p.add_argument("--decode", action="store_true",
                   help="also decode every image (slower; catches truncated files a header read misses)")
    p.add_argument("--option", dest="options", action="append", default=[], metavar="KEY=VALUE",
                   help="adapter option, e.g. stride=5 (video), max_difference=0.03 (tum); repeatable")
    return p


def parse_options(items: list[str], cls: type[Sequence]) -> dict:
    """``KEY=VALUE`` strings -> keyword arguments of the adapter's constructor (checked by name)."""
    from gasmap.config import parse_value
    allowed = [n for n in pyinspect.signature(cls.__init__).parameters if n not in ("self", "root", "intrinsics")]
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--option {item!r}: expected KEY=VALUE")
        key, text = item.split("=", 1)
        key = key.strip()
        if key not in allowed:
            raise ConfigError(f"--option {key}: not an option of layout {cls.layout!r} "
                              f"(options: {', '.join(allowed) or 'none'})")
        out[key] = parse_value(text)
    return out


def summarize(seq: Sequence, warnings: list[str]) -> dict:
    """The JSON report of a validated sequence."""
    K = seq.intrinsics
    sizes, source, depth_scale = {}, "none", None
    if isinstance(seq, IndexedSequence):
        sizes = dict(seq.size_counts())
        source = seq.describe_intrinsics()
        depth_scale = seq.depth_scale if seq.has_depth else None
        out_size = seq.output_size()
    else:
        out_size = None
    if out_size is not None:
        width, height = out_size
    elif sizes:
        width, height = max(sizes.items(), key=lambda kv: kv[1])[0]
    else:
        width, height = seq.image_size()
    stamps = [i.timestamp for i in seq.infos]
    return {
        "path": str(seq.root),
        "layout": seq.layout,
        "frames": len(seq),
        "has_depth": seq.has_depth,
        "has_gt_poses": seq.has_gt_poses,
        "has_masks": seq.has_masks,
        "width": width,
        "height": height,
        "sizes": [{"width": w, "height": h, "frames": n} for (w, h), n in sorted(sizes.items())],
        "intrinsics": None if K is None else {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
                                              "width": K.width, "height": K.height},
        "intrinsics_source": source,
        "depth_per_metre": depth_scale,
        "first_timestamp": min(stamps) if stamps else None,
        "last_timestamp": max(stamps) if stamps else None,
        "warnings": warnings,
    }


def format_text(s: dict) -> str:
    yes = lambda b: "yes" if b else "no"  # noqa: E731
    K = s["intrinsics"]
    kline = "unknown" if K is None else (f"fx={K['fx']:.4f} fy={K['fy']:.4f} cx={K['cx']:.4f} cy={K['cy']:.4f} "
                                         f"at {K['width']}x{K['height']}")
    depth = yes(s["has_depth"]) + (f" ({s['depth_per_metre']:g} per metre)" if s["has_depth"] else "")
    span = ""
    if s["frames"]:
        span = f" (t = {s['first_timestamp']:.3f} .. {s['last_timestamp']:.3f} s)"
    lines = [
        f"path:        {s['path']}",
        f"layout:      {s['layout']}",
        f"frames:      {s['frames']}{span}",
        f"resolution:  {s['width']}x{s['height']}" + (" (mixed sizes)" if len(s["sizes"]) > 1 else ""),
        f"intrinsics:  {kline}  [{s['intrinsics_source']}]",
        f"depth:       {depth}",
        f"GT poses:    {yes(s['has_gt_poses'])}",
        f"masks:       {yes(s['has_masks'])}",
    ]
    if s["warnings"]:
        lines.append(f"warnings:    {len(s['warnings'])}")
        lines += [f"  - {w}" for w in s["warnings"]]
    else:
        lines.append("warnings:    none")
    return "\n".join(lines)


def main(argv: Seq[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # the report lists the adapters' warnings itself: keep them out of the log
    logging.getLogger("gasmap.datasets").setLevel(logging.ERROR)
    from gasmap.scenes import parse_intrinsics, SceneSpec
    intr = parse_intrinsics(args.intrinsics, "--intrinsics")
    camera = SceneSpec("inspect", args.path, intrinsics=intr).camera()
    if args.layout not in (None, "", "auto"):
        try:
            layout_class(args.layout)
        except InputError as exc:
            raise InputError(str(exc), args.path) from None
    options = {}
    if args.options:
        layout = args.layout
        if layout in (None, "", "auto"):
            from gasmap.datasets import detect_layout
            layout = detect_layout(args.path)
        options = parse_options(args.options, layout_class(layout))
    seq = open_sequence(args.path, args.layout, camera, **options)
    warnings = seq.validate(decode=args.decode) if isinstance(seq, IndexedSequence) else seq.validate()
    summary = summarize(seq, warnings)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_text(summary))
    return 0


if __name__ == "__main__":  # pragma: no cover
    from gasmap.cli import entry
    entry(main, prog="gasmap inspect")
