"""RGB-D predictor (``geometry.predictor: rgbd``): sensor depth plus Open3D RGB-D odometry.

For a window of frames ``f0 .. f(n-1)`` it returns ``cam_from_first[j] = cam_j_from_cam_0`` from Open3D's
multi-scale RGB-D odometry (:func:`open3d.t.pipelines.odometry.rgbd_odometry_multi_scale`, hybrid
photometric + geometric Jacobian with Huber losses, coarse-to-fine iteration schedule
``geometry.rgbd.iterations``; run on per-frame pyramids built once, :mod:`gasmap.geometry.odometry`, with
identical results).  Open3D's result maps the *source* camera into the *target* camera,
so odometry with source ``f0`` and target ``fj`` is exactly ``cam_j_from_cam_0``.

- Consecutive pairs ``(f(j-1), fj)`` get up to five candidate poses: hybrid odometry from rest, from
  constant velocity (the previous consecutive motion) and from a geometric point-to-plane odometry
  result; a feature pose (SIFT, Lowe ratio + mutual check, source keypoints lifted with depth,
  PnP-RANSAC + Levenberg-Marquardt on the inliers: :func:`feature_pose`, ``rgbd.feature_init``); and
  hybrid odometry started from the feature pose.  The candidate with the lowest alignment residual
  (median depth disagreement / ``rgbd.residual_depth_m`` + median grey disagreement /
  ``rgbd.residual_intensity``, :func:`alignment_residual`) wins, so dense odometry replaces the feature
  pose only where it aligns the images better.  Why: at GAS's keyframe spacing (every 10th frame,
  10-30 cm and up to ~12 deg apart) dense odometry from a motion prior locks onto wrong minima with good
  fitness (SUN3D fragment 1: 41 cm off), while the feature pose is right to a few cm at any spacing
  and dense odometry from it refines it.
- Consecutive pairs are computed once and cached (a sliding window shares all but its
  last pair with the previous one); their composition initialises the direct pair ``(f0, fj)``, which is
  what the window reports (a wider baseline than chaining, so less accumulated drift); the direct pair
  keeps the chain itself when odometry from it does not lower the residual.
- Each window of three or more frames is then bundle-adjusted (:func:`window_bundle_adjust`, ``rgbd.window_refine``):
  the SIFT matches of all its frame pairs joined into tracks, one 3D point per track, reprojection residuals in
  pixels plus depth residuals weighted by the sensor noise model ``sigma_z = rgbd.depth_sigma_rel2 * z^2``,
  Cauchy loss.  The odometry poses stay unless the adjusted poses move the tracked points' projections by more
  than ``rgbd.window_refine_gate_px`` (median, any frame; :func:`reprojection_shift_px`): then dense odometry
  has left the basin the features define and the adjusted poses replace it.  Why: at stride 10 the direct
  pair decides where a new keyframe goes, and at SUN3D's depth noise (median depth 3.4 m) the alignment
  residual cannot rank its candidates (fragment 1, frames 0-20: odometry 10.1 cm from GT beats the chain's
  3.6 cm, 4.3 px of track disagreement; adjusted: 3.1 cm).  Where odometry and tracks agree (within ~1-2 px:
  fragment 2, synthetic) the dense result is kept, being the more precise one there (fragment 2 ATE 0.83 cm
  kept vs 1.18 cm with the adjusted poses everywhere).  ``info["pose_source"]`` says which was used.
- Each pair is checked: Open3D's success flag, a finite rigid result, fitness (the fraction of pixels with
  a valid correspondence) >= ``rgbd.min_fitness``, and motion within ``rgbd.max_translation_m`` /
  ``rgbd.max_rotation_deg``; a failed check raises :class:`~gasmap.errors.PredictorFailure` with the reason.
- Depth is the sensor depth (metres, beyond ``geometry.max_depth_m`` set to 0), so ``metric = True``.
- Confidence: 0 where depth is invalid, otherwise ``exp(-max(g - rgbd.edge_floor_rel, 0) / rgbd.edge_rel)``
  with ``g`` the largest relative depth jump to a 4-neighbour (an invalid neighbour counts as a jump of 1):
  depth edges and mixed pixels at object boundaries get low confidence and are dropped first by
  ``conf_percentile``.  Smooth surfaces (``g`` within the floor: 99.5% of synthetic and ~95% of SUN3D
  pixels) tie at confidence 1, so the percentile cut removes edges only; without the floor it ranked
  smooth pixels by their slope and always removed 20% of the surface (synthetic completion at 5 cm:
  88.6%, 99.0% without the cut).

Odometry runs at ``rgbd.odometry_scale`` of the image size (default 0.5): on SUN3D it is as accurate as
full resolution and about six times faster.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from typing import Sequence

import numpy as np

from gasmap.core.camera import Intrinsics, backproject, lift_keypoints, project
from gasmap.core.graph import components
from gasmap.core.transforms import invert, is_rigid, rotation_angle_deg, skew, transform_points
from gasmap.datasets.base import Frame
from gasmap.errors import PredictorFailure
from gasmap.geometry.predictor import Predictor, WindowPrediction

log = logging.getLogger(__name__)


def depth_confidence(depth_m: np.ndarray, edge_rel: float, floor_rel: float = 0.0) -> np.ndarray:
    """Per-pixel confidence in [0, 1] from depth validity and depth edges (see the module docstring):
    ``exp(-max(g - floor_rel, 0) / edge_rel)``, so smooth surfaces (``g <= floor_rel``) tie at 1."""
    d = depth_m.astype(np.float32)
    valid = d > 0
    pad = np.pad(d, 1, mode="edge")
    centre = np.where(valid, d, 1.0)
    jump = np.zeros_like(d)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + d.shape[0], dx:dx + d.shape[1]]
        rel = np.where(nb > 0, np.abs(nb - d) / centre, 1.0)
        jump = np.maximum(jump, rel)
    conf = np.exp(-np.maximum(jump - np.float32(floor_rel), 0) / np.float32(edge_rel)).astype(np.float32)
    conf[~valid] = 0.0
    return conf


def _resize_intrinsics(K: np.ndarray, width: int, height: int, new_w: int, new_h: int) -> np.ndarray:
    return Intrinsics.from_K(K, width, height).scaled(new_w, new_h).K


def make_rgbd_image(color: np.ndarray, depth_m: np.ndarray, scale: float):
    """Open3D tensor RGBDImage (colour as float RGB in [0, 1], depth float metres) resized by ``scale``."""
    import cv2
    import open3d as o3d
    if scale != 1.0:
        H, W = depth_m.shape
        size = (int(round(W * scale)), int(round(H * scale)))
        color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
        depth_m = cv2.resize(depth_m, size, interpolation=cv2.INTER_NEAREST)
    return o3d.t.geometry.RGBDImage(
        o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(color.astype(np.float32) / 255.0))),
        o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth_m.astype(np.float32)))))


def odometry(img_s, img_t, K_scaled: np.ndarray, init: np.ndarray, rconf, max_depth_m: float,
             where: str = "RGB-D odometry", method: str = "hybrid") -> tuple[np.ndarray, float]:
    """Multi-scale RGB-D odometry (``method`` hybrid or point_to_plane); ``(cam_t_from_cam_s, fitness)`` or
    PredictorFailure."""
    import open3d as o3d
    odo = o3d.t.pipelines.odometry
    meth = odo.Method.Hybrid if method == "hybrid" else odo.Method.PointToPlane
    criteria = [odo.OdometryConvergenceCriteria(int(n)) for n in rconf.iterations]
    params = odo.OdometryLossParams(rconf.depth_outlier_trunc_m, rconf.depth_huber_delta_m,
                                    rconf.intensity_huber_delta)
    try:
        res = odo.rgbd_odometry_multi_scale(img_s, img_t, o3d.core.Tensor(np.asarray(K_scaled, np.float64)),
                                            o3d.core.Tensor(np.asarray(init, np.float64)), 1.0, float(max_depth_m),
                                            criteria, meth, params)
    except RuntimeError as exc:  # Open3D raises when the system is singular (no texture/geometry)
        raise PredictorFailure(f"{where} failed: {exc}") from None
    return _checked(res.transformation.numpy().astype(np.float64), float(res.fitness), rconf, where)


def odometry_on_pyramids(source, target, init: np.ndarray, rconf, where: str = "RGB-D odometry"
                         ) -> tuple[np.ndarray, float]:
    """:func:`odometry` (hybrid) on pyramids from :func:`gasmap.geometry.odometry.build_pyramid`: the same
    iterations and result, without rebuilding both images' pyramids per call."""
    from gasmap.geometry.odometry import hybrid_odometry
    try:
        T, fitness = hybrid_odometry(source, target, init, rconf.iterations, rconf)
    except RuntimeError as exc:  # Open3D raises when no pixel is left (no texture/geometry/overlap)
        raise PredictorFailure(f"{where} failed: {exc}") from None
    return _checked(T, fitness, rconf, where)


