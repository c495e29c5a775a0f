"""Multi-view plane-sweep stereo (CPU: OpenCV perspective warps and box filters, fused numexpr algebra;
OpenCV remap for the check) and a multi-view consistency check.

For a reference view and its window neighbours, fronto-parallel planes are swept at depths sampled
uniformly in inverse depth; every source image is warped onto each plane by the plane-induced
homography (bilinear ``cv2.warpPerspective``, one call per plane, and one nearest-neighbour warp of
the image's margin mask for the pixels the source sees: no per-pixel coordinate volumes), the
photometric cost is ``1 - ZNCC`` over a square window,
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


def _evaluate(expr: str, local: dict) -> np.ndarray:
    """Fused element-wise expression: numexpr (one multi-threaded pass; installed with evo) or numpy."""
    try:
        import numexpr
    except ImportError:  # pragma: no cover - numexpr comes with evo
        return eval(expr, {"where": np.where, "sqrt": np.sqrt}, local)  # noqa: S307 - fixed internal strings
    return numexpr.evaluate(expr, local_dict=local)


def plane_sweep(ref: np.ndarray, sources: list[np.ndarray], K: np.ndarray, src_from_ref: list[np.ndarray],
                depth_min: float, depth_max: float, *, num_planes: int = 64, window: int = 7,
                aggregation: int = 5, min_texture: float = 2.0 / 255.0) -> SweepResult:
    """Plane-sweep depth of ``ref`` (H×W float grey, 0..1) against ``sources`` (same size, same ``K``).

    ``src_from_ref``: 4×4 ``cam_src_from_cam_ref`` per source.  Depths in the units of the translations.
    Pixels whose ZNCC window has a grey standard deviation below ``min_texture`` are invalid.
    Cost volumes are H×W×D (planes last) so that OpenCV box-filters all planes in one call; the
    element-wise ZNCC algebra runs fused (numexpr), since on a busy 2-core machine memory passes over
    the D×H×W volume, not arithmetic, set the time.
    """
    if not (0 < depth_min < depth_max):
        raise ValueError(f"plane_sweep: need 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
    if num_planes > 512:
        raise ValueError("plane_sweep: at most 512 planes")
    H, W = ref.shape
    D = num_planes
    r = window // 2
    Kinv = np.linalg.inv(K)
    inv_d = np.linspace(1.0 / depth_min, 1.0 / depth_max, D)
    ref = np.ascontiguousarray(ref, dtype=np.float32)
    mI = _box(ref, window)
    varI = np.maximum(_box(ref * ref, window) - mI * mI, 0)
    textured = varI > min_texture ** 2
    I3, mI3, sdI3 = ref[..., None], mI[..., None], np.sqrt(varI)[..., None]   # H×W×1
    vs, us = np.mgrid[0:H, 0:W].astype(np.float64)
    t2 = np.float32(min_texture ** 2)

    cost_sum = np.zeros((H, W, D), np.float32)
    cost_n = np.zeros((H, W, D), np.float32)
    # pixels whose window lies inside a source image: warped (nearest) with each plane's homography
    margin = np.zeros((H, W), np.uint8)
    margin[r:H - r, r:W - r] = 1
    corners = np.array([[0, 0, 1], [W - 1, 0, 1], [0, H - 1, 1], [W - 1, H - 1, 1]], np.float64)
    for src, T in zip(sources, src_from_ref):
        src = np.ascontiguousarray(src, dtype=np.float32)
        A = K @ T[:3, :3] @ Kinv
        b = K @ T[:3, 3]
        Sw = np.empty((H, W, D), np.float32)
        inside = np.empty((H, W, D), bool)
        for k in range(D):   # one warp per plane (not per pixel)
            # x_src ~ d·K R K⁻¹ x + K t ~ (K R K⁻¹ + K t e3ᵀ / d) x : the fronto-parallel plane's homography
            Hk = A + np.outer(b, [0.0, 0.0, inv_d[k]])
            Sw[:, :, k] = cv2.warpPerspective(src, Hk, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                              borderMode=cv2.BORDER_REPLICATE)
            ins = cv2.warpPerspective(margin, Hk, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
            if (corners @ Hk[2] <= 1e-6).any():    # part of the plane behind the source camera (rare)
                ins &= np.stack([us, vs, np.ones_like(us)], -1) @ Hk[2] > 1e-6
            inside[:, :, k] = ins
        mS = _box(Sw, window)
        mS2 = _box(_evaluate("Sw*Sw", {"Sw": Sw}), window)
        mIS = _box(_evaluate("Sw*I", {"Sw": Sw, "I": I3}), window)
        del Sw
        c = _evaluate(
            "where(ins & (mS2 - mS*mS > t2), "
            "1 - (mIS - mS*mI) / (sqrt(where(mS2 - mS*mS > 0, mS2 - mS*mS, 0)) * sdI + 1e-6), "
            "where(ins, 1.0, 0.0))",
            {"ins": inside, "mS2": mS2, "mS": mS, "mIS": mIS, "mI": mI3, "sdI": sdI3, "t2": t2})
        # 1 - ZNCC is in [0, 2]; clamp rounding excursions
        np.clip(c, 0.0, 2.0, out=c)
        cost_sum += c
        cost_n += inside
        del mS, mS2, mIS, c, inside
    cost = _evaluate("where(n > 0, s / where(n > 0, n, 1), 2.0)", {"n": cost_n, "s": cost_sum}).astype(np.float32)
    if aggregation > 1:
        cost = _box(cost, aggregation)
    best = np.argmin(cost, axis=-1)[..., None]                                 # H×W×1
    cmin = np.take_along_axis(cost, best, -1)[..., 0]
    lo = np.take_along_axis(cost, np.maximum(best - 1, 0), -1)[..., 0]
    hi = np.take_along_axis(cost, np.minimum(best + 1, D - 1), -1)[..., 0]
    n_src = np.take_along_axis(cost_n, best, -1)[..., 0]
    best = best[..., 0]
    denom = lo - 2 * cmin + hi
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(denom > 1e-9, 0.5 * (lo - hi) / denom, 0.0)
    off = np.clip(off, -0.5, 0.5)
    interior = (best > 0) & (best < D - 1)
    inv = inv_d[best] + off * (inv_d[1] - inv_d[0])
    ok = interior & textured & (n_src > 0) & (inv > 0)
    with np.errstate(divide="ignore"):
        depth = np.where(ok, 1.0 / np.where(ok, inv, 1.0), 0.0)
    return SweepResult(depth.astype(np.float32), (1.0 - cmin).astype(np.float32), n_src.astype(np.int32))


def consistency_count(depths: list[np.ndarray], K: np.ndarray, cam_from_first: np.ndarray,
                      rel_tol: float = 0.03) -> list[np.ndarray]:
    """For each view, how many other views' depth maps agree with its depth (H×W int counts).

    A pixel of view r agrees with view s when its 3D point, projected into s, lands inside s at a pixel
    whose depth (bilinear, both neighbours valid) matches the point's z in s within ``rel_tol``.
    """
    n = len(depths)
    H, W = depths[0].shape
    Kinv = np.linalg.inv(K)
    vs, us = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([us, vs, np.ones_like(us)], -1).reshape(-1, 3) @ Kinv.T
    # inverse depth (smoother across plane steps) and validity of every view, sampled bilinearly below
    # with cv2.remap (zero outside the image; a validity of 1 means all four neighbours are valid)
    inv_depth, valid = [], []
    for dm in depths:
        dm = np.asarray(dm, np.float32)
        with np.errstate(divide="ignore"):
            inv_depth.append(np.where(dm > 0, 1.0 / np.maximum(dm, 1e-12), 0.0).astype(np.float32))
        valid.append((dm > 0).astype(np.float32))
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
            bad = ~(np.isfinite(u) & np.isfinite(v)) | (np.abs(u) > 4 * W) | (np.abs(v) > 4 * H)
            mu = np.where(bad, -10.0, u).astype(np.float32).reshape(H, W)
            mv = np.where(bad, -10.0, v).astype(np.float32).reshape(H, W)
            samp = cv2.remap(inv_depth[s], mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0).reshape(-1).astype(np.float64)
            vfrac = cv2.remap(valid[s], mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0).reshape(-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                zs = np.where(samp > 0, 1.0 / samp, 0.0)
                agree = (d > 0) & (Xs[:, 2] > 0) & (vfrac > 0.999) & (np.abs(zs - Xs[:, 2]) < rel_tol * Xs[:, 2])
            count += agree.astype(np.int32)
        out.append(count.reshape(H, W))
    return out
