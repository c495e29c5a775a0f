"""A plain folder of images (monocular): ``ROOT/*.{png,jpg,...}``, or ``ROOT/images/*`` (COLMAP style).

Frames are in natural order (``natsort``: ``img2`` before ``img10``); ``timestamp = index / fps``
(option ``fps``, default 30).  Intrinsics, when known, come from the override, or from a file beside the
images (in the image folder, else in ROOT):

- ``intrinsics.txt``: a 3×3 K, or one line ``fx fy cx cy``;
- ``intrinsics.json``: ``{"fx", "fy", "cx", "cy"}`` (optionally ``"width"``, ``"height"``) or ``{"K": 3×3}``.

They apply to images of their size (``width``/``height`` in the JSON, else the first image's size).
Mixed image sizes are allowed and reported by :meth:`validate`; images are never resized, and frames of
another size get ``intrinsics = None``.
"""

from __future__ import annotations

from pathlib import Path

from natsort import natsorted

from gasmap.core.camera import Intrinsics
from gasmap.datasets._common import (IMAGE_EXTS, IndexedSequence, make_info, read_color, read_header,
                                     read_intrinsics_json, read_intrinsics_txt)
from gasmap.datasets.base import Frame, FrameInfo
from gasmap.errors import InputError


def list_images(folder: Path) -> list[Path]:
    """Image files of ``folder`` (not recursive), naturally sorted by name."""
    return natsorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS
                      and not p.name.startswith(".")), key=lambda p: p.name)


class ImageFolderSequence(IndexedSequence):
    """Image folder.  Options: ``fps`` (default 30)."""

    layout = "images"
    allow_mixed_sizes = True

    def __init__(self, root: Path, intrinsics: Intrinsics | None = None, fps: float = 30.0):
        super().__init__(root, intrinsics)
        if fps <= 0:
            raise InputError(f"fps must be positive, got {fps}", self.root)
        if not self.root.is_dir():
            raise InputError("not a folder", self.root, fix="pass the folder that holds the images")
        folder = self.root
        images = list_images(folder)
        if not images and (self.root / "images").is_dir():
            folder = self.root / "images"
            images = list_images(folder)
        if not images:
            raise InputError(f"no images ({', '.join(IMAGE_EXTS)})", self.root,
                             fix="point at the folder that holds the images, or use --layout")
        self.image_folder = folder
        first = read_header(images[0])
        self._first_size = (first.width, first.height)
        self._load_intrinsics_file(folder)
        for i, p in enumerate(images):
            self.infos.append(make_info(i, p.stem, i / fps, p))

    def _load_intrinsics_file(self, folder: Path) -> None:
        for base in dict.fromkeys((folder, self.root)):
            txt, js = base / "intrinsics.txt", base / "intrinsics.json"
            if txt.is_file() and js.is_file():
                raise InputError("both intrinsics.txt and intrinsics.json", base, fix="keep one of them")
            if txt.is_file():
                self._dataset_K = Intrinsics.from_K(read_intrinsics_txt(txt), *self._first_size)
                self.intrinsics_source = f"file {txt}"
                return
            if js.is_file():
                K, size = read_intrinsics_json(js)
                self._dataset_K = Intrinsics.from_K(K, *(size or self._first_size))
                self.intrinsics_source = f"file {js}"
                return
        self.intrinsics_source = "none (no intrinsics.txt / intrinsics.json)"

    @property
    def has_depth(self) -> bool:
        return False

    def load(self, info: FrameInfo) -> Frame:
        color = read_color(info.color_path)
        return Frame(info=info, color=color, intrinsics=self.frame_intrinsics(color.shape[1], color.shape[0]))
