"""Helpers shared by the dataset adapters: image headers, colour/depth decoding, pose and intrinsics
files, and :class:`IndexedSequence`, the base of every adapter in this package.

Image headers are read with PIL (``Image.open`` parses the header only; pixels are decoded on demand),
images are decoded with OpenCV.  Matrix files go through :func:`gasmap.io.read_matrix` (strict, with line
numbers).  What is written by hand here: the EXIF-orientation-aware header size (so header sizes agree
with what ``cv2.imread`` returns) and the checks that turn a bad file into one :class:`InputError`.
"""

from __future__ import annotations

import logging
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gasmap.core.camera import Intrinsics
from gasmap.datasets.base import FrameInfo, Sequence
from gasmap.errors import InputError
from gasmap.io import read_matrix
from gasmap.progress import progress

log = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".webm")
#: PIL modes of a 16-bit single-channel image (depth maps)
_UINT16_MODES = ("I;16", "I;16L", "I;16B", "I;16N")
_COLOR_MODES = ("RGB", "RGBA", "L", "LA", "P", "CMYK", "YCbCr", "I;16", "RGBX")

FORCE_HINT = "force a layout with --layout (auto, tum, replica, scannet, sun3d, images, video)"


# ----------------------------------------------------------------------------------------------
# image headers and decoding

@dataclass(frozen=True)
class ImageHeader:
    """Size (as OpenCV will decode it: EXIF orientation applied) and PIL mode of an image file."""

    width: int
    height: int
    mode: str
    format: str


def read_header(path: Path) -> ImageHeader:
    """Parse an image header without decoding the pixels; InputError when unreadable."""
    from PIL import Image, UnidentifiedImageError
    path = Path(path)
    if not path.is_file():
        raise InputError("image file not found", path, fix="restore the file or remove the frame from the index")
    try:
        with Image.open(path) as im:
            w, h = im.size
            mode, fmt = im.mode, im.format or ""
            orientation = 1
            try:
                if fmt == "PNG":
                    # an eXIf chunk before the pixels is in info; im.getexif() would decode the whole
                    # PNG to look for one after them
                    raw = im.info.get("exif")
                    if raw:
                        exif = Image.Exif()
                        exif.load(raw)
                        orientation = int(exif.get(0x0112, 1) or 1)
                else:
                    orientation = int(im.getexif().get(0x0112, 1) or 1)
            except Exception:  # a broken EXIF block is not a broken image
                orientation = 1
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
        raise InputError(f"cannot read image header ({type(exc).__name__}: {exc})", path,
                         fix="the file is corrupt or not an image; re-export it or remove the frame") from None
    if orientation in (5, 6, 7, 8):  # rotated by 90°: cv2.imread applies the EXIF orientation
        w, h = h, w
    return ImageHeader(int(w), int(h), mode, fmt)


def read_color(path: Path) -> np.ndarray:
    """Decode a colour image to H×W×3 uint8 RGB (EXIF orientation applied, as cv2 does by default)."""
    import cv2
    path = Path(path)
    if not path.is_file():
        raise InputError("colour image not found", path, fix="restore the file or remove the frame")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("cannot decode colour image", path, fix="the file is corrupt; re-export it or remove the frame")
    if img.dtype != np.uint8:  # 16-bit colour PNG
        img = (img / 257.0).round().astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_raw(path: Path) -> np.ndarray:
    """Decode a 16-bit depth PNG to H×W uint16; InputError when missing, unreadable or not uint16."""
    import cv2
    path = Path(path)
    if not path.is_file():
        raise InputError("depth image not found", path, fix="restore the file or remove the frame")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError("cannot decode depth image", path, fix="the file is corrupt; re-export it or remove the frame")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        shape = "x".join(str(s) for s in raw.shape)
        raise InputError(f"depth must be a single-channel uint16 PNG, got {raw.dtype} {shape}", path,
                         fix="write depth as 16-bit PNG in the dataset's units")
    return raw


