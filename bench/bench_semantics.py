"""Benchmarks of the semantics stage (not a test; numbers go in the report, never in assertions).

    .venv/bin/python bench/bench_semantics.py detector   [--frames 10] [--tiles '[[2, 2]]' ...]  # ssd_coco ms/frame
    .venv/bin/python bench/bench_semantics.py segmenter  [--frames 5]    # ms/object per segmenter (SUN3D)
    .venv/bin/python bench/bench_semantics.py fusion     [--objects 5 10 20 40]  # fusion ms/frame vs instances
    .venv/bin/python bench/bench_semantics.py sun3d -o /tmp/sem_sun3d  # whole stage on SUN3D fragment 2
    .venv/bin/python bench/bench_semantics.py scene /tmp/synth_s11 -o /tmp/sem_s11 --conf '{"detector": "gt"}'
    (keyframes from GT poses + sensor depth, written once into OUT/geometry)
    .venv/bin/python bench/bench_semantics.py stages /tmp/s23 --geometry /tmp/r23/geometry -o /tmp/r23_sem
    (semantics + floorplan with their default config on a workflow run's geometry output, as the
    workflow's rules call them: P/R@0.25/0.5, room IoU, wall P/R, footprint IoU, CPU and wall seconds)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = Path(os.environ.get("GASMAP_SHARED_DATA", REPO.parent / "shared" / "data"))
FRAG2 = SHARED / "sun3d_3dmatch_fusion_demo" / "fragment-2-rgbd-frames"


def sun3d_frames(folder: Path = FRAG2):
    """Yield ``(index, frame_id, rgb, depth_m, K, world_from_cam)`` of a 3DMatch/SUN3D fragment folder."""
    import cv2

    from gasmap.io import read_matrix
    K = read_matrix(folder.parent / "camera-intrinsics.txt", (3, 3))
    for i, color_path in enumerate(sorted(folder.glob("frame-*.color.png"))):
        stem = color_path.name[: -len(".color.png")]
        rgb = cv2.imread(str(color_path), cv2.IMREAD_COLOR)[:, :, ::-1].copy()
        depth = cv2.imread(str(folder / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
        pose = read_matrix(folder / f"{stem}.pose.txt", (4, 4), rigid=True)
        yield i, stem, rgb, depth, K, pose


def write_sun3d_keyframes(geometry_dir: Path, step: int = 1) -> int:
    """Keyframes from GT poses + sensor depth (a stand-in for the geometry stage)."""
    from gasmap.core.transforms import invert
    from gasmap.io import Keyframe, write_keyframe
    n = 0
    for i, stem, rgb, depth, K, pose in sun3d_frames():
        if i % step:
            continue
        write_keyframe(geometry_dir / "keyframes", Keyframe(n, i, stem, i / 30.0, rgb, depth,
                                                            np.ones_like(depth), K, invert(pose)))
        n += 1
    return n


def bench_detector(args):
    """ssd_coco per frame on the first ``--frames`` SUN3D frames, the whole image alone and with each
    ``--tiles`` setting (JSON lists of [columns, rows] grids); wall and CPU seconds."""
    from gasmap.semantics.config import SemanticsConfig
    from gasmap.semantics.detectors import get_detector
    frames = [f[2] for _, f in zip(range(args.frames), sun3d_frames())]
    for tiles in ["[]"] + args.tiles:
        det = get_detector("ssd_coco", SemanticsConfig(ssd_tiles=tuple(map(tuple, json.loads(tiles)))))
        det.detect(frames[0])
        t, c = time.perf_counter(), time.process_time()
        n = sum(len(det.detect(f)) for f in frames)
        ms = 1000 * (time.perf_counter() - t) / len(frames)
        cpu = 1000 * (time.process_time() - c) / len(frames)
        print(f"ssd_coco ssd_tiles={tiles}: {ms:.1f} ms/frame wall, {cpu:.1f} ms/frame CPU "
              f"({n} detections in {len(frames)} frames)")


def bench_segmenter(args):
    from gasmap.semantics.config import SemanticsConfig
    from gasmap.semantics.detectors import get_detector
    from gasmap.semantics.segmenters import get_segmenter
    conf = SemanticsConfig()
    det = get_detector("ssd_coco", conf)
    data = [(f[2], f[3]) for k, f in zip(range(args.frames * 10), sun3d_frames()) if k % 10 == 0]
    dets = [det.detect(rgb) for rgb, _ in data]
    for name in ("box", "depth_grabcut"):
        seg = get_segmenter(name, conf)
        t = time.perf_counter()
        n = 0
        for (rgb, depth), d in zip(data, dets):
            seg.segment(rgb, depth, d)
            n += len(d)
        print(f"segmenter {name}: {1000 * (time.perf_counter() - t) / max(1, n):.1f} ms/object ({n} objects)")


def bench_fusion(args):
    """Fusion cost per frame: a synthetic room of N box-shaped objects, each frame observing every object
    partially (60 % of its surface points, 1 cm noise), after a warm-up frame creates the instances.
    Each frame goes through ``InstanceMap.add_frame`` (the stage's call, with its once-per-frame rule),
    or with ``--one-by-one`` through ``InstanceMap.add`` per observation.  Over 32 frames the instances
    also compact their points (every 32 absorbed observations): ``--iters 100`` includes that cost."""
    from gasmap.semantics.fusion import InstanceMap, Observation
    rng = np.random.default_rng(0)
    for n_obj in args.objects:
        centers = rng.uniform([-5, -5, 0.5], [5, 5, 1.0], (n_obj, 3))
        surf = []
        for c in centers:
            p = rng.uniform(-0.3, 0.3, (4000, 3))
            ax = rng.integers(0, 3, len(p))
            p[np.arange(len(p)), ax] = np.sign(p[np.arange(len(p)), ax]) * 0.3
            surf.append(p + c)
        imap = InstanceMap(0.05, args.criterion, 0.3 if args.criterion == "iou" else 0.5)
        frames = []
        for _ in range(args.iters + 1):
            obs = []
            for k, s in enumerate(surf):
                sel = rng.random(len(s)) < 0.6
                obs.append(Observation((s[sel] + rng.normal(0, 0.01, (sel.sum(), 3))).astype(np.float32),
                                       "chair", 62, 0.9, 0))
            frames.append(obs)
        for o in frames[0]:
            imap.add(o)
        t, c = time.perf_counter(), time.process_time()
        for obs in frames[1:]:
            if args.one_by_one:
                for o in obs:
                    imap.add(o)
            else:
                imap.add_frame(obs, exclusive=True)   # as the stage fuses a keyframe
        ms = 1000 * (time.perf_counter() - t) / args.iters
        cpu = 1000 * (time.process_time() - c) / args.iters
        how = "add per observation" if args.one_by_one else "add_frame"
        print(f"fusion ({args.criterion}, {how}): {n_obj:3d} instances, {len(frames[1][0].points)} points/observation "
              f"-> {ms:.2f} ms/frame wall, {cpu:.2f} ms/frame CPU ({cpu / n_obj:.3f} ms CPU/observation, "
              f"{len(imap.instances)} instances after {args.iters} frames)")


def write_gt_keyframes(seq, geometry_dir: Path, step: int = 1) -> int:
    """Keyframes from a sequence's GT poses + sensor depth (a stand-in for the geometry stage, so the
    semantics numbers are not mixed with pose errors)."""
    from gasmap.core.transforms import invert
    from gasmap.io import Keyframe, write_keyframe
    K = seq.intrinsics.K
    n = 0
    for i in range(0, len(seq), step):
        f = seq[i]
        write_keyframe(geometry_dir / "keyframes", Keyframe(n, f.index, f.frame_id, f.timestamp, f.color,
                                                            f.depth_m, np.ones_like(f.depth_m), K,
                                                            invert(f.world_from_cam)))
        n += 1
    return n


def bench_scene(args):
    """The whole stage on one scene, keyframes from GT poses (every frame; the stage takes every
    ``frame_step``-th)."""
    import logging
    from gasmap.scenes import SceneSpec
    from gasmap.semantics.config import SemanticsConfig
    from gasmap.semantics.stage import run
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    geo = out / "geometry"
    spec = SceneSpec(Path(args.path).name, str(args.path), args.layout)
    if not (geo / "keyframes").is_dir():
        write_gt_keyframes(spec.open(), geo)
    conf = SemanticsConfig(**json.loads(args.conf))
    t = time.perf_counter()
    run(spec, geo, out / "semantics", conf)
    m = json.loads((out / "semantics" / "metrics.json").read_text())
    keys = ("detector", "num_instances", "instances_per_class", "detections", "observations_fused",
            "observations_skipped", "instances_before_final_pass", "final_pass_merges", "detector_ms_per_frame",
            "segmenter_ms_per_object", "fusion_ms_per_frame", "precision_iou25", "recall_iou25",
            "precision_iou50", "recall_iou50", "duplicates", "merges")
    print(json.dumps({k: m[k] for k in keys if k in m}, indent=1))
    print(f"stage wall time {time.perf_counter() - t:.1f} s")


def bench_stages(args):
    """Semantics then floorplan on an existing geometry folder (e.g. ``results/{scene}/geometry`` of
    ``gasmap run``), with the defaults or ``--conf`` / ``--floorplan-conf`` overrides."""
    import logging
    from gasmap.floorplan.config import FloorplanConfig
    from gasmap.floorplan.stage import run as run_floorplan
    from gasmap.scenes import SceneSpec
    from gasmap.semantics.config import SemanticsConfig
    from gasmap.semantics.stage import run as run_semantics
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    spec = SceneSpec(Path(args.path).name, str(args.path), args.layout, args.modality)
    row = {"scene": str(args.path)}
    for name, fn in (("semantics", lambda: run_semantics(spec, args.geometry, out / "semantics",
                                                          SemanticsConfig(**json.loads(args.conf)))),
                     ("floorplan", lambda: run_floorplan(spec, args.geometry, out / "semantics", out / "floorplan",
                                                         FloorplanConfig(**json.loads(args.floorplan_conf))))):
        t, c = time.perf_counter(), time.process_time()
        fn()
        row[f"{name}_wall_s"] = round(time.perf_counter() - t, 1)
        row[f"{name}_cpu_s"] = round(time.process_time() - c, 1)
    sem = json.loads((out / "semantics" / "metrics.json").read_text())
    fp = json.loads((out / "floorplan" / "metrics.json").read_text())
    for k in ("precision_iou25", "recall_iou25", "precision_iou50", "recall_iou50", "num_instances"):
        row[k] = sem.get(k)
    for k in ("room_iou", "wall_precision", "wall_recall", "object_footprint_iou_mean", "object_footprint_recall"):
        row[k] = fp.get(k)
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}))


def bench_sun3d(args):
    args.path, args.layout = str(FRAG2), "sun3d"
    args.conf = json.dumps({"detector": "ssd_coco", **json.loads(args.conf)})
    bench_scene(args)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    p = sub.add_parser("detector")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--tiles", nargs="+", default=["[[2, 2]]"], help="ssd_tiles settings as JSON")
    p = sub.add_parser("segmenter")
    p.add_argument("--frames", type=int, default=5)
    p = sub.add_parser("fusion")
    p.add_argument("--objects", type=int, nargs="+", default=[5, 10, 20, 40])
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--criterion", choices=["iou", "overlap"], default="overlap")
    p.add_argument("--one-by-one", action="store_true", help="InstanceMap.add per observation")
    p = sub.add_parser("sun3d")
    p.add_argument("-o", "--out", default="/tmp/sem_sun3d")
    p.add_argument("--conf", default="{}", help="semantics config overrides as JSON")
    p = sub.add_parser("scene")
    p.add_argument("path", help="scene folder (e.g. the output of `gasmap synth`)")
    p.add_argument("--layout", default="auto")
    p.add_argument("-o", "--out", required=True)
    p.add_argument("--conf", default="{}", help="semantics config overrides as JSON")
    p = sub.add_parser("stages")
    p.add_argument("path", help="scene folder (e.g. the output of `gasmap synth`)")
    p.add_argument("--geometry", required=True, help="geometry stage output folder of a workflow run")
    p.add_argument("--layout", default="auto")
    p.add_argument("--modality", default="rgbd", choices=["rgbd", "mono"])
    p.add_argument("-o", "--out", required=True)
    p.add_argument("--conf", default="{}", help="semantics config overrides as JSON")
    p.add_argument("--floorplan-conf", default="{}", help="floorplan config overrides as JSON")
    args = ap.parse_args()
    {"detector": bench_detector, "segmenter": bench_segmenter, "fusion": bench_fusion, "sun3d": bench_sun3d,
     "scene": bench_scene, "stages": bench_stages}[args.what](args)


if __name__ == "__main__":
    main()
