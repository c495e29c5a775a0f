"""Benchmarks of the dataset adapters (not a test; numbers go in the report, never in assertions).

    .venv/bin/python bench/bench_datasets.py index [--frames 10000]   # open/validate cost of a big sequence
    .venv/bin/python bench/bench_datasets.py real                     # ms/frame on the shared real data
    .venv/bin/python bench/bench_datasets.py video [--frames 300]     # sequential vs random video access

``index`` builds a SUN3D-layout folder of ``--frames`` frames (hard links to one 640×480 colour/depth/pose
triple, so it is quick to build) and reports the time to open (index: names + poses), to validate (every
header), to load 100 frames, and the peak resident memory — the adapter must never hold the sequence.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = Path(os.environ.get("GASMAP_SHARED_DATA", REPO.parent / "shared" / "data"))


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_index(n: int) -> None:
    import cv2
    import numpy as np

    from gasmap.datasets import open_sequence
    tmp = Path(tempfile.mkdtemp(prefix="gasmap_bench_ds_"))
    try:
        seq_dir = tmp / "big"
        seq_dir.mkdir()
        rng = np.random.default_rng(0)
        c, d, p = tmp / "c.png", tmp / "d.png", tmp / "p.txt"
        cv2.imwrite(str(c), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
        cv2.imwrite(str(d), rng.integers(500, 5000, (480, 640)).astype(np.uint16))
        p.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
        for i in range(n):
            for src, suffix in ((c, "color.png"), (d, "depth.png"), (p, "pose.txt")):
                os.link(src, seq_dir / f"frame-{i:06d}.{suffix}")
        rss0 = peak_rss_mb()
        t0 = time.perf_counter()
        seq = open_sequence(seq_dir)
        t1 = time.perf_counter()
        seq.validate()
        t2 = time.perf_counter()
        for k in range(0, len(seq), max(1, len(seq) // 100)):
            seq[k]
        t3 = time.perf_counter()
        print(f"frames={len(seq)} open_s={t1 - t0:.2f} validate_s={t2 - t1:.2f} "
              f"load_ms_per_frame={(t3 - t2) / 100 * 1e3:.1f} peak_rss_mb={peak_rss_mb():.0f} "
              f"(before open {rss0:.0f})")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def bench_real() -> None:
    from gasmap.datasets import open_sequence
    paths = [SHARED / "sun3d_3dmatch_fusion_demo" / "fragment-2-rgbd-frames",
             SHARED / "tum_fr3_long_office_household_superglue", SHARED / "vggt_examples_room"]
    for path in paths:
        if not path.exists():
            print(f"{path}: missing, skipped")
            continue
        t0 = time.perf_counter()
        seq = open_sequence(path)
        t1 = time.perf_counter()
        seq.validate()
        t2 = time.perf_counter()
        for f in seq:
            pass
        t3 = time.perf_counter()
        print(f"{path.name}: layout={seq.layout} frames={len(seq)} open_ms={(t1 - t0) * 1e3:.0f} "
              f"validate_ms={(t2 - t1) * 1e3:.0f} load_ms_per_frame={(t3 - t2) / len(seq) * 1e3:.1f}")


def bench_video(n: int) -> None:
    import cv2
    import numpy as np

    from gasmap.datasets.video import VideoSequence
    tmp = Path(tempfile.mkdtemp(prefix="gasmap_bench_video_"))
    try:
        path = tmp / "clip.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
        rng = np.random.default_rng(0)
        base = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
        for k in range(n):
            writer.write(np.roll(base, k, axis=1))
        writer.release()
        for stride in (1, 5):
            seq = VideoSequence(path, stride=stride)
            t0 = time.perf_counter()
            for _ in seq:
                pass
            dt = time.perf_counter() - t0
            print(f"sequential stride={stride}: {len(seq)} frames, {dt / len(seq) * 1e3:.1f} ms/frame")
        seq = VideoSequence(path)
        order = rng.permutation(len(seq))[:50]
        t0 = time.perf_counter()
        for i in order:
            seq[int(i)]
        print(f"random access: {(time.perf_counter() - t0) / len(order) * 1e3:.1f} ms/frame")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    ix = sub.add_parser("index")
    ix.add_argument("--frames", type=int, default=10000)
    sub.add_parser("real")
    vd = sub.add_parser("video")
    vd.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    if args.what == "index":
        bench_index(args.frames)
    elif args.what == "video":
        bench_video(args.frames)
    else:
        bench_real()


if __name__ == "__main__":
    main()
