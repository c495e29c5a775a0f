"""pycolmap's SfM against a gasmap run on a sequence without ground-truth poses (not a test).

    .venv/bin/python bench/bench_unposed.py SCENE GEOMETRY_DIR [--stride 1] [--camera SIMPLE_PINHOLE]
        [--width W --height H] [-o results.json]

``SCENE``: the sequence gasmap ran on (any layout gasmap reads); ``GEOMETRY_DIR``: that run's ``geometry/``
folder (``cam_from_world.npz``, ``metrics.json``).  pycolmap (:func:`gasmap.geometry.colmap.run_sfm`,
one shared camera of model ``--camera``, self-calibrated) runs on every ``--stride``-th frame of the
sequence, all of them at one size: the most common one, or ``--width``/``--height`` (frames of another
size are resampled; their aspect ratio must agree).  Reported:

* which frames each of the two placed, and both focal lengths at that size (gasmap's from the
  ``intrinsics`` record of its ``metrics.json``);
* for every two frames both placed, how far apart their relative poses are: the angle of the rotation
  difference and the angle between the two translation directions (median and max);
* with three or more frames in common, the RMS distance of gasmap's camera centres from pycolmap's
  after a Sim(3) fit, as a fraction of pycolmap's extent (the largest distance between two of its centres).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from itertools import combinations
from pathlib import Path

import numpy as np

from gasmap.core.transforms import invert, rotation_angle_deg
from gasmap.datasets import open_sequence
from gasmap.datasets.images import same_aspect
from gasmap.errors import InputError
from gasmap.eval.trajectory import trajectory_metrics
from gasmap.geometry import colmap
from gasmap.io import read_json

log = logging.getLogger("bench_unposed")


def stage_frames(seq, index: list[int], folder: Path, size: tuple[int, int] | None) -> tuple[list[Path], tuple]:
    """The frames ``index`` of ``seq`` as PNGs in ``folder``, decoded one at a time, all at ``size``
    (default: the size the sequence returns its frames at; for an image folder its most common one)."""
    import cv2

    W, H = size or seq.image_size()
    paths = []
    for i in index:
        c = seq[i].color
        h, w = c.shape[:2]
        if not same_aspect((w, h), (W, H)):
            raise InputError(f"frame {i} is {w}x{h}, not of the aspect ratio of {W}x{H}",
                             fix="pass frames of one camera")
        if (w, h) != (W, H):
            c = cv2.resize(c, (W, H), interpolation=cv2.INTER_AREA if w > W else cv2.INTER_LINEAR)
        paths.append(folder / f"{i:06d}.png")
        cv2.imwrite(str(paths[-1]), c[:, :, ::-1])
    return paths, (W, H)


def relative_pose_differences(a: dict, b: dict) -> dict:
    """``a``, ``b``: frame -> cam_from_world.  For every two frames both hold: rotation difference and
    translation direction angle (degrees) of their relative poses."""
    common = sorted(set(a) & set(b))
    rot, trans = [], []
    for i, j in combinations(common, 2):
        ra, rb = a[j] @ invert(a[i]), b[j] @ invert(b[i])
        rot.append(rotation_angle_deg(ra[:3, :3].T @ rb[:3, :3]))
        ca, cb = invert(ra)[:3, 3], invert(rb)[:3, 3]       # j's centre in i's camera frame
        cos = ca @ cb / (np.linalg.norm(ca) * np.linalg.norm(cb) + 1e-300)
        trans.append(float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
    out = {"common_frames": common, "pairs": len(rot)}
    if rot:
        out.update({"rotation_diff_deg_median": float(np.median(rot)), "rotation_diff_deg_max": float(max(rot)),
                    "direction_diff_deg_median": float(np.median(trans)),
                    "direction_diff_deg_max": float(max(trans))})
    if len(common) >= 3:
        wa = np.stack([invert(a[f]) for f in common])
        wb = np.stack([invert(b[f]) for f in common])
        rms = trajectory_metrics(wa, wb)["ate_sim3_rmse_m"]       # Sim(3) fit of the centres
        extent = float(max(np.linalg.norm(p - q) for p, q in combinations(wb[:, :3, 3], 2)))
        out["centre_rms_rel_extent"] = rms / extent if extent > 0 else None
    return out


def bench(scene: str, geometry_dir: str, stride: int, camera: str, size: tuple[int, int] | None) -> dict:
    seq = open_sequence(scene)
    geo = Path(geometry_dir)
    with np.load(geo / "cam_from_world.npz") as z:
        ours = {int(f): np.asarray(T, np.float64) for f, T in zip(z["frame_index"], z["cam_from_world"])}
    intr = read_json(geo / "metrics.json").get("intrinsics", {})
    index = list(range(0, len(seq), stride))
    with tempfile.TemporaryDirectory(prefix="gasmap_unposed_") as tmp:
        paths, (W, H) = stage_frames(seq, index, Path(tmp), size)
        res = colmap.run_sfm(paths, None, Path(tmp) / "sfm", camera_model=camera)
    theirs = {f: T for f, T, ok in zip(index, res.cam_from_world, res.registered) if ok}
    out = {"scene": scene, "frames": len(index), "size": [W, H], "camera": camera,
           "pycolmap_registered": sorted(theirs), "gasmap_placed": sorted(ours),
           "pycolmap_focal_px": float(res.K[0, 0]) if np.isfinite(res.K).all() else None,
           "pycolmap_failure": res.stats.get("failure"), "pycolmap_points": res.stats.get("num_points3D")}
    if intr.get("fx") and intr.get("width"):
        out["gasmap_focal_px"] = float(intr["fx"]) * W / float(intr["width"])
        out["gasmap_intrinsics_source"] = intr.get("source")
    out.update(relative_pose_differences(ours, theirs))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("geometry", help="gasmap's geometry/ output folder for that scene")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--camera", default="SIMPLE_PINHOLE", choices=("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "PINHOLE"))
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("-o", "--output")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    if (args.width is None) != (args.height is None):
        ap.error("--width and --height go together")
    out = bench(args.scene, args.geometry, args.stride, args.camera,
                (args.width, args.height) if args.width else None)
    text = json.dumps(out, indent=2)
    print(text)
    if args.output:
        Path(args.output).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
