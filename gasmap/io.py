"""File I/O shared by every stage: atomic writes, staged output folders, JSON, TUM trajectories,
and the keyframe store the geometry stage hands to the semantic and floorplan stages.

Readers and writers come in symmetric pairs and each pair has a round-trip test.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from gasmap.core.transforms import R_to_quat_wxyz, is_rigid, make_T, orthonormalize, quat_wxyz_to_R
from gasmap.errors import InputError


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only if the block succeeds.

    The temporary name keeps the suffix so libraries that dispatch on it (Open3D, cv2) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():   # mkstemp makes 0600 files: give the result the usual umask-based mode
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def staged_dir(out_dir: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder; on success move its contents into ``out_dir``.

    A stage writes everything there, so a failed run leaves no half-written outputs behind:
    the temporary folder is removed and ``out_dir`` keeps what it had before.
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    try:
        yield tmp
        out_dir.mkdir(parents=True, exist_ok=True)
        for item in sorted(tmp.iterdir()):
            target = out_dir / item.name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            os.replace(item, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | Path, data) -> Path:
    """Write JSON atomically (NaN written as null so every reader can parse it)."""
    def clean(x):
        if isinstance(x, float) and not np.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, np.ndarray):
            return clean(x.tolist())
        if isinstance(x, np.floating):
            return clean(float(x))
        return x
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(clean(data), indent=2, default=_json_default) + "\n")
    return Path(path)


def read_json(path: str | Path):
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg})", path, exc.lineno) from None


# ----------------------------------------------------------------------------------------------
# Point clouds

def write_ply(path: str | Path, points: np.ndarray, colors_u8: np.ndarray) -> Path:
    """Binary little-endian PLY of N×3 float32 points with N×3 uint8 colours, written atomically.

    Written with numpy rather than Open3D because Open3D refuses to write an empty cloud, and a scene
    without objects still gets a valid (empty) ``instances.ply``, a baseline that tracked nothing a valid
    ``sparse_map.ply``; Open3D and trimesh read the result.
    """
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    col = np.asarray(colors_u8, np.uint8).reshape(-1, 3)
    rec = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(rec.tobytes())
    return Path(path)


# ----------------------------------------------------------------------------------------------
# TUM trajectories: "timestamp tx ty tz qx qy qz qw", world_from_cam

def write_tum(path: str | Path, timestamps, world_from_cam) -> Path:
    """Write ``world_from_cam`` poses (N×4×4) as a TUM trajectory file."""
    lines = ["# timestamp tx ty tz qx qy qz qw  (world_from_cam)"]
    for ts, T in zip(timestamps, world_from_cam):
        w, x, y, z = R_to_quat_wxyz(orthonormalize(np.asarray(T)[:3, :3]))
        t = np.asarray(T)[:3, 3]
        lines.append(f"{float(ts):.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return Path(path)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory; returns ``(timestamps N, world_from_cam N×4×4)``.

    Strict: a malformed line raises InputError with the file and line number.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("trajectory file not found", path)
    stamps, poses = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise InputError(f"expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(parts)}", path, lineno)
        try:
            vals = np.array([float(p) for p in parts])
        except ValueError:
            raise InputError("not a number", path, lineno, "each line is 'timestamp tx ty tz qx qy qz qw'") from None
        if not np.all(np.isfinite(vals)):
            raise InputError("non-finite value", path, lineno)
        q_xyzw = vals[4:8]
        n = np.linalg.norm(q_xyzw)
        if n < 1e-6:
            raise InputError("zero quaternion", path, lineno)
        q_wxyz = np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]]) / n
        stamps.append(vals[0])
        poses.append(make_T(quat_wxyz_to_R(q_wxyz), vals[1:4]))
    return np.array(stamps), np.array(poses).reshape(-1, 4, 4)


def read_matrix(path: str | Path, shape: tuple[int, int], *, rigid: bool = False) -> np.ndarray:
    """Read a whitespace-separated matrix file (a 4×4 pose, a 3×3 K); strict, with line numbers."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    rows = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read ({exc})", path) from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            rows.append(([float(x) for x in line.replace(",", " ").split()], lineno))
        except ValueError:
            raise InputError(f"not a number in {line!r}", path, lineno,
                             f"expected {shape[0]} rows of {shape[1]} numbers") from None
    if len(rows) < shape[0]:
        raise InputError(f"expected {shape[0]} rows of {shape[1]} numbers, found {len(rows)} rows", path)
    for vals, lineno in rows[:shape[0]]:
        if len(vals) != shape[1]:
            raise InputError(f"expected {shape[1]} numbers, got {len(vals)}", path, lineno)
    M = np.array([vals for vals, _ in rows[:shape[0]]], dtype=np.float64)
    if not np.all(np.isfinite(M)):
        raise InputError("non-finite value (nan/inf)", path, fix="the pose of this frame is invalid; remove the frame")
    if rigid:
        R = M[:3, :3]
        # Re-orthonormalise poses stored with few digits, but never turn a reflection (det -1) into a rotation.
        if np.linalg.det(R) > 0 and np.allclose(R @ R.T, np.eye(3), atol=1e-2):
            M[:3, :3] = orthonormalize(R)
        if not is_rigid(M, tol=1e-2):
            raise InputError("not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)", path)
    return M