def depth_to_m(raw: np.ndarray, per_metre: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """uint16 depth -> float32 metres (``raw / per_metre``), 0 where ``raw`` is one of ``invalid``."""
    depth = raw.astype(np.float32) / np.float32(per_metre)
    for value in invalid:
        depth[raw == value] = 0.0
    return depth


def read_mask(path: Path) -> np.ndarray:
    """Decode a label PNG (uint8 or uint16) to H×W int32."""
    import cv2
    path = Path(path)
    if not path.is_file():
        raise InputError("mask image not found", path, fix="restore the file or remove gt/masks")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise InputError("cannot decode mask (expected a single-channel uint8/uint16 PNG)", path)
    return raw.astype(np.int32)


# ----------------------------------------------------------------------------------------------
# poses and intrinsics

_NONFINITE = re.compile(r"(?i)(?<![a-z])[-+]?(inf|infinity|nan)(?![a-z])")


def read_pose(path: Path, allow_invalid: bool = False) -> np.ndarray | None:
    """Read a 4×4 camera-to-world pose file (metres).  Strict: malformed or non-rigid -> InputError.

    ``allow_invalid``: a pose holding inf/nan (ScanNet marks lost tracking with ``-inf``) returns None
    instead of raising.
    """
    path = Path(path)
    if allow_invalid and path.is_file():
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"cannot read ({exc})", path) from None
        if _NONFINITE.search(text):
            return None
    # parsed here, checked by check_rigid: read_matrix(rigid=True) would "repair" a reflection into a rotation
    return check_rigid(read_matrix(path, (4, 4)), path)


def check_K(K: np.ndarray, path: Path | str) -> None:
    """Reject a 3×3 K that is not a pinhole matrix (positive finite focal lengths, last row 0 0 1)."""
    if not np.all(np.isfinite(K)):
        raise InputError("intrinsics hold non-finite values", path)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"focal lengths must be positive, got fx={K[0, 0]:g} fy={K[1, 1]:g}", path,
                         fix="expected K = [[fx 0 cx] [0 fy cy] [0 0 1]]")
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6) or abs(K[1, 0]) > 1e-6:
        raise InputError("not a pinhole matrix (rows must be [fx s cx], [0 fy cy], [0 0 1])", path)


def read_K_file(path: Path) -> np.ndarray:
    """A 3×3 K (ScanNet 4×4 intrinsic files are accepted: their top-left 3×3 is K)."""
    path = Path(path)
    rows = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")] \
        if path.is_file() else []
    if rows and len(rows) >= 4 and len(rows[0].replace(",", " ").split()) == 4:
        K = read_matrix(path, (4, 4))[:3, :3]
    else:
        K = read_matrix(path, (3, 3))
    check_K(K, path)
    return K


