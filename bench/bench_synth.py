"""Speed of the synthetic scene generator: seconds per frame at 640×480 (render, encode, total).

    .venv/bin/python bench/bench_synth.py [--frames 30] [--rooms 2] [--width 640 --height 480]

Prints wall and CPU seconds per frame for the ray cast, the full render (cast + texture + shading) and
the PNG/JPEG encoding, then the end-to-end ``generate`` time for the same number of frames.  CPU time
counts every thread, so on a loaded machine it is the steadier number.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from gasmap.synth import generate as gen
from gasmap.synth.config import SynthConfig


def _timed(fn, n):
    w, c = time.perf_counter(), time.process_time()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - w) / n, (time.process_time() - c) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--rooms", type=int, default=2)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    conf = SynthConfig(seed=args.seed, rooms=args.rooms, frames=300, width=args.width, height=args.height)
    w0 = time.perf_counter()
    world = gen.build_world(conf)
    print(f"setup (layout + textures + path): {time.perf_counter() - w0:.2f} s")
    poses = world.path.world_from_cam[:: max(1, 300 // args.frames)][: args.frames]
    n = len(poses)
    cast = _timed(lambda i: world.renderer.cast(poses[i]), n)
    outs = []
    render = _timed(lambda i: outs.append(world.renderer.render(poses[i])), n)

    def encode(i):
        r = outs[i]
        cv2.imencode(".jpg", r.color, [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imencode(".png", np.round(r.depth_m * 6553.5).astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        cv2.imencode(".png", r.instance, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        cv2.imencode(".png", r.coco, [cv2.IMWRITE_PNG_COMPRESSION, 3])

    enc = _timed(encode, n)
    print(f"{n} frames at {args.width}x{args.height}, s/frame (wall, cpu):")
    print(f"  ray cast        {cast[0]:.3f}  {cast[1]:.3f}")
    print(f"  render (total)  {render[0]:.3f}  {render[1]:.3f}")
    print(f"  encode 4 images {enc[0]:.3f}  {enc[1]:.3f}")
    with tempfile.TemporaryDirectory() as tmp:
        w, c = time.perf_counter(), time.process_time()
        gen.generate(Path(tmp) / "scene", SynthConfig(seed=args.seed, rooms=args.rooms, frames=n,
                                                      width=args.width, height=args.height))
        wall, cpu = time.perf_counter() - w, time.process_time() - c
    print(f"generate {n} frames end to end: {wall:.1f} s wall, {cpu:.1f} s cpu "
          f"(incl. setup; {(wall - 0) / n:.3f} s/frame wall)")


if __name__ == "__main__":
    main()
