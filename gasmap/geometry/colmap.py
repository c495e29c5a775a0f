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
from typing import Any, NamedTuple, Sequence

import numpy as np

from gasmap.core.transforms import R_to_quat_wxyz, is_rigid, orthonormalize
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
        pts_lines.extend(f"{j} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {c[0]} {c[1]} {c[2]} -1"   # lists: ~30% faster
                         for j, p, c in zip(range(1, len(xyz) + 1), xyz.tolist(), rgb.tolist()))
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


# ----------------------------------------------------------------------------------------------
# Structure from motion

class SfMResult(NamedTuple):
    """What :func:`run_sfm` returns (unpacks as ``registered, cam_from_world, K, stats``).

    ``registered``: N bool, one per input image.  ``cam_from_world``: N×4×4 in the SfM model's own
    (arbitrary-scale) world frame, NaN for unregistered images.  ``K``: 3×3 pinhole part of the
    estimated (or fixed) camera, NaN when nothing was reconstructed.  ``stats``: JSON-serialisable
    numbers (``num_images``, ``num_registered``, ``registered_ratio``, ``num_points3D``,
    ``mean_reprojection_error_px``, ``mean_track_length``, ``num_models``, ``mapper``, ``camera_model``,
    ``camera_params``, ``runtime_s`` and per-step times, ``failure``: None or the reason).
    """

    registered: np.ndarray
    cam_from_world: np.ndarray
    K: np.ndarray
    stats: dict


def _failure_result(n: int, K: np.ndarray | None, stats: dict, reason: str) -> SfMResult:
    log.warning("SfM failed: %s", reason)
    stats = dict(stats)
    stats.update(failure=reason, num_registered=0, registered_ratio=0.0)
    stats.setdefault("num_points3D", 0)
    K_out = np.asarray(K, dtype=np.float64) if K is not None else np.full((3, 3), np.nan)
    return SfMResult(np.zeros(n, dtype=bool), np.full((n, 4, 4), np.nan), K_out, stats)


def _stage_images(image_paths: Sequence[Path], image_dir: Path) -> list[str]:
    """Link (or copy) the images into one folder as ``NNNNNN_<name>`` so pycolmap sees them in order
    and names stay unique when the inputs come from several folders."""
    import shutil

    image_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for i, src in enumerate(image_paths):
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", src.stem)
        name = f"{i:06d}_{stem}{src.suffix.lower() or '.png'}"
        dst = image_dir / name
        if dst.exists() or dst.is_symlink():
            dst.unlink()
        try:
            dst.symlink_to(src.resolve())
        except OSError:
            shutil.copyfile(src, dst)
        names.append(name)
    return names


def cpu_threads(requested: int) -> int:
    """``-1`` -> the CPUs this process may run on (respects Slurm/taskset affinity, unlike COLMAP's own
    ``-1``, which takes every core of the node and oversubscribes a shared machine)."""
    import os

    if requested > 0:
        return requested
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _check_same_size(paths: Sequence[Path]) -> None:
    """One fixed camera needs one image size: compare the image headers (no decoding)."""
    from PIL import Image, UnidentifiedImageError

    first = None
    for p in paths:
        try:
            with Image.open(p) as im:
                size = im.size
        except (UnidentifiedImageError, OSError) as exc:
            raise InputError(f"not a readable image ({exc})", p) from None
        if first is None:
            first = (p, size)
        elif size != first[1]:
            raise InputError(f"image is {size[0]}×{size[1]} but {first[0].name} is {first[1][0]}×{first[1][1]}; "
                             "known intrinsics need one image size", p,
                             fix="pass K=None to estimate the camera, or resize the images")


def _pick_images(n: int, max_images: int | None) -> np.ndarray:
    if max_images is None or n <= max_images:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_images)).astype(int))


def _mapping(pycolmap, mapper: str, database: Path, image_dir: Path, out_dir: Path, known_K: bool,
             refine_intrinsics: bool, conf) -> dict:
    """Run one pycolmap mapper; returns ``{index: Reconstruction}`` (empty when nothing was built)."""
    fix_intrinsics = known_K and not refine_intrinsics
    out_dir.mkdir(parents=True, exist_ok=True)
    if mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = cpu_threads(conf.num_threads)
        opts.random_seed = conf.seed
        opts.min_model_size = 3
        opts.extract_colors = True
        if fix_intrinsics:
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
            opts.mapper.abs_pose_refine_focal_length = False
            opts.mapper.abs_pose_refine_extra_params = False
        return dict(pycolmap.incremental_mapping(database, image_dir, out_dir, options=opts))
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = cpu_threads(conf.num_threads)
    opts.random_seed = conf.seed
    opts.min_model_size = 3
    opts.mapper.global_positioning.use_gpu = False
    opts.mapper.bundle_adjustment.ceres.use_gpu = False
    if fix_intrinsics:
        opts.mapper.bundle_adjustment.refine_focal_length = False
        opts.mapper.bundle_adjustment.refine_principal_point = False
        opts.mapper.bundle_adjustment.refine_extra_params = False
    return dict(pycolmap.global_mapping(database, image_dir, out_dir, options=opts))


