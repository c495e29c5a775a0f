"""Multi-scale hybrid RGB-D odometry on per-frame pyramids that are built once and reused.

Open3D's ``rgbd_odometry_multi_scale`` (hybrid photometric + geometric loss, Park et al. 2017) rebuilds both
images' pyramids on every call: depth clipping, grey conversion, Gaussian pyramids, Sobel gradients and
vertex maps — 5.7 ms of a call's CPU time on one core at 320×240, for work that depends on one frame only.
The RGB-D front end aligns every keyframe with up to three others, so :func:`build_pyramid` prepares each
frame once (both its roles: source depth, intensity and vertex maps; target depth/intensity gradients) and
:func:`hybrid_odometry` runs the same coarse-to-fine Gauss-Newton iterations through Open3D's single-step
kernel (``compute_odometry_result_hybrid``), with Open3D's schedule and early-exit rule.

The pyramid follows Open3D 0.19's ``RGBDOdometryMultiScaleHybrid`` step by step (depth clipped to
``(0, depth_max)`` with NaN for invalid pixels; intrinsics halved per level; intensity ``pyrdown``; Sobel
gradients of the target's depth and intensity; vertex maps of the source) except the depth pyramid, whose
``PyrDownDepth`` has no Python binding: :func:`pyr_down_depth` is the same edge-preserving 5×5 Gaussian
(weights 0.0625, 0.25, 0.375 per axis, neighbours further than ``depth_diff`` from the centre pixel left
out) written with NumPy in Open3D's summation order.  Results agree with Open3D's own call to within what
its multi-threaded reductions vary by from run to run (tested: the pose within 1e-4, at most a few pixels'
inlier status).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_G = (0.375, 0.25, 0.0625)   # 1-D Gaussian weights at offsets 0, 1, 2


def pyr_down_depth(depth: np.ndarray, depth_diff: float) -> np.ndarray:
    """Half-resolution depth (H//2 × W//2, float32, NaN = invalid): at each even pixel the weighted mean of
    its 5×5 neighbours that are valid and within ``depth_diff`` of it (invalid where the centre is)."""
    d = np.asarray(depth, np.float32)
    H, W = d.shape
    h, w = H // 2, W // 2
    centre = d[0:2 * h:2, 0:2 * w:2]
    pad = np.pad(d, 2, constant_values=np.nan)
    v_sum = np.zeros((h, w), np.float32)
    w_sum = np.zeros((h, w), np.float32)
    for dy in range(-2, 3):            # Open3D's summation order (row by row)
        for dx in range(-2, 3):
            v = pad[2 + dy:2 + dy + 2 * h:2, 2 + dx:2 + dx + 2 * w:2]
            with np.errstate(invalid="ignore"):
                ok = np.abs(v - centre) < depth_diff          # False where either is NaN
            wt = np.float32(_G[abs(dx)] * _G[abs(dy)])
            v_sum += np.where(ok, wt * v, np.float32(0))
            w_sum += np.where(ok, wt, np.float32(0))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = v_sum / w_sum
    out[w_sum == 0] = np.nan
    return out


@dataclass
class Level:
    """One pyramid level of a frame (Open3D tensors, shapes (h, w, c)) and its intrinsics (3×3 tensor)."""

    depth: object
    intensity: object
    vertex_map: object
    depth_dx: object
    depth_dy: object
    intensity_dx: object
    intensity_dy: object
    K: object


def build_pyramid(img, K: np.ndarray, n_levels: int, depth_diff: float, depth_max: float) -> list[Level]:
    """Pyramid of an Open3D tensor RGBDImage (colour float RGB, depth float metres) with intrinsics ``K``;
    coarsest level first (the order the iterations run in).  ``depth_diff``: Open3D uses twice the
    odometry's depth outlier truncation."""
    import open3d as o3d
    Image, Tensor = o3d.t.geometry.Image, o3d.core.Tensor
    depth = img.depth.clip_transform(1.0, 0.0, float(depth_max), float("nan"))
    intensity = img.color.rgb_to_gray().to(o3d.core.float32)
    Kl = np.asarray(K, np.float64).copy()
    levels: list[Level] = []
    for i in range(n_levels):
        Kt = Tensor(Kl.copy())
        ix, iy = intensity.filter_sobel()
        dx, dy = depth.filter_sobel()
        levels.append(Level(depth.as_tensor(), intensity.as_tensor(),
                            depth.create_vertex_map(Kt, float("nan")).as_tensor(),
                            dx.as_tensor(), dy.as_tensor(), ix.as_tensor(), iy.as_tensor(), Kt))
        if i != n_levels - 1:
            down = pyr_down_depth(depth.as_tensor().numpy()[..., 0], depth_diff)
            depth = Image(Tensor(np.ascontiguousarray(down[..., None])))
            intensity = intensity.pyrdown()
            Kl = Kl / 2
            Kl[2, 2] = 1.0
    return levels[::-1]


def hybrid_odometry(source: list[Level], target: list[Level], init: np.ndarray, iterations, rconf
                    ) -> tuple[np.ndarray, float]:
    """``(cam_target_from_cam_source 4×4, fitness)`` by Open3D's hybrid Gauss-Newton step, ``iterations[i]``
    steps at level i (coarse to fine), leaving a level early when fitness and inlier RMSE both change by
    less than 1e-6 relative (Open3D's default criteria).  Raises RuntimeError where Open3D's kernel does
    (no inlier left)."""
    import open3d as o3d
    odo = o3d.t.pipelines.odometry
    T = np.asarray(init, np.float64).copy()
    rmse, fitness = 0.0, 1.0
    for s, t, n_it in zip(source, target, iterations):
        for _ in range(int(n_it)):
            r = odo.compute_odometry_result_hybrid(
                s.depth, t.depth, s.intensity, t.intensity, t.depth_dx, t.depth_dy, t.intensity_dx,
                t.intensity_dy, s.vertex_map, s.K, o3d.core.Tensor(T), float(rconf.depth_outlier_trunc_m),
                float(rconf.depth_huber_delta_m), float(rconf.intensity_huber_delta))
            T = r.transformation.numpy().astype(np.float64) @ T
            # Open3D starts from rmse 0 (its relative change is then infinite: no exit on the first step)
            if (rmse > 0 and fitness > 0 and abs(fitness - r.fitness) / fitness < 1e-6
                    and abs(rmse - r.inlier_rmse) / rmse < 1e-6):
                break
            rmse, fitness = r.inlier_rmse, r.fitness
    return T, float(fitness)