def _checked(T: np.ndarray, fitness: float, rconf, where: str) -> tuple[np.ndarray, float]:
    if not is_rigid(T, tol=1e-4):
        raise PredictorFailure(f"{where}: result is not a finite rigid transform")
    if fitness < rconf.min_fitness:
        raise PredictorFailure(f"{where}: fitness {fitness:.2f} < rgbd.min_fitness {rconf.min_fitness}")
    return T, fitness


def odometry_information(img_s, img_t, K_scaled: np.ndarray, T: np.ndarray, dist_m: float,
                         max_depth_m: float) -> np.ndarray:
    """6×6 information matrix of an RGB-D alignment (Open3D, from the depth correspondences)."""
    import open3d as o3d
    info = o3d.t.pipelines.odometry.compute_odometry_information_matrix(
        img_s.depth, img_t.depth, o3d.core.Tensor(np.asarray(K_scaled, np.float64)),
        o3d.core.Tensor(np.asarray(T, np.float64)), float(dist_m), 1.0, float(max_depth_m))
    return info.numpy().astype(np.float64)


def alignment_residual(depth_s: np.ndarray, gray_s: np.ndarray, depth_t: np.ndarray, gray_t: np.ndarray,
                       K: np.ndarray, T: np.ndarray, stride: int = 2) -> tuple[float, float]:
    """``(geometric m, photometric)`` medians of source pixels moved into the target by ``T``
    (``cam_t_from_cam_s``): |z_t(projected) - z_projected| and |I_t(projected) - I_s| (grey in [0, 1]);
    ``(inf, inf)`` when under 10% of the sampled pixels land on valid target depth.  All images at one
    resolution matching ``K``."""
    pts, pix = backproject(depth_s, K, stride=stride)
    if len(pts) == 0:
        return float("inf"), float("inf")
    uv, z = project(transform_points(T, pts.astype(np.float64)), K)
    H, W = depth_t.shape
    u = np.round(uv[:, 0])
    v = np.round(uv[:, 1])
    ok = (z > 0) & np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v = u[ok].astype(np.int64), v[ok].astype(np.int64)
    d = depth_t[v, u]
    good = d > 0
    if good.sum() < 0.1 * len(pts):
        return float("inf"), float("inf")
    geo = float(np.median(np.abs(d[good] - z[ok][good])))
    i_s = gray_s.reshape(-1)[pix[ok][good]]
    photo = float(np.median(np.abs(gray_t[v[good], u[good]] - i_s)))
    return geo, photo


