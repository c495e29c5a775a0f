"""Everything gasmap does with COLMAP, and the only module that calls pycolmap.

* :func:`write_text_model` / :func:`read_text_model` — our result as a COLMAP text model
  (``cameras.txt``, ``images.txt``, ``points3D.txt``; PINHOLE cameras) and back.  The writer is plain
  text (no pycolmap needed) in the legacy three-file layout, which COLMAP 3.x reads as is and COLMAP 4
  (pycolmap 4.x) upgrades to trivial rigs and frames on load.
* :func:`run_sfm` — pycolmap structure-from-motion on a list of images: SIFT extraction on the CPU,
  sequential matching (loop detection off: no vocabulary tree is downloaded), incremental mapping with
  a fixed PINHOLE camera when the intrinsics are known, self-calibration otherwise.
* :func:`self_calibrate` — a SIMPLE_RADIAL/PINHOLE camera refined by SfM on the first images.
* :func:`bundle_adjust` — pycolmap's bundle adjustment on a reconstruction built from our own
  tracks, first pose fixed and the scale gauge fixed by one more translation coordinate.
* The ``colmap`` stage (:func:`run`, :func:`main`): SfM on the geometry stage's keyframes, Sim(3)
  alignment of its camera centres to our trajectory and to ground truth, ``metrics.json`` and the
  SfM model as text.

Written by hand here: only the text writer/reader (trivial formats) and the glue; feature extraction,
matching, mapping, BA and the reading of COLMAP models are pycolmap's.

Conventions: ``cam_from_world`` is the 4×4 OpenCV extrinsic, as COLMAP's; COLMAP's ``images.txt``
stores it as ``QW QX QY QZ TX TY TZ`` (quaternion wxyz of the rotation of ``cam_from_world``).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from gasmap.core.transforms import R_to_quat_wxyz, is_rigid, make_T, orthonormalize, quat_wxyz_to_R
from gasmap.errors import DependencyError, InputError

log = logging.getLogger(__name__)

#: the pycolmap major version whose API this module is written against (and the tested release)
PYCOLMAP_MAJOR = 4
PYCOLMAP_TESTED = "4.2.1"


# ----------------------------------------------------------------------------------------------
# pycolmap import and version check

def check_pycolmap_version(version: str) -> None:
    """Raise :class:`DependencyError` unless ``version`` is a pycolmap 4.x release.

    The pycolmap API changed incompatibly between major versions (3.x had no rigs/frames, a different
    pipeline-options layout and ``Image.cam_from_world`` as an attribute), so other majors are refused.
    """
    match = re.match(r"^\s*(\d+)\.(\d+)", str(version))
    if match is None:
        raise DependencyError(f"pycolmap reports an unreadable version {version!r}; "
                              f"install pycolmap=={PYCOLMAP_TESTED} (pip install pycolmap=={PYCOLMAP_TESTED})")
    if int(match.group(1)) != PYCOLMAP_MAJOR:
        raise DependencyError(f"pycolmap {version} is installed but gasmap needs pycolmap {PYCOLMAP_MAJOR}.x; "
                              f"install it with: pip install pycolmap=={PYCOLMAP_TESTED}")


def require_pycolmap():
    """Import pycolmap (lazily: importing gasmap stays fast) and check its major version."""
    try:
        import pycolmap
    except ImportError as exc:
        raise DependencyError(f"pycolmap is not installed ({exc}); install it with: "
                              f"pip install pycolmap=={PYCOLMAP_TESTED}") from None
    check_pycolmap_version(getattr(pycolmap, "__version__", "unknown"))
    return pycolmap


# ----------------------------------------------------------------------------------------------
# COLMAP text model: writer and reader

def _as_per_image_K(K: np.ndarray, n: int) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (n, 3, 3))
    if K.shape != (n, 3, 3):
        raise InputError(f"K must be 3×3 or {n}×3×3 (one per image), got shape {K.shape}")
    if not np.all(np.isfinite(K)) or np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
        raise InputError("K must be finite with positive focal lengths")
    if np.any(np.abs(K[:, 0, 1]) > 1e-9 * np.abs(K[:, 0, 0])):
        raise InputError("K has a skew term; COLMAP's PINHOLE model has none")
    return K


def _check_image_name(name: str) -> str:
    name = str(name)
    if not name or any(c.isspace() for c in name):
        raise InputError(f"image name {name!r} is empty or holds whitespace, which COLMAP's images.txt "
                         "cannot store", fix="rename the image")
    return name


def write_text_model(folder: str | Path, K: np.ndarray, cam_from_world: np.ndarray,
                     image_names: Sequence[str], width: int, height: int,
                     points_xyz: np.ndarray | None = None, points_rgb: np.ndarray | None = None) -> Path:
    """Write poses, intrinsics and (optionally) points as a COLMAP text model in ``folder``.

    ``K``: 3×3 (one camera shared by all images) or N×3×3 (identical matrices share one camera).
    ``cam_from_world``: N×4×4 rigid, OpenCV convention (COLMAP's).  ``image_names``: N names, relative
    to the image folder COLMAP is pointed at, without whitespace.  ``width``/``height``: image size in
    pixels.  ``points_xyz``: M×3 world points written without tracks (error -1); ``points_rgb``: M×3
    colours, uint8 or floats in [0, 1].  Cameras are PINHOLE ``fx fy cx cy``.  Images get ids 1..N in
    the given order.  The three files are written atomically; returns ``folder``.
    """
    from gasmap.io import atomic_path

    folder = Path(folder)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    names = [_check_image_name(n) for n in image_names]
    n = len(names)
    if cam_from_world.shape != (n, 4, 4):
        raise InputError(f"cam_from_world must be N×4×4 with N = {n} image names, got shape {cam_from_world.shape}")
    if len(set(names)) != n:
        raise InputError("image names must be unique")
    if int(width) <= 0 or int(height) <= 0:
        raise InputError(f"image size must be positive, got {width}×{height}")
    for i, T in enumerate(cam_from_world):
        if not is_rigid(T, tol=1e-4):
            raise InputError(f"cam_from_world[{i}] ({names[i]}) is not a finite rigid transform",
                             fix="drop failed keyframes before writing the model")
    Ks = _as_per_image_K(K, n)

    # Cameras: one per distinct K.
    camera_ids: list[int] = []
    cameras: list[np.ndarray] = []
    for Ki in Ks:
        for cid, Kc in enumerate(cameras, 1):
            if np.array_equal(Kc, Ki):
                camera_ids.append(cid)
                break
        else:
            cameras.append(Ki)
            camera_ids.append(len(cameras))

    cam_lines = ["# Camera list with one line of data per camera:",
                 "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                 f"# Number of cameras: {len(cameras)}"]
    for cid, Kc in enumerate(cameras, 1):
        cam_lines.append(f"{cid} PINHOLE {int(width)} {int(height)} "
                         f"{Kc[0, 0]:.17g} {Kc[1, 1]:.17g} {Kc[0, 2]:.17g} {Kc[1, 2]:.17g}")

    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                 "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                 f"# Number of images: {n}, mean observations per image: 0"]
    for i, (T, name) in enumerate(zip(cam_from_world, names)):
        q = R_to_quat_wxyz(orthonormalize(T[:3, :3]))
        if q[0] < 0:  # same rotation; COLMAP writes qw >= 0
            q = -q
        t = T[:3, 3]
        img_lines.append(f"{i + 1} {q[0]:.17g} {q[1]:.17g} {q[2]:.17g} {q[3]:.17g} "
                         f"{t[0]:.17g} {t[1]:.17g} {t[2]:.17g} {camera_ids[i]} {name}")
        img_lines.append("")  # no 2D observations

    pts_lines = ["# 3D point list with one line of data per point:",
                 "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    if points_xyz is not None:
        xyz = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
        if points_rgb is None:
            rgb = np.full((len(xyz), 3), 128, dtype=np.int64)
        else:
            rgb_in = np.asarray(points_rgb)
            if rgb_in.shape != xyz.shape:
                raise InputError(f"points_rgb must be {xyz.shape}, got {rgb_in.shape}")
            if np.issubdtype(rgb_in.dtype, np.floating):
                rgb = np.clip(np.round(rgb_in * 255.0), 0, 255).astype(np.int64)
            else:
                rgb = np.clip(rgb_in, 0, 255).astype(np.int64)
        keep = np.all(np.isfinite(xyz), axis=1)
        if not np.all(keep):
            log.warning("write_text_model: dropping %d non-finite points", int((~keep).sum()))
        xyz, rgb = xyz[keep], rgb[keep]
        pts_lines.append(f"# Number of points: {len(xyz)}, mean track length: 0")
        pts_lines.extend(f"{j + 1} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {c[0]} {c[1]} {c[2]} -1"
                         for j, (p, c) in enumerate(zip(xyz, rgb)))
    else:
        pts_lines.append("# Number of points: 0, mean track length: 0")

    folder.mkdir(parents=True, exist_ok=True)
    for fname, lines in (("cameras.txt", cam_lines), ("images.txt", img_lines), ("points3D.txt", pts_lines)):
        with atomic_path(folder / fname) as tmp:
            tmp.write_text("\n".join(lines) + "\n")
    return folder


@dataclass
class ColmapModel:
    """A COLMAP model as arrays (what :func:`read_text_model` returns).

    ``image_names``: N names sorted by image id; ``cam_from_world``: N×4×4 (NaN for images without a
    pose); ``K``: N×3×3 (the pinhole part of each image's camera); ``camera_models``: N model names;
    ``width``/``height``: N image sizes; ``points_xyz``: M×3; ``points_rgb``: M×3 uint8;
    ``points_error``: M mean reprojection errors (px, -1 unknown); ``track_length``: M.
    """

    image_names: list[str]
    cam_from_world: np.ndarray
    K: np.ndarray
    camera_models: list[str]
    width: np.ndarray
    height: np.ndarray
    points_xyz: np.ndarray
    points_rgb: np.ndarray
    points_error: np.ndarray
    track_length: np.ndarray
    camera_params: list[list[float]] = field(default_factory=list)


def _camera_K(camera) -> np.ndarray:
    return np.asarray(camera.calibration_matrix(), dtype=np.float64)


def _rigid3d_to_T(rigid) -> np.ndarray:
    """pycolmap.Rigid3d -> 4×4."""
    T = np.eye(4)
    T[:3, :] = np.asarray(rigid.matrix(), dtype=np.float64)
    return T


def _model_from_reconstruction(rec) -> ColmapModel:
    ids = sorted(rec.images.keys())
    names, poses, Ks, models, ws, hs, params = [], [], [], [], [], [], []
    for iid in ids:
        im = rec.images[iid]
        cam = rec.cameras[im.camera_id]
        names.append(im.name)
        poses.append(_rigid3d_to_T(im.cam_from_world()) if im.has_pose else np.full((4, 4), np.nan))
        Ks.append(_camera_K(cam))
        models.append(str(cam.model.name))
        ws.append(int(cam.width))
        hs.append(int(cam.height))
        params.append([float(p) for p in cam.params])
    pids = sorted(rec.points3D.keys())
    xyz = np.array([rec.points3D[p].xyz for p in pids], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[p].color for p in pids], dtype=np.uint8).reshape(-1, 3)
    err = np.array([rec.points3D[p].error for p in pids], dtype=np.float64)
    tl = np.array([rec.points3D[p].track.length() for p in pids], dtype=np.int64)
    return ColmapModel(names, np.array(poses).reshape(-1, 4, 4), np.array(Ks).reshape(-1, 3, 3), models,
                       np.array(ws, dtype=np.int64), np.array(hs, dtype=np.int64), xyz, rgb, err, tl, params)


def read_text_model(folder: str | Path) -> ColmapModel:
    """Read a COLMAP model folder (text or binary, as pycolmap reads it) into arrays."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("COLMAP model folder not found", folder)
    has_text = all((folder / f).is_file() for f in ("cameras.txt", "images.txt", "points3D.txt"))
    has_bin = all((folder / f).is_file() for f in ("cameras.bin", "images.bin", "points3D.bin"))
    if not (has_text or has_bin):
        raise InputError("not a COLMAP model (needs cameras, images and points3D .txt or .bin)", folder)
    pycolmap = require_pycolmap()
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except (ValueError, RuntimeError, IndexError, KeyError) as exc:
        raise InputError(f"pycolmap cannot read this model ({exc})", folder) from None
    return _model_from_reconstruction(rec)
