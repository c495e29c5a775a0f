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

import cv2
import numpy as np


@dataclass
class SweepResult:
    """``depth``: H×W (0 = invalid); ``score``: H×W peak ZNCC in [-1, 1]; ``n_sources``: H×W number of
    source views that saw the pixel at the chosen depth."""

    depth: np.ndarray
    score: np.ndarray
    n_sources: np.ndarray


def _box(x: np.ndarray, k: int) -> np.ndarray:
    """Mean over a k×k window of an H×W or H×W×C float32 array (C <= 512; OpenCV's SIMD box filter,
    border replicated).  ``torch.avg_pool2d`` costs k² per pixel and dominated the sweep."""
    if k <= 1:
        return x
    return cv2.boxFilter(x, -1, (k, k), normalize=True, borderType=cv2.BORDER_REPLICATE)


def plane_sweep(ref: np.ndarray, sources: list[np.ndarray], K: np.ndarray, src_from_ref: list[np.ndarray],
                depth_min: float, depth_max: float, *, num_planes: int = 64, window: int = 7,
                aggregation: int = 5, min_texture: float = 2.0 / 255.0) -> SweepResult:
    """Plane-sweep depth of ``ref`` (H×W float grey, 0..1) against ``sources`` (same size, same ``K``).

    ``src_from_ref``: 4×4 ``cam_src_from_cam_ref`` per source.  Depths in the units of the translations.
    Pixels whose ZNCC window has a grey standard deviation below ``min_texture`` are invalid.
    Cost volumes are H×W×D (planes last) so that OpenCV filters all planes in one call.
    """
    import torch

    if not (0 < depth_min < depth_max):
        raise ValueError(f"plane_sweep: need 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
    if num_planes > 512:
        raise ValueError("plane_sweep: at most 512 planes")
    H, W = ref.shape
    D = num_planes
    r = window // 2
    Kinv = np.linalg.inv(K)
    inv_d = np.linspace(1.0 / depth_min, 1.0 / depth_max, D)
    depths = torch.from_numpy((1.0 / inv_d).astype(np.float32))                 # D
    ref = np.ascontiguousarray(ref, dtype=np.float32)
    mI_np = _box(ref, window)
    varI_np = np.maximum(_box(ref * ref, window) - mI_np * mI_np, 0)
    textured = varI_np > min_texture ** 2
    I = torch.from_numpy(ref)[..., None]                                         # H×W×1
    mI = torch.from_numpy(mI_np)[..., None]
    sdI = torch.from_numpy(np.sqrt(varI_np))[..., None]
    vs, us = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([us, vs, np.ones_like(us)], -1) @ Kinv.T                     # H×W×3

    cost_sum = torch.zeros(H, W, D)
    cost_n = torch.zeros(H, W, D)
    for src, T in zip(sources, src_from_ref):
        src = np.ascontiguousarray(src, dtype=np.float32)
        A = torch.from_numpy((rays @ (K @ T[:3, :3]).T).astype(np.float32)).permute(2, 0, 1)   # 3×H×W
        b = torch.from_numpy((K @ T[:3, 3]).astype(np.float32))
        dd = depths[:, None, None]
        # x_src(d) ~ d·K R K⁻¹ x + K t : the homography of the fronto-parallel plane at depth d
        z = dd * A[2] + b[2]                                                     # D×H×W
        u = (dd * A[0] + b[0]) / z
        v = (dd * A[1] + b[1]) / z
        inside = ((z > 1e-6) & (u >= r) & (u <= W - 1 - r) & (v >= r) & (v <= H - 1 - r)).permute(1, 2, 0)
        un, vn = u.numpy(), v.numpy()
        Sw_np = np.empty((H, W, D), np.float32)
        for d in range(D):   # one remap per plane (not per pixel)
            Sw_np[:, :, d] = cv2.remap(src, un[d], vn[d], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        Sw = torch.from_numpy(Sw_np)
        mS = torch.from_numpy(_box(Sw_np, window))
        varS = (torch.from_numpy(_box(Sw_np * Sw_np, window)) - mS * mS).clamp_min_(0)
        cov = torch.from_numpy(_box((Sw * I).numpy(), window)) - mS * mI
        sdS = varS.sqrt_()
        zncc = cov.div_(sdS * sdI + 1e-6).clamp_(-1, 1)
        zncc = torch.where(sdS > min_texture, zncc, torch.zeros_like(zncc))
        valid = inside.float()
        cost_sum += (1.0 - zncc) * valid
        cost_n += valid
        del Sw, Sw_np, mS, varS, cov, zncc, u, v, z
    cost = torch.where(cost_n > 0, cost_sum / cost_n.clamp_min(1), torch.full_like(cost_sum, 2.0))
    if aggregation > 1:
        cost = torch.from_numpy(_box(cost.numpy(), aggregation))
    best = torch.argmin(cost, -1, keepdim=True)                 # H×W×1
    cmin = torch.gather(cost, -1, best)[..., 0]
    lo = torch.gather(cost, -1, (best - 1).clamp_min(0))[..., 0]
    hi = torch.gather(cost, -1, (best + 1).clamp_max(D - 1))[..., 0]
    n_src = torch.gather(cost_n, -1, best)[..., 0]
    best = best[..., 0]
    denom = lo - 2 * cmin + hi
    off = torch.where(denom > 1e-9, 0.5 * (lo - hi) / denom.clamp_min(1e-9), torch.zeros_like(denom)).clamp(-0.5, 0.5)
    interior = (best > 0) & (best < D - 1)
    step = float(inv_d[1] - inv_d[0])
    inv = torch.from_numpy(inv_d.astype(np.float32))[best] + off * step
    ok = interior & torch.from_numpy(textured) & (n_src > 0) & (inv > 0)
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
