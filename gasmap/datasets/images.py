"""A plain folder of images (monocular): ``ROOT/*.{png,jpg,...}``, or ``ROOT/images/*`` (COLMAP style).

Frames are in natural order (``natsort``: ``img2`` before ``img10``); ``timestamp = index / fps``
(option ``fps``, default 30).  Intrinsics, when known, come from the override, or from a file beside the
images (in the image folder, else in ROOT):

- ``intrinsics.txt``: a 3×3 K, or one line ``fx fy cx cy``;
- ``intrinsics.json``: ``{"fx", "fy", "cx", "cy"}`` (optionally ``"width"``, ``"height"``) or ``{"K": 3×3}``.

They apply to images of their size (``width``/``height`` in the JSON, else the first image's size).

Mixed image sizes are allowed and reported by :meth:`validate`.  Option ``resize`` says what happens to
them: ``aspect`` (default) resamples every image of the aspect ratio of the folder's most common size to
that size (a thumbnail or a downscaled export of the same camera; intrinsics of that aspect ratio are
rescaled with it), so one camera of one size sees them all; ``none`` keeps every image's size.  Images of
another aspect ratio (portrait among landscape) keep their size either way, and get ``intrinsics = None``
unless the intrinsics are for their size (the geometry stage then leaves them out).
"""

from __future__ import annotations

from collections import Counter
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


#: two sizes "have one aspect ratio" when their width/height ratios differ by less than this (relative):
#: 1280x960 and 512x384 do, 1920x1080 and 1280x720 do, 640x480 and 640x360 do not
ASPECT_TOLERANCE = 0.01


def same_aspect(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Whether sizes ``a`` and ``b`` (width, height) have one aspect ratio (:data:`ASPECT_TOLERANCE`)."""
    ra, rb = a[0] / a[1], b[0] / b[1]
    return abs(ra - rb) <= ASPECT_TOLERANCE * rb


class ImageFolderSequence(IndexedSequence):
    """Image folder.  Options: ``fps`` (default 30), ``resize`` (``aspect`` or ``none``, see the module)."""

    layout = "images"
    allow_mixed_sizes = True

    def __init__(self, root: Path, intrinsics: Intrinsics | None = None, fps: float = 30.0,
                 resize: str = "aspect"):
        super().__init__(root, intrinsics)
        if fps <= 0:
            raise InputError(f"fps must be positive, got {fps}", self.root)
        if resize not in ("aspect", "none"):
            raise InputError(f"resize must be 'aspect' or 'none', got {resize!r}", self.root)
        self.resize = resize
        self._common_size: tuple[int, int] | None = None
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

    def output_size(self) -> tuple[int, int] | None:
        """With ``resize="aspect"``: the most common image size (ties: the first image's), from every
        image's header, read once on first use; None with ``resize="none"``."""
        if self.resize == "none":
            return None
        if self._common_size is None:
            sizes = Counter({self._first_size: 0})      # first in the count order: wins a tie
            for info in self.infos:
                hdr = read_header(info.color_path)
                sizes[(hdr.width, hdr.height)] += 1
            self._common_size = sizes.most_common(1)[0][0]
        return self._common_size

    def _at_output_size(self, K: Intrinsics | None) -> Intrinsics | None:
        """Intrinsics rescaled to the output size only when they have its aspect ratio: others apply
        to images of their own size only."""
        size = self.output_size()
        if K is None or size is None or not same_aspect((K.width, K.height), size):
            return K
        return super()._at_output_size(K)

    def mixed_sizes_note(self) -> str:
        if self.resize == "none":
            return super().mixed_sizes_note()
        W, H = self.output_size()
        return (f"images of the aspect ratio of {W}x{H} are resampled to it (option resize=none keeps "
                "their sizes); images of another aspect ratio keep theirs, and intrinsics apply only to "
                "frames of their size")

    def load(self, info: FrameInfo) -> Frame:
        color = read_color(info.color_path)
        size, own = self.output_size(), (color.shape[1], color.shape[0])
        if size is not None and own != size and same_aspect(own, size):
            import cv2
            shrink = own[0] > size[0]
            color = cv2.resize(color, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return Frame(info=info, color=color, intrinsics=self.frame_intrinsics(color.shape[1], color.shape[0]))