def run_sfm(image_paths: Sequence[str | Path], K: np.ndarray | None, workdir: str | Path,
            conf=None, camera_model: str = "SIMPLE_RADIAL") -> SfMResult:
    """pycolmap SfM on ``image_paths`` (in sequence order).

    ``K``: known 3×3 intrinsics (a fixed PINHOLE camera shared by all images; every image must have
    the same size) or None (one shared ``camera_model`` camera, SIMPLE_RADIAL or PINHOLE, initialised
    from the image size and refined by bundle adjustment).  ``workdir``: scratch folder (database,
    image links, models); the largest reconstruction is written there as text under ``sfm/``.
    ``conf``: :class:`~gasmap.geometry.config.ColmapConfig` (defaults when None).

    Too few images or too few registered images is not an error: it is reported in
    ``stats["failure"]`` (see :class:`SfMResult`).
    """
    import time

    from gasmap.geometry.config import ColmapConfig

    conf = conf or ColmapConfig()
    pycolmap = require_pycolmap()
    t0 = time.perf_counter()
    paths = [Path(p) for p in image_paths]
    n = len(paths)
    for p in paths:
        if not p.is_file():
            raise InputError("image not found", p, fix="check the image list given to the SfM check")
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"run_sfm: K must be 3×3, got shape {K.shape}")
        _as_per_image_K(K, 1)  # finite, positive focal lengths, no skew
        _check_same_size(paths)
        camera_model = "PINHOLE"
    elif camera_model not in ("SIMPLE_RADIAL", "PINHOLE", "SIMPLE_PINHOLE", "RADIAL", "OPENCV"):
        raise InputError(f"run_sfm: unsupported camera model {camera_model!r}",
                         fix="use SIMPLE_RADIAL or PINHOLE")
    mapper_name = conf.mapper
    stats: dict[str, Any] = {"num_images": n, "mapper": mapper_name, "camera_model": camera_model,
                             "intrinsics_known": K is not None, "num_models": 0, "image_names": []}
    if n < 2:
        stats["runtime_s"] = time.perf_counter() - t0
        return _failure_result(n, K, stats, f"SfM needs at least 2 images, got {n}")

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    image_dir = workdir / "images"
    names = _stage_images(paths, image_dir)
    stats["image_names"] = names
    database = workdir / "database.db"
    if database.exists():
        database.unlink()
    pycolmap.set_random_seed(conf.seed)

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if K is not None:
        reader.camera_params = ",".join(f"{float(v):.17g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.num_threads = cpu_threads(conf.num_threads)
    extraction.max_image_size = conf.max_image_size
    extraction.sift.max_num_features = conf.max_num_features
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    t_extract = time.perf_counter()
    with pycolmap.Database.open(database) as db:
        num_keypoints = {img.name: int(db.num_keypoints_for_image(img.image_id)) for img in db.read_all_images()}
    stats["num_keypoints_median"] = float(np.median(list(num_keypoints.values()))) if num_keypoints else 0.0
    stats["num_images_with_features"] = int(sum(v > 0 for v in num_keypoints.values()))

    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = cpu_threads(conf.num_threads)
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = conf.overlap
    pairing.loop_detection = False
    if conf.vocab_tree is not None:
        vocab = Path(conf.vocab_tree)
        if not vocab.is_file():
            raise DependencyError(f"geometry.colmap.vocab_tree: {vocab} not found; download a COLMAP vocabulary "
                                  "tree there on a machine with internet, or set vocab_tree: null")
        pairing.loop_detection = True
        pairing.vocab_tree_path = vocab
    pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                              device=pycolmap.Device.cpu)
    t_match = time.perf_counter()
    stats.update(extract_s=t_extract - t0, match_s=t_match - t_extract)

    def mapped(mapper: str) -> dict:
        try:
            return _mapping(pycolmap, mapper, database, image_dir, workdir / f"models_{mapper}",
                            K is not None, conf.refine_intrinsics, conf)
        except (RuntimeError, ValueError) as exc:  # pycolmap raises these for degenerate input
            log.warning("pycolmap %s mapping raised: %s", mapper, exc)
            return {}

    def best(recs: dict):
        return max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), default=None)

    min_registered = max(3, int(np.ceil(conf.min_registered_ratio * n)))
    recs = mapped(mapper_name)
    rec = best(recs)
    tried = [mapper_name]
    if (mapper_name == "incremental" and conf.global_fallback
            and (rec is None or rec.num_reg_images() < min_registered)):
        log.info("incremental mapping registered %d of %d images; trying the global mapper",
                 0 if rec is None else rec.num_reg_images(), n)
        recs_g = mapped("global")
        tried.append("global")
        rec_g = best(recs_g)
        if rec_g is not None and (rec is None or rec_g.num_reg_images() > rec.num_reg_images()):
            rec, recs, mapper_name = rec_g, recs_g, "global"
    t_map = time.perf_counter()
    stats.update(map_s=t_map - t_match, runtime_s=t_map - t0, mapper=mapper_name, num_models=len(recs),
                 mappers_tried=tried)
    if rec is None:
        return _failure_result(n, K, stats, "pycolmap reconstructed no model (too few features or matches)")

    index_of = {name: i for i, name in enumerate(names)}
    registered = np.zeros(n, dtype=bool)
    poses = np.full((n, 4, 4), np.nan)
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        i = index_of[image.name]
        registered[i] = True
        poses[i] = _rigid3d_to_T(image.cam_from_world())
    cams = {rec.images[i].camera_id for i in rec.reg_image_ids()}
    camera = rec.cameras[sorted(cams)[0]]
    K_est = _camera_K(camera)
    rec.write_text(str(_mkdir(workdir / "sfm")))
    num_reg = int(registered.sum())
    stats.update(num_registered=num_reg, registered_ratio=num_reg / n, num_points3D=int(rec.num_points3D()),
                 mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()),
                 mean_track_length=float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
                 camera_model=str(camera.model.name), camera_params=[float(p) for p in camera.params],
                 model_dir=str(workdir / "sfm"), failure=None)
    if num_reg < min_registered:
        stats["failure"] = (f"only {num_reg} of {n} images registered (needs {min_registered}: "
                            f"colmap.min_registered_ratio = {conf.min_registered_ratio})")
        log.warning("SfM check: %s", stats["failure"])
    log.info("SfM (%s): %d/%d images registered, %d points, %.2f px mean reprojection error, %.1f s",
             mapper_name, num_reg, n, stats["num_points3D"], stats["mean_reprojection_error_px"], stats["runtime_s"])
    return SfMResult(registered, poses, K_est, stats)


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def self_calibrate(image_paths: Sequence[str | Path], workdir: str | Path | None = None, conf=None,
                   camera_model: str = "SIMPLE_RADIAL") -> np.ndarray:
    """Estimate 3×3 pinhole intrinsics of a sequence with unknown calibration.

    Runs :func:`run_sfm` without K on the first ``conf.self_calibration_images`` images with one shared
    ``camera_model`` camera (SIMPLE_RADIAL: one focal length plus radial distortion, the COLMAP default;
    SIMPLE_PINHOLE: one focal length; PINHOLE: fx and fy) refined by bundle adjustment; the principal
    point stays at the image centre (refining it from a short sequence is ill-conditioned).  Returns the
    pinhole part of the camera; a SIMPLE_RADIAL distortion term is logged but not returned (the rest of
    gasmap is pinhole).
    Raises :class:`InputError` when SfM registers fewer than ``conf.self_calibration_min_images``
    images or gives a non-square pixel aspect (fx/fy outside 0.9..1.1): a focal length the images do
    not constrain is refused rather than returned.  Measured: 17 TUM fr3 frames give f = 530.6 px
    (true 535.4/539.2); 10 SUN3D frames 542 px (true 570.3); 3 TUM frames 970 px (hence the minimum).
    It runs on one thread whatever ``conf.num_threads`` says, so the same images give the same camera:
    with all threads pycolmap's mapper gave 524-569 px run to run on the same 17 SUN3D fragment-1
    keyframes (526.0 px three times on one thread, 6 -> 8 s).
    """
    import dataclasses
    import tempfile

    from gasmap.geometry.config import ColmapConfig

    conf = dataclasses.replace(conf or ColmapConfig(), num_threads=1)
    if camera_model not in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE", "PINHOLE"):
        raise InputError(f"self_calibrate: camera_model must be SIMPLE_RADIAL, SIMPLE_PINHOLE or PINHOLE, "
                         f"got {camera_model!r}")
    paths = [Path(p) for p in image_paths][: conf.self_calibration_images]
    with tempfile.TemporaryDirectory(prefix="gasmap_selfcalib_") as tmp:
        result = run_sfm(paths, None, workdir if workdir is not None else tmp, conf, camera_model=camera_model)
    stats = result.stats
    where = paths[0] if paths else None
    fix = "give the intrinsics in the scene sheet (fx,fy,cx,cy,width,height)"
    if stats.get("failure") or not np.all(np.isfinite(result.K)):
        raise InputError(f"self-calibration failed on the first {len(paths)} images: "
                         f"{stats.get('failure') or 'no camera estimated'}", where, fix=fix)
    if stats["num_registered"] < conf.self_calibration_min_images:
        raise InputError(f"self-calibration registered only {stats['num_registered']} of {len(paths)} images; "
                         f"at least {conf.self_calibration_min_images} are needed to constrain the focal length "
                         "(geometry.colmap.self_calibration_min_images)", where, fix=fix)
    aspect = result.K[0, 0] / result.K[1, 1]
    if not 0.9 < aspect < 1.1:
        raise InputError(f"self-calibration gave fx/fy = {aspect:.3f}, which no real camera has: the focal "
                         "length is not constrained by these images", where, fix=fix)
    if camera_model == "SIMPLE_RADIAL":
        k1 = stats["camera_params"][3]
        if abs(k1) > 0.1:
            log.warning("self-calibration: strong radial distortion k1 = %.3f; gasmap models a pinhole camera, "
                        "so undistort the images first for best results", k1)
    log.info("self-calibrated %s from %d/%d images: fx=%.1f fy=%.1f cx=%.1f cy=%.1f", camera_model,
             stats["num_registered"], len(paths), result.K[0, 0], result.K[1, 1], result.K[0, 2], result.K[1, 2])
    return result.K


