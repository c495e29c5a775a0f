"""Global bundle adjustment of a monocular keyframe trajectory on the predictor's own feature tracks.

The triplet engine chains windows one by one, so each window's small errors (rotation, the Sim(3)
scale taken from the shared frames) accumulate along the sequence.  After chaining, the pairwise
inlier matches every window found (consecutive pairs and the window's first-to-last pair) are joined
into tracks across the whole segment by union-find, triangulated with the chained poses and refined,
poses and points together, by pycolmap's (Ceres) bundle adjustment (:func:`gasmap.geometry.colmap.
bundle_adjust`, K fixed, Cauchy loss).  The gauge is COLMAP's: the first keyframe fixed and one
translation coordinate of the second, so the result stays in the chain's world frame and scale.

A keyframe's stored depth came at its window's scale; after the adjustment the local scale around the
keyframe may differ, so each keyframe gets a depth factor: the median ratio, over the tracks it sees,
of the point's depth in the camera after and before the adjustment.

Written here (not taken from a library) are only the track bookkeeping and the batched multi-view
DLT triangulation; the solver is pycolmap's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from gasmap.core.camera import project
from gasmap.core.graph import components
from gasmap.geometry.mono.relpose import triangulate_views

log = logging.getLogger(__name__)


@dataclass
class MatchStore:
    """Pairwise inlier matches the predictor found, for the global adjustment.

    ``keypoints[(matcher, frame_index)]``: N×2 float32 pixels; ``pairs[(key_a, key_b)]``: M×2 int32
    keypoint indices into a's and b's keypoints (essential-matrix inliers)."""

    keypoints: dict = field(default_factory=dict)
    pairs: dict = field(default_factory=dict)

    def add(self, key_a, xy_a: np.ndarray, key_b, xy_b: np.ndarray, idx: np.ndarray) -> None:
        self.keypoints.setdefault(key_a, np.asarray(xy_a, np.float32))
        self.keypoints.setdefault(key_b, np.asarray(xy_b, np.float32))
        self.pairs[(key_a, key_b)] = np.asarray(idx, np.int32)

    def tracks(self, views: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Tracks over the frames in ``views`` (frame index -> view number).

        Returns ``(obs O×3 int64 rows (track, view, row into xy), xy O×2)``: union-find over the pairs of
        placed frames; tracks holding two keypoints of one view, and single observations, are dropped."""
        keys = sorted({k for pair in self.pairs for k in pair if k[1] in views})
        offset, n = {}, 0
        for k in keys:
            offset[k] = n
            n += len(self.keypoints[k])
        used_a, used_b = [], []
        for (ka, kb), idx in self.pairs.items():
            if ka[1] not in views or kb[1] not in views or not len(idx):
                continue
            used_a.append(idx[:, 0] + offset[ka])
            used_b.append(idx[:, 1] + offset[kb])
        if not used_a:
            return np.zeros((0, 3), np.int64), np.zeros((0, 2))
        a, b = np.concatenate(used_a), np.concatenate(used_b)
        nodes = np.unique(np.r_[a, b]).astype(np.int64)
        roots = components(n, a, b)[nodes]
        starts = np.array([offset[k] for k in keys])
        key_of = np.searchsorted(starts, nodes, side="right") - 1
        view = np.array([views[keys[i][1]] for i in key_of], dtype=np.int64)
        xy = np.concatenate([self.keypoints[k] for k in keys]).astype(np.float64)[nodes]
        _, tid = np.unique(roots, return_inverse=True)
        # drop tracks with < 2 observations or two observations in one view
        n_obs = np.bincount(tid)
        pair_key = tid * (view.max() + 1) + view
        dup = np.zeros(len(n_obs), bool)
        u, c = np.unique(pair_key, return_counts=True)
        dup[(u[c > 1] // (view.max() + 1))] = True
        good = (n_obs >= 2) & ~dup
        keep = good[tid]
        remap = np.full(len(n_obs), -1, np.int64)
        remap[good] = np.arange(int(good.sum()))
        return np.c_[remap[tid[keep]], view[keep], np.arange(int(keep.sum()))], xy[keep]

    def forget_before(self, frame_index: int) -> None:
        """Drop everything of frames before ``frame_index`` (memory bound for long sequences)."""
        self.pairs = {k: v for k, v in self.pairs.items() if k[0][1] >= frame_index and k[1][1] >= frame_index}
        self.keypoints = {k: v for k, v in self.keypoints.items() if k[1] >= frame_index}


def triangulate_tracks(K: np.ndarray, cam_from_world: np.ndarray, track: np.ndarray, view: np.ndarray,
                       xy: np.ndarray, n_tracks: int) -> np.ndarray:
    """Linear multi-view (DLT) triangulation of every track, batched by track length
    (:func:`~gasmap.geometry.mono.relpose.triangulate_views`).  Returns P×3."""
    Pm = K[None] @ cam_from_world[:, :3, :]                     # V×3×4
    X = np.full((n_tracks, 3), np.nan)
    order = np.argsort(track, kind="stable")
    counts = np.bincount(track, minlength=n_tracks)
    start = np.concatenate([[0], np.cumsum(counts)])
    for L in np.unique(counts[counts >= 2]):
        tids = np.nonzero(counts == L)[0]
        rows = order[start[tids][:, None] + np.arange(L)[None]]  # T×L observation rows
        X[tids] = triangulate_views(Pm[view[rows]], xy[rows])   # T×L×3×4 projections, T×L×2 pixels
    return X


def project_observations(K: np.ndarray, cam_from_world: np.ndarray, X: np.ndarray, view: np.ndarray,
                         track: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and depth of points ``X[track]`` in views ``view`` (one row per observation)."""
    pc = np.einsum("nij,nj->ni", cam_from_world[view, :3, :3], X[track]) + cam_from_world[view, :3, 3]
    return project(pc, K)


@dataclass
class GlobalBAResult:
    world_from_cam: np.ndarray      # N×4×4, refined
    depth_scale: np.ndarray         # N, factor for each keyframe's stored depth (1 = unchanged)
    stats: dict


def global_bundle_adjust(K: np.ndarray, world_from_cam: np.ndarray, frame_index: list[int], matches: MatchStore,
                         *, max_reproj_px: float = 4.0, min_angle_deg: float = 1.0, loss_scale_px: float = 1.0,
                         max_iterations: int = 50, min_track_views: int = 2,
                         num_threads: int = -1) -> GlobalBAResult | None:
    """Bundle-adjust ``world_from_cam`` (N×4×4 keyframes of one segment, world = the chain's) on the tracks
    of ``matches``.  Returns None when there is too little to adjust (fewer than 3 keyframes or 50 tracks)
    or the adjustment does not lower the reprojection error."""
    from gasmap.geometry import colmap

    N = len(frame_index)
    if N < 3:
        return None
    views = {int(f): i for i, f in enumerate(frame_index)}
    obs, xy = matches.tracks(views)
    if not len(obs):
        return None
    track, view = obs[:, 0], obs[:, 1]
    n_tracks = int(track.max()) + 1
    cfw = np.stack([np.linalg.inv(T) for T in world_from_cam])
    X = triangulate_tracks(K, cfw, track, view, xy, n_tracks)
    uv, z = project_observations(K, cfw, X, view, track)
    err = np.linalg.norm(uv - xy, axis=1)
    ok_obs = np.isfinite(err) & (err < max_reproj_px) & (z > 0)
    # a point must keep two good observations and a triangulation angle of at least min_angle_deg
    centres = np.stack([T[:3, 3] for T in world_from_cam])
    ray = X[track] - centres[view]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True) + 1e-12
    n_good = np.bincount(track[ok_obs], minlength=n_tracks)
    first_ray = np.zeros((n_tracks, 3))
    sel = np.nonzero(ok_obs)[0]
    first_ray[track[sel[::-1]]] = ray[sel[::-1]]                # first good ray of each track
    cosang = np.einsum("ij,ij->i", ray, first_ray[track])
    min_cos = np.full(n_tracks, 1.0)
    np.minimum.at(min_cos, track[ok_obs], cosang[ok_obs])
    good_pt = (n_good >= max(2, min_track_views)) & (min_cos < np.cos(np.radians(min_angle_deg))) \
        & np.all(np.isfinite(X), axis=1)
    keep = ok_obs & good_pt[track]
    remap = np.full(n_tracks, -1, np.int64)
    remap[good_pt] = np.arange(int(good_pt.sum()))
    track_k, view_k, xy_k = remap[track[keep]], view[keep], xy[keep]
    X_k = X[good_pt]
    stats = {"tracks": int(n_tracks), "points": int(len(X_k)), "observations": int(len(track_k)),
             "keyframes": N}
    if len(X_k) < 50:
        log.info("global BA skipped: only %d well-triangulated tracks", len(X_k))
        return None
    observed = np.bincount(view_k, minlength=N)
    if (observed == 0).any():
        stats["views_without_points"] = int((observed == 0).sum())
    o = np.c_[view_k, track_k, xy_k].astype(np.float64)
    res = colmap.bundle_adjust(K, cfw, o, X_k, loss="cauchy", loss_scale_px=loss_scale_px,
                               max_iterations=max_iterations, num_threads=num_threads)
    # second pass without the gross outliers the first one exposed
    uv1, z1 = project_observations(K, res.cam_from_world, res.points, view_k, track_k)
    e1 = np.linalg.norm(uv1 - xy_k, axis=1)
    inl = (e1 < max(2.0, 2.5 * loss_scale_px)) & (z1 > 0)
    cnt = np.bincount(track_k[inl], minlength=len(X_k))
    inl &= cnt[track_k] >= 2
    if inl.sum() >= 100 and inl.mean() < 0.999:
        res = colmap.bundle_adjust(K, res.cam_from_world, o[inl], res.points, loss="cauchy",
                                   loss_scale_px=loss_scale_px, max_iterations=max_iterations,
                                   num_threads=num_threads)
    stats.update({"initial_rmse_px": res.stats["initial_rmse_px"], "final_rmse_px": res.stats["final_rmse_px"],
                  "inlier_ratio": float(inl.mean()), "termination": res.stats["termination"]})
    if not (res.stats["usable"] and np.all(np.isfinite(res.cam_from_world))):
        log.warning("global BA not usable (%s): chained poses kept", res.stats["termination"])
        return None
    # per-keyframe depth factor: point depth after / before, median over the keyframe's inlier tracks
    _, z_before = project_observations(K, cfw, X_k, view_k, track_k)
    _, z_after = project_observations(K, res.cam_from_world, res.points, view_k, track_k)
    ratio = z_after / np.where(z_before > 0, z_before, np.nan)
    scale = np.ones(N)
    for v in range(N):
        r = ratio[(view_k == v) & inl & np.isfinite(ratio)]
        if len(r) >= 10:
            scale[v] = float(np.median(r))
    stats["depth_scale_range"] = [float(scale.min()), float(scale.max())]
    log.info("global BA over %d keyframes, %d points: %.3f -> %.3f px", N, len(X_k),
             stats["initial_rmse_px"], stats["final_rmse_px"])
    wfc = np.stack([np.linalg.inv(T) for T in res.cam_from_world])
    return GlobalBAResult(wfc, scale, stats)
