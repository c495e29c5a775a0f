"""Replica in the NICE-SLAM layout (and gasmap's synthetic scenes, which use the same layout plus ``gt/``).

::

    ROOT/results/frameNNNNNN.{jpg,png}   colour
    ROOT/results/depthNNNNNN.png         uint16 depth, ``scale`` per metre (6553.5), 0 = no hit
    ROOT/traj.txt                        one line per frame: 16 numbers, 4×4 camera-to-world, row-major
    ROOT/cam_params.json (or ../)        {"camera": {"w","h","fx","fy","cx","cy","scale"}}
    ROOT/gt/masks/instanceNNNNNN.png     optional uint16 instance ids (0 = none)
    ROOT/gt/masks/classNNNNNN.png        optional uint16 COCO category ids (0 = background)

``traj.txt`` line *i* is the pose of the *i*-th frame in frame-number order; poses are ``world_from_cam``
in the OpenCV camera convention (NICE-SLAM flips y/z itself when it loads them; we do not).  Replica has no
clock: ``timestamp = frame number / fps`` (option ``fps``, default 30).  Without ``cam_params.json`` the
NICE-SLAM Replica camera is used (1200×680, fx = fy = 600, cx = 599.5, cy = 339.5, scale 6553.5).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gasmap.core.camera import Intrinsics
from gasmap.datasets._common import (IndexedSequence, check_rigid, depth_to_m, make_info, read_color,
                                     read_depth_raw, read_header, read_mask, read_text_lines)
from gasmap.datasets.base import Frame, FrameInfo
from gasmap.errors import InputError
from gasmap.io import read_json

NICE_SLAM_REPLICA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}
_FRAME = re.compile(r"frame(\d+)")
_DEPTH = re.compile(r"depth(\d+)")


def read_traj(path: Path) -> list[np.ndarray]:
    """NICE-SLAM ``traj.txt``: one 4×4 camera-to-world matrix (16 numbers, row-major) per line."""
    poses = []
    for lineno, line in read_text_lines(path):
        parts = line.replace(",", " ").split()
        if len(parts) != 16:
            raise InputError(f"expected 16 numbers (a 4x4 camera-to-world matrix, row-major), got {len(parts)}",
                             path, lineno)
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise InputError("not a number", path, lineno, "each line holds 16 numbers") from None
        poses.append(check_rigid(np.array(vals).reshape(4, 4), path, lineno))
    return poses


def write_traj(path: Path, world_from_cam) -> Path:
    """Write poses (N×4×4 camera-to-world) as a NICE-SLAM ``traj.txt`` (the inverse of :func:`read_traj`)."""
    from gasmap.io import atomic_path
    lines = [" ".join(f"{v:.10g}" for v in np.asarray(T, dtype=np.float64).reshape(16)) for T in world_from_cam]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return Path(path)


def _numbered(folder: Path, pattern: re.Pattern, exts: tuple[str, ...]) -> dict[int, Path]:
    out: dict[int, Path] = {}
    for p in folder.iterdir():
        m = pattern.fullmatch(p.stem)
        if m and p.suffix.lower() in exts:
            n = int(m.group(1))
            if n in out:
                raise InputError(f"two files for frame {n}: {out[n].name} and {p.name}", folder,
                                 fix="keep one colour format per frame")
            out[n] = p
    return out


class ReplicaSequence(IndexedSequence):
    """Replica / NICE-SLAM layout.  Options: ``fps`` (default 30) for the synthetic clock."""

    layout = "replica"

    def __init__(self, root: Path, intrinsics: Intrinsics | None = None, fps: float = 30.0):
        super().__init__(root, intrinsics)
        if fps <= 0:
            raise InputError(f"fps must be positive, got {fps}", self.root)
        results = self.root / "results"
        if not results.is_dir():
            raise InputError("no results/ folder (Replica NICE-SLAM layout)", self.root,
                             fix="point at the scene folder that holds results/ and traj.txt, or use --layout")
        colors = _numbered(results, _FRAME, (".jpg", ".jpeg", ".png"))
        depths = _numbered(results, _DEPTH, (".png",))
        if not colors:
            raise InputError("no frameNNNNNN.jpg/png images", results, fix="check the folder or use --layout")
        numbers = sorted(colors)
        if depths:
            missing = [n for n in numbers if n not in depths]
            extra = sorted(set(depths) - set(colors))
            if missing or extra:
                n = (missing or extra)[0]
                what = f"depth{n:06d}.png missing for frame{n:06d}" if missing else f"depth{n:06d}.png has no colour frame"
                raise InputError(f"{len(colors)} colour vs {len(depths)} depth images ({what})", results,
                                 fix="every frame needs both frameNNNNNN and depthNNNNNN, or remove all depth")
        self._has_depth = bool(depths)

        # camera
        cam_file = next((p for p in (self.root / "cam_params.json", self.root.parent / "cam_params.json")
                         if p.is_file()), None)
        first = read_header(colors[numbers[0]])
        self._size = (first.width, first.height)
        if cam_file is not None:
            cam = read_json(cam_file)
            cam = cam.get("camera", cam) if isinstance(cam, dict) else cam
            need = ("w", "h", "fx", "fy", "cx", "cy")
            if not isinstance(cam, dict) or any(k not in cam for k in need):
                raise InputError("expected {\"camera\": {\"w\", \"h\", \"fx\", \"fy\", \"cx\", \"cy\", \"scale\"}}",
                                 cam_file)
            try:
                K = Intrinsics(*(float(cam[k]) for k in ("fx", "fy", "cx", "cy")), int(cam["w"]), int(cam["h"]))
                self.depth_scale = float(cam.get("scale", NICE_SLAM_REPLICA["scale"]))
            except (TypeError, ValueError):
                raise InputError("camera values must be numbers", cam_file) from None
            if K.fx <= 0 or K.fy <= 0 or self.depth_scale <= 0:
                raise InputError("fx, fy and scale must be positive", cam_file)
            if (K.width, K.height) != self._size:
                raise InputError(f"camera is {K.width}x{K.height} but {colors[numbers[0]].name} is "
                                 f"{self._size[0]}x{self._size[1]}", cam_file, fix="fix w/h in cam_params.json")
            self._dataset_K = K
            self.intrinsics_source = f"file {cam_file.name}"
        else:
            d = NICE_SLAM_REPLICA
            self.depth_scale = d["scale"]
            if self._size == (d["w"], d["h"]):
                self._dataset_K = Intrinsics(d["fx"], d["fy"], d["cx"], d["cy"], d["w"], d["h"])
                self.intrinsics_source = "NICE-SLAM Replica defaults (no cam_params.json)"
            else:
                self.warn(f"no cam_params.json and images are {self._size[0]}x{self._size[1]}, not Replica's "
                          "1200x680: intrinsics unknown")
        if not self._has_depth:
            self.depth_scale = None

        # poses
        traj = self.root / "traj.txt"
        poses: list[np.ndarray | None] = [None] * len(numbers)
        if traj.is_file():
            read = read_traj(traj)
            if len(read) != len(numbers):
                raise InputError(f"{len(read)} poses for {len(numbers)} frames", traj,
                                 fix="traj.txt needs one line per frameNNNNNN image")
            poses = read

        # masks
        masks = self.root / "gt" / "masks"
        self._masks: dict[int, tuple[Path, Path]] = {}
        if masks.is_dir():
            inst = _numbered(masks, re.compile(r"instance(\d+)"), (".png",))
            cls = _numbered(masks, re.compile(r"class(\d+)"), (".png",))
            if inst or cls:
                for n in numbers:
                    if n not in inst or n not in cls:
                        name = f"instance{n:06d}.png" if n not in inst else f"class{n:06d}.png"
                        raise InputError(f"mask {name} missing for frame{n:06d}", masks,
                                         fix="every frame needs instanceNNNNNN.png and classNNNNNN.png, "
                                             "or remove gt/masks")
                    self._masks[n] = (inst[n], cls[n])

        self._numbers = numbers
        for i, n in enumerate(numbers):
            self.infos.append(make_info(i, f"{n:06d}", n / fps, colors[n], depths.get(n), poses[i]))

    @property
    def has_depth(self) -> bool:
        return self._has_depth

    @property
    def has_masks(self) -> bool:
        return bool(self._masks)

    def output_size(self) -> tuple[int, int]:
        return self._size

    def load(self, info: FrameInfo) -> Frame:
        color = read_color(info.color_path)
        depth = None
        if info.depth_path is not None:
            depth = depth_to_m(read_depth_raw(info.depth_path), self.depth_scale)
            if depth.shape != color.shape[:2]:
                raise InputError(f"depth is {depth.shape[1]}x{depth.shape[0]}, colour "
                                 f"{color.shape[1]}x{color.shape[0]}", info.depth_path)
        inst = sem = None
        n = self._numbers[info.index]
        if n in self._masks:
            inst, sem = (read_mask(p) for p in self._masks[n])
            for m, p in zip((inst, sem), self._masks[n]):
                if m.shape != color.shape[:2]:
                    raise InputError(f"mask is {m.shape[1]}x{m.shape[0]}, colour {color.shape[1]}x{color.shape[0]}", p)
        return Frame(info=info, color=color, depth_m=depth,
                     intrinsics=self.frame_intrinsics(color.shape[1], color.shape[0]),
                     instance_mask=inst, semantic_mask=sem)

    def extra_checks(self) -> list[str]:
        for inst, cls in self._masks.values():
            for p in (inst, cls):
                h = read_header(p)
                if (h.width, h.height) != self._size:
                    raise InputError(f"mask is {h.width}x{h.height}, colour {self._size[0]}x{self._size[1]}", p)
                if h.mode not in ("L", "I;16", "I;16L", "I;16B", "I"):
                    raise InputError(f"mask must be a single-channel PNG, got PIL mode {h.mode!r}", p)
        return []