def read_intrinsics_txt(path: Path) -> np.ndarray:
    """``intrinsics.txt``: a 3×3 K, or one line ``fx fy cx cy``.  Returns K."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read ({exc})", path) from None
    lines = [(i, ln) for i, ln in enumerate(text.splitlines(), 1) if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) == 1:
        lineno, line = lines[0]
        parts = line.replace(",", " ").split()
        if len(parts) != 4:
            raise InputError(f"expected 'fx fy cx cy' or a 3x3 matrix, got {len(parts)} numbers", path, lineno)
        try:
            fx, fy, cx, cy = (float(p) for p in parts)
        except ValueError:
            raise InputError(f"not a number in {line.strip()!r}", path, lineno, "expected 'fx fy cx cy'") from None
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    else:
        K = read_matrix(path, (3, 3))
    check_K(K, path)
    return K


def read_intrinsics_json(path: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """``intrinsics.json``: ``{"fx","fy","cx","cy"[,"width","height"]}`` (optionally under "camera", or
    ``{"K": 3×3}``).  Returns (K, (width, height) or None)."""
    from gasmap.io import read_json
    data = read_json(path)
    if isinstance(data, dict) and isinstance(data.get("camera"), dict):
        data = data["camera"]
    if not isinstance(data, dict):
        raise InputError("expected a JSON object with fx, fy, cx, cy (or K)", path)
    try:
        if "K" in data:
            K = np.array(data["K"], dtype=np.float64)
            if K.shape != (3, 3):
                raise InputError(f"K must be 3x3, got shape {K.shape}", path)
        else:
            missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
            if missing:
                raise InputError(f"missing key(s) {', '.join(missing)}", path,
                                 fix='expected {"fx": .., "fy": .., "cx": .., "cy": ..}')
            K = np.array([[float(data["fx"]), 0, float(data["cx"])], [0, float(data["fy"]), float(data["cy"])],
                          [0, 0, 1.0]])
        size = None
        w, h = data.get("width", data.get("w")), data.get("height", data.get("h"))
        if w is not None and h is not None:
            size = (int(w), int(h))
    except (TypeError, ValueError) as exc:
        raise InputError(f"intrinsics values must be numbers ({exc})", path) from None
    check_K(K, path)
    return K, size


# ----------------------------------------------------------------------------------------------
# the common adapter base

class IndexedSequence(Sequence):
    """Base of the adapters here: per-sequence warnings, the source of the intrinsics, the depth
    scale, and a whole-sequence :meth:`validate` over image headers that subclasses extend.

    ``_color_size``: (width, height) colour frames come out of :meth:`load` with; subclasses set it
    from the first frame's header at index time (cheap) so ``intrinsics`` always has a size.
    """

    #: depth units per metre of the raw files (None: no depth)
    depth_scale: float | None = None
    #: whether colour images of different sizes are allowed (image folders) or an error (sequences)
    allow_mixed_sizes: bool = False

    def __init__(self, root: Path, intrinsics: Intrinsics | None = None):
        super().__init__(Path(root), intrinsics)
        self.warnings: list[str] = []
        self.intrinsics_source: str = "none"
        self._dataset_K: Intrinsics | None = None
        self._sizes: Counter = Counter()

    def warn(self, message: str) -> None:
        """Record a warning for ``inspect`` and log it."""
        self.warnings.append(message)
        log.warning("%s: %s", self.root, message)

    # --- intrinsics ---------------------------------------------------------------------------
    def dataset_intrinsics(self) -> Intrinsics | None:
        return self._dataset_K

    @property
    def intrinsics(self) -> Intrinsics | None:
        """Colour intrinsics at the size frames are returned with (the override wins; an override
        given for another image size is rescaled, pixel-centre aware)."""
        return self._at_output_size(self._intrinsics_override or self._dataset_K)

    def _at_output_size(self, K: Intrinsics | None) -> Intrinsics | None:
        """``K`` rescaled (pixel-centre aware) to the size frames are returned with, when it differs."""
        if K is None:
            return None
        size = self.output_size()
        if size is not None and (K.width, K.height) != size:
            return K.scaled(*size)
        return K

    def output_size(self) -> tuple[int, int] | None:
        """(width, height) of the colour images as :meth:`load` returns them (None when unknown)."""
        return None

    def image_size(self) -> tuple[int, int]:
        """(width, height) frames come out with (from the index; decodes frame 0 only when unknown)."""
        size = self.output_size()
        return size if size is not None else super().image_size()

    def frame_intrinsics(self, width: int, height: int) -> Intrinsics | None:
        """Intrinsics for one decoded frame of ``width``×``height`` (None when they do not apply)."""
        K = self.intrinsics
        if K is None or (K.width, K.height) == (width, height):
            return K
        return None

    def describe_intrinsics(self) -> str:
        return "override (--intrinsics / scene sheet)" if self._intrinsics_override else self.intrinsics_source

    # --- validation -----------------------------------------------------------------------------
    def validate(self, decode: bool = False) -> list[str]:
        """Check every frame: colour (and depth) headers readable and of one size, depth uint16 and
        (unless the adapter registers them) of the colour size.  ``decode``: also decode every image.

        Returns the warnings (index-time ones included); raises InputError on the first error.
        """
        super().validate()
        warnings = list(self.warnings)
        sizes: Counter = Counter()
        first_of: dict[tuple[int, int], Path] = {}
        depth_size = None
        for info in progress(self.infos, desc=f"validating {self.root.name}", total=len(self.infos)):
            if info.color_path is not None:
                hdr = read_header(info.color_path)
                if hdr.mode not in _COLOR_MODES:
                    raise InputError(f"unsupported colour image mode {hdr.mode!r}", info.color_path,
                                     fix="convert it to 8-bit RGB")
                sizes[(hdr.width, hdr.height)] += 1
                first_of.setdefault((hdr.width, hdr.height), info.color_path)
                if decode:
                    read_color(info.color_path)
            if info.depth_path is not None:
                dh = read_header(info.depth_path)
                if dh.mode not in _UINT16_MODES:
                    raise InputError(f"depth must be a 16-bit single-channel PNG, got PIL mode {dh.mode!r}",
                                     info.depth_path, fix="write depth as uint16 PNG in the dataset's units")
                expected = self.expected_depth_size(hdr.width, hdr.height) if info.color_path else depth_size
                if expected is not None and (dh.width, dh.height) != expected:
                    raise InputError(f"depth is {dh.width}x{dh.height} but the colour image is "
                                     f"{hdr.width}x{hdr.height}", info.depth_path,
                                     fix="depth must be registered to colour at the same size")
                if depth_size is None:
                    depth_size = (dh.width, dh.height)
                elif (dh.width, dh.height) != depth_size:
                    raise InputError(f"depth is {dh.width}x{dh.height}, other depth images are "
                                     f"{depth_size[0]}x{depth_size[1]}", info.depth_path)
                if decode:
                    read_depth_raw(info.depth_path)
        if len(sizes) > 1 and not self.allow_mixed_sizes:
            first = next(iter(sizes))
            odd = next(s for s in sizes if s != first)
            raise InputError(f"colour image is {odd[0]}x{odd[1]}, the first frame {first[0]}x{first[1]}",
                             first_of[odd], fix="every frame of a sequence must have the same size")
        if len(sizes) > 1:
            (main_size, n_main), = sizes.most_common(1)
            others = ", ".join(f"{n} at {w}x{h} (e.g. {first_of[(w, h)].name})"
                               for (w, h), n in sizes.items() if (w, h) != main_size)
            warnings.append(f"mixed image sizes: {n_main} frames at {main_size[0]}x{main_size[1]}, {others}; "
                            + self.mixed_sizes_note())
        self._sizes = sizes
        K = self.intrinsics
        if K is None:
            warnings.append("no intrinsics known (pass --intrinsics fx,fy,cx,cy,width,height or add an "
                            "intrinsics file); predictors will have to estimate them")
        elif sizes and (K.width, K.height) not in sizes and (K.width, K.height) != self.output_size():
            warnings.append(f"intrinsics are for {K.width}x{K.height} but no image has that size: no frame "
                            "gets intrinsics")
        warnings.extend(self.extra_checks())
        return warnings

    def mixed_sizes_note(self) -> str:
        """What :meth:`load` does with frames of several sizes (for :meth:`validate`'s warning)."""
        return "images are not resized, intrinsics apply only to frames of their size"

    def expected_depth_size(self, color_w: int, color_h: int) -> tuple[int, int] | None:
        """Size the raw depth files must have given a colour size (None: any, but consistent)."""
        return (color_w, color_h)

    def extra_checks(self) -> list[str]:
        """Adapter-specific checks run at the end of :meth:`validate`; returns warnings."""
        return []

    def size_counts(self) -> Counter:
        """Colour sizes seen by the last :meth:`validate` (empty before)."""
        return self._sizes


def make_info(index: int, frame_id: str, timestamp: float, color: Path | None, depth: Path | None = None,
              world_from_cam: np.ndarray | None = None) -> FrameInfo:
    return FrameInfo(index=index, frame_id=frame_id, timestamp=float(timestamp), color_path=color,
                     depth_path=depth, world_from_cam=world_from_cam)


def check_rigid(M: np.ndarray, path: Path | str, line: int | None = None) -> np.ndarray:
    """Return ``M`` (4×4, rotation re-orthonormalised when stored with few digits) or raise InputError
    naming the file and line when it is non-finite or not a rigid transform (tolerance 1e-2, as
    :func:`gasmap.core.transforms.is_rigid` with the tolerance of :func:`gasmap.io.read_matrix`).

    Written with plain array maxima rather than ``np.allclose``: it runs once per frame at index time.
    """
    from gasmap.core.transforms import orthonormalize
    M = np.array(M, dtype=np.float64).reshape(4, 4)
    if not np.isfinite(M).all():
        raise InputError("non-finite pose (nan/inf)", path, line, "fix or remove this frame's pose")
    R = M[:3, :3]
    ortho_err = float(np.abs(R @ R.T - np.eye(3)).max())
    last_err = float(np.abs(M[3] - (0.0, 0.0, 0.0, 1.0)).max())
    # never "repair" a reflection (det -1) into a rotation
    if ortho_err >= 1e-2 or last_err >= 1e-2 or np.linalg.det(R) <= 0:
        raise InputError("pose is not a rigid transform (rotation not orthonormal with det +1, or last row "
                         "not 0 0 0 1)", path, line, "expected a 4x4 camera-to-world matrix")
    if ortho_err > 1e-12:
        M[:3, :3] = orthonormalize(R)
    M[3] = (0.0, 0.0, 0.0, 1.0)
    return M


def read_text_lines(path: Path) -> list[tuple[int, str]]:
    """Non-empty, non-comment lines of a text file as (line number, stripped text)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read as text ({exc})", path) from None
    return [(i, ln.strip()) for i, ln in enumerate(text.splitlines(), 1)
            if ln.strip() and not ln.lstrip().startswith("#")]
