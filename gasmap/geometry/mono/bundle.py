"""Feature tracks and a small bundle adjustment over one window of keyframes.

Written here rather than taken from pycolmap because it runs on every window (3 views, a few hundred
points) inside the predictor, where building a COLMAP reconstruction per window costs more than the
solve; SciPy's ``least_squares`` (trust-region reflective, sparse Jacobian, Huber loss) does the work.

Parameters: per view 1..n-1 a rotation vector and translation of ``cam_from_first`` (view 0 is fixed
at the identity), per track a 3D point in the first camera's frame, optionally one shared focal length
(principal point fixed).  The scale gauge is fixed by a stiff prior on the norm of view 1's translation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation

from gasmap.core.graph import components
from gasmap.core.transforms import make_T


@dataclass
class Tracks:
    """``obs``: list of (track id, view, keypoint index) rows as an O×3 int array; ``n_tracks`` tracks."""

    obs: np.ndarray
    n_tracks: int

    def views_of(self, track: int) -> np.ndarray:
        return self.obs[self.obs[:, 0] == track, 1]


def build_tracks(n_views: int, n_kp: list[int], pair_matches: dict[tuple[int, int], np.ndarray]) -> Tracks:
    """Union-find over pairwise matches ``{(i, j): M×2 keypoint indices}`` (i < j) into tracks.

    Tracks that hold two keypoints of the same view (inconsistent matches) are dropped; so are
    single observations.
    """
    offsets = np.concatenate([[0], np.cumsum(n_kp)]).astype(np.int64)
    ends = [(m[:, 0] + offsets[i], m[:, 1] + offsets[j]) for (i, j), m in pair_matches.items()]
    a = np.concatenate([e[0] for e in ends] or [np.zeros(0, np.int64)])
    b = np.concatenate([e[1] for e in ends] or [np.zeros(0, np.int64)])
    nodes = np.unique(np.r_[a, b]).astype(np.int64)
    roots = components(int(offsets[-1]), a, b)[nodes]
    views = np.searchsorted(offsets, nodes, side="right") - 1
    kps = nodes - offsets[views]
    uniq, tid = np.unique(roots, return_inverse=True)
    # a track is kept when it has >= 2 observations, all in different views (counted, not looped:
    # the per-track loop was ~0.13 CPU s per window with 2048 keypoints)
    n_obs = np.bincount(tid, minlength=len(uniq))
    n_views_seen = np.bincount(np.unique(tid * n_views + views) // n_views, minlength=len(uniq))
    good = (n_obs >= 2) & (n_views_seen == n_obs)
    if not good.any():
        return Tracks(np.zeros((0, 3), np.int64), 0)
    keep = good[tid]
    new_id = np.cumsum(good) - 1
    order = np.argsort(tid[keep], kind="stable")        # grouped by track, keypoint order kept
    obs = np.stack([new_id[tid[keep]], views[keep], kps[keep]], axis=1)[order]
    return Tracks(obs.astype(np.int64), int(good.sum()))


@dataclass
class BAResult:
    cam_from_first: np.ndarray   # n×4×4
    points: np.ndarray           # T×3, first camera frame
    focal: float
    rms_before_px: float
    rms_after_px: float
    residual_px: np.ndarray      # per observation, after


def bundle_adjust(cam_from_first: np.ndarray, points: np.ndarray, obs_view: np.ndarray, obs_point: np.ndarray,
                  obs_xy: np.ndarray, K: np.ndarray, *, refine_focal: bool = False, huber_px: float = 1.0,
                  max_nfev: int = 100) -> BAResult:
    """Jointly refine views 1..n-1, the points and (optionally) the focal length.

    ``cam_from_first``: n×4×4 initial poses (view 0 identity).  ``points``: P×3.  ``obs_view``,
    ``obs_point``: O view/point indices; ``obs_xy``: O×2 observed pixels.  K: fx≈fy assumed when
    ``refine_focal`` (one focal parameter); otherwise fx, fy are kept as given.
    """
    n, P, O = len(cam_from_first), len(points), len(obs_xy)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    s0 = float(np.linalg.norm(cam_from_first[1][:3, 3])) if n > 1 else 1.0
    x0 = [np.r_[Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]] for T in cam_from_first[1:]]
    x0 = np.concatenate(x0 + [points.ravel(), [fx] if refine_focal else []])

    def unpack(x):
        poses = x[:6 * (n - 1)].reshape(n - 1, 6)
        pts = x[6 * (n - 1):6 * (n - 1) + 3 * P].reshape(P, 3)
        f = x[-1] if refine_focal else None
        return poses, pts, f

    def residuals(x):
        poses, pts, f = unpack(x)
        R = np.concatenate([np.eye(3)[None], Rotation.from_rotvec(poses[:, :3]).as_matrix()])
        t = np.concatenate([np.zeros((1, 3)), poses[:, 3:]])
        pc = np.einsum("oij,oj->oi", R[obs_view], pts[obs_point]) + t[obs_view]
        z = np.where(np.abs(pc[:, 2]) < 1e-9, 1e-9, pc[:, 2])
        if refine_focal:
            u = f * pc[:, 0] / z + cx
            v = f * pc[:, 1] / z + cy
        else:
            u = fx * pc[:, 0] / z + cx
            v = fy * pc[:, 1] / z + cy
        r = np.c_[u - obs_xy[:, 0], v - obs_xy[:, 1]].ravel()
        gauge = 100.0 * (np.linalg.norm(t[1]) - s0) if n > 1 else 0.0
        return np.r_[r, gauge]

    # Jacobian sparsity: each residual row depends on its view's 6 pose parameters (view 0 fixed),
    # its point's 3 coordinates and the focal; the gauge row on view 1's translation.
    rows, cols = [], []
    obs_rows = np.repeat(np.arange(2 * O), 1).reshape(O, 2)
    moving = obs_view > 0
    pose_cols = 6 * (obs_view[moving] - 1)[:, None] + np.arange(6)[None]             # M×6
    for k in range(2):
        rows.append(np.repeat(obs_rows[moving, k], 6))
        cols.append(pose_cols.ravel())
        rows.append(np.repeat(obs_rows[:, k], 3))
        cols.append((6 * (n - 1) + 3 * obs_point[:, None] + np.arange(3)[None]).ravel())
    if refine_focal:
        rows.append(np.arange(2 * O))
        cols.append(np.full(2 * O, len(x0) - 1))
    if n > 1:
        rows.append(np.full(3, 2 * O))
        cols.append(np.arange(3, 6))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    A = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(2 * O + 1, len(x0))).tocsr()
    A.data[:] = 1

    r0 = residuals(x0)[:-1].reshape(-1, 2)
    sol = least_squares(residuals, x0, jac_sparsity=A, method="trf", loss="huber", f_scale=huber_px,
                        x_scale="jac", max_nfev=max_nfev, xtol=1e-10, ftol=1e-8)
    poses, pts, f = unpack(sol.x)
    out = [np.eye(4)] + [make_T(Rotation.from_rotvec(p[:3]).as_matrix(), p[3:]) for p in poses]
    r1 = residuals(sol.x)[:-1].reshape(-1, 2)
    e0, e1 = np.linalg.norm(r0, axis=1), np.linalg.norm(r1, axis=1)
    return BAResult(np.stack(out), pts, float(f if refine_focal else fx), float(np.sqrt(np.mean(e0 ** 2))),
                    float(np.sqrt(np.mean(e1 ** 2))), e1)