# ----------------------------------------------------------------------------------------------
# Bundle adjustment on our own tracks

class BAResult(NamedTuple):
    """What :func:`bundle_adjust` returns.

    ``cam_from_world``: N×4×4 refined; ``points``: P×3 refined; ``K``: 3×3 (refined when asked);
    ``stats``: ``initial_rmse_px``, ``final_rmse_px``, ``num_residuals``, ``termination``, ``usable``,
    ``iterations``, ``num_points`` (adjusted), ``num_skipped_points`` (seen by one image, unchanged).
    """

    cam_from_world: np.ndarray
    points: np.ndarray
    K: np.ndarray
    stats: dict


def _reprojection_rmse(K: np.ndarray, poses: np.ndarray, points: np.ndarray, obs: np.ndarray) -> float:
    img, pid = obs[:, 0].astype(np.int64), obs[:, 1].astype(np.int64)
    R, t = poses[img, :3, :3], poses[img, :3, 3]
    pc = np.einsum("nij,nj->ni", R, points[pid]) + t
    uv = pc[:, :2] / pc[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return float(np.sqrt(np.mean(np.sum((uv - obs[:, 2:4]) ** 2, axis=1))))


def bundle_adjust(K: np.ndarray, cam_from_world: np.ndarray, observations: np.ndarray, points: np.ndarray, *,
                  width: int | None = None, height: int | None = None, refine_focal_length: bool = False,
                  refine_principal_point: bool = False, loss: str = "cauchy", loss_scale_px: float = 1.0,
                  max_iterations: int = 100, num_threads: int = -1, function_tolerance: float = 0.0) -> BAResult:
    """pycolmap (Ceres) bundle adjustment of poses and points from our own matches.

    ``K``: 3×3 shared PINHOLE camera.  ``cam_from_world``: N×4×4 initial poses (OpenCV).
    ``observations``: M×4 rows ``(image_index, point_index, u, v)`` (pixels, pixel centres at integers,
    at most one observation of a point per image).  ``points``: P×3 initial world points.
    The gauge is fixed as COLMAP does it (``TWO_CAMS_FROM_WORLD``): the first pose is held constant and
    one translation coordinate of the second, which fixes the scale; so at least 2 images are needed.
    Points observed by a single image are left out (COLMAP needs tracks of two or more) and returned
    unchanged; the RMSEs in ``stats`` are over the observations of the adjusted points.  ``loss``: ``trivial`` | ``huber`` | ``cauchy``
    (robust scale ``loss_scale_px``).  ``width``/``height`` default to ``2·cx``/``2·cy``.
    ``function_tolerance``: Ceres stops when an iteration lowers the cost by less than this fraction
    (0, COLMAP's setting: run ``max_iterations`` unless the gradient vanishes).  ``num_threads``: Ceres's
    threads, ``-1`` the CPUs this process may run on (:func:`cpu_threads`).
    """
    pycolmap = require_pycolmap()
    K = np.asarray(K, dtype=np.float64)
    poses = np.asarray(cam_from_world, dtype=np.float64)
    obs = np.asarray(observations, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"bundle_adjust: K must be 3×3, got {K.shape}")
    _as_per_image_K(K, 1)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 2:
        raise InputError(f"bundle_adjust: cam_from_world must be N×4×4 with N >= 2, got {poses.shape}")
    bad = [i for i, T in enumerate(poses) if not is_rigid(T, tol=1e-4)]
    if bad:
        raise InputError(f"bundle_adjust: cam_from_world[{bad[0]}] is not a finite rigid transform")
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise InputError(f"bundle_adjust: points must be a finite P×3 array, got shape {pts.shape}")
    if obs.ndim != 2 or obs.shape[1] != 4 or len(obs) == 0 or not np.all(np.isfinite(obs)):
        raise InputError("bundle_adjust: observations must be a finite M×4 array (image_index, point_index, u, v)")
    img_idx, pt_idx = obs[:, 0].astype(np.int64), obs[:, 1].astype(np.int64)
    if np.any(img_idx != obs[:, 0]) or np.any(pt_idx != obs[:, 1]):
        raise InputError("bundle_adjust: image_index and point_index must be integers")
    if img_idx.min() < 0 or img_idx.max() >= len(poses) or pt_idx.min() < 0 or pt_idx.max() >= len(pts):
        raise InputError(f"bundle_adjust: an observation refers to an image outside 0..{len(poses) - 1} "
                         f"or a point outside 0..{len(pts) - 1}")
    pairs = img_idx * len(pts) + pt_idx
    if len(np.unique(pairs)) != len(pairs):
        raise InputError("bundle_adjust: a point is observed twice in one image")
    loss_types = {"trivial": "TRIVIAL", "huber": "HUBER", "cauchy": "CAUCHY"}
    if loss not in loss_types:
        raise InputError(f"bundle_adjust: loss must be one of {', '.join(loss_types)}, got {loss!r}")

    w = int(width) if width is not None else max(1, int(round(2 * K[0, 2])))
    h = int(height) if height is not None else max(1, int(round(2 * K[1, 2])))
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=w, height=h,
                             params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    rec.add_camera_with_trivial_rig(camera)
    tracks: dict[int, list] = {}
    order = np.argsort(img_idx, kind="stable")
    bounds = np.searchsorted(img_idx[order], np.arange(len(poses) + 1))
    for i in range(len(poses)):
        rows = order[bounds[i]:bounds[i + 1]]
        image = pycolmap.Image(name=f"{i:06d}", keypoints=obs[rows, 2:4], camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(poses[i, :3, :]))
        for k, r in enumerate(rows):
            tracks.setdefault(int(pt_idx[r]), []).append(pycolmap.TrackElement(i + 1, k))
    # COLMAP's BA needs every point in at least two images; points seen once are left out (unchanged).
    point_ids: dict[int, int] = {}
    for p, elements in sorted(tracks.items()):
        if len(elements) >= 2:
            point_ids[p] = rec.add_point3D(pts[p], pycolmap.Track(elements))
    if not point_ids:
        raise InputError("bundle_adjust: no point is observed by two or more images")
    used = np.isin(pt_idx, np.fromiter(point_ids, dtype=np.int64))

    config = pycolmap.BundleAdjustmentConfig()
    for i in range(len(poses)):
        config.add_image(i + 1)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = refine_focal_length
    options.refine_principal_point = refine_principal_point
    options.refine_extra_params = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss_types[loss])
    options.ceres.loss_function_scale = float(loss_scale_px)
    options.ceres.solver_options.max_num_iterations = int(max_iterations)
    options.ceres.solver_options.function_tolerance = float(function_tolerance)
    options.ceres.solver_options.num_threads = cpu_threads(int(num_threads))
    options.ceres.use_gpu = False
    if not (refine_focal_length or refine_principal_point):
        config.set_constant_cam_intrinsics(1)

    initial = _reprojection_rmse(K, poses, pts, obs[used])
    summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    ceres_summary = summary.ceres_summary
    out_poses = np.stack([_rigid3d_to_T(rec.images[i + 1].cam_from_world()) for i in range(len(poses))])
    out_pts = pts.copy()
    for p, pid in point_ids.items():
        out_pts[p] = rec.points3D[pid].xyz
    K_out = _camera_K(rec.cameras[1])
    final = _reprojection_rmse(K_out, out_poses, out_pts, obs[used])
    stats = {"initial_rmse_px": initial, "final_rmse_px": final, "num_residuals": int(summary.num_residuals),
             "termination": str(summary.termination_type.name), "usable": bool(summary.is_solution_usable()),
             "iterations": int(ceres_summary.num_successful_steps + ceres_summary.num_unsuccessful_steps),
             "num_points": len(point_ids), "num_skipped_points": int(len(tracks) - len(point_ids))}
    log.debug("bundle adjustment: %.3f -> %.3f px over %d residuals (%s)", initial, final,
              stats["num_residuals"], stats["termination"])
    return BAResult(out_poses, out_pts, K_out, stats)


