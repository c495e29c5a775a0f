"""ScanNet exports (the ``SensReader`` output).

::

    ROOT/color/N.jpg                      colour, 1296×968
    ROOT/depth/N.png                      optional uint16 depth, 1000 per metre, 0 = invalid, 640×480
    ROOT/pose/N.txt                       optional 4×4 camera-to-world; ``-inf`` everywhere where tracking was lost
    ROOT/intrinsic/intrinsic_color.txt    4×4 (or 3×3) K of the colour camera
    ROOT/intrinsic/intrinsic_depth.txt    4×4 (or 3×3) K of the depth camera

Registration (one documented way): when the sequence has depth, frames come out at the **depth
resolution in the depth camera**.  Colour is first resized to the depth size (``INTER_AREA``, intrinsics
scaled pixel-centre aware), then warped by the homography ``K_color' · K_depth⁻¹`` so that each pixel
sees the ray of the same depth pixel; ``Frame.intrinsics`` is ``intrinsic_depth``.  This is exact because
ScanNet's colour-to-depth extrinsic is the identity (the two cameras are calibrated into one frame); it
leaves a thin black border where the depth camera sees beyond the colour image.  Without
``intrinsic_depth.txt`` the scaled colour intrinsics are used (no warp).  Colour-only exports come out
at the colour resolution with ``intrinsic_color``.

Poses with inf/nan (lost tracking) give ``world_from_cam = None`` for that frame and a warning, not an
error.  ``has_gt_poses`` keeps the protocol's meaning (every frame has a pose), so such a sequence reports
no GT as a whole; :meth:`ScanNetSequence.valid_pose_mask` tells which frames have one.  No clock: ``timestamp = frame number / fps``
(option ``fps``, default 30).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gasmap.core.camera import Intrinsics
from gasmap.datasets._common import (IndexedSequence, depth_to_m, make_info, read_color, read_depth_raw,
                                     read_header, read_K_file, read_pose)
from gasmap.datasets.base import Frame, FrameInfo
from gasmap.errors import InputError

DEPTH_PER_METRE = 1000.0
_NUM = re.compile(r"(\d+)")


def _numbered(folder: Path, exts: tuple[str, ...]) -> dict[int, Path]:
    out: dict[int, Path] = {}
    if not folder.is_dir():
        return out
    for p in folder.iterdir():
        m = _NUM.fullmatch(p.stem)
        if m and p.suffix.lower() in exts:
            n = int(m.group(1))
            if n in out:
                raise InputError(f"two files for frame {n}: {out[n].name} and {p.name}", folder)
            out[n] = p
    return out


class ScanNetSequence(IndexedSequence):
    """ScanNet export.  Options: ``fps`` (default 30)."""

    layout = "scannet"
    depth_scale = DEPTH_PER_METRE

    def __init__(self, root: Path, intrinsics: Intrinsics | None = None, fps: float = 30.0):
        super().__init__(root, intrinsics)
        if fps <= 0:
            raise InputError(f"fps must be positive, got {fps}", self.root)
        colors = _numbered(self.root / "color", (".jpg", ".jpeg", ".png"))
        if not colors:
            raise InputError("no color/N.jpg images", self.root / "color",
                             fix="point at a ScanNet export (color/, depth/, pose/, intrinsic/), or use --layout")
        depths = _numbered(self.root / "depth", (".png",))
        poses = _numbered(self.root / "pose", (".txt",))
        numbers = sorted(colors)
        for kind, table, ext in (("depth", depths, "png"), ("pose", poses, "txt")):
            if not table:
                continue
            missing = [n for n in numbers if n not in table]
            extra = sorted(set(table) - set(colors))
            if missing or extra:
                what = f"{kind}/{missing[0]}.{ext} missing" if missing else f"{kind}/{extra[0]}.{ext} has no colour image"
                raise InputError(f"{len(colors)} colour vs {len(table)} {kind} files ({what})", self.root,
                                 fix=f"every frame needs a {kind} file, or remove the {kind}/ folder")
        self._has_depth = bool(depths)
        if not depths:
            self.depth_scale = None

        first = read_header(colors[numbers[0]])
        self._color_size = (first.width, first.height)
        self._depth_size = None
        if depths:
            dh = read_header(depths[numbers[0]])
            self._depth_size = (dh.width, dh.height)
        k_color_file = self.root / "intrinsic" / "intrinsic_color.txt"
        k_depth_file = self.root / "intrinsic" / "intrinsic_depth.txt"
        self._K_color = Intrinsics.from_K(read_K_file(k_color_file), *self._color_size) \
            if k_color_file.is_file() else None
        self._K_depth = None
        if self._depth_size is not None and k_depth_file.is_file():
            self._K_depth = Intrinsics.from_K(read_K_file(k_depth_file), *self._depth_size)
        self._warp = None
        if self._depth_size is None:
            self._dataset_K = self._K_color
            self.intrinsics_source = "file intrinsic/intrinsic_color.txt" if self._K_color else "none"
        elif self._K_depth is not None:
            self._dataset_K = self._K_depth
            self.intrinsics_source = "file intrinsic/intrinsic_depth.txt (colour registered to depth)"
            if self._K_color is not None:
                Kc = self._K_color.scaled(*self._depth_size)
                self._warp = Kc.K @ np.linalg.inv(self._K_depth.K)   # depth pixel -> resized colour pixel
        elif self._K_color is not None:
            self._dataset_K = self._K_color.scaled(*self._depth_size)
            self.intrinsics_source = "file intrinsic/intrinsic_color.txt, scaled to the depth size"
        if self._dataset_K is None:
            self.intrinsics_source = "none (no intrinsic/intrinsic_color.txt)"

        invalid = []
        for i, n in enumerate(numbers):
            T = read_pose(poses[n], allow_invalid=True) if poses else None
            if poses and T is None:
                invalid.append(n)
            self.infos.append(make_info(i, str(n), n / fps, colors[n], depths.get(n), T))
        if invalid:
            shown = ", ".join(str(n) for n in invalid[:5]) + (", ..." if len(invalid) > 5 else "")
            self.warn(f"{len(invalid)} of {len(numbers)} poses are invalid (inf/nan, lost tracking): frames "
                      f"{shown} have no GT pose, so the sequence counts as having no GT")

    def valid_pose_mask(self) -> np.ndarray:
        """N bools: which frames have a finite GT pose."""
        return np.array([i.world_from_cam is not None for i in self.infos], dtype=bool)

    @property
    def has_depth(self) -> bool:
        return self._has_depth

    def output_size(self) -> tuple[int, int]:
        return self._depth_size or self._color_size

    def expected_depth_size(self, color_w: int, color_h: int) -> tuple[int, int] | None:
        return None   # colour and depth differ in size by design; depth sizes are checked for consistency

    def register_color(self, color: np.ndarray) -> np.ndarray:
        """Colour (any size) -> the depth camera's view at the depth size (see the module docstring)."""
        import cv2
        if self._depth_size is None:
            return color
        w, h = self._depth_size
        if (color.shape[1], color.shape[0]) != (w, h):
            color = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
        if self._warp is not None:
            color = cv2.warpPerspective(color, self._warp, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return color

    def load(self, info: FrameInfo) -> Frame:
        color = read_color(info.color_path)
        if (color.shape[1], color.shape[0]) != self._color_size:
            raise InputError(f"colour is {color.shape[1]}x{color.shape[0]}, the first frame "
                             f"{self._color_size[0]}x{self._color_size[1]}", info.color_path)
        color = self.register_color(color)
        depth = None
        if info.depth_path is not None:
            depth = depth_to_m(read_depth_raw(info.depth_path), DEPTH_PER_METRE)
            if (depth.shape[1], depth.shape[0]) != self._depth_size:
                raise InputError(f"depth is {depth.shape[1]}x{depth.shape[0]}, the first depth image "
                                 f"{self._depth_size[0]}x{self._depth_size[1]}", info.depth_path)
        return Frame(info=info, color=color, depth_m=depth,
                     intrinsics=self.frame_intrinsics(color.shape[1], color.shape[0]))

    def extra_checks(self) -> list[str]:
        out = []
        if self._has_depth and self._K_color is None:
            out.append("no intrinsic/intrinsic_color.txt: colour is only resized to the depth size, not "
                       "registered to the depth camera")
        return out
