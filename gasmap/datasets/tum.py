"""TUM RGB-D benchmark sequences.

::

    ROOT/rgb.txt            "timestamp filename" per line (# comments), filenames relative to ROOT
    ROOT/depth.txt          same for depth (uint16 PNG, 5000 per metre, 0 = invalid, registered to colour)
    ROOT/groundtruth.txt    "timestamp tx ty tz qx qy qz qw" (world_from_cam, mocap, ~100 Hz)

A TUM-style folder without the index files is accepted too: ``rgb/<timestamp>.png`` (and
``depth/<timestamp>.png``), timestamps taken from the file names.

Association (as TUM's ``associate.py``): every colour frame is paired with the depth image closest in time,
unique pairs chosen greedily by increasing time difference, accepted when ``|Δt| <= max_difference``
(option, default 0.02 s).  When the sequence has depth, colour frames without a depth partner are dropped
(and counted in a warning), so that every frame is RGB-D.  Ground truth (option ``gt``): ``"interpolate"``
(default) takes the pose at the colour timestamp by linear interpolation of the translation and SLERP of
the rotation between the two bracketing mocap samples, when both lie within ``max_difference``;
otherwise, and with ``gt="nearest"``, the nearest sample within ``max_difference``; else None.

Intrinsics: the TUM website's calibrated values for freiburg1/2/3, chosen from the folder name
(``freiburg1``/``fr1``, ...; the folder and its two parents are searched).  fr1 and fr2 images carry lens
distortion (TUM's d0..d4, OpenCV order k1 k2 p1 p2 k3): with option ``undistort=True`` (default) colour
and depth are remapped to the distortion-free pinhole camera with the same K (bilinear for colour,
nearest for depth, so depth stays registered and no depth values are blended); with ``undistort=False``
the raw images come out and ``validate`` warns.  fr3 images are already undistorted.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gasmap.core.camera import Intrinsics
from gasmap.datasets._common import (IMAGE_EXTS, IndexedSequence, depth_to_m, make_info, read_color,
                                     read_depth_raw, read_header, read_text_lines)
from gasmap.datasets.base import Frame, FrameInfo
from gasmap.errors import InputError
from gasmap.io import read_tum

DEPTH_PER_METRE = 5000.0
#: fx, fy, cx, cy at 640×480 (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats)
TUM_INTRINSICS = {
    1: (517.3, 516.5, 318.6, 255.3),
    2: (520.9, 521.0, 325.1, 249.7),
    3: (535.4, 539.2, 320.1, 247.6),
}
#: d0..d4 (OpenCV k1 k2 p1 p2 k3) of the colour cameras; fr3 has none
TUM_DISTORTION = {
    1: (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    2: (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
}
_FR = re.compile(r"(?:^|[^a-z0-9])(?:freiburg|fr)([123])(?:[^0-9]|$)")
_STAMP = re.compile(r"\d+(\.\d+)?")
#: slack on time comparisons so that a difference of exactly max_difference survives float rounding
_EPS = 1e-9


def freiburg_camera(root: Path) -> int | None:
    """1, 2 or 3 from a folder name such as ``rgbd_dataset_freiburg3_...`` or ``tum_fr1_desk`` (or parents)."""
    for part in (root.name, root.parent.name, root.parent.parent.name):
        m = _FR.search(part.lower())
        if m:
            return int(m.group(1))
    return None


def read_index(path: Path) -> list[tuple[float, str, str]]:
    """A TUM ``rgb.txt`` / ``depth.txt``: returns (timestamp, timestamp text, filename) in file order;
    timestamps must increase strictly."""
    out: list[tuple[float, str, str]] = []
    for lineno, line in read_text_lines(path):
        parts = line.split()
        if len(parts) != 2:
            raise InputError(f"expected 'timestamp filename', got {len(parts)} fields", path, lineno)
        try:
            t = float(parts[0])
        except ValueError:
            raise InputError(f"timestamp {parts[0]!r} is not a number", path, lineno,
                             "each line is 'timestamp filename'") from None
        if not np.isfinite(t):
            raise InputError("non-finite timestamp", path, lineno)
        if out and t <= out[-1][0]:
            raise InputError(f"timestamp {parts[0]} does not increase (previous {out[-1][1]})", path, lineno,
                             "sort the file by timestamp and remove duplicates")
        out.append((t, parts[0], parts[1]))
    if not out:
        raise InputError("no entries", path, fix="each line is 'timestamp filename'")
    return out


def index_folder(folder: Path) -> list[tuple[float, str, str]]:
    """``<timestamp>.png`` files of a folder, as :func:`read_index` returns them (filenames relative to
    the folder's parent)."""
    out = []
    for p in folder.iterdir():
        if p.is_file() and p.suffix.lower() in IMAGE_EXTS:
            if not _STAMP.fullmatch(p.stem):
                raise InputError(f"file name {p.name!r} is not a timestamp", p,
                                 fix="TUM folders without rgb.txt need <timestamp>.png names; or use --layout images")
            out.append((float(p.stem), p.stem, f"{folder.name}/{p.name}"))
    out.sort()
    for a, b in zip(out, out[1:]):
        if a[0] == b[0]:
            raise InputError(f"two images with timestamp {a[1]}", folder)
    return out


def associate(t_a: np.ndarray, t_b: np.ndarray, max_difference: float) -> dict[int, int]:
    """Unique nearest-in-time pairs ``{index in a: index in b}`` with ``|Δt| <= max_difference``,
    chosen greedily by increasing ``|Δt|`` (TUM ``associate.py`` semantics, without its offset).
    ``t_b`` must be sorted."""
    pairs = []
    max_difference = max_difference + _EPS
    lo = np.searchsorted(t_b, t_a - max_difference, side="left")
    hi = np.searchsorted(t_b, t_a + max_difference, side="right")
    for i in range(len(t_a)):
        for j in range(lo[i], hi[i]):
            d = abs(t_a[i] - t_b[j])
            if d <= max_difference:
                pairs.append((d, i, j))
    pairs.sort()
    out: dict[int, int] = {}
    used: set[int] = set()
    for _, i, j in pairs:
        if i not in out and j not in used:
            out[i] = j
            used.add(j)
    return out


def gt_at(stamps: np.ndarray, poses: np.ndarray, t: float, max_difference: float,
          mode: str = "interpolate") -> np.ndarray | None:
    """Pose at time ``t`` from a sorted trajectory (see the module docstring for the rule)."""
    from scipy.spatial.transform import Rotation, Slerp
    max_difference = max_difference + _EPS
    k = int(np.searchsorted(stamps, t, side="left"))
    if k < len(stamps) and stamps[k] == t:
        return poses[k].copy()
    if mode == "interpolate" and 0 < k < len(stamps):
        t0, t1 = stamps[k - 1], stamps[k]
        if t - t0 <= max_difference and t1 - t <= max_difference:
            a = (t - t0) / (t1 - t0)
            rot = Slerp([0.0, 1.0], Rotation.from_matrix(poses[k - 1:k + 1, :3, :3]))(a)
            T = np.eye(4)
            T[:3, :3] = rot.as_matrix()
            T[:3, 3] = (1 - a) * poses[k - 1, :3, 3] + a * poses[k, :3, 3]
            return T
    cands = [j for j in (k - 1, k) if 0 <= j < len(stamps)]
    if not cands:
        return None
    j = min(cands, key=lambda j: abs(stamps[j] - t))
    return poses[j].copy() if abs(stamps[j] - t) <= max_difference else None


class TUMSequence(IndexedSequence):
    """TUM RGB-D.  Options: ``max_difference`` (s, default 0.02), ``gt`` ("interpolate" | "nearest")."""

    layout = "tum"
    depth_scale = DEPTH_PER_METRE

    def __init__(self, root: Path, intrinsics: Intrinsics | None = None, max_difference: float = 0.02,
                 gt: str = "interpolate", undistort: bool = True):
        super().__init__(root, intrinsics)
        if not max_difference > 0:
            raise InputError(f"max_difference must be positive, got {max_difference}", self.root)
        if gt not in ("interpolate", "nearest"):
            raise InputError(f"gt must be 'interpolate' or 'nearest', got {gt!r}", self.root)
        self.max_difference = float(max_difference)
        self.gt_mode = gt
        if not self.root.is_dir():
            raise InputError("not a folder", self.root, fix="pass the TUM sequence folder")

        rgb_txt, depth_txt = self.root / "rgb.txt", self.root / "depth.txt"
        if rgb_txt.is_file():
            rgb = read_index(rgb_txt)
        elif (self.root / "rgb").is_dir():
            rgb = index_folder(self.root / "rgb")
            if not rgb:
                raise InputError("no images", self.root / "rgb", fix="add rgb/<timestamp>.png or an rgb.txt")
        else:
            raise InputError("no rgb.txt and no rgb/ folder", self.root,
                             fix="point at a TUM sequence folder, or use --layout")
        if depth_txt.is_file():
            depth = read_index(depth_txt)
        elif (self.root / "depth").is_dir():
            depth = index_folder(self.root / "depth")
        else:
            depth = []

        t_rgb = np.array([r[0] for r in rgb])
        pairs: dict[int, int] = {}
        if depth:
            t_depth = np.array([d[0] for d in depth])
            pairs = associate(t_rgb, t_depth, self.max_difference)
            dropped = len(rgb) - len(pairs)
            if not pairs:
                raise InputError(f"no colour frame has a depth image within {self.max_difference} s",
                                 depth_txt if depth_txt.is_file() else self.root / "depth",
                                 fix="check the timestamps, or raise max_difference")
            if dropped:
                self.warn(f"{dropped} of {len(rgb)} colour frames have no depth within "
                          f"{self.max_difference} s and are skipped")
        self._has_depth = bool(depth)
        if not depth:
            self.depth_scale = None

        gt_file = self.root / "groundtruth.txt"
        gt_stamps = gt_poses = None
        if gt_file.is_file():
            gt_stamps, gt_poses = read_tum(gt_file)
            if len(gt_stamps) == 0:
                raise InputError("no poses", gt_file, fix="each line is 'timestamp tx ty tz qx qy qz qw'")
            order = np.argsort(gt_stamps, kind="stable")
            gt_stamps, gt_poses = gt_stamps[order], gt_poses[order]

        keep = [i for i in range(len(rgb)) if not depth or i in pairs]
        no_gt = 0
        for index, i in enumerate(keep):
            t, t_text, name = rgb[i]
            T = None
            if gt_stamps is not None:
                T = gt_at(gt_stamps, gt_poses, t, self.max_difference, self.gt_mode)
                no_gt += T is None
            dpath = self.root / depth[pairs[i]][2] if depth else None
            self.infos.append(make_info(index, t_text, t, self.root / name, dpath, T))
        if no_gt:
            self.warn(f"{no_gt} of {len(keep)} frames have no ground-truth pose within {self.max_difference} s "
                      f"in {gt_file.name}; the sequence is treated as having no GT")

        self._size = None
        if self.infos:
            first = read_header(self.infos[0].color_path)
            self._size = (first.width, first.height)
        self.freiburg = freiburg_camera(self.root)
        if self.freiburg is not None:
            fx, fy, cx, cy = TUM_INTRINSICS[self.freiburg]
            self._dataset_K = Intrinsics(fx, fy, cx, cy, 640, 480)
            self.intrinsics_source = f"TUM freiburg{self.freiburg} calibration (from the folder name)"
        else:
            self.intrinsics_source = "none (folder name has no freiburg1/2/3 or fr1/2/3)"
        self._maps = None
        if (undistort and self.freiburg in TUM_DISTORTION and self._intrinsics_override is None
                and self._size == (640, 480)):
            import cv2
            K = self._dataset_K.K
            dist = np.array(TUM_DISTORTION[self.freiburg])
            # colour: bilinear; depth: nearest (separate maps so depth values are never blended)
            self._maps = cv2.initUndistortRectifyMap(K, dist, None, K, self._size, cv2.CV_32FC1)
            self.intrinsics_source += ", images undistorted"

    @property
    def has_depth(self) -> bool:
        return self._has_depth

    def output_size(self) -> tuple[int, int] | None:
        return self._size

    def load(self, info: FrameInfo) -> Frame:
        color = read_color(info.color_path)
        depth = None
        if info.depth_path is not None:
            depth = depth_to_m(read_depth_raw(info.depth_path), DEPTH_PER_METRE)
            if depth.shape != color.shape[:2]:
                raise InputError(f"depth is {depth.shape[1]}x{depth.shape[0]}, colour "
                                 f"{color.shape[1]}x{color.shape[0]}", info.depth_path)
        if self._maps is not None and (color.shape[1], color.shape[0]) == self._size:
            import cv2
            mx, my = self._maps
            color = cv2.remap(color, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            if depth is not None:
                depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return Frame(info=info, color=color, depth_m=depth,
                     intrinsics=self.frame_intrinsics(color.shape[1], color.shape[0]))

    def extra_checks(self) -> list[str]:
        out = []
        if self.freiburg in TUM_DISTORTION and self._maps is None:
            out.append(f"freiburg{self.freiburg} images are distorted (TUM gives d0..d4) and are not undistorted "
                       "here (undistort=False, an intrinsics override, or not 640x480): the pinhole intrinsics "
                       "ignore the distortion")
        if self._size is not None and self._dataset_K is not None and self._size != (640, 480):
            out.append(f"TUM intrinsics are for 640x480 but images are {self._size[0]}x{self._size[1]}; "
                       "they were rescaled")
        return out