# ----------------------------------------------------------------------------------------------
# The colmap stage: SfM on the geometry stage's keyframes, compared with our trajectory and GT

def _load_trajectory(geometry_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(frame_index K, cam_from_world K×4×4)`` from ``geometry/cam_from_world.npz``."""
    path = geometry_dir / "cam_from_world.npz"
    if not path.is_file():
        raise InputError("trajectory file not found", path, fix="re-run the geometry stage")
    try:
        with np.load(path) as z:
            poses = np.asarray(z["cam_from_world"], dtype=np.float64)
            index = np.asarray(z["frame_index"], dtype=np.int64)
    except (KeyError, ValueError, OSError) as exc:
        raise InputError(f"not a trajectory archive with cam_from_world and frame_index ({exc})", path,
                         fix="re-run the geometry stage") from None
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(index) != len(poses):
        raise InputError(f"cam_from_world must be K×4×4 with one frame_index each, got {poses.shape} and "
                         f"{index.shape}", path, fix="re-run the geometry stage")
    return index, poses


def _gt_poses(spec, frame_index: np.ndarray) -> tuple[np.ndarray | None, object]:
    """Ground-truth ``world_from_cam`` per keyframe (NaN where missing) and the sequence (or None)."""
    try:
        seq = spec.open()
    except InputError as exc:
        log.warning("cannot open the scene (%s); no ground truth for the SfM check", exc)
        return None, None
    gt = np.full((len(frame_index), 4, 4), np.nan)
    for k, i in enumerate(frame_index):
        if 0 <= i < len(seq.infos) and seq.infos[i].world_from_cam is not None:
            gt[k] = seq.infos[i].world_from_cam
    return (gt if np.any(np.isfinite(gt[:, 0, 0])) else None), seq


def _sim3_ate(est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray) -> dict | None:
    """Sim(3) ATE of ``est`` against ``ref`` (both N×4×4 world_from_cam); None with fewer than 3 poses."""
    from gasmap.eval.trajectory import trajectory_metrics

    if len(est_world_from_cam) < 3:
        return None
    try:
        return trajectory_metrics(est_world_from_cam, ref_world_from_cam)
    except ValueError as exc:
        log.warning("trajectory alignment failed: %s", exc)
        return None


def run(spec, frames_csv: str | Path, geometry_dir: str | Path, out: str | Path, conf) -> Path:
    """The SfM check of one scene; writes ``out/metrics.json``, ``out/sfm/`` and ``out/config.json``.

    ``spec``: :class:`~gasmap.scenes.SceneSpec`; ``frames_csv``: the subsample stage's ``frames.csv``;
    ``geometry_dir``: the geometry stage's folder (``keyframes/kf_*.npz``, ``cam_from_world.npz``);
    ``conf``: :class:`~gasmap.geometry.config.GeometryConfig` (its ``colmap`` section drives pycolmap).
    Metrics: ``colmap_registered_ratio``, ``colmap_agreement_ate_m`` (RMSE of the SfM camera centres
    after a Sim(3) alignment to our trajectory, in our map units; ``colmap_agreement_ate_rel`` divides it
    by the RMS spread of our camera centres, for up-to-scale maps), ``colmap_ate_sim3_rmse_m`` (pycolmap
    against GT), ``geometry_ate_sim3_rmse_m_on_registered`` (ours against GT on the same keyframes),
    ``colmap_runtime_s`` and pycolmap's model statistics.  An SfM failure is reported
    (``colmap_failure``), not raised.
    """
    import tempfile

    import cv2

    from gasmap.config import to_dict
    from gasmap.core.transforms import invert
    from gasmap.io import list_keyframes, read_keyframe, staged_dir, write_json
    from gasmap.subsample import read_frames_csv

    geometry_dir, out = Path(geometry_dir), Path(out)
    cconf = conf.colmap
    if not conf.colmap_check:
        log.info("geometry.colmap_check is off; writing an empty SfM check")
        with staged_dir(out) as tmp_out:
            (tmp_out / "sfm").mkdir()
            write_json(tmp_out / "metrics.json", {"colmap_skipped": True})
        return out
    rows = read_frames_csv(frames_csv)
    listed = {r["index"] for r in rows}
    # bridge keyframes: frames the geometry stage placed between listed ones (windows.csv says which)
    wcsv = geometry_dir / "windows.csv"
    if wcsv.is_file():
        from gasmap.geometry.engine import read_windows_csv
        listed |= {int(w["new_frame"]) for w in read_windows_csv(wcsv) if w["status"] == "bridge"}
    kf_paths = list_keyframes(geometry_dir / "keyframes")
    if not kf_paths:
        raise InputError("no keyframes (kf_*.npz)", geometry_dir / "keyframes", fix="re-run the geometry stage")
    traj_index, traj_cam_from_world = _load_trajectory(geometry_dir)
    traj_by_index = {int(i): T for i, T in zip(traj_index, traj_cam_from_world)}

    with staged_dir(out) as tmp_out, tempfile.TemporaryDirectory(prefix="gasmap_colmap_") as work:
        work = Path(work)
        picked = _pick_images(len(kf_paths), cconf.max_images)
        image_paths, frame_index, frame_ids, ours, Ks, sizes = [], [], [], [], [], set()
        for j in picked:
            kf = read_keyframe(kf_paths[j])
            if kf.frame_index not in listed:
                raise InputError(f"keyframe {kf_paths[j].name} is frame {kf.frame_index}, which {Path(frames_csv).name} "
                                 "does not list (nor windows.csv as a bridge keyframe)", frames_csv,
                                 fix="re-run the geometry stage after subsample")
            if kf.frame_index not in traj_by_index:
                raise InputError(f"keyframe {kf_paths[j].name} (frame {kf.frame_index}) has no pose in "
                                 "cam_from_world.npz", geometry_dir, fix="re-run the geometry stage")
            path = work / "keyframes" / f"kf_{kf.kf:06d}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(kf.color), cv2.COLOR_RGB2BGR)):
                raise InputError("cannot write the keyframe image for pycolmap", path)
            image_paths.append(path)
            frame_index.append(kf.frame_index)
            frame_ids.append(kf.frame_id)
            ours.append(traj_by_index[kf.frame_index])
            Ks.append(np.asarray(kf.K, dtype=np.float64))
            sizes.add(kf.color.shape[:2])
        frame_index = np.array(frame_index)
        ours_world_from_cam = np.stack([invert(T) for T in ours])

        gt, seq = _gt_poses(spec, frame_index)
        known = spec.intrinsics is not None or (seq is not None and seq.intrinsics is not None)
        K = None
        if known and len(sizes) == 1:
            K = Ks[0]
            if any(not np.allclose(Kj, K, rtol=1e-6) for Kj in Ks):
                log.warning("keyframes carry different K; the SfM check fixes the first keyframe's K")
        elif known:
            log.warning("keyframes have different sizes %s; SfM estimates the camera", sorted(sizes))
        result = run_sfm(image_paths, K, work / "sfm_work", cconf)
        reg = result.registered
        stats = result.stats

        metrics: dict[str, Any] = {
            "colmap_num_keyframes": int(len(image_paths)),
            "colmap_num_keyframes_total": int(len(kf_paths)),
            "colmap_num_registered": int(reg.sum()),
            "colmap_registered_ratio": float(reg.mean()) if len(reg) else 0.0,
            "colmap_failure": stats.get("failure"),
            "colmap_mapper": stats.get("mapper"),
            "colmap_mappers_tried": stats.get("mappers_tried", []),
            "colmap_num_models": stats.get("num_models", 0),
            "colmap_intrinsics_known": K is not None,
            "colmap_K": [float(result.K[0, 0]), float(result.K[1, 1]), float(result.K[0, 2]), float(result.K[1, 2])],
            "colmap_camera_model": stats.get("camera_model"),
            "colmap_camera_params": stats.get("camera_params"),
            "colmap_num_points3D": stats.get("num_points3D", 0),
            "colmap_mean_reprojection_error_px": stats.get("mean_reprojection_error_px", float("nan")),
            "colmap_mean_track_length": stats.get("mean_track_length", float("nan")),
            "colmap_runtime_s": stats.get("runtime_s", float("nan")),
            "colmap_extract_s": stats.get("extract_s", float("nan")),
            "colmap_match_s": stats.get("match_s", float("nan")),
            "colmap_map_s": stats.get("map_s", float("nan")),
            "colmap_unregistered_frame_index": [int(i) for i in frame_index[~reg]],
            "colmap_agreement_ate_m": float("nan"),
            "colmap_agreement_scale": float("nan"),
            "colmap_agreement_ate_rel": float("nan"),
            "colmap_ate_sim3_rmse_m": float("nan"),
            "colmap_ate_num_poses": 0,
            "geometry_ate_sim3_rmse_m_on_registered": float("nan"),
        }
        sfm_world_from_cam = np.stack([invert(T) if r else np.full((4, 4), np.nan)
                                       for T, r in zip(result.cam_from_world, reg)])
        agreement = _sim3_ate(sfm_world_from_cam[reg], ours_world_from_cam[reg])
        if agreement is not None:
            metrics["colmap_agreement_ate_m"] = agreement["ate_sim3_rmse_m"]
            metrics["colmap_agreement_scale"] = agreement["sim3_scale"]
            # scale-free version (for up-to-scale maps): RMSE over the RMS spread of our camera centres
            centres = ours_world_from_cam[reg][:, :3, 3]
            spread = float(np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, axis=1))))
            metrics["colmap_agreement_ate_rel"] = agreement["ate_sim3_rmse_m"] / spread if spread > 0 else float("nan")
        if gt is not None:
            both = reg & np.isfinite(gt[:, 0, 0])
            vs_gt = _sim3_ate(sfm_world_from_cam[both], gt[both])
            ours_vs_gt = _sim3_ate(ours_world_from_cam[both], gt[both])
            if vs_gt is not None:
                metrics["colmap_ate_sim3_rmse_m"] = vs_gt["ate_sim3_rmse_m"]
                metrics["colmap_ate_num_poses"] = int(both.sum())
            if ours_vs_gt is not None:
                metrics["geometry_ate_sim3_rmse_m_on_registered"] = ours_vs_gt["ate_sim3_rmse_m"]

        sfm_dir = tmp_out / "sfm"
        sfm_dir.mkdir()
        model_dir = stats.get("model_dir")
        if model_dir:
            import shutil
            for f in Path(model_dir).iterdir():
                shutil.copyfile(f, sfm_dir / f.name)
            (sfm_dir / "image_names.csv").write_text(
                "sfm_name,frame_index,frame_id,registered\n" + "".join(
                    f"{name},{fi},{fid},{int(r)}\n"
                    for name, fi, fid, r in zip(stats["image_names"], frame_index, frame_ids, reg)))
        write_json(tmp_out / "metrics.json", metrics)
        write_json(tmp_out / "config.json", {"geometry": {"colmap": to_dict(cconf)}})
        log.info("colmap check: %d/%d keyframes registered, agreement ATE %.4f, pycolmap ATE vs GT %.4f",
                 metrics["colmap_num_registered"], metrics["colmap_num_keyframes"],
                 metrics["colmap_agreement_ate_m"], metrics["colmap_ate_sim3_rmse_m"])
    return out


def main(argv: Sequence[str] | None = None) -> int:
    from gasmap.cli import stage_args
    from gasmap.scenes import SceneSpec

    args, conf = stage_args(argv, "gasmap colmap", "pycolmap SfM check of the geometry stage's keyframes.",
                            "geometry", {"--frames": "frames.csv of the subsample stage",
                                         "--geometry": "the geometry stage's output folder"},
                            output_help="output folder (metrics.json, sfm/)")
    run(SceneSpec.from_json(args.scene), args.frames, args.geometry, args.output, conf)
    return 0


if __name__ == "__main__":
    from gasmap.cli import entry
    entry(main)
