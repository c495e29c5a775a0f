"""bench/bench_mono.py's scores of the global BA's observations against ground truth."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from gasmap.core.transforms import make_T

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _bench_mono():
    path = Path(__file__).resolve().parents[2] / "bench" / "bench_mono.py"
    spec = importlib.util.spec_from_file_location("bench_mono", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _plane_scene(n_views=5, n_points=300, seed=0):
    """Cameras stepping along x, looking at +z onto the plane z = 4 m (so every depth map is 4 m), and
    the exact observations ``(view, point, u, v)`` of points on it."""
    rng = np.random.default_rng(seed)
    wfc = [make_T(np.eye(3), [0.2 * i, 0.0, 0.0]) for i in range(n_views)]
    X = np.c_[rng.uniform(-0.8, 1.6, n_points), rng.uniform(-1.5, 1.5, n_points), np.full(n_points, 4.0)]
    rows = []
    for v, T in enumerate(wfc):
        pc = X - T[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        rows.append(np.c_[np.full(n_points, v), np.arange(n_points), uv])
    frames = {10 * v: SimpleNamespace(world_from_cam=T, depth_m=np.full((480, 640), 4.0, np.float32))
              for v, T in enumerate(wfc)}
    return frames, np.concatenate(rows)


@pytest.mark.parametrize("scales", [1.5, (1.5, 0.2)])      # the global BA's one pass, or its two
def test_ba_observation_scores_find_a_misplaced_observation_and_the_optimum_from_gt(scales):
    bench = _bench_mono()
    frames, obs = _plane_scene()
    obs[(obs[:, 0] == 2) & (obs[:, 1] == 0), 2] += 5.0          # one observation 5 px off
    out = bench.ba_observation_scores(frames, [0, 10, 20, 30, 40], K, obs, loss_scales_px=scales)
    t = out["gt_transfer_px"]
    # 300 points x 5 views: 20 ordered pairs each; the bad observation is in 8 of them (as either end)
    assert t["pairs"] == 300 * 20
    assert t["median"] < 1e-6
    assert t["beyond_3px"] == pytest.approx(8 / 6000)
    g = out["from_gt"]
    # exact observations otherwise: the optimum stays at the GT poses, and costs no more than them
    assert g["ate_sim3_rmse_m"] < 1e-3
    assert g["optimum_robust_cost"] <= g["gt_poses_robust_cost"] + 1e-9


def test_ba_observation_scores_without_gt_depth_keep_the_optimum_from_gt():
    bench = _bench_mono()
    frames, obs = _plane_scene()
    for f in frames.values():
        f.depth_m = None
    out = bench.ba_observation_scores(frames, [0, 10, 20, 30, 40], K, obs, loss_scales_px=1.5)
    assert "gt_transfer_px" not in out
    assert out["observations"] == len(obs) and out["points"] == 300
    assert out["from_gt"]["ate_sim3_rmse_m"] < 1e-3
