"""Multi-view plane-sweep stereo (CPU, vectorised with torch) and a multi-view consistency check.

For a reference view and its window neighbours, fronto-parallel planes are swept at depths sampled
uniformly in inverse depth; every source image is warped onto each plane by the plane-induced
homography (bilinear ``grid_sample``), the photometric cost is ``1 - ZNCC`` over a square window,
costs of the sources are averaged where valid, aggregated with a box filter, and the depth is the
winner-take-all plane refined by a parabola through the cost of its neighbours.  Depth maps of all
views are then checked against each other (reprojection of depth into the neighbours); the number of
agreeing neighbours is the confidence.

OpenCV's StereoSGBM needs rectified pairs and Open3D has no plane sweep, hence the hand-written
sweep; the per-pixel work is all tensor operations, there is no Python loop over pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SweepResult:
    """``depth``: H×W (0 = invalid); ``score``: H×W peak ZNCC in [-1, 1]; ``n_sources``: H×W number of
    source views that saw the pixel at the chosen depth."""

    depth: np.ndarray
    score: np.ndarray
    n_sources: np.ndarray


def _box(x, k: int):
    import torch.nn.functional as F
    return F.avg_pool2d(x, k, stride=1, padding=k // 2, count_include_pad=False)


def plane_sweep(ref: np.ndarray, sources: list[np.ndarray], K: np.ndarray, src_from_ref: list[np.ndarray],
                depth_min: float, depth_max: float, *, num_planes: int = 64, window: int = 7,
                aggregation: int = 5, min_texture: float = 2.0 / 255.0) -> SweepResult:
    """Plane-sweep depth of ``ref`` (H×W float grey, 0..1) against ``sources`` (same size, same ``K``).

    ``src_from_ref``: 4×4 ``cam_src_from_cam_ref`` per source.  Depths in the units of the translations.
    Pixels whose ZNCC window has a grey standard deviation below ``min_texture`` are invalid.
    """
    import torch
    import torch.nn.functional as F

    if not (0 < depth_min < depth_max):
        raise ValueError(f"plane_sweep: need 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
    H, W = ref.shape
    Kt = torch.as_tensor(K, dtype=torch.float64)
    Kinv = torch.linalg.inv(Kt)
    inv_d = torch.linspace(1.0 / depth_min, 1.0 / depth_max, num_planes, dtype=torch.float64)
    depths = 1.0 / inv_d                                            # D
    I = torch.as_tensor(ref, dtype=torch.float32)[None, None]       # 1×1×H×W
    mI = _box(I, window)
    varI = (_box(I * I, window) - mI * mI).clamp_min(0)
    textured = varI[0, 0] > min_texture ** 2
    vs, us = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    pix = torch.stack([us.ravel(), vs.ravel(), torch.ones(H * W, dtype=torch.float64)], 0)   # 3×HW
    rays = Kinv @ pix                                                                     # 3×HW

    cost_sum = torch.zeros(num_planes, H, W)
    cost_n = torch.zeros(num_planes, H, W)
    for src, T in zip(sources, src_from_ref):
        T = torch.as_tensor(T, dtype=torch.float64)
        A = Kt @ T[:3, :3] @ rays                        # 3×HW
        b = Kt @ T[:3, 3]                                # 3
        proj = depths[:, None, None] * A[None] + b[None, :, None]     # D×3×HW
        z = proj[:, 2]
        u = proj[:, 0] / z
        v = proj[:, 1] / z
        inside = (z > 1e-9) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        grid = torch.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], -1).float().reshape(num_planes, H, W, 2)
        S = torch.as_tensor(src, dtype=torch.float32)[None, None].expand(num_planes, 1, H, W)
        Sw = F.grid_sample(S, grid, mode="bilinear", padding_mode="border", align_corners=True)  # D×1×H×W
        valid = _box(inside.reshape(num_planes, 1, H, W).float(), window) > 0.999
        mS = _box(Sw, window)
        varS = (_box(Sw * Sw, window) - mS * mS).clamp_min(0)
        cov = _box(Sw * I, window) - mS * mI
        zncc = cov / torch.sqrt(varS * varI + 1e-12)
        zncc = torch.where(varS > min_texture ** 2, zncc, torch.zeros_like(zncc))
        c = (1.0 - zncc.clamp(-1, 1))[:, 0]
        v_ = valid[:, 0].float()
        cost_sum += c * v_
        cost_n += v_
        del Sw, mS, varS, cov, zncc, proj, grid
    cost = torch.where(cost_n > 0, cost_sum / cost_n.clamp_min(1), torch.full_like(cost_sum, 2.0))
    if aggregation > 1:
        cost = _box(cost[:, None], aggregation)[:, 0]
    best = torch.argmin(cost, 0)                          # H×W
    cmin = torch.gather(cost, 0, best[None])[0]
    lo = torch.gather(cost, 0, (best - 1).clamp_min(0)[None])[0]
    hi = torch.gather(cost, 0, (best + 1).clamp_max(num_planes - 1)[None])[0]
    denom = lo - 2 * cmin + hi
    off = torch.where(denom > 1e-9, 0.5 * (lo - hi) / denom, torch.zeros_like(denom)).clamp(-0.5, 0.5)
    interior = (best > 0) & (best < num_planes - 1)
    step = (inv_d[1] - inv_d[0]).item()
    inv = inv_d[best].float() + off * step
    n_src = torch.gather(cost_n, 0, best[None])[0]
    ok = interior & textured & (n_src > 0) & (inv > 0)
    depth = torch.where(ok, 1.0 / inv.clamp_min(1e-12), torch.zeros_like(inv))
    return SweepResult(depth.numpy().astype(np.float32), (1.0 - cmin).numpy().astype(np.float32),
                       n_src.numpy().astype(np.int32))


def consistency_count(depths: list[np.ndarray], K: np.ndarray, cam_from_first: np.ndarray,
                      rel_tol: float = 0.03) -> list[np.ndarray]:
    """For each view, how many other views' depth maps agree with its depth (H×W int counts).

    A pixel of view r agrees with view s when its 3D point, projected into s, lands inside s at a pixel
    whose depth (bilinear, both neighbours valid) matches the point's z in s within ``rel_tol``.
    """
    import torch
    import torch.nn.functional as F

    n = len(depths)
    H, W = depths[0].shape
    Kinv = np.linalg.inv(K)
    vs, us = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([us, vs, np.ones_like(us)], -1).reshape(-1, 3) @ Kinv.T
    out = []
    for r in range(n):
        d = depths[r].reshape(-1).astype(np.float64)
        X = rays * d[:, None]
        count = np.zeros(H * W, np.int32)
        for s in range(n):
            if s == r:
                continue
            T = cam_from_first[s] @ np.linalg.inv(cam_from_first[r])
            Xs = X @ T[:3, :3].T + T[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = K[0, 0] * Xs[:, 0] / Xs[:, 2] + K[0, 2]
                v = K[1, 1] * Xs[:, 1] / Xs[:, 2] + K[1, 2]
            grid = torch.from_numpy(np.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], -1)).float()
            grid = torch.nan_to_num(grid, nan=-2.0).reshape(1, H, W, 2)
            ds = torch.from_numpy(depths[s].astype(np.float32))[None, None]
            inv_s = torch.where(ds > 0, 1.0 / ds.clamp_min(1e-12), torch.zeros_like(ds))
            # sample inverse depth (smoother across plane steps) and a validity fraction
            samp = F.grid_sample(inv_s, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            vfrac = F.grid_sample((ds > 0).float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
            samp = samp.reshape(-1).numpy().astype(np.float64)
            vfrac = vfrac.reshape(-1).numpy()
            with np.errstate(divide="ignore", invalid="ignore"):
                zs = np.where(samp > 0, 1.0 / samp, 0.0)
                agree = (d > 0) & (Xs[:, 2] > 0) & (vfrac > 0.999) & (np.abs(zs - Xs[:, 2]) < rel_tol * Xs[:, 2])
            count += agree.astype(np.int32)
        out.append(count.reshape(H, W))
    return out