def sift_features(color: np.ndarray, n: int, scale: float = 1.0):
    """SIFT keypoints of an RGB image detected on the image resized by ``scale``: ``(uv K×2 float64 pixels of
    the full-resolution image, descriptors K×128 float32)``."""
    import cv2
    g = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY) if color.ndim == 3 else color
    if scale != 1.0:
        H, W = g.shape
        g = cv2.resize(g, (int(round(W * scale)), int(round(H * scale))), interpolation=cv2.INTER_AREA)
    kps, des = cv2.SIFT_create(nfeatures=int(n)).detectAndCompute(g, None)
    if des is None or not kps:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    uv = np.array([k.pt for k in kps], dtype=np.float64)
    if scale != 1.0:   # pixel centres: u_full + 0.5 = (u_small + 0.5) / scale
        uv[:, 0] = (uv[:, 0] + 0.5) * (W / g.shape[1]) - 0.5
        uv[:, 1] = (uv[:, 1] + 0.5) * (H / g.shape[0]) - 0.5
    return uv, des.astype(np.float32)


def match_features(feat_s, feat_t, ratio: float) -> np.ndarray:
    """SIFT matches ``(i_s, i_t)`` (M×2 int64): Lowe ratio test and mutual best match."""
    import cv2
    (uv_s, des_s), (uv_t, des_t) = feat_s, feat_t
    if len(uv_s) < 2 or len(uv_t) < 2:
        return np.zeros((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    knn = matcher.knnMatch(des_s, des_t, k=2)
    back = {m[0].queryIdx: m[0].trainIdx for m in matcher.knnMatch(des_t, des_s, k=1) if m}
    return np.array([(m[0].queryIdx, m[0].trainIdx) for m in knn
                     if len(m) == 2 and m[0].distance < ratio * m[1].distance
                     and back.get(m[0].trainIdx) == m[0].queryIdx], dtype=np.int64).reshape(-1, 2)


def feature_pose(feat_s, depth_s: np.ndarray, feat_t, K: np.ndarray, rconf,
                 seed: int = 0, pairs: np.ndarray | None = None) -> tuple[np.ndarray | None, int, str]:
    """Wide-baseline relative pose ``cam_t_from_cam_s`` from features: SIFT matches (:func:`match_features`,
    or ``pairs`` when given), source keypoints lifted to 3D with the source depth, PnP-RANSAC against the
    target pixels (``cv2.solvePnPRansac``, threshold ``rgbd.pnp_px``), Levenberg-Marquardt refinement on the
    inliers.  2D-3D rather than 3D-3D: a pixel is far more precise than a sensor depth, so only one depth
    enters each residual.  Returns ``(T, inliers, "")`` or ``(None, inliers, reason)``."""
    import cv2
    (uv_s, _), (uv_t, _) = feat_s, feat_t
    need = rconf.feature_min_inliers
    if len(uv_s) < need or len(uv_t) < need:
        return None, 0, f"too few SIFT features ({len(uv_s)}, {len(uv_t)})"
    if pairs is None:
        pairs = match_features(feat_s, feat_t, rconf.feature_ratio)
    obj = lift_keypoints(uv_s[pairs[:, 0]], depth_s, K)
    has = np.isfinite(obj[:, 2])
    pairs, obj = pairs[has], obj[has]
    if len(pairs) < need:
        return None, 0, f"{len(pairs)} SIFT matches with depth < rgbd.feature_min_inliers {need}"
    img = uv_t[pairs[:, 1]]
    # classic RANSAC on purpose: USAC/MAGSAC++ was ~8x faster on SUN3D (24 vs 190 ms a pair) but its result
    # depends on the seed (fragment-1 ATE 4.1-5.7 cm over seeds 0-3, against 4.60 cm for every seed here)
    cv2.setRNGSeed(seed)   # reproducible RANSAC
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=2000,
                                             reprojectionError=float(rconf.pnp_px), confidence=0.9999,
                                             flags=cv2.SOLVEPNP_EPNP)
    n_inl = 0 if inl is None else len(inl)
    if not ok or n_inl < need:
        return None, n_inl, f"{n_inl} PnP inliers < rgbd.feature_min_inliers {need}"
    inl = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    if not is_rigid(T, tol=1e-4):
        return None, n_inl, "PnP result is not a finite rigid transform"
    return T, n_inl, ""


def _pose_exp(x: np.ndarray) -> np.ndarray:
    """4×4 rigid transform of a 6-vector (rotation vector, translation)."""
    import cv2
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(x[:3], np.float64))[0]
    T[:3, 3] = x[3:]
    return T


