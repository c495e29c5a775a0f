"""Layout detection from the files present (no image is decoded).

Rules, first match wins:

=========  =====================================================================================
video      a file with a video extension (.mp4, .avi, .mov, .mkv, ...)
tum        ``rgb.txt``, or an ``rgb/`` folder whose images are named by timestamps (``1341847980.72.png``)
replica    ``results/`` holding ``frameNNNNNN.{jpg,png}`` (NICE-SLAM layout)
scannet    ``color/`` holding images, next to ``pose/``, ``depth/`` or ``intrinsic/`` (ScanNet export)
sun3d      ``frame-NNNNNN.color.{png,jpg}`` files (7-Scenes, SUN3D, 3DMatch)
images     image files in the folder, or in its ``images/`` subfolder
=========  =====================================================================================

A 7-Scenes scene folder (only ``seq-XX/`` subfolders) is refused with the sequence folders to pass
instead: concatenating sequences would put a jump in the middle of one SLAM run.
"""

from __future__ import annotations

import re
from pathlib import Path

from gasmap.datasets._common import FORCE_HINT, IMAGE_EXTS, VIDEO_EXTS
from gasmap.errors import InputError

_TIMESTAMP = re.compile(r"\d+(\.\d+)?")
_REPLICA = re.compile(r"frame\d+")
_SUN3D = re.compile(r"frame-\d+\.color\.(png|jpg|jpeg)", re.IGNORECASE)
_SEQ = re.compile(r"seq-\d+")


def _images(folder: Path, limit: int = 0) -> list[Path]:
    out = []
    for p in folder.iterdir():
        if p.is_file() and p.suffix.lower() in IMAGE_EXTS:
            out.append(p)
            if limit and len(out) >= limit:
                break
    return out


def detect_layout(path: str | Path) -> str:
    """Return the layout name of ``path`` (see the module docstring); InputError when none fits."""
    path = Path(path)
    if not path.exists():
        raise InputError("path not found", path, fix="check the scene path")
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTS:
            return "video"
        if path.suffix.lower() in IMAGE_EXTS:
            raise InputError("a single image is not a sequence", path,
                             fix="pass the folder that holds the images (--layout images)")
        raise InputError(f"unrecognised file type {path.suffix!r}", path,
                         fix=f"pass a video ({', '.join(VIDEO_EXTS)}) or a dataset folder, or {FORCE_HINT}")
    try:
        entries = list(path.iterdir())
    except OSError as exc:
        raise InputError(f"cannot list folder ({exc.strerror})", path) from None
    visible = [e for e in entries if not e.name.startswith(".")]
    if not visible:
        raise InputError("folder is empty", path, fix="point at a dataset folder, or " + FORCE_HINT)
    names = {e.name for e in visible}

    if "rgb.txt" in names:
        return "tum"
    rgb = path / "rgb"
    if rgb.is_dir():
        imgs = _images(rgb, limit=20)
        if imgs and all(_TIMESTAMP.fullmatch(p.stem) for p in imgs):
            return "tum"
    results = path / "results"
    if results.is_dir() and any(_REPLICA.fullmatch(p.stem) and p.suffix.lower() in IMAGE_EXTS
                                for p in results.glob("frame*")):
        return "replica"
    color = path / "color"
    if color.is_dir() and _images(color, limit=1) and names & {"pose", "depth", "intrinsic"}:
        return "scannet"
    if any(_SUN3D.fullmatch(e.name) for e in visible):
        return "sun3d"
    seqs = sorted(e.name for e in visible if e.is_dir() and _SEQ.fullmatch(e.name))
    if seqs:
        raise InputError(f"a 7-Scenes scene folder with sequences {', '.join(seqs)}", path,
                         fix=f"pass one sequence folder, e.g. {path / seqs[0]}")
    if _images(path, limit=1):
        return "images"
    if (path / "images").is_dir() and _images(path / "images", limit=1):
        return "images"
    videos = [e for e in visible if e.is_file() and e.suffix.lower() in VIDEO_EXTS]
    if len(videos) == 1:
        raise InputError(f"folder holds a video ({videos[0].name})", path, fix=f"pass the video file {videos[0]}")
    shown = ", ".join(sorted(names)[:6]) + (", ..." if len(names) > 6 else "")
    raise InputError(f"no known dataset layout recognised (found: {shown})", path, fix=FORCE_HINT)
