"""Odometry on cached per-frame pyramids: the result of Open3D's own multi-scale call."""

import numpy as np
import pytest

pytest.importorskip("open3d")


def test_pyr_down_depth_preserves_edges_and_holes():
    from gasmap.geometry.odometry import pyr_down_depth
    d = np.full((8, 12), 2.0, np.float32)
    d[:, 6:] = 3.0                      # a 1 m step between columns 5 and 6
    d[4, 4] = np.nan                    # a hole that is a centre pixel
    d[2, 3] = np.nan                    # a hole that is only a neighbour
    out = pyr_down_depth(d, depth_diff=0.14)
    assert out.shape == (4, 6)
    assert np.isnan(out[2, 2])                              # centre (4, 4) invalid -> invalid
    valid = ~np.isnan(out)
    assert np.all(np.isin(out[valid], [2.0, 3.0]))          # no mixing across the step
    assert np.all(out[:, :3][valid[:, :3]] == 2.0) and np.all(out[:, 3:] == 3.0)
    ramp = np.tile(np.linspace(1, 2, 12, dtype=np.float32), (8, 1))
    got = pyr_down_depth(ramp, depth_diff=10.0)[1, 2]        # all 25 neighbours in: the 5x5 Gaussian mean
    g = np.array([0.0625, 0.25, 0.375, 0.25, 0.0625])
    assert got == pytest.approx(float(g @ ramp[2, 2:7]), abs=1e-6)


def _rgbd(rng, shift=0):
    import cv2
    import open3d as o3d
    tex = cv2.GaussianBlur(rng.random((240, 320, 3)).astype(np.float32), (0, 0), 3)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    yy, xx = np.mgrid[0:240, 0:320]
    depth = (2.0 + 0.002 * xx + 0.5 * (xx > 200)).astype(np.float32)
    depth[100:110, 50:80] = 0                                 # invalid pixels
    tex, depth = np.roll(tex, shift, axis=1), np.roll(depth, shift, axis=1)
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(tex))),
                                    o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth))))


def test_hybrid_odometry_on_pyramids_equals_open3d():
    import open3d as o3d

    from gasmap.geometry.config import GeometryConfig
    from gasmap.geometry.odometry import build_pyramid, hybrid_odometry
    rc = GeometryConfig().rgbd
    src = _rgbd(np.random.default_rng(0))
    dst = _rgbd(np.random.default_rng(0), shift=3)            # the same scene, 3 px to the right
    K = np.array([[260.0, 0, 160], [0, 260.0, 120], [0, 0, 1]])
    odo = o3d.t.pipelines.odometry
    ref = odo.rgbd_odometry_multi_scale(
        src, dst, o3d.core.Tensor(K), o3d.core.Tensor(np.eye(4)), 1.0, 6.0,
        [odo.OdometryConvergenceCriteria(int(n)) for n in rc.iterations], odo.Method.Hybrid,
        odo.OdometryLossParams(rc.depth_outlier_trunc_m, rc.depth_huber_delta_m, rc.intensity_huber_delta))
    ps = build_pyramid(src, K, len(rc.iterations), 2 * rc.depth_outlier_trunc_m, 6.0)
    pd = build_pyramid(dst, K, len(rc.iterations), 2 * rc.depth_outlier_trunc_m, 6.0)
    assert [lv.depth.shape[0] for lv in ps] == [60, 120, 240]             # coarsest first
    T, fitness = hybrid_odometry(ps, pd, np.eye(4), rc.iterations, rc)
    T_ref = ref.transformation.numpy()
    assert abs(T_ref[0, 3]) > 0.005                                        # it moved
    # not bit for bit: Open3D's kernels reduce over threads, and the result moves with the threads' share
    # of the image (this 2-core host: pose 1.2e-7 to 2.5e-5 apart, fitness 0 or one pixel of the finest
    # level's 76800, with OMP_NUM_THREADS unset or 1, alone or after the other test), so the bound is a
    # few pixels' worth
    assert np.allclose(T, T_ref, rtol=0, atol=1e-4) and fitness == pytest.approx(ref.fitness, abs=5e-5)
