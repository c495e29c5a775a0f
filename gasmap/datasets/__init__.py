"""Dataset adapters, one module each, behind the protocol in :mod:`gasmap.datasets.base`.

``open_sequence(path, layout="auto")`` detects the layout (or takes a forced one) and returns a
:class:`~gasmap.datasets.base.Sequence`.  Adapters are imported lazily by name.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from gasmap.core.camera import Intrinsics
from gasmap.datasets.base import Frame, FrameInfo, Sequence
from gasmap.errors import InputError

#: layout name -> "module:class"
LAYOUTS: dict[str, str] = {
    "tum": "gasmap.datasets.tum:TUMSequence",
    "replica": "gasmap.datasets.replica:ReplicaSequence",
    "scannet": "gasmap.datasets.scannet:ScanNetSequence",
    "sun3d": "gasmap.datasets.sun3d:SUN3DSequence",
    "images": "gasmap.datasets.images:ImageFolderSequence",
    "video": "gasmap.datasets.video:VideoSequence",
}
#: other names accepted for a layout
ALIASES = {"7scenes": "sun3d", "3dmatch": "sun3d", "nice_slam": "replica", "image_folder": "images"}

__all__ = ["Frame", "FrameInfo", "Sequence", "LAYOUTS", "open_sequence", "detect_layout", "layout_class"]


def layout_class(layout: str) -> type[Sequence]:
    name = ALIASES.get(layout, layout)
    if name not in LAYOUTS:
        known = ", ".join(sorted(set(LAYOUTS) | set(ALIASES)))
        raise InputError(f"unknown layout {layout!r}", fix=f"use one of: auto, {known}")
    module, cls = LAYOUTS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def detect_layout(path: str | Path) -> str:
    """Guess the layout of ``path`` from the files it holds (see :mod:`gasmap.datasets.detect`)."""
    from gasmap.datasets.detect import detect_layout as _detect
    return _detect(Path(path))


def open_sequence(path: str | Path, layout: str = "auto", intrinsics: Intrinsics | None = None,
                  **options) -> Sequence:
    """Open a sequence folder (or video file).  ``options`` go to the adapter (e.g. ``stride`` for video)."""
    path = Path(path)
    if not path.exists():
        raise InputError("path not found", path, fix="check the scene path")
    if layout in (None, "", "auto"):
        layout = detect_layout(path)
    cls = layout_class(layout)
    return cls(path, intrinsics=intrinsics, **options)
