"""Two-view and PnP pose estimation with degeneracy checks (OpenCV RANSAC estimators).

Conventions: poses are ``cam_from_first`` (4×4, OpenCV camera frame, x right / y down / z forward);
``cam_b_from_a`` maps points of camera ``a`` into camera ``b``.  Pixel coordinates are OpenCV's
(pixel centres at integers).  OpenCV provides the estimators (5-point essential matrix with RANSAC,
``recoverPose``, ``solvePnPRansac``, homography RANSAC and its decomposition); this module adds the
checks that turn a bad pair into a :class:`~gasmap.errors.PredictorFailure` with a reason instead of a
silently wrong pose, and the choice between the two motions a planar scene leaves to the five-point
solver (:func:`_essential_pose`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gasmap.core.camera import project
from gasmap.core.transforms import make_T, rotation_angle_deg, skew
from gasmap.errors import PredictorFailure, TooLittleMotion


class TooFewMatches(PredictorFailure):
    """Not enough (inlier) correspondences: another feature backend may still succeed."""


@dataclass
class TwoViewResult:
    """``cam_b_from_a`` has a unit-norm translation.  ``inliers``: boolean mask over the input matches.
    ``parallax_px``: median rotation-compensated flow of the inliers (≈0 for pure rotation)."""

    cam_b_from_a: np.ndarray
    inliers: np.ndarray
    parallax_px: float
    n_matches: int


def rotation_compensated_flow(xa: np.ndarray, xb: np.ndarray, K_a: np.ndarray, K_b: np.ndarray,
                              R_ba: np.ndarray) -> np.ndarray:
    """Per-match distance (px) between ``xb`` and ``xa`` warped by the infinite homography
    ``K_b R_ba K_a⁻¹``: the part of the flow that only translation (parallax) can explain."""
    H = K_b @ R_ba @ np.linalg.inv(K_a)
    ha = np.c_[xa, np.ones(len(xa))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        wa = ha[:, :2] / ha[:, 2:3]
    d = np.linalg.norm(wa - xb, axis=1)
    return np.where(np.isfinite(d), d, np.inf)


#: cheirality depth caps, in baselines: OpenCV's recoverPose default, and COLMAP's (far scenes, see relative_pose)
NEAR_DEPTH = 50.0
FAR_DEPTH = 1000.0


def _check_rotation_only(xa, xb, K, ransac_px: float, min_parallax_px: float, what: str) -> None:
    """Raise when a homography of the form ``K R K⁻¹`` (a rotation about the camera centre) explains
    the matches with less than ``min_parallax_px`` median residual flow.  Tested before the essential
    matrix, which is undefined for pure rotation (its RANSAC then returns an arbitrary translation)."""
    Hm, mask = cv2.findHomography(xa, xb, cv2.RANSAC, ransac_px)
    if Hm is None or mask is None or mask.sum() < 0.5 * len(xa):
        return
    A = np.linalg.inv(K) @ Hm @ K
    U, sv, Vt = np.linalg.svd(A)
    if sv[2] / sv[0] < 0.98:        # a plane seen from two centres: not a rotation
        return
    R = U @ Vt
    if np.linalg.det(R) < 0:
        return
    par = float(np.median(rotation_compensated_flow(xa, xb, K, K, R)))
    if par < min_parallax_px:
        raise TooLittleMotion(f"{what}: pure rotation or too small baseline (median parallax {par:.2f} px "
                               f"< {min_parallax_px} px after removing the best rotation)")


def triangulate_views(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of T points each seen in L views, batched: ``P`` T×L×3×4 projections
    (broadcastable), ``uv`` T×L×2 pixels -> T×3 points.

    The linear system of ``cv2.triangulatePoints`` (two rows per view, rows normalised), solved at once
    for all points instead of a per-point loop (about 20x faster here): the least right singular vector
    of each 2L×4 matrix A is the least eigenvector of the 4×4 AᵀA, which a batched ``eigh`` finds 1.7x
    (two views) to 2.8x (six) faster than a batched SVD of A.  Squaring A's condition costs nothing that
    counts: the eigenvector's error is about 1e-16 / σ₃² (σ₃ grows with the triangulation angle), 1e-10
    at a milliradian, far below what 0.1 px of noise does there."""
    uv = np.asarray(uv, np.float64)
    P = np.broadcast_to(P, uv.shape[:2] + (3, 4))
    A = np.stack([uv[..., :1] * P[..., 2, :] - P[..., 0, :], uv[..., 1:] * P[..., 2, :] - P[..., 1, :]], axis=2)
    A = A.reshape(len(uv), -1, 4)
    A /= np.linalg.norm(A, axis=2, keepdims=True) + 1e-12
    h = np.linalg.eigh(A.transpose(0, 2, 1) @ A)[1][:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[:, :3] / h[:, 3:4]


def triangulate_dlt(Pa: np.ndarray, Pb: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Two-view :func:`triangulate_views`: N×3 points from 3×4 projections and N×2 pixels."""
    return triangulate_views(np.stack([Pa, Pb]), np.stack([xa, xb], axis=1))


def recover_pose(E: np.ndarray, xa: np.ndarray, xb: np.ndarray, K: np.ndarray, mask: np.ndarray,
                 max_depth: float = NEAR_DEPTH) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (R, t) of the four decompositions of ``E`` that puts most ``mask`` inliers in front of both
    cameras, closer than ``max_depth`` baselines; returns ``(R, t (3,), inliers)``.

    What ``cv2.recoverPose`` does, at a fraction of its cost (it measured 80 ms CPU per pair on 550
    matches, its per-point triangulation most of it; here a batched DLT per rotation on the inliers).
    ``-t`` needs no triangulation of its own: negating the projection's last column negates the DLT's
    solution, so its points are the ``t`` candidate's negated, and so are both depths."""
    R1, R2, t = cv2.decomposeEssentialMat(E)
    t = t.ravel()
    sel = np.nonzero(mask)[0]
    Pa = K @ np.eye(3, 4)
    best = None
    for R in (R1, R2):
        X = triangulate_dlt(Pa, K @ np.c_[R, t], xa[sel], xb[sel])
        za, zb = X[:, 2], X @ R[2] + t[2]
        finite = np.isfinite(X).all(1)
        for sign in (1.0, -1.0):
            good = finite & (sign * za > 0) & (sign * zb > 0) & (sign * za < max_depth) & (sign * zb < max_depth)
            if best is None or good.sum() > best[2].sum():
                best = (R, sign * t, good)
    R, tt, good = best
    inl = np.zeros(len(xa), bool)
    inl[sel[good]] = True
    return R, tt, inl


def fundamental_matrix(R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``F = K⁻ᵀ [t]× R K⁻¹`` of ``cam_b_from_a = (R, t)`` (one camera ``K``): ``x_bᵀ F x_a = 0``."""
    Ki = np.linalg.inv(K)
    return Ki.T @ skew(np.asarray(t, np.float64).ravel()) @ R @ Ki


def sampson_px(R: np.ndarray, t: np.ndarray, xa: np.ndarray, xb: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Sampson distance (px, first-order geometric error) of each match ``xa[i] <-> xb[i]`` (N×2 pixels)
    to the epipolar geometry of ``cam_b_from_a = (R, t)`` under intrinsics ``K``.  Returns N."""
    F = fundamental_matrix(R, t, K)
    ha, hb = np.c_[xa, np.ones(len(xa))], np.c_[xb, np.ones(len(xb))]
    Fa, Fb = ha @ F.T, hb @ F
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Fb[:, 0] ** 2 + Fb[:, 1] ** 2
    return np.abs(np.einsum("ij,ij->i", hb, Fa)) / np.sqrt(np.maximum(den, 1e-300))


def msac_cost(R, t, xa, xb, K, ransac_px: float) -> float:
    """Truncated-quadratic (MSAC) Sampson cost of the matches under ``cam_b_from_a = (R, t)``."""
    e = sampson_px(R, t, xa, xb, K)
    return float(np.sum(np.minimum(e, ransac_px) ** 2))


def _essential_pose(xa: np.ndarray, xb: np.ndarray, K: np.ndarray, ransac_px: float, what: str,
                    attempts: int = 4, min_front_ratio: float = 0.9,
                    planar_ratio: float = 0.8, seed: int = 0, max_depth: float = NEAR_DEPTH
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC essential matrix, decomposed by :func:`recover_pose` (points in front closer than ``max_depth``
    baselines); ``(R, t, inliers)``.

    RANSAC scores an E by its epipolar inliers only.  Under a strong rotation with a short baseline a
    wrong E can fit as many matches as the true one and put about half of them behind a camera
    (synthetic seed 1, frames 240->250: 779 epipolar inliers, 435 in front, 7 deg rotation error,
    against 779 / 779 / 0.4 deg for the true E).  When fewer than ``min_front_ratio`` of the epipolar
    inliers end up in front, RANSAC is rerun on the matches in another (seeded, so deterministic) order,
    up to ``attempts`` times, and the decomposition with the most points in front is kept.
    ``seed`` > 0 permutes the matches before the first run too (OpenCV's RANSAC samples in a fixed
    sequence, so the input order is what varies its samples): a way to measure how much a result owes
    to RANSAC's luck (``geometry.mono.ransac_seed``).

    On a (nearly) planar scene the five-point solutions come in pairs that explain the plane's matches
    equally well (the two motions of a homography's decomposition), and RANSAC keeps whichever it
    sampled first: synthetic seed 2, frames 120->130 (a wall and floor, 640 matches, a homography
    explains 626): the E kept was 6.4 deg wrong, 630 inliers.  So where a homography explains at
    least ``planar_ratio`` of the epipolar inliers (COLMAP's test for a planar or panoramic pair, 0.8
    as its default), the motions of the homography's decomposition (:func:`homography_motions`)
    compete with RANSAC's: the one with the lowest truncated-quadratic (MSAC) Sampson cost over all
    matches whose points lie in front is kept (120->130: 0.07 deg, 639 inliers; 140->150: 9.7 -> 0.07 deg)."""
    best, best_epipolar = None, None
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(xa)) if seed else np.arange(len(xa))
    for _ in range(attempts):
        E, mask = cv2.findEssentialMat(xa[order], xb[order], K, method=cv2.RANSAC, prob=0.9999,
                                       threshold=ransac_px, maxIters=5000)
        if E is None or E.shape != (3, 3):
            break
        m = np.zeros(len(xa), bool)
        m[order] = mask.ravel().astype(bool)
        R, t, inl = recover_pose(E, xa, xb, K, m, max_depth)
        if best is None or inl.sum() > best[2].sum():
            best, best_epipolar = (R, t, inl), m
        if inl.sum() >= min_front_ratio * m.sum():
            break
        order = rng.permutation(len(xa))
    if best is None:
        raise PredictorFailure(f"{what}: essential matrix estimation failed ({len(xa)} matches)")
    # the homography is fitted to the epipolar inliers only: a planar pair has >= planar_ratio of them on
    # it, which 100 four-point samples find with > 99.9 % confidence (on all matches of a non-planar pair
    # RANSAC ran its 2000 iterations: 60 ms a pair)
    motions, h_inliers = homography_motions(xa[best_epipolar], xb[best_epipolar], K, ransac_px, max_iters=100)
    if h_inliers < planar_ratio * best_epipolar.sum():
        return best     # not planar: the five-point solution is unambiguous
    cost = msac_cost(best[0], best[1], xa, xb, K, ransac_px)
    for Rh, th in motions:
        mask = sampson_px(Rh, th, xa, xb, K) < ransac_px
        if mask.sum() < 8:
            continue
        tx = np.array([[0.0, -th[2], th[1]], [th[2], 0.0, -th[0]], [-th[1], th[0], 0.0]])
        R, t, inl = recover_pose(tx @ Rh, xa, xb, K, mask, max_depth)
        if inl.sum() < min_front_ratio * mask.sum():
            continue
        c = msac_cost(R, t, xa, xb, K, ransac_px)
        if c < cost:
            best, cost = (R, t, inl), c
    return best


def homography_motions(xa: np.ndarray, xb: np.ndarray, K: np.ndarray, ransac_px: float,
                       max_iters: int = 2000) -> tuple[list, int]:
    """The distinct motions ``(R, t unit, up to sign)`` of the decomposition of the RANSAC homography of the matches
    (``cv2.findHomography`` + ``cv2.decomposeHomographyMat``) and the homography's inlier count;
    ``([], 0)`` when there is no homography."""
    if len(xa) < 8:
        return [], 0
    H, mask = cv2.findHomography(xa, xb, cv2.RANSAC, ransac_px, maxIters=max_iters, confidence=0.999)
    if H is None or H.shape != (3, 3) or not np.all(np.isfinite(H)) or mask is None:
        return [], 0
    _, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
    out = []
    for R, t in zip(Rs, ts):
        t = np.asarray(t, np.float64).ravel()
        n = np.linalg.norm(t)
        if n < 1e-9:
            continue    # no translation: a rotation-only homography says nothing about the baseline
        t = t / n
        if not any(np.allclose(R, R2, atol=1e-6) and abs(float(t @ t2)) > 1 - 1e-6 for R2, t2 in out):
            out.append((R, t))
    return out, int(mask.sum())


def relative_pose(xa: np.ndarray, xb: np.ndarray, K: np.ndarray, *, ransac_px: float = 1.0,
                  min_matches: int = 40, min_inliers: int = 30, min_parallax_px: float = 2.0,
                  what: str = "pair", seed: int = 0) -> TwoViewResult:
    """Essential-matrix relative pose of two views sharing intrinsics ``K``.

    ``xa``, ``xb``: M×2 matched pixels.  Raises PredictorFailure (reason in the message) when there are
    too few matches or inliers, or when the motion is (close to) a pure rotation / zero baseline, where
    the translation direction is undetermined.  ``seed``: see :func:`_essential_pose`.
    """
    n = len(xa)
    if n < min_matches:
        raise TooFewMatches(f"{what}: too few matches ({n} < {min_matches}; textureless or no overlap)")
    flow = np.linalg.norm(xb - xa, axis=1)
    if np.median(flow) < 0.25 * min_parallax_px:
        raise TooLittleMotion(f"{what}: zero baseline (median flow {np.median(flow):.2f} px; identical frames?)")
    _check_rotation_only(xa, xb, K, ransac_px, min_parallax_px, what)
    R, t, inl = _essential_pose(xa, xb, K, ransac_px, what, seed=seed)
    if int(inl.sum()) < min_inliers:
        # a far scene: SUN3D fragment-1 (median depth 3.4 m) at stride 4, frames 939->943, 4.4 cm apart:
        # 351 of 413 matches in front but only 15 closer than 50 baselines, so the window (and the DISK retry,
        # ~5 s) failed; COLMAP's cheirality test counts points up to 1000 baselines.  Only where the usual
        # cap leaves too few, so that every pair that passed before keeps its result; the parallax test
        # below still rejects a baseline too short to tell
        near = int(inl.sum())
        R, t, inl = _essential_pose(xa, xb, K, ransac_px, what, seed=seed, max_depth=FAR_DEPTH)
        if int(inl.sum()) < min_inliers:
            raise TooFewMatches(f"{what}: too few essential-matrix inliers ({near} of {n} < {min_inliers}; "
                                f"{int(inl.sum())} within {FAR_DEPTH:.0f} baselines)")
    par = float(np.median(rotation_compensated_flow(xa[inl], xb[inl], K, K, R)))
    if par < min_parallax_px:
        raise TooLittleMotion(f"{what}: pure rotation or too small baseline (median parallax {par:.2f} px "
                               f"< {min_parallax_px} px)")
    return TwoViewResult(make_T(R, t.ravel()), inl, par, n)


def triangulate(cam_a_from_first: np.ndarray, cam_b_from_first: np.ndarray, xa: np.ndarray, xb: np.ndarray,
                K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear (DLT, :func:`triangulate_dlt`) triangulation of matched pixels into the first camera's frame.

    Returns ``(points N×3, ok N bool)``; ``ok`` is False for points behind either camera or with a
    triangulation angle under 0.5 degrees (too poorly constrained to seed anything).
    """
    Pa = K @ cam_a_from_first[:3]
    Pb = K @ cam_b_from_first[:3]
    X = triangulate_dlt(Pa, Pb, xa, xb) if len(xa) else np.zeros((0, 3))
    ok = np.all(np.isfinite(X), axis=1)
    za = X @ cam_a_from_first[:3, :3].T + cam_a_from_first[:3, 3]
    zb = X @ cam_b_from_first[:3, :3].T + cam_b_from_first[:3, 3]
    ok &= (za[:, 2] > 0) & (zb[:, 2] > 0)
    ca = -cam_a_from_first[:3, :3].T @ cam_a_from_first[:3, 3]
    cb = -cam_b_from_first[:3, :3].T @ cam_b_from_first[:3, 3]
    ra, rb = X - ca, X - cb
    with np.errstate(divide="ignore", invalid="ignore"):
        cosang = np.sum(ra * rb, 1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
    ok &= cosang < np.cos(np.radians(0.5))
    X[~ok] = 0.0
    return X, ok


def pnp_pose(X: np.ndarray, x: np.ndarray, K: np.ndarray, *, ransac_px: float = 2.0, min_inliers: int = 30,
             what: str = "frame") -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_first`` of a view from 3D points ``X`` (first-camera frame) and their pixels ``x``.

    RANSAC PnP (EPnP minimal solver) followed by Levenberg–Marquardt refinement on the inliers.
    Returns ``(cam_from_first 4×4, inlier mask)``; raises PredictorFailure when it cannot register.
    """
    if len(X) < max(6, min_inliers):
        raise TooFewMatches(f"{what}: too few 2D-3D correspondences for PnP ({len(X)} < {max(6, min_inliers)})")
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X.astype(np.float64), x.astype(np.float64), K, None,
                                             reprojectionError=ransac_px, iterationsCount=2000,
                                             confidence=0.9999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_inliers:
        raise TooFewMatches(f"{what}: PnP failed ({0 if inl is None else len(inl)} inliers of {len(X)} "
                               f"< {min_inliers})")
    idx = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[idx].astype(np.float64), x[idx].astype(np.float64), K, None, rvec, tvec)
    mask = np.zeros(len(X), bool)
    mask[idx] = True
    return make_T(cv2.Rodrigues(rvec)[0], tvec.ravel()), mask


def pose_from_pair(cam_a_from_first: np.ndarray, cam_b_from_a: np.ndarray, X: np.ndarray, x_b: np.ndarray,
                   K: np.ndarray, *, ransac_px: float = 2.0, min_inliers: int = 8,
                   what: str = "frame") -> tuple[np.ndarray, np.ndarray]:
    """``cam_b_from_first`` of view b from its essential-matrix pose relative to a registered view a
    (``cam_b_from_a``, unit translation) and the scale of that translation fixed by a few 3D points.

    The fallback of :func:`pnp_pose` where too few tracks reach view b for PnP (a window whose views
    overlap pairwise but hardly all together): rotation and translation direction come from all the
    pair's inliers; each 3D point ``X`` (first-camera frame) seen at ``x_b`` gives the scale ``s`` that
    puts it on its ray, ``x̂ × (R Y + s t) = 0`` with ``Y`` the point in camera a (least squares in s),
    and the median of those is kept when at least ``min_inliers`` points then reproject within
    ``ransac_px``.  Returns ``(cam_b_from_first, inlier mask)``; raises TooFewMatches otherwise.
    """
    if len(X) < min_inliers:
        raise TooFewMatches(f"{what}: too few 3D points in view to scale the pair pose ({len(X)} < {min_inliers})")
    R, t = cam_b_from_a[:3, :3], cam_b_from_a[:3, 3]
    Y = X @ cam_a_from_first[:3, :3].T + cam_a_from_first[:3, 3]
    RY = Y @ R.T
    rays = np.c_[x_b, np.ones(len(x_b))] @ np.linalg.inv(K).T
    ct, cr = np.cross(rays, t), np.cross(rays, RY)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_pt = -np.sum(ct * cr, axis=1) / np.sum(ct * ct, axis=1)
    s_pt = s_pt[np.isfinite(s_pt) & (s_pt > 0)]
    if len(s_pt) < min_inliers:
        raise TooFewMatches(f"{what}: too few points in front of the pair's cameras to scale its pose")
    s = float(np.median(s_pt))
    Z = RY + s * t
    uv, _ = project(Z, K)
    err = np.linalg.norm(uv - x_b, axis=1)
    inl = (Z[:, 2] > 0) & (err < ransac_px)
    if int(inl.sum()) < min_inliers:
        raise TooFewMatches(f"{what}: scaled pair pose has {int(inl.sum())} of {len(X)} points within "
                            f"{ransac_px} px (< {min_inliers})")
    return make_T(R, s * t) @ cam_a_from_first, inl


def rotation_cycle_outliers(rel: dict, max_deg: float) -> tuple[list[tuple[int, int]], float]:
    """Pairs to drop so that every 3-cycle of the window's relative rotations closes within ``max_deg``.

    ``rel``: ``{(i, j): TwoViewResult}`` (``cam_b_from_a``: view j from view i).  Around a triangle
    i < j < k the rotations compose to ``R_ik⁻¹ R_jk R_ij = I`` when all three are right; one wrong
    essential matrix breaks every cycle it is in.  While a cycle is broken one pair is dropped: the
    one in the most broken cycles; among equals a non-consecutive one (the pairs (i, i+1) carry the
    chain, a longer one only adds tracks; in a window of 3, whose one cycle cannot tell, it was the
    wrong one in each of the 5 broken windows measured on synthetic seeds 1 and 2: a rotation 13-83 deg
    off that absorbed the translation, 13-16 px of parallax where its two halves had 31-99 px, and its
    inlier ratio the lowest in only 2 of the 5); then the lowest inlier ratio.  Returns ``(dropped
    pairs, largest cycle error in degrees before any drop)`` (0.0 without a triangle)."""
    rel = dict(rel)
    dropped: list[tuple[int, int]] = []
    worst = 0.0
    while True:
        views = sorted({v for p in rel for v in p})
        broken: dict[tuple[int, int], int] = {}
        for a, i in enumerate(views):
            for b, j in enumerate(views[a + 1:], a + 1):
                for k in views[b + 1:]:
                    if (i, j) not in rel or (j, k) not in rel or (i, k) not in rel:
                        continue
                    R = (rel[(i, k)].cam_b_from_a[:3, :3].T @ rel[(j, k)].cam_b_from_a[:3, :3]
                         @ rel[(i, j)].cam_b_from_a[:3, :3])
                    err = rotation_angle_deg(R)
                    if not dropped:
                        worst = max(worst, err)
                    if err > max_deg:
                        for p in ((i, j), (j, k), (i, k)):
                            broken[p] = broken.get(p, 0) + 1
        if not broken:
            return dropped, float(worst)
        ratio = {p: float(rel[p].inliers.sum()) / max(rel[p].n_matches, 1) for p in broken}
        p = max(broken, key=lambda q: (broken[q], q[1] - q[0] > 1, -ratio[q]))
        dropped.append(p)
        del rel[p]


def initial_pair(rel: dict, init_parallax_px: float) -> int:
    """The view ``j`` whose pair ``(0, j)`` starts a window's reconstruction: most essential-matrix inliers,
    each weighted by ``min(1, parallax / init_parallax_px)`` (a small-parallax pair triangulates few,
    noisy points: SUN3D fragment-1 had a first pair at 5 px and 61 inliers, the pair 0-2 at 38 px and
    147).  ``rel``: ``{(i, j): TwoViewResult}``, with ``(0, 1)`` present."""
    def score(j):
        r = rel[(0, j)]
        return float(r.inliers.sum()) * min(1.0, r.parallax_px / max(init_parallax_px, 1e-9))
    return max(sorted(j for i, j in rel if i == 0), key=score)