def track_arrays(matches: dict[tuple[int, int], np.ndarray], n_keypoints: Sequence[int]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feature tracks from pairwise matches ``{(a, b): M×2 (i_a, i_b)}`` as observation arrays
    ``(track, frame, keypoint)``, sorted by track and, within a track, by frame: connected components of the
    match graph (``n_keypoints[f]`` is frame f's keypoint count); a track that sees one frame twice
    (inconsistent matches) or only once is dropped.  Tracks are numbered 0.. in the order of their smallest
    (frame, keypoint)."""
    empty = np.zeros(0, np.int64)
    offset = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    pairs = [(a, b, m) for (a, b), m in matches.items() if len(m)]
    if not pairs:
        return empty, empty, empty
    ia = np.concatenate([offset[a] + m[:, 0] for a, _, m in pairs])
    ib = np.concatenate([offset[b] + m[:, 1] for _, b, m in pairs])
    nodes = np.unique(np.r_[ia, ib]).astype(np.int64)
    label = components(int(offset[-1]), ia, ib)[nodes]
    order = np.argsort(label, kind="stable")            # nodes are sorted, so each track comes out sorted
    nodes, label = nodes[order], label[order]
    frame = np.searchsorted(offset, nodes, side="right") - 1
    kp = nodes - offset[frame]
    first = np.r_[True, label[1:] != label[:-1]]
    track = np.cumsum(first) - 1                        # 0.. per component, in label order
    size = np.bincount(track)
    bad = np.zeros(len(size), bool)
    bad[track[1:][(~first[1:]) & (frame[1:] == frame[:-1])]] = True   # a frame twice in one track
    keep_track = (size >= 2) & ~bad
    keep = keep_track[track]
    renumber = np.cumsum(keep_track) - 1
    return renumber[track[keep]], frame[keep], kp[keep]


def window_bundle_adjust(tracks: tuple[np.ndarray, np.ndarray, np.ndarray], uv: Sequence[np.ndarray],
                         z: Sequence[np.ndarray],
                         K: np.ndarray, cam_from_first: np.ndarray, sigma_px: float, sigma_z_rel2: float,
                         loss_scale: float = 2.0, iterations: int = 30, optimise_poses: bool = True,
                         ) -> tuple[np.ndarray, np.ndarray, dict]:
    """RGB-D bundle adjustment of one window: poses of frames 1..n-1 (frame 0 fixed) and one 3D point per
    feature track.  Each observation gives a reprojection residual (pixels / ``sigma_px``) and, where the
    frame has depth at the keypoint, a depth residual ``(z_pred - z_meas) / (sigma_z_rel2 * z_meas^2)``: the
    sensor depth noise grows as z^2, so a far point's depth is trusted less than a near one's, and pixels
    (precise) constrain what depth (noisy) does not.  Cauchy loss of scale ``loss_scale`` (in sigmas).

    Solved by Levenberg-Marquardt on iteratively reweighted normal equations with the points eliminated
    (Schur complement, 3×3 blocks), written here because a window is tiny (6 (n-1) pose unknowns) and
    scipy's sparse trust-region solver converged too slowly along the rotation/translation valley.

    ``uv[f]`` keypoint pixels (N_f×2) and ``z[f]`` their depths (N_f, NaN = none) of frame ``f``; ``tracks``
    the observation arrays ``(track, frame, keypoint)`` of :func:`track_arrays`; only tracks with depth
    somewhere are used (they are initialised from it).
    ``optimise_poses=False`` keeps the poses and refines the points only (the cost of given poses).
    Returns ``(refined cam_from_first n×4×4, points P×3 in the first camera's frame, info)``; info has the
    track and observation counts, the mean robust cost (``log(1 + (r / loss_scale)^2)`` per residual) before
    and after, ``total_after`` (sum of ``loss_scale^2 log(1 + (r / loss_scale)^2)``, ~ chi-square) and
    ``residual_px`` (median reprojection error after, pixels)."""
    n = len(cam_from_first)
    C = np.asarray(cam_from_first, np.float64).copy()
    first_from = np.stack([invert(T) for T in C])
    t_id, o_f, o_k = (np.asarray(a, np.int64) for a in tracks)
    offset = np.concatenate([[0], np.cumsum([len(u) for u in uv])]).astype(np.int64)
    at = offset[o_f] + o_k
    o_uv = np.concatenate([np.asarray(u, np.float64).reshape(-1, 2) for u in uv])[at]
    o_z = np.concatenate([np.asarray(d, np.float64).ravel() for d in z])[at]
    has_z = np.isfinite(o_z)
    # one point per track with depth somewhere, lifted from its first observation with depth
    with_z, first = np.unique(t_id[has_z], return_index=True)
    first = np.flatnonzero(has_z)[first]
    f0, uv0, z0 = o_f[first], o_uv[first], o_z[first]
    p_cam = np.stack([(uv0[:, 0] - K[0, 2]) / K[0, 0], (uv0[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(z0))],
                     1) * z0[:, None]
    X = np.einsum("pij,pj->pi", first_from[f0, :3, :3], p_cam) + first_from[f0, :3, 3]
    keep = np.isin(t_id, with_z)
    pid_of = np.full(int(t_id.max(initial=-1)) + 1, -1, np.int64)
    pid_of[with_z] = np.arange(len(with_z))
    o_pt, o_f, o_uv, o_z = pid_of[t_id[keep]], o_f[keep], o_uv[keep], o_z[keep]
    info: dict = {"tracks": len(X), "observations": len(o_pt)}
    if len(X) < 6 or n < 2:
        return C, np.asarray(X, np.float64).reshape(-1, 3), info
    P, m = len(X), len(o_pt)
    valid = np.ones((m, 3))
    valid[:, 2] = np.isfinite(o_z)
    zm = np.where(np.isfinite(o_z), o_z, 1.0)
    sig = np.stack([np.full(m, sigma_px), np.full(m, sigma_px), sigma_z_rel2 * zm ** 2], 1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    from scipy.sparse import csr_matrix
    sum_pt = csr_matrix((np.ones(m), (o_pt, np.arange(m))), shape=(P, m))     # sums observations per point
    sum_f = csr_matrix((np.ones(m), (o_f, np.arange(m))), shape=(n, m))       # ... per frame

    def evaluate(C, X):
        Q = np.matmul(C[o_f, :3, :3], X[o_pt][:, :, None])[:, :, 0] + C[o_f, :3, 3]
        zq = np.maximum(Q[:, 2], 1e-6)
        pred = np.stack([fx * Q[:, 0] / zq + cx, fy * Q[:, 1] / zq + cy, Q[:, 2]], 1)
        meas = np.concatenate([o_uv, zm[:, None]], 1)
        return (pred - meas) / sig * valid, Q

    def cost(r):
        return float(np.sum(np.log1p((r / loss_scale) ** 2) * valid) / valid.sum())

    r, Q = evaluate(C, X)
    info["cost_before"] = c_now = cost(r)
    lam = 1e-3
    for _ in range(iterations):
        w = valid / (1.0 + (r / loss_scale) ** 2)                      # IRLS weights of the Cauchy loss
        zq = np.maximum(Q[:, 2], 1e-6)
        JQ = np.zeros((m, 3, 3))                                        # d residual / d Q
        JQ[:, 0, 0], JQ[:, 0, 2] = fx / zq, -fx * Q[:, 0] / zq ** 2
        JQ[:, 1, 1], JQ[:, 1, 2] = fy / zq, -fy * Q[:, 1] / zq ** 2
        JQ[:, 2, 2] = 1.0
        JQ /= sig[:, :, None]
        JX = JQ @ C[o_f, :3, :3]
        Jxi = np.concatenate([-JQ @ skew(Q), JQ], 2)                    # left perturbation exp(xi) C_f
        WJxi, WJX = w[:, :, None] * Jxi, w[:, :, None] * JX
        JxiT, JXT = Jxi.transpose(0, 2, 1), JX.transpose(0, 2, 1)
        A_o, B_o, Hx_o = JxiT @ WJxi, JxiT @ WJX, JXT @ WJX
        gxi_o = (WJxi.transpose(0, 2, 1) @ r[:, :, None])[:, :, 0]
        gX_o = (WJX.transpose(0, 2, 1) @ r[:, :, None])[:, :, 0]
        Hpp = (sum_f @ A_o.reshape(m, 36)).reshape(n, 6, 6)
        gp = sum_f @ gxi_o
        HX = (sum_pt @ Hx_o.reshape(m, 9)).reshape(P, 3, 3)
        gX = sum_pt @ gX_o
        Bp = np.zeros((P, n, 6, 3))
        Bp[o_pt, o_f] = B_o
        Bp, Hpp, gp = Bp[:, 1:], Hpp[1:], gp[1:]                       # frame 0 is the gauge
        improved = False
        for _try in range(8):
            HXd = HX + lam * (np.einsum("pii->pi", HX)[:, :, None] * np.eye(3) + 1e-9 * np.eye(3))
            HXi = np.linalg.inv(HXd)
            S = np.zeros((6 * (n - 1), 6 * (n - 1)))
            for f in range(n - 1):
                S[6 * f:6 * f + 6, 6 * f:6 * f + 6] = Hpp[f] + lam * np.diag(np.diag(Hpp[f]) + 1e-9)
            Bf = Bp.reshape(P, 6 * (n - 1), 3)                            # per point: all pose rows
            BH = Bf @ HXi
            S -= np.sum(BH @ Bf.transpose(0, 2, 1), axis=0)
            rhs = -gp.reshape(-1) + np.sum(BH @ gX[:, :, None], axis=0)[:, 0]
            try:
                dxi = np.linalg.solve(S, rhs).reshape(n - 1, 6) if optimise_poses else np.zeros((n - 1, 6))
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            dX = -(HXi @ (gX + (Bf.transpose(0, 2, 1) @ dxi.reshape(-1)))[:, :, None])[:, :, 0]
            C_new = C.copy()
            for f in range(1, n):
                C_new[f] = _pose_exp(dxi[f - 1]) @ C[f]
            X_new = X + dX
            r_new, Q_new = evaluate(C_new, X_new)
            c_new = cost(r_new)
            if np.isfinite(c_new) and c_new < c_now:
                improved = True
                rel = (c_now - c_new) / max(c_now, 1e-12)
                C, X, r, Q, c_now = C_new, X_new, r_new, Q_new, c_new
                lam = max(lam / 3, 1e-7)
                break
            lam *= 5
        if not improved or rel < 1e-4:
            break
    info["cost_after"] = c_now
    info["total_after"] = float(np.sum(loss_scale ** 2 * np.log1p((r / loss_scale) ** 2) * valid))
    info["residual_px"] = float(np.median(np.hypot(r[:, 0], r[:, 1]))) * sigma_px   # median reprojection error
    return C, X, info


def reprojection_shift_px(points: np.ndarray, K: np.ndarray, cam_from_a: np.ndarray, cam_from_b: np.ndarray
                          ) -> float:
    """Median image distance (pixels) between the projections of ``points`` (P×3) by two poses of one
    camera (4×4 each); points behind either camera are left out (inf when none is left)."""
    qa = points @ cam_from_a[:3, :3].T + cam_from_a[:3, 3]
    qb = points @ cam_from_b[:3, :3].T + cam_from_b[:3, 3]
    ok = (qa[:, 2] > 1e-6) & (qb[:, 2] > 1e-6)
    if not ok.any():
        return float("inf")
    (ua, _), (ub, _) = project(qa[ok], K), project(qb[ok], K)
    return float(np.median(np.linalg.norm(ua - ub, axis=1)))


def scaled_K(K: np.ndarray, width: int, height: int, scale: float) -> np.ndarray:
    if scale == 1.0:
        return np.asarray(K, dtype=np.float64)
    return _resize_intrinsics(K, width, height, int(round(width * scale)), int(round(height * scale)))


class RGBDPredictor(Predictor):
    """Sensor depth + cached pairwise RGB-D odometry.  ``conf``: the GeometryConfig."""

    name = "rgbd"
    metric = True
    needs_depth = True

    def __init__(self, conf):
        import open3d as o3d  # heavy: imported when the predictor is built

        self._o3d = o3d
        self.conf = conf
        self.rconf = conf.rgbd
        self._pairs: OrderedDict[tuple[int, int], tuple[np.ndarray, float]] = OrderedDict()
        self._images: OrderedDict[int, object] = OrderedDict()
        # per frame index: (the frame's depth array, value): SIFT features, clean depth, confidence,
        # odometry pyramid (with its intrinsics)
        self._feats: OrderedDict[int, tuple] = OrderedDict()
        self._depths: OrderedDict[int, tuple] = OrderedDict()
        self._confs: OrderedDict[int, tuple] = OrderedDict()
        self._pyramids: OrderedDict[int, tuple] = OrderedDict()
        self._matches: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self.last_candidates: list = []
        # bounded caches keep memory flat in sequence length
        self._max_pairs = 4 * max(conf.window, 2) + 8
        self._max_images = max(conf.window, 2) + 2
        self.stats = {"pairs_computed": 0, "pairs_cached": 0}
        self._last_motion: np.ndarray | None = None

    # --- helpers ------------------------------------------------------------------------------
    def _cached(self, cache: OrderedDict, frame: Frame, make):
        """Per-frame cache (each frame is in up to ``window`` windows), bounded like the image cache; keyed by
        the frame index and valid only for the same depth array (a frame rebuilt with other data recomputes)."""
        hit = cache.get(frame.index)
        if hit is not None and hit[0] is frame.depth_m:
            cache.move_to_end(frame.index)
            return hit[1]
        value = make()
        cache[frame.index] = (frame.depth_m, value)
        cache.move_to_end(frame.index)
        while len(cache) > self._max_images:
            cache.popitem(last=False)
        return value

    def _depth(self, frame: Frame) -> np.ndarray:
        """Sensor depth (m) with invalid and too-far pixels set to 0 (cached per frame; read-only)."""
        return self._cached(self._depths, frame, lambda: self._make_depth(frame))

    def _confidence(self, frame: Frame) -> np.ndarray:
        return self._cached(self._confs, frame, lambda: depth_confidence(self._depth(frame), self.rconf.edge_rel,
                                                                          self.rconf.edge_floor_rel))

    def _make_depth(self, frame: Frame) -> np.ndarray:
        if frame.depth_m is None:
            raise PredictorFailure(f"frame {frame.frame_id} has no depth (the rgbd predictor needs RGB-D input; "
                                   "use modality mono for colour-only sequences)")
        d = np.asarray(frame.depth_m, dtype=np.float32).copy()
        d[~np.isfinite(d)] = 0
        d[d > self.conf.max_depth_m] = 0
        if d.shape != frame.color.shape[:2]:
            raise PredictorFailure(f"frame {frame.frame_id}: depth {d.shape} is not registered to colour "
                                   f"{frame.color.shape[:2]}")
        valid = float((d > 0).mean())
        if valid < self.rconf.min_valid_depth:
            raise PredictorFailure(f"frame {frame.frame_id}: only {valid:.0%} valid depth pixels "
                                   f"(rgbd.min_valid_depth = {self.rconf.min_valid_depth:.0%})")
        d.flags.writeable = False
        return d

    def _odometry_K(self, K: np.ndarray, frame: Frame) -> np.ndarray:
        H, W = frame.color.shape[:2]
        return scaled_K(K, W, H, self.rconf.odometry_scale)

    def _image(self, frame: Frame, depth: np.ndarray):
        """Open3D tensor RGBDImage at odometry resolution (cached per frame index)."""
        if frame.index in self._images:
            self._images.move_to_end(frame.index)
            return self._images[frame.index]
        img = make_rgbd_image(frame.color, depth, self.rconf.odometry_scale)
        self._images[frame.index] = img
        while len(self._images) > self._max_images:
            self._images.popitem(last=False)
        return img

    def _pyramid(self, frame: Frame, img, Ko: np.ndarray):
        """Odometry pyramid of a frame's RGBDImage (:func:`gasmap.geometry.odometry.build_pyramid`), built
        once per frame (:meth:`_cached`, also keyed by the intrinsics) and shared by all its pairs."""
        from gasmap.geometry.odometry import build_pyramid
        Ko = np.array(Ko, np.float64)

        def make():
            return Ko, build_pyramid(img, Ko, len(self.rconf.iterations), 2 * self.rconf.depth_outlier_trunc_m,
                                     self.conf.max_depth_m)
        K_, pyr = self._cached(self._pyramids, frame, make)
        if not np.array_equal(K_, Ko):   # the same frame with other intrinsics: rebuild, keep the new one
            self._pyramids.pop(frame.index)
            K_, pyr = self._cached(self._pyramids, frame, make)
        return pyr

    def _gray_depth(self, img) -> tuple[np.ndarray, np.ndarray]:
        """Grey [0, 1] and depth (m) arrays of an odometry-resolution RGBDImage."""
        c = img.color.as_tensor().numpy()
        gray = c @ np.array([0.299, 0.587, 0.114], np.float32) if c.ndim == 3 and c.shape[2] == 3 else c[..., 0]
        return np.ascontiguousarray(gray, dtype=np.float32), img.depth.as_tensor().numpy()[..., 0]

    def _features(self, frame: Frame):
        """SIFT features of a frame, detected at ``rgbd.feature_scale`` (cached per frame)."""
        return self._cached(self._feats, frame, lambda: sift_features(frame.color, self.rconf.feature_count,
                                                                        self.rconf.feature_scale))

    def pair(self, src: Frame, dst: Frame, K: np.ndarray, init: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """``(cam_dst_from_cam_src 4×4, fitness)`` (cached by frame index).

        Candidates: dense hybrid odometry from rest, from constant velocity and from point-to-plane odometry
        (or from ``init`` when given), the feature pose (:func:`feature_pose`) and hybrid odometry started
        from it.  The candidate with the lowest alignment residual wins (:meth:`_score`), so a dense result
        replaces the feature pose only when it aligns the images better."""
        key = (src.index, dst.index)
        if key in self._pairs:
            self._pairs.move_to_end(key)
            self.stats["pairs_cached"] += 1
            return self._pairs[key]
        depth_s, depth_d = self._depth(src), self._depth(dst)
        img_s = self._image(src, depth_s)
        img_d = self._image(dst, depth_d)
        Ko = self._odometry_K(K, src)
        where = f"RGB-D odometry {src.frame_id} -> {dst.frame_id}"
        self.stats["pairs_computed"] += 1
        gs, ds = self._gray_depth(img_s)
        gd, dd = self._gray_depth(img_d)
        cands: list[tuple[str, np.ndarray, float | None]] = []   # (name, T, fitness or None)
        errors: list[str] = []

        def dense(name, start, method="hybrid"):
            try:
                if method == "hybrid":   # Open3D's hybrid odometry on the frames' cached pyramids
                    T_, f_ = odometry_on_pyramids(self._pyramid(src, img_s, Ko), self._pyramid(dst, img_d, Ko),
                                                  start, self.rconf, f"{where} ({name})")
                else:
                    T_, f_ = odometry(img_s, img_d, Ko, start, self.rconf, self.conf.max_depth_m,
                                      f"{where} ({name})", method=method)
            except PredictorFailure as exc:
                errors.append(str(exc))
                return None
            if method == "hybrid":
                cands.append((name, T_, f_))
            return T_

        if init is None:
            # two independent starts first: the feature pose and the motion prior (constant velocity, else
            # rest) — one dense run when the two starts already agree (rgbd.start_agreement_m).  When dense
            # odometry from both lands on the same pose it is the basin both lead to and the remaining starts
            # (rest, point-to-plane) are skipped; otherwise they all compete.
            T_fh = None
            if self.rconf.feature_init:
                T_f, n_inl, reason = feature_pose(self._features(src), depth_s, self._features(dst), K, self.rconf,
                                                  pairs=self._pair_matches(src, dst))
                if T_f is None:
                    errors.append(f"feature pose: {reason}")
                else:
                    cands.append(("features", T_f, None))
                    T_fh = dense("features + hybrid", T_f)
            prior = self._last_motion is not None
            if (T_fh is not None and prior and self.rconf.start_agreement_m > 0
                    and self._agree(T_f, self._last_motion, self.rconf.start_agreement_m,
                                    self.rconf.start_agreement_deg)):
                # the feature pose and the motion prior are one start already: one dense run settles it
                self.stats["pairs_one_start"] = self.stats.get("pairs_one_start", 0) + 1
            else:
                T_m = dense("constant velocity" if prior else "rest", self._last_motion if prior else np.eye(4))
                if T_fh is not None and T_m is not None and self._agree(T_fh, T_m):
                    self.stats["pairs_early_exit"] = self.stats.get("pairs_early_exit", 0) + 1
                else:
                    if prior:
                        dense("rest", np.eye(4))
                    T_g = dense("point-to-plane", np.eye(4), method="point_to_plane")
                    if T_g is not None:
                        dense("point-to-plane + hybrid", T_g)
        else:   # a direct pair starts from the feature-backed chain
            cands.append(("init", np.asarray(init, np.float64), None))
            dense("from init", np.asarray(init, np.float64))
        scored = []
        for name, T_, f_ in cands:
            geo, photo = alignment_residual(ds, gs, dd, gd, Ko, T_)
            scored.append((self._score(geo, photo), name, T_, f_, geo, photo))
        self.last_candidates = [(n, T_, f_, g, p) for _, n, T_, f_, g, p in scored]
        best = None
        for sc, name, T, fitness, geo, photo in sorted((c for c in scored if np.isfinite(c[0])), key=lambda c: c[0]):
            dt, dr = float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])
            if dt > self.rconf.max_translation_m or dr > self.rconf.max_rotation_deg:
                errors.append(f"{where} ({name}): implausible motion {dt:.2f} m / {dr:.1f} deg (limits "
                              f"rgbd.max_translation_m {self.rconf.max_translation_m} m / rgbd.max_rotation_deg "
                              f"{self.rconf.max_rotation_deg} deg)")
                continue
            if fitness is None:   # a pose no dense odometry confirmed: fitness from its depth correspondences
                try:
                    fitness = self._fitness(img_s, img_d, Ko, T, f"{where} ({name})")
                except PredictorFailure as exc:
                    errors.append(str(exc))
                    continue
            best = (name, T, fitness, geo, photo)
            break
        if best is None:
            raise PredictorFailure("; ".join(errors) or f"{where}: no candidate pose overlaps the target")
        name, T, fitness, geo, photo = best
        log.debug("%s: %s wins (geo %.4f m, photo %.4f)", where, name, geo, photo)
        self.stats[f"won_{name}"] = self.stats.get(f"won_{name}", 0) + 1
        self._pairs[key] = (T, fitness)
        if init is None:
            self._last_motion = T
        while len(self._pairs) > self._max_pairs:
            self._pairs.popitem(last=False)
        return T, fitness

    def _agree(self, T_a: np.ndarray, T_b: np.ndarray, tol_m: float | None = None,
               tol_deg: float | None = None) -> bool:
        """Two poses within ``tol_m`` / ``tol_deg`` (default ``rgbd.agreement_m`` / ``rgbd.agreement_deg``)
        of each other."""
        D = invert(T_a) @ T_b
        return (float(np.linalg.norm(D[:3, 3])) <= (self.rconf.agreement_m if tol_m is None else tol_m)
                and rotation_angle_deg(D[:3, :3]) <= (self.rconf.agreement_deg if tol_deg is None else tol_deg))

    def _score(self, geo_m: float, photo: float) -> float:
        """Lower is better: median depth disagreement plus median grey disagreement, each over its scale
        (``rgbd.residual_depth_m``, ``rgbd.residual_intensity``)."""
        return geo_m / self.rconf.residual_depth_m + photo / self.rconf.residual_intensity

    def _fitness(self, img_s, img_d, Ko, T, where: str) -> float:
        """Fraction of source pixels with a depth correspondence within ``rgbd.depth_outlier_trunc_m`` at
        ``T``; below ``rgbd.min_fitness`` -> PredictorFailure."""
        _, ds = self._gray_depth(img_s)
        _, dd = self._gray_depth(img_d)
        pts, _ = backproject(ds, Ko, stride=2)
        uv, z = project(transform_points(T, pts.astype(np.float64)), Ko)
        H, W = dd.shape
        u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
        ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = dd[v[ok].astype(np.int64), u[ok].astype(np.int64)]
        fit = float(((d > 0) & (np.abs(d - z[ok]) < self.rconf.depth_outlier_trunc_m)).sum() / max(len(pts), 1))
        if fit < self.rconf.min_fitness:
            raise PredictorFailure(f"{where}: fitness {fit:.2f} < rgbd.min_fitness {self.rconf.min_fitness}")
        return fit

    def _pair_matches(self, a: Frame, b: Frame) -> np.ndarray:
        """SIFT matches of two frames (cached by frame index pair, bounded like the pair cache)."""
        key = (a.index, b.index)
        if key not in self._matches:
            self._matches[key] = match_features(self._features(a), self._features(b), self.rconf.feature_ratio)
            while len(self._matches) > self._max_pairs:
                self._matches.popitem(last=False)
        return self._matches[key]

    def _window_refine(self, frames, depths, K, cam_from_first, **kw):
        """:func:`window_bundle_adjust` on the SIFT tracks of all frame pairs of the window."""
        n = len(frames)
        feats = [self._features(f) for f in frames]
        matches = {(a, b): self._pair_matches(frames[a], frames[b]) for a in range(n) for b in range(a + 1, n)}
        tracks = track_arrays(matches, [len(f[0]) for f in feats])
        uv = [f[0] for f in feats]
        z = [lift_keypoints(u, d, K)[:, 2] for u, d in zip(uv, depths)]
        return window_bundle_adjust(tracks, uv, z, K, cam_from_first, self.rconf.window_refine_px,
                                    self.rconf.depth_sigma_rel2, **kw)

    # --- the Predictor interface --------------------------------------------------------------
    def predict(self, frames: Sequence[Frame], K: np.ndarray | None) -> WindowPrediction:
        if len(frames) < 2:
            raise PredictorFailure("a window needs at least 2 frames")
        if K is None:
            intr = frames[0].intrinsics
            if intr is None:
                raise PredictorFailure("the rgbd predictor needs intrinsics (give them in the scene sheet)")
            K = intr.K
        K = np.asarray(K, dtype=np.float64)
        depths = [self._depth(f) for f in frames]
        n = len(frames)
        cam_from_first = np.tile(np.eye(4), (n, 1, 1))
        fitness = {}
        chained = np.eye(4)
        for j in range(1, n):
            T_step, fit_step = self.pair(frames[j - 1], frames[j], K)
            fitness[f"{j - 1}-{j}"] = fit_step
            chained = T_step @ chained           # cam_j_from_cam_0 through the consecutive pairs
            if j == 1 or not self.rconf.direct_pairs:
                cam_from_first[j] = chained
                continue
            try:
                T_direct, fit_direct = self.pair(frames[0], frames[j], K, init=chained)
                fitness[f"0-{j}"] = fit_direct
                cam_from_first[j] = T_direct
            except PredictorFailure as exc:
                # the wider baseline failed but the chain of consecutive pairs holds: use the chain
                log.debug("direct pair failed (%s); using the chained consecutive pairs", exc)
                fitness[f"0-{j}"] = None
                cam_from_first[j] = chained
        source, ba = "odometry", {}
        if self.rconf.window_refine and n > 2:
            # the window's tracks against its odometry poses: kept unless they disagree (module docstring)
            refined, points, ba = self._window_refine(frames, depths, K, cam_from_first)
            shift = max((reprojection_shift_px(points, K, cam_from_first[j], refined[j]) for j in range(1, n)),
                        default=0.0) if len(points) else 0.0
            if shift > self.rconf.window_refine_gate_px:
                cam_from_first, source = refined, "bundle adjustment"
            self.stats[f"window_{source}"] = self.stats.get(f"window_{source}", 0) + 1
            ba["shift_px"] = shift
        confs = np.stack([self._confidence(f) for f in frames])
        return WindowPrediction(cam_from_first=cam_from_first, K=np.tile(K, (n, 1, 1)),
                                depth_m=np.stack(depths), conf=confs, metric=True,
                                info={"odometry_fitness": fitness, "pose_source": source, "bundle_adjustment": ba})
