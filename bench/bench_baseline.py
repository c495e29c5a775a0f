"""Speed and accuracy of the ORB-style baseline on the SUN3D fragments (shared data).

    .venv/bin/python bench/bench_baseline.py [--stride 10] [--mode rgbd|mono] [--fragment 1|2]

Prints keyframes/s, wall and CPU seconds (``time.process_time``: the machine may be shared), per-part
seconds, ATE, the map (points kept after ORB-SLAM's fusing and culling, fused, culled, not yet tested) and
the reconstruction metrics for each fragment.  Timings go here, never into tests.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from gasmap.baselines.stage import run
from gasmap.report.config import BaselineConfig
from gasmap.scenes import SceneSpec
from gasmap.subsample import run as subsample
from gasmap.subsample_config import SubsampleConfig

DATA = Path(os.environ.get("GASMAP_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--mode", choices=["rgbd", "mono"], default="rgbd")
    ap.add_argument("--fragment", type=int, choices=[1, 2], action="append")
    args = ap.parse_args()
    for frag in args.fragment or [1, 2]:
        root = DATA / "sun3d_3dmatch_fusion_demo" / f"fragment-{frag}-rgbd-frames"
        if not root.is_dir():
            print(f"skip: {root} not found")
            continue
        spec = SceneSpec(f"sun3d_f{frag}", str(root), "sun3d", args.mode)
        with tempfile.TemporaryDirectory() as tmp:
            frames = subsample(spec.open(), Path(tmp) / "frames.csv", SubsampleConfig(stride=args.stride))
            t0, c0 = time.perf_counter(), time.process_time()
            out = run(spec, frames, Path(tmp) / "baseline", BaselineConfig())
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            m = json.loads((out / "metrics.json").read_text())
        keys = ("num_keyframes", "tracked_keyframes", "tracking_failures", "points", "points_fused",
                "points_culled", "points_pending_cull", "keyframes_per_s",
                "ate_rmse_m", "ate_sim3_rmse_m", "rpe_trans_m", "rpe_rot_deg", "recon_accuracy_m",
                "recon_completion_m", "recon_completion_ratio_5cm", "time_features_s", "time_tracking_s",
                "time_local_ba_s", "time_eval_s")
        print(f"fragment-{frag} {args.mode} stride {args.stride}: wall {wall:.1f} s, CPU {cpu:.1f} s")
        for k in keys:
            v = m.get(k)
            print(f"  {k:28s} {v:.4f}" if isinstance(v, float) else f"  {k:28s} {v}")


if __name__ == "__main__":
    main()
