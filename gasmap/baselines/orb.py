"""ORB-style sparse visual odometry with a local map: the baseline gasmap is compared against.

In the spirit of ORB-SLAM (tracking + local mapping, no loop closure):

* **Features**: OpenCV ORB, over-detected then bucketed on a ``grid_cols × grid_rows`` grid so that
  they spread over the image (ORB-SLAM's per-cell FAST detection does the same job).
* **RGB-D**: the first frame's depth-backed keypoints start the map; every later frame is matched
  (descriptor ratio test) against the points seen by the last ``local_window`` keyframes and located
  by ``cv2.solvePnPRansac`` followed by ``cv2.solvePnPRefineLM`` on the inliers.  Unmatched keypoints
  with valid depth become new map points.
* **Monocular**: two-view initialisation (``cv2.findEssentialMat`` + ``cv2.recoverPose``, accepted
  only with enough parallax and triangulated points), then PnP against the map and triangulation of
  new points against the previous keyframe.  The scale is arbitrary (median initial depth = 1).
* **Local bundle adjustment** over the last ``local_window`` keyframes and the points they observe,
  by ``scipy.optimize.least_squares`` with an analytic sparse Jacobian and a soft-L1 robust loss.  The oldest
  keyframe of the window is held fixed (two for monocular, which also fixes the scale gauge).
  RGB-D observations add a disparity residual ``bf·(1/z_pred − 1/z_meas)`` as ORB-SLAM's RGB-D BA does.
* **The map** is what ORB-SLAM keeps, its map points, not every keypoint of every keyframe:

  - *one point per landmark*: a keypoint matched to a map point (PnP, then a guided search around the
    projections of the local map) observes it instead of adding a point; after each keyframe the points it
    created are projected into the other keyframes of the window and fused with the landmark found there
    (ORB-SLAM's SearchInNeighbors: radius :data:`FUSE_RADIUS_PX`, Hamming <= :data:`FUSE_MAX_HAMMING`,
    consistent disparity), the landmark with fewer observations going into the other;
  - *culling* (ORB-SLAM's MapPointCulling, run at every keyframe): a new point leaves the map when it was
    found in fewer than 25 % of the keyframes whose pose puts it in the image, or when two keyframes have
    passed since its creation and fewer than 3 keyframes observe it (:data:`CULL_MIN_FOUND_RATIO`,
    :data:`CULL_MIN_KEYFRAMES`, the paper's rule).  Points created by the last two keyframes have not been
    tested yet when the sequence ends; they stay, as they would in ORB-SLAM's map (``points_pending_cull``
    in the stage metrics counts them).  BA outliers are removed too.

  Culling and fusing change only the map's bookkeeping, not what tracking matches against: the tracker
  keeps matching culled and fused points, which ORB-SLAM would not.  The workflow hands the baseline
  keyframes 10 frames apart, far sparser than ORB-SLAM's own keyframes, and removing culled points from
  tracking cost up to 0.5 cm of ATE on the SUN3D fragments (fragment-1, stride 10: 1.33 -> 1.80 cm);
  this way the trajectory is exactly the one without the map policy, and the comparison can only favour
  the baseline's tracking.
* **Failures**: too few PnP inliers = tracking lost.  The tracker counts the event, tries to
  relocalise against the whole current map for ``relocalize_tries`` frames, then re-initialises a new
  map segment anchored at the last tracked pose.  Lost frames get no pose.  It never raises on bad
  images.

Every frame handed to :meth:`Tracker.track` is a keyframe (the workflow already subsampled them).
Written by hand because neither OpenCV nor pycolmap ships an incremental feature tracker; all the
geometric kernels (ORB, PnP, essential matrix, triangulation, least squares) are library calls.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation

from gasmap.core.camera import project
from gasmap.core.transforms import invert, make_T
from gasmap.report.config import BaselineConfig

log = logging.getLogger(__name__)

#: ORB-SLAM's "bf" for RGB-D (focal × virtual stereo baseline): weights the disparity residual in BA.
VIRTUAL_BASELINE_M = 0.08
#: ORB-SLAM's map point culling (LocalMapping::MapPointCulling): a new point must be found in at least this
#: share of the keyframes predicted to see it ...
CULL_MIN_FOUND_RATIO = 0.25
#: ... and, once two keyframes have passed since its creation, be observed by at least this many keyframes
CULL_MIN_KEYFRAMES = 3
#: fusing duplicate points (ORB-SLAM's SearchInNeighbors): search radius around the projection (pixels) and
#: the largest Hamming distance of one landmark's descriptors (ORB-SLAM's TH_LOW)
FUSE_RADIUS_PX = 3.0
FUSE_MAX_HAMMING = 50


@dataclass
class Features:
    """ORB features of one image: ``uv`` N×2 float64 pixels, ``desc`` N×32 uint8, ``depth_m`` N (nan = none)."""

    uv: np.ndarray
    desc: np.ndarray
    depth_m: np.ndarray
    color: np.ndarray  # N×3 uint8 RGB at the keypoints


@dataclass
class KeyframeState:
    """One tracked keyframe: its pose, its features and which map point each feature observes (-1: none)."""

    frame: int                 # position in the input order
    segment: int
    cam_from_world: np.ndarray
    feats: Features
    point_id: np.ndarray       # N int64
    kf_id: int = -1            # insertion order over the whole run (set by Tracker._insert_keyframe)


@dataclass
class TrackResult:
    """Outcome of tracking one frame."""

    frame: int
    ok: bool
    cam_from_world: np.ndarray | None
    inliers: int = 0
    status: str = ""           # "init", "tracked", "relocalized", "reinit", "lost", "no_features", ...


@dataclass
class TrackerStats:
    tracking_failures: int = 0      # times tracking was lost (events)
    lost_frames: int = 0            # frames that got no pose
    reinitializations: int = 0
    relocalizations: int = 0
    segments: int = 0
    ba_runs: int = 0
    culled_points: int = 0          # map points removed by the ORB-SLAM culling test
    fused_points: int = 0           # duplicate map points merged into an existing one
    time_features_s: float = 0.0
    time_tracking_s: float = 0.0
    time_mapping_s: float = 0.0
    time_ba_s: float = 0.0
    inliers: list[int] = field(default_factory=list)


class SparseMap:
    """Map points in growable arrays: ``xyz`` N×3 (world), ``desc`` N×32, ``color`` N×3, ``segment`` N,
    ``n_obs`` N (keyframes observing the point), ``first_kf`` N (id of the keyframe that created it),
    ``n_visible`` / ``n_found`` N (keyframes whose tracked pose put the point in the image / that matched
    it: ORB-SLAM's found ratio), ``valid`` N (False once rejected as a BA outlier: no longer tracked),
    ``culled`` N (True once ORB-SLAM's culling test removed it from the map) and ``root`` N (the point a
    duplicate was fused into; itself for a point that stands for its landmark).  The observation counts
    are kept on the root points."""

    def __init__(self):
        self.xyz = np.zeros((0, 3))
        self.desc = np.zeros((0, 32), np.uint8)
        self.color = np.zeros((0, 3), np.uint8)
        self.segment = np.zeros(0, np.int64)
        self.n_obs = np.zeros(0, np.int64)
        self.first_kf = np.zeros(0, np.int64)
        self.n_visible = np.zeros(0, np.int64)
        self.n_found = np.zeros(0, np.int64)
        self.valid = np.zeros(0, bool)
        self.culled = np.zeros(0, bool)
        self.root = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.xyz)

    def add(self, xyz: np.ndarray, desc: np.ndarray, color: np.ndarray, segment: int, first_kf: int = 0,
            n_obs: int = 1) -> np.ndarray:
        """Append points created by keyframe ``first_kf`` and seen by ``n_obs`` keyframes; returns their ids."""
        start = len(self.xyz)
        n = len(xyz)
        self.xyz = np.concatenate([self.xyz, xyz.reshape(-1, 3)])
        self.desc = np.concatenate([self.desc, desc.reshape(-1, 32)])
        self.color = np.concatenate([self.color, color.reshape(-1, 3)])
        self.segment = np.concatenate([self.segment, np.full(n, segment, np.int64)])
        self.n_obs = np.concatenate([self.n_obs, np.full(n, n_obs, np.int64)])
        self.first_kf = np.concatenate([self.first_kf, np.full(n, first_kf, np.int64)])
        self.n_visible = np.concatenate([self.n_visible, np.ones(n, np.int64)])
        self.n_found = np.concatenate([self.n_found, np.ones(n, np.int64)])
        self.valid = np.concatenate([self.valid, np.ones(n, bool)])
        self.culled = np.concatenate([self.culled, np.zeros(n, bool)])
        self.root = np.concatenate([self.root, np.arange(start, start + n)])
        return np.arange(start, start + n)

    def good(self) -> np.ndarray:
        """Ids of the points kept in the output map: one per landmark (roots), not BA outliers, not culled."""
        return np.flatnonzero(self.valid & ~self.culled & (self.root == np.arange(len(self.root))))

    def roots(self, ids: np.ndarray) -> np.ndarray:
        """The landmark (root point) of each point of ``ids``."""
        r = self.root[np.asarray(ids, dtype=np.int64)]
        while True:
            nxt = self.root[r]
            if np.array_equal(nxt, r):
                return r
            r = nxt


def extract_features(color: np.ndarray, depth_m: np.ndarray | None, conf: BaselineConfig,
                     orb: cv2.ORB | None = None) -> Features:
    """ORB keypoints bucketed on a grid (best responses per cell), with descriptors and sampled depth."""
    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY) if color.ndim == 3 else color
    H, W = gray.shape
    if orb is None:
        orb = cv2.ORB_create(nfeatures=conf.n_features * 3, scaleFactor=conf.scale_factor,
                             nlevels=conf.n_levels, fastThreshold=10)
    kps = orb.detect(gray, None)
    empty = Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0), np.zeros((0, 3), np.uint8))
    if not kps:
        return empty
    # Bucketing: keep the strongest responses of each cell, an equal share per cell.
    per_cell = max(1, int(np.ceil(conf.n_features / (conf.grid_cols * conf.grid_rows))))
    pts = np.array([k.pt for k in kps])
    resp = np.array([k.response for k in kps])
    cell = (np.minimum((pts[:, 1] * conf.grid_rows / H).astype(int), conf.grid_rows - 1) * conf.grid_cols
            + np.minimum((pts[:, 0] * conf.grid_cols / W).astype(int), conf.grid_cols - 1))
    order = np.lexsort((-resp, cell))
    rank = np.empty(len(order), int)
    cell_sorted = cell[order]
    starts = np.searchsorted(cell_sorted, cell_sorted, side="left")
    rank[order] = np.arange(len(order)) - starts
    keep = np.flatnonzero(rank < per_cell)
    kps = [kps[i] for i in keep]
    kps, desc = orb.compute(gray, kps)
    if desc is None or not kps:
        return empty
    uv = np.array([k.pt for k in kps], dtype=np.float64)
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    if depth_m is not None:
        d = depth_m[vi, ui].astype(np.float64)
        d[~np.isfinite(d) | (d < conf.min_depth_m) | (d > conf.max_depth_m)] = np.nan
    else:
        d = np.full(len(uv), np.nan)
    rgb = color[vi, ui] if color.ndim == 3 else np.repeat(gray[vi, ui][:, None], 3, 1)
    return Features(uv, desc, d, rgb.astype(np.uint8))


def match_descriptors(desc_q: np.ndarray, desc_t: np.ndarray, ratio: float, max_hamming: int,
                      matcher: cv2.BFMatcher | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test matches query→train, one query per train (best distance wins).

    Returns ``(query_idx, train_idx)`` int arrays.
    """
    if len(desc_q) < 2 or len(desc_t) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    matcher = matcher or cv2.BFMatcher(cv2.NORM_HAMMING)
    knn = matcher.knnMatch(desc_q, desc_t, k=2)
    q, t, dist = [], [], []
    for pair in knn:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance <= max_hamming and m.distance < ratio * n.distance:
            q.append(m.queryIdx)
            t.append(m.trainIdx)
            dist.append(m.distance)
    if not q:
        return np.zeros(0, int), np.zeros(0, int)
    q, t, dist = np.array(q), np.array(t), np.array(dist)
    order = np.lexsort((dist, t))
    first = np.ones(len(order), bool)
    first[1:] = t[order][1:] != t[order][:-1]
    sel = order[first]
    return q[sel], t[sel]


def _rt_to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return make_T(R, np.asarray(tvec).reshape(3))


def reprojection_errors(cam_from_world: np.ndarray, xyz: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel distances between the projections of ``xyz`` (world, N×3) and ``uv`` (N×2); inf behind the camera."""
    proj, z = project(xyz @ cam_from_world[:3, :3].T + cam_from_world[:3, 3], K)
    err = np.linalg.norm(proj - uv, axis=1)
    err[~(z > 1e-6)] = np.inf
    return err


def solve_pnp(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, conf: BaselineConfig,
              guess: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray]:
    """PnP-RANSAC then Levenberg–Marquardt refinement on the inliers.

    Returns ``(cam_from_world or None, inlier indices)``.
    """
    if len(xyz) < max(6, conf.min_inliers // 2):
        return None, np.zeros(0, int)
    obj = xyz.astype(np.float64).reshape(-1, 1, 3)
    img = uv.astype(np.float64).reshape(-1, 1, 2)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=300,
                                                 reprojectionError=conf.ransac_reproj_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return None, np.zeros(0, int)
    if not ok or inl is None or len(inl) < 6:
        return None, np.zeros(0, int)
    inl = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    T = _rt_to_T(rvec, tvec)
    # Re-score every correspondence with the refined pose, and refine once more on that set.
    err = reprojection_errors(T, xyz, uv, K)
    inl = np.flatnonzero(err < conf.ransac_reproj_px)
    if len(inl) >= 6:
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
        T = _rt_to_T(rvec, tvec)
        inl = np.flatnonzero(reprojection_errors(T, xyz, uv, K) < conf.ransac_reproj_px)
    if not np.all(np.isfinite(T)):
        return None, np.zeros(0, int)
    return T, inl


def triangulate(T1: np.ndarray, T2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, K: np.ndarray,
                max_err_px: float = 2.0, min_parallax_deg: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate correspondences between two ``cam_from_world`` poses.

    Returns ``(xyz M×3 world, indices of the accepted correspondences)``: in front of both cameras,
    reprojection error below ``max_err_px`` in both and triangulation angle above ``min_parallax_deg``.
    """
    if len(uv1) == 0:
        return np.zeros((0, 3)), np.zeros(0, int)
    P1, P2 = K @ T1[:3], K @ T2[:3]
    X = cv2.triangulatePoints(P1, P2, uv1.T.astype(np.float64), uv2.T.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = (X[:3] / X[3]).T
    ok = np.all(np.isfinite(xyz), axis=1)
    e1 = reprojection_errors(T1, xyz, uv1, K)
    e2 = reprojection_errors(T2, xyz, uv2, K)
    c1, c2 = invert(T1)[:3, 3], invert(T2)[:3, 3]
    r1, r2 = xyz - c1, xyz - c2
    with np.errstate(invalid="ignore"):
        cosang = np.sum(r1 * r2, 1) / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1))
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    ok &= (e1 < max_err_px) & (e2 < max_err_px) & (ang > min_parallax_deg)
    idx = np.flatnonzero(ok)
    return xyz[idx], idx


class BundleProblem:
    """Bundle adjustment of ``n`` poses (the first ``n_fixed`` held fixed) and ``P`` points.

    ``cam_from_world``: n×4×4 initial poses; ``xyz``: P×3 initial points (world); observation ``j`` is
    point ``obs_pt[j]`` seen by pose ``obs_kf[j]`` at pixel ``obs_uv[j]`` with sensor depth ``obs_z[j]``
    (NaN: none).  Residuals: reprojection (u, v) in pixels, plus ``bf·(1/z_pred − 1/z_meas)`` for
    observations with depth (ORB-SLAM's RGB-D term, ``bf = fx · 0.08 m``).  Free pose parameters are left
    increments ``(dω, dt)``: ``R = exp(dω)·R0``, ``t = t0 + dt``; the analytic Jacobian uses
    ``∂(exp(dω)·y)/∂dω ≈ −[y]ₓ`` (exact at dω = 0, where each solver step starts its linearisation
    from the increments found so far, which stay small in a local window).
    """

    def __init__(self, cam_from_world: np.ndarray, n_fixed: int, xyz: np.ndarray, obs_kf: np.ndarray,
                 obs_pt: np.ndarray, obs_uv: np.ndarray, obs_z: np.ndarray, K: np.ndarray):
        self.T0 = np.asarray(cam_from_world, dtype=np.float64)
        self.n = len(self.T0)
        self.n_fixed = int(n_fixed)
        self.n_free = self.n - self.n_fixed
        self.xyz0 = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        self.obs_kf = np.asarray(obs_kf, dtype=np.int64)
        self.obs_pt = np.asarray(obs_pt, dtype=np.int64)
        self.obs_uv = np.asarray(obs_uv, dtype=np.float64)
        self.obs_z = np.asarray(obs_z, dtype=np.float64)
        self.K = np.asarray(K, dtype=np.float64)
        self.bf = self.K[0, 0] * VIRTUAL_BASELINE_M
        self.z_idx = np.flatnonzero(np.isfinite(self.obs_z))
        self.m = len(self.obs_kf)
        self.free_obs = self.obs_kf >= self.n_fixed
        self.x0 = np.concatenate([np.zeros(6 * self.n_free), self.xyz0.ravel()])

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Parameters -> ``(cam_from_world n×4×4, xyz P×3)``."""
        d = np.zeros((self.n, 6))
        d[self.n_fixed:] = x[:6 * self.n_free].reshape(-1, 6)
        R = Rotation.from_rotvec(d[:, :3]).as_matrix() @ self.T0[:, :3, :3]
        T = np.repeat(np.eye(4)[None], self.n, 0)
        T[:, :3, :3] = R
        T[:, :3, 3] = self.T0[:, :3, 3] + d[:, 3:]
        return T, x[6 * self.n_free:].reshape(-1, 3)

    def _camera_points(self, x):
        T, X = self.unpack(x)
        RX = np.einsum("nij,nj->ni", T[self.obs_kf, :3, :3], X[self.obs_pt])
        return RX, RX + T[self.obs_kf, :3, 3], T[:, :3, :3]

    def residuals(self, x: np.ndarray) -> np.ndarray:
        K, obs_uv = self.K, self.obs_uv
        _, pc, _ = self._camera_points(x)
        z = np.maximum(pc[:, 2], 1e-6)
        r_uv = np.stack([K[0, 0] * pc[:, 0] / z + K[0, 2] - obs_uv[:, 0],
                         K[1, 1] * pc[:, 1] / z + K[1, 2] - obs_uv[:, 1]], 1).ravel()
        r_z = self.bf * (1.0 / z[self.z_idx] - 1.0 / self.obs_z[self.z_idx])
        return np.concatenate([r_uv, r_z])

    def jacobian(self, x: np.ndarray):
        K, m, n_free, n_fixed = self.K, self.m, self.n_free, self.n_fixed
        obs_kf, obs_pt, z_idx = self.obs_kf, self.obs_pt, self.z_idx
        RX, pc, R = self._camera_points(x)
        z = np.maximum(pc[:, 2], 1e-6)
        # rows 0, 1: d(u, v)/d(pc); row 2: d(disparity)/d(pc) = [0, 0, -bf/z²]
        J_proj = np.zeros((m, 3, 3))
        J_proj[:, 0, 0] = K[0, 0] / z
        J_proj[:, 0, 2] = -K[0, 0] * pc[:, 0] / z ** 2
        J_proj[:, 1, 1] = K[1, 1] / z
        J_proj[:, 1, 2] = -K[1, 1] * pc[:, 1] / z ** 2
        J_proj[:, 2, 2] = -self.bf / z ** 2
        J_pt = J_proj @ R[obs_kf]                       # d/dX
        skew = np.zeros((m, 3, 3))                       # d(pc)/d(dω) ≈ -[R X]ₓ
        skew[:, 0, 1], skew[:, 0, 2] = RX[:, 2], -RX[:, 1]
        skew[:, 1, 0], skew[:, 1, 2] = -RX[:, 2], RX[:, 0]
        skew[:, 2, 0], skew[:, 2, 1] = RX[:, 1], -RX[:, 0]
        J_rot = J_proj @ skew
        rows, cols, vals = [], [], []
        fo = np.flatnonzero(self.free_obs)
        pose_col = 6 * (obs_kf[fo] - n_fixed)
        for r, row in ((0, 2 * np.arange(m)), (1, 2 * np.arange(m) + 1)):
            for c in range(3):
                rows += [row, row[fo], row[fo]]
                cols += [6 * n_free + 3 * obs_pt + c, pose_col + c, pose_col + 3 + c]
                vals += [J_pt[:, r, c], J_rot[fo, r, c], J_proj[fo, r, c]]
        zr = 2 * m + np.arange(len(z_idx))
        fz = np.flatnonzero(self.free_obs[z_idx])
        zc = 6 * (obs_kf[z_idx[fz]] - n_fixed)
        for c in range(3):
            rows += [zr, zr[fz], zr[fz]]
            cols += [6 * n_free + 3 * obs_pt[z_idx] + c, zc + c, zc + 3 + c]
            vals += [J_pt[z_idx, 2, c], J_rot[z_idx[fz], 2, c], J_proj[z_idx[fz], 2, c]]
        return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(2 * m + len(z_idx), len(self.x0))).tocsr()

    def solve(self, max_nfev: int = 10, f_scale_px: float = 2.0):
        """Robust trust-region solve (soft-L1 loss, scale ``f_scale_px``).

        Returns ``(cam_from_world n×4×4, xyz P×3, reprojection error per observation (px))``, or
        ``(None, None, None)`` when the solution is not finite.  Soft-L1 rather than Huber: scipy's Huber
        stalls when most residuals start beyond its threshold (its second derivative is zero there).
        """
        sol = least_squares(self.residuals, self.x0, jac=self.jacobian, method="trf", loss="soft_l1",
                            f_scale=f_scale_px, x_scale="jac", max_nfev=max_nfev, tr_solver="lsmr")
        if not np.all(np.isfinite(sol.x)):
            return None, None, None
        T, X = self.unpack(sol.x)
        err = np.linalg.norm(self.residuals(sol.x)[:2 * self.m].reshape(-1, 2), axis=1)
        return T, X, err


class Tracker:
    """Incremental ORB tracker.  ``mode`` is ``"rgbd"`` (metric, needs depth) or ``"mono"``.

    Call :meth:`track` once per keyframe in order; read :attr:`results`, :attr:`map`, :attr:`stats`.
    """

    def __init__(self, K: np.ndarray, mode: str, conf: BaselineConfig | None = None):
        if mode not in ("rgbd", "mono"):
            raise ValueError(f"mode must be 'rgbd' or 'mono', got {mode!r}")
        self.K = np.asarray(K, dtype=np.float64)
        self.mode = mode
        self.conf = conf or BaselineConfig()
        self.map = SparseMap()
        self.keyframes: list[KeyframeState] = []
        self.results: list[TrackResult] = []
        self.stats = TrackerStats()
        self._orb = cv2.ORB_create(nfeatures=self.conf.n_features * 3, scaleFactor=self.conf.scale_factor,
                                   nlevels=self.conf.n_levels, fastThreshold=10)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._state = "init"          # init | tracking | lost
        self._lost_run = 0
        self._segment = -1
        self._last_pose: np.ndarray | None = None     # last tracked cam_from_world (any segment)
        self._init_ref: tuple[int, Features] | None = None   # monocular initialisation reference
        self._scale_hint = 1.0        # monocular: median depth the new segment is scaled to
        self._image_size: tuple[int, int] | None = None      # (W, H) of the keyframes
        self._recent = np.zeros(0, np.int64)  # new map points whose culling test is still pending
        self._obs: dict[int, set[int]] = {}      # landmark (root point) -> ids of the keyframes observing it

    # ------------------------------------------------------------------------------------------
    def track(self, frame: int, color: np.ndarray, depth_m: np.ndarray | None = None) -> TrackResult:
        """Track one keyframe.  ``color`` H×W×3 uint8 RGB; ``depth_m`` H×W metres (RGB-D mode)."""
        t0 = time.perf_counter()
        self._image_size = (color.shape[1], color.shape[0])
        feats = extract_features(color, depth_m if self.mode == "rgbd" else None, self.conf, self._orb)
        self.stats.time_features_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            res = self._track(frame, feats)
        finally:
            self.stats.time_tracking_s += time.perf_counter() - t0
        if not res.ok:
            self.stats.lost_frames += 1
        else:
            self._last_pose = res.cam_from_world
            self.stats.inliers.append(res.inliers)
        self.results.append(res)
        return res

    def _track(self, frame: int, feats: Features) -> TrackResult:
        if self._state == "init":
            return self._initialize(frame, feats)
        if self._state == "tracking":
            res = self._locate(frame, feats, local=True)
            if res.ok:
                return res
            self.stats.tracking_failures += 1
            self._state = "lost"
            self._lost_run = 1
            self._scale_hint = self._median_depth_last_keyframe() or self._scale_hint
            log.info("frame %d: tracking lost (%s)", frame, res.status)
            return res
        # lost: relocalise against the whole segment map, then give up and start a new segment
        res = self._locate(frame, feats, local=False)
        if res.ok:
            self.stats.relocalizations += 1
            self._state = "tracking"
            res.status = "relocalized"
            return res
        self._lost_run += 1
        if self._lost_run > self.conf.relocalize_tries:
            self.stats.reinitializations += 1
            self._state = "init"
            self._init_ref = None
            log.info("frame %d: relocalisation failed %d times; re-initialising", frame, self._lost_run)
            return self._initialize(frame, feats)
        return res

    # ------------------------------------------------------------------------------------------
    def _new_segment(self) -> int:
        self._segment += 1
        self.stats.segments += 1
        return self._segment

    def _initialize(self, frame: int, feats: Features) -> TrackResult:
        if self.mode == "rgbd":
            return self._initialize_rgbd(frame, feats)
        return self._initialize_mono(frame, feats)

    def _initialize_rgbd(self, frame: int, feats: Features) -> TrackResult:
        has_d = np.isfinite(feats.depth_m)
        if has_d.sum() < self.conf.min_inliers * 2:
            return TrackResult(frame, False, None, 0, "init_failed_no_depth_features")
        # A new segment starts where the previous one was last seen (identity for the first).
        T = self._last_pose.copy() if self._last_pose is not None else np.eye(4)
        seg = self._new_segment()
        kf = self._insert_keyframe(KeyframeState(frame, seg, T, feats, np.full(len(feats.uv), -1, np.int64)))
        self._add_depth_points(kf, np.flatnonzero(has_d))
        self._state = "tracking"
        return TrackResult(frame, True, T, int(has_d.sum()), "init" if seg == 0 else "reinit")

    def _initialize_mono(self, frame: int, feats: Features) -> TrackResult:
        conf = self.conf
        if len(feats.uv) < conf.init_min_points:
            return TrackResult(frame, False, None, 0, "init_failed_few_features")
        if self._init_ref is None:
            self._init_ref = (frame, feats)
            return TrackResult(frame, False, None, 0, "init_waiting")
        ref_frame, ref = self._init_ref
        qi, ti = match_descriptors(feats.desc, ref.desc, conf.ratio, conf.max_hamming, self._matcher)
        if len(qi) < conf.init_min_points:
            self._init_ref = (frame, feats)       # too little overlap: this frame becomes the reference
            return TrackResult(frame, False, None, len(qi), "init_failed_few_matches")
        p_ref, p_cur = ref.uv[ti], feats.uv[qi]
        E, mask = cv2.findEssentialMat(p_ref, p_cur, self.K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
        if E is None or E.shape != (3, 3):
            self._init_ref = (frame, feats)
            return TrackResult(frame, False, None, 0, "init_failed_essential")
        n_good, R, t, mask = cv2.recoverPose(E, p_ref, p_cur, self.K, mask=mask)
        inl = np.flatnonzero(mask.reshape(-1) > 0)
        T_ref = np.eye(4)
        T_cur = make_T(R, t.reshape(3))
        xyz, ok = triangulate(T_ref, T_cur, p_ref[inl], p_cur[inl], self.K, max_err_px=2.0,
                              min_parallax_deg=0.25)
        if len(ok) < conf.init_min_points:
            # keep the reference: the baseline may still grow with the next frame
            return TrackResult(frame, False, None, len(ok), "init_failed_few_points")
        rel = xyz - invert(T_ref)[:3, 3]
        rel2 = xyz - invert(T_cur)[:3, 3]
        cosang = np.sum(rel * rel2, 1) / (np.linalg.norm(rel, axis=1) * np.linalg.norm(rel2, axis=1))
        parallax = float(np.median(np.degrees(np.arccos(np.clip(cosang, -1, 1)))))
        if parallax < conf.init_min_parallax_deg:
            return TrackResult(frame, False, None, len(ok), "init_failed_low_parallax")
        # Scale: median depth in the reference = the scale hint (1 for the first segment).
        s = self._scale_hint / float(np.median(xyz[:, 2]))
        xyz = xyz * s
        T_cur[:3, 3] *= s
        # Anchor the new segment at the last tracked pose (identity for the first).
        anchor = self._last_pose.copy() if self._last_pose is not None else np.eye(4)
        world_from_ref = invert(anchor)
        T_ref_w = anchor
        T_cur_w = T_cur @ invert(world_from_ref)
        xyz_w = xyz @ world_from_ref[:3, :3].T + world_from_ref[:3, 3]
        seg = self._new_segment()
        kf_ref = self._insert_keyframe(KeyframeState(ref_frame, seg, T_ref_w, ref, np.full(len(ref.uv), -1, np.int64)))
        kf_cur = self._insert_keyframe(KeyframeState(frame, seg, T_cur_w, feats, np.full(len(feats.uv), -1, np.int64)))
        sel = inl[ok]
        ids = self._new_points(xyz_w, feats.desc[qi[sel]], feats.color[qi[sel]], kf_cur, also=kf_ref)
        kf_ref.point_id[ti[sel]] = ids
        kf_cur.point_id[qi[sel]] = ids
        # The reference frame was reported lost while waiting; it now has a pose.
        for r in self.results:
            if r.frame == ref_frame and not r.ok:
                r.ok, r.cam_from_world, r.status = True, T_ref_w, "init_reference"
                self.stats.lost_frames -= 1
        self._init_ref = None
        self._state = "tracking"
        self._local_ba()
        log.info("monocular map initialised from frames %d,%d: %d points, parallax %.1f deg",
                 ref_frame, frame, len(ids), parallax)
        return TrackResult(frame, True, self.keyframes[-1].cam_from_world, len(ids), "init")

    # ------------------------------------------------------------------------------------------
    def _segment_keyframes(self) -> list[KeyframeState]:
        return [k for k in self.keyframes if k.segment == self._segment]

    def _locate(self, frame: int, feats: Features, local: bool) -> TrackResult:
        conf = self.conf
        if len(feats.uv) < conf.min_inliers:
            return TrackResult(frame, False, None, 0, "lost_few_features")
        seg_kfs = self._segment_keyframes()
        window = seg_kfs[-conf.local_window:] if local else seg_kfs
        ids = np.unique(np.concatenate([k.point_id[k.point_id >= 0] for k in window]))
        ids = ids[self.map.valid[ids]]
        if len(ids) < conf.min_inliers:
            return TrackResult(frame, False, None, 0, "lost_empty_map")
        qi, ti = match_descriptors(feats.desc, self.map.desc[ids], conf.ratio, conf.max_hamming, self._matcher)
        T, inl = solve_pnp(self.map.xyz[ids[ti]], feats.uv[qi], self.K, conf)
        if T is None or len(inl) < conf.min_inliers:
            return TrackResult(frame, False, None, len(inl), "lost_pnp")
        point_id = np.full(len(feats.uv), -1, np.int64)
        point_id[qi[inl]] = ids[ti[inl]]
        # Guided search: project the local map and match the unmatched keypoints near each projection.
        T, point_id = self._guided_search(T, feats, point_id, ids)
        n_inl = int((point_id >= 0).sum())
        t0 = time.perf_counter()
        kf = self._insert_keyframe(KeyframeState(frame, self._segment, T, feats, point_id))
        matched = point_id[point_id >= 0]
        self.map.desc[matched] = feats.desc[point_id >= 0]   # latest appearance matches best next time
        self._count_visible(T, ids, matched, kf.kf_id)
        self._cull_recent_points(kf.kf_id)
        if self.mode == "rgbd":
            self._add_depth_points(kf, np.flatnonzero((point_id < 0) & np.isfinite(feats.depth_m)))
        else:
            self._triangulate_new(kf)
        self._fuse_new_points(kf)
        self.stats.time_mapping_s += time.perf_counter() - t0
        self._local_ba()
        return TrackResult(frame, True, kf.cam_from_world, n_inl, "tracked")

    def _guided_search(self, T: np.ndarray, feats: Features, point_id: np.ndarray,
                       ids: np.ndarray, radius_px: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
        conf = self.conf
        free = np.flatnonzero(point_id < 0)
        taken = np.zeros(len(self.map), bool)
        taken[point_id[point_id >= 0]] = True
        cand = ids[~taken[ids]]
        if len(free) == 0 or len(cand) == 0:
            return T, point_id
        H_est = 2 * self.K[1, 2] + 1
        W_est = 2 * self.K[0, 2] + 1
        pc = self.map.xyz[cand] @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 1e-3
        cand = cand[front]
        uv, _ = project(pc[front], self.K)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W_est) & (uv[:, 1] >= 0) & (uv[:, 1] < H_est)
        cand, uv = cand[inside], uv[inside]
        if len(cand) == 0:
            return T, point_id
        from scipy.spatial import cKDTree
        tree = cKDTree(feats.uv[free])
        neigh = tree.query_ball_point(uv, r=radius_px)
        best_for_kp: dict[int, tuple[int, int]] = {}
        bits = np.unpackbits(feats.desc[free], axis=1)
        cand_bits = np.unpackbits(self.map.desc[cand], axis=1)
        for j, nb in enumerate(neigh):
            if not nb:
                continue
            d = np.count_nonzero(bits[nb] != cand_bits[j], axis=1)
            k = int(np.argmin(d))
            if d[k] > conf.max_hamming * 0.8:
                continue
            kp = free[nb[k]]
            if kp not in best_for_kp or d[k] < best_for_kp[kp][1]:
                best_for_kp[kp] = (int(cand[j]), int(d[k]))
        if not best_for_kp:
            return T, point_id
        new_kp = np.array(list(best_for_kp))
        new_pt = np.array([v[0] for v in best_for_kp.values()])
        all_kp = np.concatenate([np.flatnonzero(point_id >= 0), new_kp])
        all_pt = np.concatenate([point_id[point_id >= 0], new_pt])
        obj = self.map.xyz[all_pt].reshape(-1, 1, 3)
        img = feats.uv[all_kp].reshape(-1, 1, 2)
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, self.K, None, rvec, T[:3, 3].reshape(3, 1).copy())
        T2 = _rt_to_T(rvec, tvec)
        err = reprojection_errors(T2, self.map.xyz[all_pt], feats.uv[all_kp], self.K)
        good = err < conf.ransac_reproj_px
        if good.sum() < (point_id >= 0).sum():  # the refinement made things worse: keep the PnP result
            return T, point_id
        out = np.full(len(point_id), -1, np.int64)
        out[all_kp[good]] = all_pt[good]
        return T2, out

    # ------------------------------------------------------------------------------------------
    @property
    def points_pending_cull(self) -> int:
        """Map points still waiting for their culling test (created by the last two keyframes)."""
        good = self.map.good()
        return int(np.count_nonzero(len(self.keyframes) - 1 - self.map.first_kf[good] < 2))

    def _insert_keyframe(self, kf: KeyframeState) -> KeyframeState:
        kf.kf_id = len(self.keyframes)
        self.keyframes.append(kf)
        return kf

    def _new_points(self, xyz: np.ndarray, desc: np.ndarray, color: np.ndarray, kf: KeyframeState,
                    also: KeyframeState | None = None) -> np.ndarray:
        """Add map points created by ``kf`` (and observed by ``also`` too: two-view triangulation); they
        wait in the recent list for the culling test."""
        seen_by = {kf.kf_id} if also is None else {kf.kf_id, also.kf_id}
        ids = self.map.add(xyz, desc, color, kf.segment, kf.kf_id, len(seen_by))
        self._obs.update((int(i), set(seen_by)) for i in ids)
        self._recent = np.concatenate([self._recent, ids])
        return ids

    def _observe(self, root: int, kf_id: int) -> None:
        obs = self._obs.setdefault(root, set())
        obs.add(kf_id)
        self.map.n_obs[root] = len(obs)

    def _count_visible(self, cam_from_world: np.ndarray, candidates: np.ndarray, found: np.ndarray,
                       kf_id: int) -> None:
        """ORB-SLAM's IncreaseVisible / IncreaseFound: the local-map ``candidates`` that project into the
        image of the tracked pose were visible, the ``found`` ones were matched."""
        uv, z = project(self.map.xyz[candidates] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3], self.K)
        W, H = self._image_size
        inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        if self.mode == "rgbd":
            inside &= (z >= self.conf.min_depth_m) & (z <= self.conf.max_depth_m)
        seen = np.zeros(len(self.map), bool)
        seen[self.map.roots(candidates[inside])] = True
        found = np.unique(self.map.roots(found))
        seen[found] = True
        self.map.n_visible[seen] += 1
        self.map.n_found[found] += 1
        for r in found.tolist():
            self._observe(r, kf_id)

    def _cull_recent_points(self, kf_id: int) -> None:
        """ORB-SLAM's map point culling, run when keyframe ``kf_id`` is inserted (its matches counted).

        A recent point of the current segment is culled when it was matched in fewer than
        :data:`CULL_MIN_FOUND_RATIO` of the keyframes it was visible in, or when two keyframes have passed
        since its creation and fewer than :data:`CULL_MIN_KEYFRAMES` keyframes observe it.  Three keyframes
        after its creation a point that survived leaves the recent list for good.  Points of earlier
        segments (tracking was lost) are no longer tested.  A culled point leaves the map
        (:meth:`SparseMap.good`) but stays matchable by tracking (see the module docstring).
        """
        m = self.map
        rec = self._recent
        ids = rec[m.valid[rec] & (m.segment[rec] == self._segment) & (m.root[rec] == rec)]
        age = kf_id - m.first_kf[ids]
        ratio = m.n_found[ids] / np.maximum(m.n_visible[ids], 1)
        bad = (ratio < CULL_MIN_FOUND_RATIO) | ((age >= 2) & (m.n_obs[ids] < CULL_MIN_KEYFRAMES))
        m.culled[ids[bad]] = True
        self.stats.culled_points += int(bad.sum())
        self._recent = ids[~bad & (age < 3)]

    def _fuse_new_points(self, kf: KeyframeState) -> None:
        """ORB-SLAM's SearchInNeighbors / Fuse, for the map: one map point per landmark.

        The points ``kf`` just created are projected into the other keyframes of the local window.  Where
        one lands within :data:`FUSE_RADIUS_PX` of a keypoint with a similar descriptor (Hamming distance
        <= :data:`FUSE_MAX_HAMMING`) and, for RGB-D, a consistent disparity, the two are one landmark: if
        that keypoint already has a map point, the landmark with fewer observations is fused into the other
        (its counts move over, it leaves the map); if the keypoint has none, it counts as one more
        observation of the new point.  Only the map's bookkeeping changes: tracking and BA keep matching
        the individual points (see the module docstring).
        """
        m = self.map
        new = np.flatnonzero((m.first_kf == kf.kf_id) & m.valid & (m.segment == kf.segment))
        neighbours = [k for k in self._segment_keyframes()[-self.conf.local_window:] if k is not kf]
        if len(new) == 0 or not neighbours:
            return
        from scipy.spatial import cKDTree
        bf = self.K[0, 0] * VIRTUAL_BASELINE_M
        W, H = self._image_size
        in_kf = set(m.roots(kf.point_id[kf.point_id >= 0]).tolist())   # landmarks kf observes
        new_bits_all = np.unpackbits(m.desc[new], axis=1)
        for nb in neighbours:
            if len(nb.feats.uv) == 0:
                continue
            uv, z = project(m.xyz[new] @ nb.cam_from_world[:3, :3].T + nb.cam_from_world[:3, 3], self.K)
            ok = np.flatnonzero((z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H))
            if len(ok) == 0:
                continue
            neigh = cKDTree(nb.feats.uv).query_ball_point(uv[ok], r=FUSE_RADIUS_PX)
            nb_bits = np.unpackbits(nb.feats.desc, axis=1)
            for j, cand in zip(ok, neigh):
                if not cand:
                    continue
                cand = np.asarray(cand)
                if self.mode == "rgbd":
                    # ORB-SLAM checks the stereo coordinate; here the disparity residual bf·|1/z − 1/z_meas|
                    d_meas = nb.feats.depth_m[cand]
                    with np.errstate(invalid="ignore", divide="ignore"):
                        cons = ~np.isfinite(d_meas) | (bf * np.abs(1 / z[j] - 1 / d_meas) <= FUSE_RADIUS_PX)
                    cand = cand[cons]
                    if len(cand) == 0:
                        continue
                ham = np.count_nonzero(nb_bits[cand] != new_bits_all[j], axis=1)
                best = int(np.argmin(ham))
                if ham[best] > FUSE_MAX_HAMMING:
                    continue
                rp = int(m.roots([new[j]])[0])
                q = int(nb.point_id[cand[best]])
                if q < 0:
                    self._observe(rp, nb.kf_id)   # the neighbour sees the landmark at a keypoint without a point
                    continue
                rq = int(m.roots([q])[0])
                if rq == rp or not m.valid[rq] or m.culled[rq]:
                    continue
                if rq in in_kf:               # kf matched that landmark already: p is a second copy of it
                    keep, drop = rq, rp
                else:
                    keep, drop = (rp, rq) if m.n_obs[rp] > m.n_obs[rq] else (rq, rp)
                m.root[drop] = keep
                obs = self._obs.setdefault(keep, set())
                obs |= self._obs.pop(drop, set())
                m.n_obs[keep] = max(len(obs), 1)
                m.n_visible[keep] += m.n_visible[drop]
                m.n_found[keep] += m.n_found[drop]
                in_kf.add(keep)
                self.stats.fused_points += 1

    def _add_depth_points(self, kf: KeyframeState, kp_idx: np.ndarray) -> None:
        if len(kp_idx) == 0:
            return
        uv, z = kf.feats.uv[kp_idx], kf.feats.depth_m[kp_idx]
        pc = np.stack([(uv[:, 0] - self.K[0, 2]) / self.K[0, 0] * z,
                       (uv[:, 1] - self.K[1, 2]) / self.K[1, 1] * z, z], 1)
        world_from_cam = invert(kf.cam_from_world)
        xyz = pc @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        kf.point_id[kp_idx] = self._new_points(xyz, kf.feats.desc[kp_idx], kf.feats.color[kp_idx], kf)

    def _triangulate_new(self, kf: KeyframeState) -> None:
        """Monocular mapping: match unmatched keypoints with the previous keyframes' unmatched ones."""
        conf = self.conf
        prev = [k for k in self._segment_keyframes()[:-1]][-2:]
        for other in reversed(prev):
            free_c = np.flatnonzero(kf.point_id < 0)
            free_o = np.flatnonzero(other.point_id < 0)
            if len(free_c) < 8 or len(free_o) < 8:
                continue
            qi, ti = match_descriptors(kf.feats.desc[free_c], other.feats.desc[free_o], conf.ratio,
                                       conf.max_hamming, self._matcher)
            if len(qi) < 8:
                continue
            ic, io = free_c[qi], free_o[ti]
            xyz, ok = triangulate(other.cam_from_world, kf.cam_from_world, other.feats.uv[io],
                                  kf.feats.uv[ic], self.K, max_err_px=2.0, min_parallax_deg=1.0)
            if len(ok) == 0:
                continue
            ids = self._new_points(xyz, kf.feats.desc[ic[ok]], kf.feats.color[ic[ok]], kf, also=other)
            kf.point_id[ic[ok]] = ids
            other.point_id[io[ok]] = ids

    # ------------------------------------------------------------------------------------------
    def _local_ba(self) -> None:
        """Bundle-adjust the last ``local_window`` keyframes of the segment and the points they see."""
        conf = self.conf
        if not conf.local_ba:
            return
        window = self._segment_keyframes()[-conf.local_window:]
        n_fixed = 2 if self.mode == "mono" else 1
        if len(window) <= n_fixed:
            return
        t0 = time.perf_counter()
        obs_kf, obs_pt, obs_uv, obs_z = [], [], [], []
        for i, k in enumerate(window):
            sel = np.flatnonzero(k.point_id >= 0)
            sel = sel[self.map.valid[k.point_id[sel]]]
            obs_kf.append(np.full(len(sel), i))
            obs_pt.append(k.point_id[sel])
            obs_uv.append(k.feats.uv[sel])
            obs_z.append(k.feats.depth_m[sel])
        obs_kf = np.concatenate(obs_kf)
        obs_pt_global = np.concatenate(obs_pt)
        obs_uv = np.concatenate(obs_uv)
        obs_z = np.concatenate(obs_z) if self.mode == "rgbd" else np.full(len(obs_kf), np.nan)
        pts, obs_pt = np.unique(obs_pt_global, return_inverse=True)
        # Only points seen at least twice inside the window constrain the poses; others just follow.
        counts = np.bincount(obs_pt, minlength=len(pts))
        keep = counts[obs_pt] >= 2
        if keep.sum() < 20:
            self.stats.time_ba_s += time.perf_counter() - t0
            return
        obs_kf, obs_uv, obs_z = obs_kf[keep], obs_uv[keep], obs_z[keep]
        pts, obs_pt = np.unique(obs_pt_global[keep], return_inverse=True)
        problem = BundleProblem(np.stack([k.cam_from_world for k in window]), n_fixed, self.map.xyz[pts],
                                obs_kf, obs_pt, obs_uv, obs_z, self.K)
        try:
            poses, xyz, err = problem.solve(conf.ba_iterations)
        except (ValueError, np.linalg.LinAlgError) as exc:   # degenerate window: keep the tracked poses
            log.debug("local BA skipped: %s", exc)
            self.stats.time_ba_s += time.perf_counter() - t0
            return
        if poses is not None:
            for k, T in zip(window[n_fixed:], poses[n_fixed:]):
                k.cam_from_world = T
            self.map.xyz[pts] = xyz
            # Cull points whose observations stay far off after BA (outliers).
            bad = err > 3 * conf.ransac_reproj_px
            if bad.any():
                self.map.valid[pts[np.unique(obs_pt[bad])]] = False
            self.stats.ba_runs += 1
        self.stats.time_ba_s += time.perf_counter() - t0

    def _median_depth_last_keyframe(self) -> float | None:
        """Median depth of the points the last keyframe sees: a new monocular segment is scaled to it."""
        if not self.keyframes:
            return None
        k = self.keyframes[-1]
        ids = k.point_id[k.point_id >= 0]
        if len(ids) < 10:
            return None
        z = self.map.xyz[ids] @ k.cam_from_world[2, :3] + k.cam_from_world[2, 3]
        z = z[z > 0]
        return float(np.median(z)) if len(z) else None

    # ------------------------------------------------------------------------------------------
    def poses(self) -> dict[int, np.ndarray]:
        """Final ``cam_from_world`` per tracked frame (after BA), keyed by input position."""
        out = {r.frame: r.cam_from_world for r in self.results if r.ok and r.cam_from_world is not None}
        for k in self.keyframes:      # BA-refined poses win
            out[k.frame] = k.cam_from_world
        return out

    def map_points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(xyz N×3 world, rgb N×3 uint8)`` of the kept map points."""
        ids = self.map.good()
        return self.map.xyz[ids], self.map.color[ids]
