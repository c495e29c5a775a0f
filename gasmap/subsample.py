"""Frame subsampling stage: every Nth frame and/or motion-based keyframes.

``run(scene, out_csv, conf)`` writes ``frames.csv`` with columns ``index,frame_id,timestamp,source_path``
(``index`` is the position in the sequence).  GAS processes every 10th frame (``stride: 10``).  When
the sequence has ground-truth poses and a motion threshold is set, a strided frame is kept only if the
camera moved at least ``min_translation_m`` or turned ``min_rotation_deg`` since the last kept frame.
Only the dataset index is read (no image is decoded), so this is fast on any sequence length.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Sequence as Seq

from gasmap.cli import stage_args
from gasmap.core.transforms import relative_motion
from gasmap.datasets.base import FrameInfo, Sequence
from gasmap.errors import ConfigError, InputError
from gasmap.io import atomic_path
from gasmap.scenes import SceneSpec
from gasmap.subsample_config import SubsampleConfig

log = logging.getLogger(__name__)

COLUMNS = ["index", "frame_id", "timestamp", "source_path"]


def select(infos: Seq[FrameInfo], conf: SubsampleConfig) -> list[FrameInfo]:
    """Pick the frames to keep (pure function of the index, easy to test)."""
    motion = conf.min_translation_m > 0 or conf.min_rotation_deg > 0
    use_motion = motion and all(i.world_from_cam is not None for i in infos)
    if motion and not use_motion:
        log.warning("motion-based keyframes need ground-truth poses; using the stride alone")
    kept: list[FrameInfo] = []
    for info in list(infos)[conf.start::conf.stride]:
        if use_motion and kept:
            dt, dr = relative_motion(kept[-1].world_from_cam, info.world_from_cam)
            if dt < conf.min_translation_m and dr < conf.min_rotation_deg:
                continue
        kept.append(info)
        if conf.max_frames is not None and len(kept) >= conf.max_frames:
            break
    return kept


def write_frames_csv(path: str | Path, infos: Seq[FrameInfo]) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(COLUMNS)
            for i in infos:
                w.writerow([i.index, i.frame_id, f"{i.timestamp:.6f}", str(i.color_path or "")])
    return Path(path)


def read_frames_csv(path: str | Path) -> list[dict]:
    """Read ``frames.csv``; returns rows with ``index`` (int), ``frame_id``, ``timestamp`` (float), ``source_path``."""
    path = Path(path)
    if not path.is_file():
        raise InputError("frames list not found", path, fix="run the subsample stage first")
    rows = []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames != COLUMNS:
            raise InputError(f"header must be {','.join(COLUMNS)}", path, 1)
        for lineno, rec in enumerate(reader, 2):
            try:
                rows.append({"index": int(rec["index"]), "frame_id": rec["frame_id"],
                             "timestamp": float(rec["timestamp"]), "source_path": rec["source_path"]})
            except (TypeError, ValueError):
                raise InputError("malformed row (index must be an integer, timestamp a number)",
                                 path, lineno) from None
    if not rows:
        raise InputError("no frames listed", path, fix="check subsample.stride / start / max_frames")
    return rows


def run(sequence: Sequence, out_csv: str | Path, conf: SubsampleConfig) -> Path:
    """Subsample ``sequence`` and write ``frames.csv`` to ``out_csv``."""
    if len(sequence) == 0:
        raise InputError("sequence has no frames", sequence.root)
    if conf.start >= len(sequence):
        raise ConfigError(f"subsample.start={conf.start} but the sequence has only {len(sequence)} frames")
    kept = select(sequence.infos, conf)
    log.info("kept %d of %d frames (stride %d)", len(kept), len(sequence), conf.stride)
    return write_frames_csv(out_csv, kept)


def main(argv: Seq[str] | None = None) -> int:
    args, conf = stage_args(argv, "gasmap subsample", __doc__, "subsample", {}, output_help="frames.csv to write")
    run(SceneSpec.from_json(args.scene).open(), args.output, conf)
    return 0


if __name__ == "__main__":
    from gasmap.cli import entry
    entry(main)