# ----------------------------------------------------------------------------------------------
# Keyframe store: geometry -> semantics/floorplan.  A folder with index.csv and one .npz per keyframe.

@dataclass
class Keyframe:
    """One keyframe as the geometry stage hands it on.

    ``color``: H×W×3 uint8 RGB.  ``depth_m``: H×W float32 metres in map units (0 = invalid), at the
    colour resolution.  ``conf``: H×W float32 confidence (higher is better).  ``K``: 3×3.
    ``cam_from_world``: 4×4 refined pose (OpenCV convention).
    """

    kf: int
    frame_index: int
    frame_id: str
    timestamp: float
    color: np.ndarray
    depth_m: np.ndarray
    conf: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray

    @property
    def world_from_cam(self) -> np.ndarray:
        from gasmap.core.transforms import invert
        return invert(self.cam_from_world)


def write_keyframe(folder: str | Path, kf: Keyframe, compresslevel: int = 6) -> Path:
    """``folder/kf_NNNNNN.npz`` (zip-deflated .npy members, as ``np.savez_compressed`` writes them);
    ``compresslevel`` 1 compresses about twice as fast for files ~10% larger; 0 stores the members
    uncompressed (as ``np.savez``: the geometry engine's working store)."""
    import zipfile
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"kf_{kf.kf:06d}.npz"
    arrays = {"color": kf.color, "depth_m": kf.depth_m.astype(np.float32), "conf": kf.conf.astype(np.float32),
              "K": kf.K, "cam_from_world": kf.cam_from_world,
              "meta": np.array([kf.kf, kf.frame_index, kf.timestamp], dtype=np.float64),
              "frame_id": np.array(kf.frame_id)}
    with atomic_path(path) as tmp:
        level = int(compresslevel)
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED if level else zipfile.ZIP_STORED,
                             compresslevel=level if level else None) as zf:
            for name, arr in arrays.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)
    return path


def read_keyframe(path: str | Path) -> Keyframe:
    path = Path(path)
    if not path.is_file():
        raise InputError("keyframe file not found", path, fix="re-run the geometry stage")
    with np.load(path) as z:
        meta = z["meta"]
        return Keyframe(kf=int(meta[0]), frame_index=int(meta[1]), frame_id=str(z["frame_id"]),
                        timestamp=float(meta[2]), color=z["color"], depth_m=z["depth_m"], conf=z["conf"],
                        K=z["K"], cam_from_world=z["cam_from_world"])


def list_keyframes(folder: str | Path) -> list[Path]:
    """Keyframe files of a keyframe folder, in keyframe order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("keyframe folder not found", folder, fix="re-run the geometry stage")
    return sorted(folder.glob("kf_*.npz"))


# ----------------------------------------------------------------------------------------------
# alignment.json: the geometry stage's alignment of its world frame to the ground truth

def read_alignment(path: str | Path) -> tuple[np.ndarray, str]:
    """``(gt_from_world 4×4, kind)`` from ``geometry/alignment.json`` (``p_gt = gt_from_world · p_world``).

    The geometry stage writes ``gt_from_world_se3`` and ``gt_from_world_sim3`` with ``metric``: SE(3) is
    the one for metric maps, Sim(3) for up-to-scale ones (without ``metric``, Sim(3), which carries the
    scale).  Every stage that evaluates in the GT frame reads the file through this one function.
    """
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise InputError("expected a JSON object", path, fix="re-run the geometry stage")
    order = ("se3", "sim3") if data.get("metric") is True else ("sim3", "se3")
    candidates = [(k, data[f"gt_from_world_{k}"]) for k in order if f"gt_from_world_{k}" in data]
    if not candidates:
        raise InputError("no gt_from_world_se3 / gt_from_world_sim3 matrix", path, fix="re-run the geometry stage")
    kind, value = candidates[0]
    try:
        T = np.asarray(value, dtype=np.float64).reshape(4, 4)
    except (ValueError, TypeError):
        raise InputError(f"gt_from_world_{kind}: not a 4×4 matrix", path, fix="re-run the geometry stage") from None
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(f"gt_from_world_{kind}: not a finite 4×4 transform with last row 0 0 0 1", path)
    return T, kind
