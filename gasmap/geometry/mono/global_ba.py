"""Global bundle adjustment of a monocular keyframe trajectory on the predictor's own feature tracks.

The triplet engine chains windows one by one, so each window's small errors (rotation, the Sim(3)
scale taken from the shared frames) accumulate along the sequence.  After chaining:

1. more pairs (:func:`match_more_pairs`): the windows only matched keyframes at most two apart; every
   keyframe is now also matched against the keyframes up to ``max_gap`` (4) back and against its best
   covisible farther keyframes (loop candidates, found from the tracks once the near pairs are
   matched), on the features the windows kept
   (:attr:`MatchStore.features`), by epipolar-guided matching under the chained poses
   (:func:`guided_match`), each pair verified by an essential matrix (OpenCV's USAC: the best model
   locally optimised before its inliers are taken) whose rotation must agree with the chain;
2. all pairwise matches are joined into tracks across the whole segment (connected components; a view
   holding two keypoints of one track loses those observations, the rest of the track stays),
   triangulated with the chained poses, the observations chosen for the solver moved onto one scene
   point per track by patch alignment (:mod:`gasmap.geometry.mono.refine`: the detections of one
   point differ by up to a few pixels under motion blur) and triangulated again, and refined, poses
   and points together, by pycolmap's (Ceres)
   bundle adjustment (:func:`gasmap.geometry.colmap.bundle_adjust`, K fixed, Cauchy loss in pixels),
   twice: first only the points seen three or more times (a wrong two-view match fits its pair's
   epipolar gate and cannot show itself; a longer track can), then every observation within the
   inlier gate of the first pass's poses, the two-view points triangulated again under them;
3. the result is kept only when it lowers the solver's own robust cost (the same loss) of the final
   inlier observations below the chained poses' (the only yardstick without ground truth; not their
   RMSE, which a few points sent far off can dominate).

The gauge is COLMAP's: the first keyframe fixed and one translation coordinate of the second, so the
result stays in the chain's world frame and scale.

A keyframe's stored depth came at its window's scale; after the adjustment the local scale around the
keyframe may differ, so each keyframe gets a depth factor: the median ratio, over the tracks it sees,
of the point's depth in the camera after and before the adjustment.

Written here (not taken from a library) are the track bookkeeping, the guided matching, the
covisibility test and the batched multi-view DLT triangulation; detection, essential matrices and
the solver are OpenCV's and pycolmap's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from gasmap.core.camera import project
from gasmap.core.graph import components
from gasmap.core.transforms import rotation_angle_deg
from gasmap.geometry.mono.refine import refine_track_keypoints
from gasmap.geometry.mono.relpose import fundamental_matrix, triangulate_dlt, triangulate_views

log = logging.getLogger(__name__)


@dataclass
class MatchStore:
    """Pairwise inlier matches the predictor found, for the global adjustment.

    ``keypoints[(matcher, frame_index)]``: N×2 float32 pixels; ``pairs[(key_a, key_b)]``: M×2 int32
    keypoint indices into a's and b's keypoints (essential-matrix inliers)."""

    keypoints: dict = field(default_factory=dict)
    pairs: dict = field(default_factory=dict)
    #: ``features[key]``: the frame's :class:`~gasmap.geometry.mono.features.Features` (keypoints and
    #: descriptors), kept so that :func:`match_more_pairs` can match frames that never shared a window
    features: dict = field(default_factory=dict)
    #: ``spare[(key_a, key_b)]``: matches kept out of the adjustment (the windows' own SIFT matches where
    #: the global BA has SIFT keypoints of its own); :func:`match_more_pairs` uses them only to join two
    #: consecutive keyframes that no other pair joins
    spare: dict = field(default_factory=dict)
    #: ``images[frame_index]``: a grey copy of the keyframe, kept where the global BA refines its keypoints
    #: on it (``mono.global_ba_refine_radius``) or may have to detect them again
    #: (``mono.global_ba_sparse_pairs``) and ``reserves`` has nothing for it
    images: dict = field(default_factory=dict)
    #: ``reserves[frame_index]``: the keyframe's keypoints at the global BA's lower contrast threshold
    #: (``mono.global_ba_sparse_contrast``), a :class:`~gasmap.geometry.mono.features.Superset` of its
    #: ``features[(BA_FEATURES, frame_index)]``, taken from the detection the windows share; kept, in place
    #: of a grey copy, only where the global BA may have to use them
    reserves: dict = field(default_factory=dict)
    #: ``depths[frame_index]``: ``(depth, (width, height))``, the keyframe's plane-sweep depth at stereo
    #: resolution (0 = invalid; at its window's scale) and the image size it covers, from the first window
    #: that computed it, kept only for the depth check of :func:`global_bundle_adjust`
    #: (``mono.global_ba_depth_check_px``)
    depths: dict = field(default_factory=dict)

    def keep_features(self, key, feats) -> None:
        self.features.setdefault(key, feats)

    def replace_features(self, new: dict) -> int:
        """New features ``new[key]`` for each of its keys: the old ones go, and with them every pair (spare
        ones too) that indexes them.  Returns how many pairs went."""
        self.features.update(new)
        for key in new:
            self.keypoints.pop(key, None)
        gone = 0
        for store in (self.pairs, self.spare):
            for pair in [p for p in store if p[0] in new or p[1] in new]:
                del store[pair]
                gone += 1
        return gone

    def nbytes(self) -> int:
        """Bytes of the arrays held (keypoints, pair indices, the kept features and reserves, grey images
        and depths)."""
        feats = sum(f.xy.nbytes + f.desc.nbytes + f.scores.nbytes for f in self.features.values())
        depths = sum(d.nbytes for d, _ in self.depths.values())
        reserves = sum(r.nbytes for r in self.reserves.values())
        return feats + depths + reserves + sum(a.nbytes for d in (self.keypoints, self.pairs, self.spare, self.images)
                                               for a in d.values())

    def add(self, key_a, xy_a: np.ndarray, key_b, xy_b: np.ndarray, idx: np.ndarray, spare: bool = False
            ) -> None:
        """Keep a pair's matches (``spare``: among the spare ones, see :attr:`spare`)."""
        self.keypoints.setdefault(key_a, np.asarray(xy_a, np.float32))
        self.keypoints.setdefault(key_b, np.asarray(xy_b, np.float32))
        (self.spare if spare else self.pairs)[(key_a, key_b)] = np.asarray(idx, np.int32)

    def join_gaps(self, frame_index: list[int]) -> int:
        """Where no pair joins two consecutive keyframes of ``frame_index``, the spare pairs between them
        become pairs.  Returns how many did."""
        joined = {frozenset((a[1], b[1])) for a, b in self.pairs}
        used = 0
        for f, g in zip(frame_index[:-1], frame_index[1:]):
            if frozenset((f, g)) in joined:
                continue
            for (ka, kb), idx in list(self.spare.items()):
                if {ka[1], kb[1]} == {f, g} and len(idx):
                    self.pairs[(ka, kb)] = self.spare.pop((ka, kb))
                    used += 1
        return used

    def tracks(self, views: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Tracks over the frames in ``views`` (frame index -> view number).

        Returns ``(obs O×3 int64 rows (track, view, row into xy), xy O×2)``: connected components over the
        pairs of placed frames.  Where a track holds two keypoints of one view (a wrong match somewhere
        along it), that view's observations are dropped and the rest of the track is kept; tracks left
        with fewer than two observations are dropped."""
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
        # drop the observations of a view that holds two keypoints of one track, then tracks with < 2 left
        pair_key = tid * (view.max() + 1) + view
        _, inv, c = np.unique(pair_key, return_inverse=True, return_counts=True)
        keep, remap = tracks_seen_twice(tid, c[inv] == 1, int(tid.max()) + 1)
        return np.c_[remap[tid[keep]], view[keep], np.arange(int(keep.sum()))], xy[keep]

    def forget_before(self, frame_index: int) -> None:
        """Drop everything of frames before ``frame_index`` (memory bound for long sequences)."""
        self.pairs = {k: v for k, v in self.pairs.items() if k[0][1] >= frame_index and k[1][1] >= frame_index}
        self.spare = {k: v for k, v in self.spare.items() if k[0][1] >= frame_index and k[1][1] >= frame_index}
        self.keypoints = {k: v for k, v in self.keypoints.items() if k[1] >= frame_index}
        self.images = {k: v for k, v in self.images.items() if k >= frame_index}
        self.reserves = {k: v for k, v in self.reserves.items() if k >= frame_index}
        self.depths = {k: v for k, v in self.depths.items() if k >= frame_index}
        self.features = {k: v for k, v in self.features.items() if k[1] >= frame_index}


def tracks_seen_twice(track: np.ndarray, keep: np.ndarray, n_tracks: int) -> tuple[np.ndarray, np.ndarray]:
    """The observations ``keep`` (a mask over ``track``, their track ids < ``n_tracks``) of the tracks that
    keep two or more of them, and those tracks' new ids (0, 1, ... in track order; -1 for the others)."""
    n_left = np.bincount(track[keep], minlength=n_tracks)
    good = n_left >= 2
    remap = np.full(n_tracks, -1, np.int64)
    remap[good] = np.arange(int(good.sum()))
    return keep & good[track], remap


def robust_cost(residual_px: np.ndarray, loss: str, scale_px: float) -> float:
    """Ceres's robust cost of reprojection errors ``residual_px`` (pixels): ``trivial`` (least squares),
    ``huber`` or ``cauchy`` with scale ``scale_px``, summed over the observations (half of Ceres's sum of
    ρ(s), s the squared error, constant factors aside)."""
    s = np.square(residual_px, dtype=np.float64)
    c2 = float(scale_px) ** 2
    if loss == "cauchy":
        rho = c2 * np.log1p(s / c2)
    elif loss == "huber":
        rho = np.where(s <= c2, s, 2.0 * np.sqrt(c2 * s) - c2)
    else:
        rho = s
    return float(np.sum(rho))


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


def _group_median(values: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """Median of ``values`` (M×C) within each of ``n_groups`` groups (``group`` M ints); NaN for empty groups."""
    out = np.full((n_groups, values.shape[1]), np.nan)
    counts = np.bincount(group, minlength=n_groups)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    has = counts > 0
    lo, hi = (starts + (counts - 1) // 2)[has], (starts + counts // 2)[has]
    for c in range(values.shape[1]):
        v = values[np.lexsort((values[:, c], group)), c]
        out[has, c] = 0.5 * (v[lo] + v[hi])
    return out


def depth_outliers(K: np.ndarray, cam_from_world: np.ndarray, track: np.ndarray, view: np.ndarray,
                   xy: np.ndarray, depths: list, gate_px: float, min_view_obs: int = 20) -> np.ndarray:
    """Observations that the keyframes' own dense depth contradicts: a boolean mask over the observations.

    Each observation with a valid depth (``depths[view]``: ``(H×W depth, (image width, image height))``,
    the depth at any resolution of the image, 0 = invalid; or None) is back-projected into the world.
    The depth maps come at their windows' scales, so each view's is first scaled to its tracks (median
    ratio of the tracks' chained-pose DLT depth to the map's, over at least ``min_view_obs``
    observations, else the view's depth is not used).  Each track's point is the median of its
    observations' back-projections, and an observation is an outlier when that point reprojects more
    than ``gate_px`` from it.  What it finds: matches that fit the epipolar geometry of their pair (so
    the essential-matrix and reprojection gates keep them) but lie at the wrong depth along the line,
    and observations where a track drifted off its point."""
    n_tracks = int(track.max()) + 1 if len(track) else 0
    d = np.zeros(len(xy))
    Kinv = np.linalg.inv(K)
    for v, entry in enumerate(depths):
        m = view == v
        if entry is None or not m.any():
            continue
        D, (W_img, H_img) = entry
        h, w = D.shape
        u = np.floor((xy[m, 0] + 0.5) * w / W_img).astype(int)
        r = np.floor((xy[m, 1] + 0.5) * h / H_img).astype(int)
        inside = (u >= 0) & (u < w) & (r >= 0) & (r < h)
        d[np.nonzero(m)[0][inside]] = D[r[inside], u[inside]]
    X = triangulate_tracks(K, cam_from_world, track, view, xy, n_tracks)
    _, z = project_observations(K, cam_from_world, X, view, track)
    ok = (d > 0) & np.isfinite(z) & (z > 0)
    scale = np.full(len(depths), np.nan)
    for v in range(len(depths)):
        m = ok & (view == v)
        if m.sum() >= min_view_obs:
            scale[v] = np.median(z[m] / d[m])
    ok &= np.isfinite(scale[view])
    if not ok.any():
        return np.zeros(len(xy), bool)
    rows = np.nonzero(ok)[0]
    rays = np.c_[xy[rows], np.ones(len(rows))] @ Kinv.T * (d[rows] * scale[view[rows]])[:, None]
    R, t = cam_from_world[view[rows], :3, :3], cam_from_world[view[rows], :3, 3]
    Xw = np.einsum("nji,nj->ni", R, rays - t)            # world = Rᵀ (x_cam - t)
    P = _group_median(Xw, track[rows], n_tracks)
    uv, zp = project_observations(K, cam_from_world, P, view, track)
    err = np.linalg.norm(uv - xy, axis=1)
    return np.isfinite(P[track, 0]) & ~((err <= gate_px) & (zp > 0))


def in_front(K: np.ndarray, cam_b_from_a: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Which matches (N×2 pixels in a and b) triangulate (DLT) in front of both cameras under
    ``cam_b_from_a``."""
    Pa = K @ np.eye(3, 4)
    Pb = K @ cam_b_from_a[:3, :]
    X = triangulate_dlt(Pa, Pb, xa, xb)
    za = X[:, 2]
    zb = X @ cam_b_from_a[2, :3] + cam_b_from_a[2, 3]
    return np.isfinite(za) & (za > 0) & (zb > 0)


def project_observations(K: np.ndarray, cam_from_world: np.ndarray, X: np.ndarray, view: np.ndarray,
                         track: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and depth of points ``X[track]`` in views ``view`` (one row per observation)."""
    pc = np.einsum("nij,nj->ni", cam_from_world[view, :3, :3], X[track]) + cam_from_world[view, :3, 3]
    return project(pc, K)


def covisibility(K: np.ndarray, cam_from_world: np.ndarray, X: np.ndarray, track: np.ndarray, view: np.ndarray,
                 image_size: tuple[int, int]) -> np.ndarray:
    """V×V matrix: the share of view a's triangulated points (``X[track]`` of its observations) that
    project inside view b's image, in front of it (occlusion ignored).  NaN points do not count."""
    V = len(cam_from_world)
    w, h = image_size
    out = np.zeros((V, V))
    # every view's camera coordinates of a view's points in one product (4 × 3V), and the image test
    # without the division: 0 <= fx·x/z + cx < w is 0 <= fx·x + cx·z < w·z in front of the camera
    # (a 100-keyframe dump of 78k observations: 2.02 -> 0.13 s, the same matrix)
    M = cam_from_world[:, :3, :].reshape(3 * V, 4).T
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    order = np.argsort(view, kind="stable")
    bounds = np.searchsorted(view[order], np.arange(V + 1))
    for a in range(V):
        P = X[track[order[bounds[a]:bounds[a + 1]]]]
        P = P[np.all(np.isfinite(P), axis=1)]
        if not len(P):
            continue
        pc = (P @ M[:3] + M[3]).reshape(len(P), V, 3)
        x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
        u, v = fx * x + cx * z, fy * y + cy * z
        inside = (z > 0) & (u >= 0) & (u < w * z) & (v >= 0) & (v < h * z)
        out[a] = inside.mean(axis=0)
    return out


def epipolar_band_pairs(lines: np.ndarray, xb: np.ndarray, gate_px: float, desc_a: np.ndarray | None = None,
                        desc_b: np.ndarray | None = None, *, lines_per_group: int = 32):
    """All ``(i, j)`` with ``|lines[i] · (xb[j], 1)| < gate_px``: keypoint j of b within ``gate_px`` of
    epipolar line i (``lines`` N×3, normals of unit length, all through one epipole), without testing
    all N×M pairs.

    The lines are sorted by the angle of their normal (oriented into [0, π)) and cut into groups of
    ``lines_per_group``; every line of a group lies in the wedge between the group's first and last
    line (the points where their signed distances differ in sign; for parallel lines, the strip), so
    a point within ``gate_px`` of one of them is in that wedge or within ``gate_px`` of its two
    bounding lines.  Only those points are tested against the group's lines.  ~2·N/group·M + the
    candidates' tests instead of N·M (2048×2048 SIFT keypoints: ~6x less CPU).

    Returns ``(i, j, d)``: int64 index arrays and, when descriptors ``desc_a`` (N×D) and ``desc_b``
    (M×D) are given, the L2 descriptor distance of each pair (from one small matrix product per
    group), else None."""
    L = np.asarray(lines, np.float64)
    flip = (L[:, 1] < 0) | ((L[:, 1] == 0) & (L[:, 0] < 0))
    L = np.where(flip[:, None], -L, L)
    order = np.argsort(np.arctan2(L[:, 1], L[:, 0]), kind="stable")
    Xb = np.c_[xb, np.ones(len(xb))]
    n = len(order)
    starts = np.arange(0, n, lines_per_group)
    ends = np.minimum(starts + lines_per_group, n) - 1
    d_first = L[order[starts]] @ Xb.T                       # G×M signed distances to the bounding lines
    d_last = L[order[ends]] @ Xb.T
    slack = gate_px * (1.0 + 1e-6) + 1e-9
    near = (d_first * d_last <= 0) | (np.abs(d_first) < slack) | (np.abs(d_last) < slack)
    with_desc = desc_a is not None and desc_b is not None
    if with_desc:
        A = np.asarray(desc_a, np.float32)
        B = np.asarray(desc_b, np.float32)
        na, nb = np.einsum("ij,ij->i", A, A), np.einsum("ij,ij->i", B, B)
    out_i, out_j, out_d = [], [], []
    for g, (s0, e0) in enumerate(zip(starts, ends)):
        jj = np.nonzero(near[g])[0]
        if not len(jj):
            continue
        ii = order[s0:e0 + 1]
        hit_i, hit_j = np.nonzero(np.abs(L[ii] @ Xb[jj].T) < gate_px)
        out_i.append(ii[hit_i])
        out_j.append(jj[hit_j])
        if with_desc and len(hit_i):
            dot = A[ii] @ B[jj].T
            out_d.append(na[ii[hit_i]] + nb[jj[hit_j]] - 2.0 * dot[hit_i, hit_j])
    if not out_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), (np.zeros(0) if with_desc else None)
    i, j = np.concatenate(out_i).astype(np.int64), np.concatenate(out_j).astype(np.int64)
    d = np.sqrt(np.maximum(np.concatenate(out_d), 0.0)) if with_desc and out_d else \
        (np.zeros(0) if with_desc else None)
    return i, j, d


def guided_match(xa: np.ndarray, desc_a: np.ndarray, xb: np.ndarray, desc_b: np.ndarray, K: np.ndarray,
                 cam_b_from_a: np.ndarray, *, gate_px: float = 3.0, ratio: float = 0.8) -> np.ndarray:
    """Epipolar-guided descriptor matching: for each keypoint of a, the nearest descriptor (L2) among b's
    keypoints within ``gate_px`` of its epipolar line under ``cam_b_from_a``, kept when it passes Lowe's
    ratio test against the second nearest in that band, or, when it is alone in the band, against the
    second nearest in the whole image (a lone candidate is not evidence by itself), and when the match
    is mutual (a's keypoint is also the nearest of b's among its band candidates).  Restricting the
    candidates to the band recovers matches that the unguided ratio test loses to repeated texture
    elsewhere in the image.  The band's candidates come from :func:`epipolar_band_pairs`.  Returns M×2
    int64 index pairs."""
    if len(xa) < 2 or len(xb) < 2:
        return np.zeros((0, 2), np.int64)
    t = cam_b_from_a[:3, 3]
    F = fundamental_matrix(cam_b_from_a[:3, :3], t / (np.linalg.norm(t) + 1e-300), K)
    lines = np.c_[xa, np.ones(len(xa))] @ F.T                                     # epipolar lines in b
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True) + 1e-12
    # the band's candidates (~1 % of all pairs) and their descriptor distances
    i, j, d = epipolar_band_pairs(lines, xb, gate_px, desc_a, desc_b)
    if not len(i):
        return np.zeros((0, 2), np.int64)
    A = np.asarray(desc_a, np.float32)
    B = np.asarray(desc_b, np.float32)
    # epipolar_band_pairs yields each keypoint of a's candidates as one contiguous run (a keypoint's line
    # is in one group, whose hits come row by row): the nearest and second nearest per run by two
    # reduceats, no sort of the ~10^5 candidates of a wide (loop) gate
    best = np.nonzero(np.r_[True, i[1:] != i[:-1]])[0]
    n_cand = np.diff(np.r_[best, len(i)])
    d_min = np.minimum.reduceat(d, best)
    run = np.repeat(np.arange(len(best)), n_cand)
    at_min = np.nonzero(d == d_min[run])[0]
    first_min = at_min[np.r_[True, run[at_min][1:] != run[at_min][:-1]]]   # first nearest of each run
    d_rest = d.copy()
    d_rest[first_min] = np.inf
    second = np.where(n_cand > 1, np.minimum.reduceat(d_rest, best), np.inf)
    by_a = np.argsort(i[first_min], kind="stable")       # the matches in a's keypoint order
    best, n_cand, second = first_min[by_a], n_cand[by_a], second[by_a]
    # mutual: the best keypoint of a for each keypoint of b among its band candidates (ties: lowest index)
    # in d's own dtype: ufunc.at has no fast path for a cast (float32 into float64: 40x slower, ~40 % of a
    # 3500-keypoint pair's matching)
    d_of_b = np.full(len(xb), np.inf, d.dtype)
    np.minimum.at(d_of_b, j, d)
    tie = d == d_of_b[j]
    best_a_of_b = np.full(len(xb), np.iinfo(np.int64).max, np.int64)
    np.minimum.at(best_a_of_b, j[tie], i[tie])
    rows, cols = i[best], j[best]
    ok = best_a_of_b[cols] == rows
    lone = (n_cand == 1) & ok
    if lone.any():   # against the whole image's second nearest (only where the rest already holds)
        ia = rows[lone]
        R = A[ia] @ B.T
        R *= -2.0
        R += (B * B).sum(1)[None, :]
        d2 = np.partition(R, 1, axis=1)[:, 1] + (A[ia] * A[ia]).sum(1)
        second[lone] = np.sqrt(np.maximum(d2, 0.0))
    ok &= d[best] < ratio * second
    return np.c_[rows[ok], cols[ok]].astype(np.int64)


#: how far (px) from the chained epipolar line :func:`match_more_pairs` looks for a near pair's match
EPIPOLAR_GATE_PX = 3.0
#: :func:`match_more_pairs` matches every two keyframes at most this far apart in the segment (near pairs)
NEAR_GAP = 4
#: the smallest loss scale (px) :func:`global_bundle_adjust` takes from its first pass's residuals
MIN_LOSS_SCALE_PX = 0.1
#: observations per keyframe (on average) that :func:`global_bundle_adjust` estimates the focal length on
FOCAL_OBS_PER_VIEW = 300


def epipolar_shift_px(K: np.ndarray, before: np.ndarray, after: np.ndarray, max_gap: int = NEAR_GAP) -> float:
    """How far the epipolar lines that guided matching used can have moved between two sets of
    ``world_from_cam`` poses: the largest change of the relative rotation of two keyframes at most
    ``max_gap`` apart, as the focal length (px) times its angle."""
    n, worst = len(before), 0.0
    for p in range(n):
        for q in range(p + 1, min(n, p + max_gap + 1)):
            r0 = before[q][:3, :3].T @ before[p][:3, :3]
            r1 = after[q][:3, :3].T @ after[p][:3, :3]
            worst = max(worst, rotation_angle_deg(r0.T @ r1))
    return float(np.radians(worst) * max(K[0, 0], K[1, 1]))


def match_more_pairs(K: np.ndarray, world_from_cam: np.ndarray, frame_index: list[int], matches: MatchStore, *,
                     max_gap: int = NEAR_GAP, loop_pairs: int = 2, min_covisible: float = 0.5, ransac_px: float = 1.0,
                     epipolar_gate_px: float = EPIPOLAR_GATE_PX, ratio: float = 0.8, max_rotation_diff_deg: float = 3.0,
                     min_inliers: int = 40, min_front: float = 0.5, threads: int = 1) -> dict:
    """Match keyframes of a segment that never shared a window, so the global adjustment sees longer tracks.

    Pairs: every two keyframes at most ``max_gap`` apart in the segment's order, matched first; then, for
    each keyframe, up to ``loop_pairs`` farther ones whose view overlaps it (:func:`covisibility`, under
    the chained poses, of the tracks of all near pairs, those just matched included: a feature set the
    windows never matched has no tracks before).  Each pair not matched yet is matched
    for every feature set both frames have (a window's matcher, its retry matcher) by
    :func:`guided_match` within ``epipolar_gate_px`` of the chained epipolar geometry (four times wider
    for a loop candidate, whose chain may have drifted); the matches are kept when an essential matrix
    on them (USAC, ``ransac_px``) agrees with the chained relative rotation within
    ``max_rotation_diff_deg`` (so a wrong loop candidate adds nothing), as its inliers, if there are
    at least ``min_inliers``, and when at least ``min_front`` of them triangulate in front of both cameras
    under the chained poses (a pair of frames that do not overlap matches along the epipolar lines all the
    same, and most of those matches land behind a camera).
    Only the images and the chain decide; no ground truth.  ``threads`` > 1 matches the pairs in a
    thread pool, with the same result.
    Returns counts (pairs tried, added, rejected by reason), CPU seconds and wall-clock seconds."""
    t0, t_wall = time.process_time(), time.perf_counter()
    try:    # small matrix products: OpenBLAS's second thread only adds CPU (as in the geometry stage)
        from threadpoolctl import threadpool_limits
        limits = threadpool_limits(limits=1, user_api="blas")
    except ImportError:   # pinned in requirements.txt; without it NumPy keeps its threads
        limits = None
    try:
        stats = _match_more_pairs(K, world_from_cam, frame_index, matches, max_gap=max_gap, loop_pairs=loop_pairs,
                                  min_covisible=min_covisible, ransac_px=ransac_px,
                                  epipolar_gate_px=epipolar_gate_px, ratio=ratio,
                                  max_rotation_diff_deg=max_rotation_diff_deg, min_inliers=min_inliers,
                                  min_front=min_front, threads=threads)
    finally:
        if limits is not None:
            limits.restore_original_limits()
    stats["seconds_cpu"] = time.process_time() - t0
    stats["seconds"] = time.perf_counter() - t_wall
    log.info("global BA: %d more pairs matched (%d tried, %d loop candidates)", stats["pairs_added"],
             stats["pairs_tried"], stats["loop_candidates"])
    return stats


def _match_more_pairs(K, world_from_cam, frame_index, matches, *, max_gap, loop_pairs, min_covisible, ransac_px,
                      epipolar_gate_px, ratio, max_rotation_diff_deg, min_inliers, min_front, threads) -> dict:
    N = len(frame_index)
    pos = {int(f): i for i, f in enumerate(frame_index)}
    by_frame: dict[int, dict] = {}
    for key in matches.features:
        if key[1] in pos:
            by_frame.setdefault(pos[key[1]], {})[key[0]] = key
    cfw = np.stack([np.linalg.inv(T) for T in world_from_cam])
    stats = {"pairs_tried": 0, "pairs_added": 0, "loop_candidates": 0, "rejected_few_matches": 0,
             "rejected_rotation": 0, "rejected_few_inliers": 0, "rejected_behind": 0}
    near = [(p, q) for p in range(N) for q in range(p + 1, min(N, p + max_gap + 1))]
    kw = dict(ratio=ratio, ransac_px=ransac_px, max_rotation_diff_deg=max_rotation_diff_deg, min_inliers=min_inliers,
              min_front=min_front, threads=threads)
    _match_pairs(near, K, cfw, world_from_cam, by_frame, matches, stats, gate_px=epipolar_gate_px, **kw)
    # two consecutive keyframes no pair joins (too few keypoints for guided matching, e.g. motion blur)
    # would split the adjustment in two, the second part free to move: their window's matches join them
    stats["spare_pairs"] = matches.join_gaps([int(f) for f in frame_index])
    stats["pairs_added"] += stats["spare_pairs"]
    if loop_pairs <= 0 or N <= max_gap + 1:
        return stats
    # loop candidates from the tracks of every near pair, those just matched included
    obs, xy = matches.tracks(pos)
    if not len(obs):
        return stats
    X = triangulate_tracks(K, cfw, obs[:, 0], obs[:, 1], xy, int(obs[:, 0].max()) + 1)
    size = next(iter(matches.features.values())).image_size
    cov = covisibility(K, cfw, X, obs[:, 0], obs[:, 1], size)
    cov = np.minimum(cov, cov.T)
    loops: set = set()
    for p in range(N):
        far = [q for q in range(N) if abs(q - p) > max_gap and cov[p, q] >= min_covisible]
        loops.update((min(p, q), max(p, q)) for q in sorted(far, key=lambda q: -cov[p, q])[:loop_pairs])
    stats["loop_candidates"] = len(loops)
    # four times the epipolar gate: the chain between the two frames of a loop may have drifted
    _match_pairs(sorted(loops), K, cfw, world_from_cam, by_frame, matches, stats, gate_px=4.0 * epipolar_gate_px,
                 **kw)
    return stats


def _match_pairs(pairs, K, cfw, world_from_cam, by_frame, matches, stats, *, gate_px, ratio, ransac_px,
                 max_rotation_diff_deg, min_inliers, min_front, threads) -> None:
    """Keyframes p and q (positions in the segment) of each of ``pairs`` on every feature set both have,
    unless matched.  The pairs are independent: with ``threads`` > 1 they are matched in a thread pool
    (NumPy's larger operations and OpenCV's essential matrix release the GIL), and their matches are
    kept in the order of ``pairs``, so the store is the same as matching them one by one."""
    jobs = []
    for p, q in pairs:
        for name in sorted(set(by_frame.get(p, {})) & set(by_frame.get(q, {}))):
            ka, kb = by_frame[p][name], by_frame[q][name]
            if (ka, kb) not in matches.pairs and (kb, ka) not in matches.pairs:
                jobs.append((ka, kb, cfw[q] @ world_from_cam[p]))

    def one(job):
        ka, kb, chain_b_from_a = job
        return _pair_inliers(matches.features[ka], matches.features[kb], K, chain_b_from_a, gate_px=gate_px,
                             ratio=ratio, ransac_px=ransac_px, max_rotation_diff_deg=max_rotation_diff_deg,
                             min_inliers=min_inliers, min_front=min_front)

    if threads > 1 and len(jobs) > 1:
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="gasmap-pairs") as pool:
            results = list(pool.map(one, jobs))
    else:
        results = [one(job) for job in jobs]
    for (ka, kb, _), (idx, why) in zip(jobs, results):
        stats["pairs_tried"] += 1
        if idx is None:
            stats[why] += 1
            continue
        matches.add(ka, matches.features[ka].xy, kb, matches.features[kb].xy, idx)
        stats["pairs_added"] += 1


def _pair_inliers(fa, fb, K, chain_b_from_a, *, gate_px, ratio, ransac_px, max_rotation_diff_deg, min_inliers,
                  min_front) -> tuple[np.ndarray | None, str]:
    """One pair's guided matches that pass the checks of :func:`match_more_pairs`, as ``(idx, "")``, or
    ``(None, the stats key of why not)``."""
    import cv2

    idx = guided_match(fa.xy, fa.desc, fb.xy, fb.desc, K, chain_b_from_a, gate_px=gate_px, ratio=ratio)
    if len(idx) < min_inliers:
        return None, "rejected_few_matches"
    xa, xb = fa.xy[idx[:, 0]].astype(np.float64), fb.xy[idx[:, 1]].astype(np.float64)
    # USAC rather than plain RANSAC: these inliers go straight into the global BA, and USAC locally
    # optimises the winning sample's E before taking them, so they depend less on which minimal
    # sample won (measured in bench_mono, see the commit that made it the default)
    E, mask = cv2.findEssentialMat(xa, xb, K, method=cv2.USAC_DEFAULT, prob=0.999, threshold=ransac_px,
                                   maxIters=1000)
    if E is None or E.shape[0] < 3 or E.shape[1] != 3 or mask is None:
        return None, "rejected_few_inliers"
    R1, R2, _ = cv2.decomposeEssentialMat(E[:3])      # several solutions come stacked: the first
    if min(rotation_angle_deg(R.T @ chain_b_from_a[:3, :3]) for R in (R1, R2)) > max_rotation_diff_deg:
        return None, "rejected_rotation"
    inl = mask.ravel().astype(bool)
    if int(inl.sum()) < min_inliers:
        return None, "rejected_few_inliers"
    # guided matches lie on the chain's epipolar lines by construction, so the E check cannot tell a
    # pair of frames that do not overlap (its matches slide along the lines: repeated texture) from
    # one that does; their triangulation under the chain can: most of such matches land behind a
    # camera.  The pair goes as a whole: dropping only the matches behind (and keeping the wrong ones
    # that happen to land in front) changed handheld seed 5 from 1.45 to 1.91 cm
    if in_front(K, chain_b_from_a, xa[inl], xb[inl]).mean() < min_front:
        return None, "rejected_behind"
    return idx[inl], ""


@dataclass
class GlobalBAResult:
    world_from_cam: np.ndarray | None   # N×4×4, refined; None when rejected (the chain is kept)
    depth_scale: np.ndarray | None      # N, factor for each keyframe's stored depth (1 = unchanged)
    stats: dict                         # diagnostics; ``accepted``, and ``rejected`` (why) when not
    # M×4 rows (view, point, u, v) the last pass adjusted, views numbered as ``frame_index``, points 0..P-1
    # (bench/bench_mono.py scores them against GT depth); None when rejected
    observations: np.ndarray | None = None
    # the Cauchy scales of the passes (first, second; the second adjusted ``observations``)
    loss_scales_px: tuple[float, float] | None = None


def global_bundle_adjust(K: np.ndarray, world_from_cam: np.ndarray, frame_index: list[int], matches: MatchStore,
                         *, max_reproj_px: float = 4.0, min_angle_deg: float = 1.0, loss_scale_px: float = 1.0,
                         max_iterations: int = 50, min_track_views: int = 2, max_points_per_view: int = 400,
                         num_threads: int = -1, loss: str = "cauchy",
                         min_long_obs_per_view: int = 30, function_tolerance: float = 1e-6,
                         estimate_focal: bool = False, depth_check_px: float = 0.0,
                         refine_radius: int = 0, refine_drop_failed: bool = False,
                         loss_noise_factor: float = 0.0) -> GlobalBAResult | None:
    """Bundle-adjust ``world_from_cam`` (N×4×4 keyframes of one segment, world = the chain's) on the tracks
    of ``matches``.  Each view keeps its ``max_points_per_view`` longest tracks (0 = all) for the solver.
    Two passes: the first on the points seen >= 3 times when every keyframe has at least
    ``min_long_obs_per_view`` observations of them (else on all), the second on every observation
    within the inlier gate of the first's poses (two-view points triangulated again under them).
    ``loss_noise_factor`` > 0: the second pass's loss scale is this many times the median reprojection
    error of the first pass's observations (between :data:`MIN_LOSS_SCALE_PX` and ``loss_scale_px``), and
    the second pass runs whenever that is below ``loss_scale_px``; the chain and the result are then
    compared at that scale.
    Each pass stops when an iteration lowers the cost by less than ``function_tolerance`` (Ceres's own
    default, 1e-6; COLMAP's 0 runs all ``max_iterations``: synthetic 100 keyframes, 29k points, BA wall
    14.0 -> 6.3 s with ATE 0.1174 -> 0.1175 cm).
    ``depth_check_px`` > 0: first drop the observations that the keyframes' own dense depth
    (``matches.depths``) puts farther than this from their track's point (:func:`depth_outliers`).
    ``refine_radius`` > 0: the observations chosen for the solver are moved onto their track's anchor's
    scene point by aligning their (2·radius+1)² patches of ``matches.images`` under the chained poses
    (:func:`~gasmap.geometry.mono.refine.refine_track_keypoints`; the keyframes without a grey copy keep
    their keypoints), and their points triangulated again; with ``refine_drop_failed`` those that do not
    align are left out (and the tracks that keep fewer than two observations) instead of kept as detected.
    ``estimate_focal``: one more pass on the first pass's observations (every few tracks', about
    :data:`FOCAL_OBS_PER_VIEW` per keyframe) with the focal length free (one shared fx, fy at K's aspect
    ratio, principal point fixed); its value goes to
    ``stats["focal_estimate_px"]`` and nothing else (the poses come from the passes with K fixed).
    ``stats["passes"]``: each solver pass's name, observations, iterations and wall seconds.
    Returns None when there is too little to adjust (fewer than 3 keyframes or 50 tracks).  When the
    solver's result is unusable or does not lower the robust reprojection cost below the chained poses', the
    result has no poses (``world_from_cam`` None: keep the chain) but keeps its ``stats``, the focal
    estimate among them (a focal far off is one reason a fixed-K adjustment can fail)."""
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
    depth_dropped = 0
    if depth_check_px > 0 and matches.depths:
        bad = depth_outliers(K, cfw, track, view, xy, [matches.depths.get(int(f)) for f in frame_index],
                             depth_check_px)
        depth_dropped = int(bad.sum())
        keep, renum = tracks_seen_twice(track, ~bad, n_tracks)
        track, view, xy = renum[track[keep]], view[keep], xy[keep]
        if not len(track):
            return None
        n_tracks = int(track.max()) + 1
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
    if max_points_per_view and good_pt.sum() > max_points_per_view * N:
        # BA time grows with the points, pose accuracy hardly beyond a few hundred per view: each view
        # keeps its max_points_per_view longest tracks (ties by track number), the union is adjusted
        chosen = np.zeros(n_tracks, bool)
        rows = np.nonzero(ok_obs & good_pt[track])[0]
        order = rows[np.lexsort((track[rows], -n_good[track[rows]], view[rows]))]   # by view, longest first
        v_sorted = view[order]
        first = np.searchsorted(v_sorted, np.arange(N))
        rank = np.arange(len(order)) - first[v_sorted]
        chosen[track[order[rank < max_points_per_view]]] = True
        good_pt &= chosen
    keep = ok_obs & good_pt[track]
    remap = np.full(n_tracks, -1, np.int64)
    remap[good_pt] = np.arange(int(good_pt.sum()))
    track_k, view_k, xy_k = remap[track[keep]], view[keep], xy[keep]
    X_k = X[good_pt]
    refined = None
    if refine_radius > 0 and matches.images and len(X_k) >= 50:
        # only the observations the solver gets (at 100 keyframes a fraction of all tracks')
        ref = refine_track_keypoints([matches.images.get(int(f)) for f in frame_index], K, cfw, X_k, track_k,
                                     view_k, xy_k, radius=refine_radius)
        xy_k, refined = ref.xy, ref.stats
        if refine_drop_failed and ref.failed.any():
            # on handheld synthetic frames 34 % of these are more than 1 px off the GT-consistent position,
            # against 4.5 % of those that moved
            kept, renum = tracks_seen_twice(track_k, ~ref.failed, len(X_k))
            refined["dropped"] = int(len(track_k) - kept.sum())
            X_k = X_k[renum >= 0]
            track_k, view_k, xy_k = renum[track_k[kept]], view_k[kept], xy_k[kept]
        X_r = triangulate_tracks(K, cfw, track_k, view_k, xy_k, len(X_k))
        ok = np.all(np.isfinite(X_r), axis=1)
        X_k[ok] = X_r[ok]
    stats = {"tracks": int(n_tracks), "points": int(len(X_k)), "observations": int(len(track_k)),
             "keyframes": N, **({"depth_check_dropped": depth_dropped} if depth_check_px > 0 else {}),
             **({"refined_keypoints": refined} if refined is not None else {})}
    if len(X_k) < 50:
        log.info("global BA skipped: only %d well-triangulated tracks", len(X_k))
        return None
    stats["passes"] = []

    def solve(name, cfw, o, X, **kw):
        # the solver's passes, each with its observations, iterations and wall seconds in stats["passes"]
        t0 = time.perf_counter()
        r = colmap.bundle_adjust(K, cfw, o, X, loss=loss, max_iterations=max_iterations, num_threads=num_threads,
                                 function_tolerance=function_tolerance, **kw)
        stats["passes"].append({"pass": name, "observations": len(o), "iterations": r.stats.get("iterations"),
                                "seconds": time.perf_counter() - t0})
        return r

    observed = np.bincount(view_k, minlength=N)
    if (observed == 0).any():
        stats["views_without_points"] = int((observed == 0).sum())
    o = np.c_[view_k, track_k, xy_k].astype(np.float64)
    # A point seen twice fits any pose within its pair's epipolar gate, so a wrong two-view match cannot
    # show itself; a longer track can.  The first pass adjusts only points seen >= 3 times (when every
    # keyframe has enough of them); the two-view points are then triangulated again under those poses
    # and pass the same inlier gate as the rest before the second pass adjusts everything.
    n_obs_k = np.bincount(track_k, minlength=len(X_k))
    long_obs = n_obs_k[track_k] >= 3
    long_per_view = np.bincount(view_k[long_obs], minlength=N)
    two_view_later = bool(not long_obs.all() and long_per_view.min() >= min_long_obs_per_view
                          and len(np.unique(track_k[long_obs])) >= 50)
    first = long_obs if two_view_later else np.ones(len(o), bool)
    if estimate_focal:
        # COLMAP's PINHOLE refines fx and fy separately; the mean is the shared focal (their ratio stays K's)
        # on every step-th track only, about FOCAL_OBS_PER_VIEW observations per keyframe: one focal length
        # needs far fewer than the poses (on the BA's inputs of three synthetic scenes, within 0.1 % of the
        # estimate from all of them; the refit thresholds are 0.5-1.5 %), and this pass cost a third of the
        # global BA's solver time at 100 keyframes
        step = max(1, int(first.sum()) // (FOCAL_OBS_PER_VIEW * N))
        on = first & (track_k % step == 0)
        stats["focal_estimate_observations"] = int(on.sum())
        foc = solve("focal", cfw, o[on], X_k, refine_focal_length=True, loss_scale_px=loss_scale_px)
        if foc.stats["usable"] and np.isfinite(foc.K).all():
            scale = 0.5 * (foc.K[0, 0] / K[0, 0] + foc.K[1, 1] / K[1, 1])
            stats.update({"focal_estimate_px": float(K[0, 0] * scale), "focal_in_use_px": float(K[0, 0]),
                          "focal_estimate_rmse_px": float(foc.stats["final_rmse_px"])})
    res = solve("first", cfw, o[first], X_k, loss_scale_px=loss_scale_px)
    pts1, initial_rmse_px = res.points, res.stats["initial_rmse_px"]
    if two_view_later:
        two = n_obs_k == 2
        m2 = two[track_k]
        renum = np.full(len(X_k), -1, np.int64)
        renum[two] = np.arange(int(two.sum()))
        pts1 = pts1.copy()
        pts1[two] = triangulate_tracks(K, res.cam_from_world, renum[track_k[m2]], view_k[m2], xy_k[m2],
                                       int(two.sum()))
        pts1[~np.all(np.isfinite(pts1), axis=1)] = 0.0     # fails the gate below (not in front)
    # second pass without the gross outliers the first one exposed
    uv1, z1 = project_observations(K, res.cam_from_world, pts1, view_k, track_k)
    e1 = np.linalg.norm(uv1 - xy_k, axis=1)
    inl = (e1 < max(2.0, 2.5 * loss_scale_px)) & (z1 > 0)
    cnt = np.bincount(track_k[inl], minlength=len(X_k))
    inl &= cnt[track_k] >= 2
    stats["first_pass_long_tracks_only"] = bool(two_view_later)
    adjusted = first
    second_scale = loss_scale_px
    if loss_noise_factor > 0 and (inl & first).any():
        # the second pass's scale from the noise the first pass leaves: a fixed scale many times the noise
        # of refined keypoints lets their 1-3 px tail pull the poses (median residual after the first pass:
        # 0.035 px on clean synthetic frames, 0.18-0.20 handheld, 0.29-0.47 on SUN3D)
        second_scale = float(np.clip(loss_noise_factor * np.median(e1[inl & first]), MIN_LOSS_SCALE_PX,
                                     loss_scale_px))
    if inl.sum() >= 100 and (inl.mean() < 0.999 or two_view_later or second_scale < loss_scale_px):
        adjusted = inl
        res = solve("second", res.cam_from_world, o[inl], pts1, loss_scale_px=second_scale)
    else:
        second_scale = loss_scale_px
    stats["loss_scale_px"] = [float(loss_scale_px), second_scale]
    stats.update({"initial_rmse_px": initial_rmse_px, "final_rmse_px": res.stats["final_rmse_px"],
                  "inlier_ratio": float(inl.mean()), "termination": res.stats["termination"]})
    if not (res.stats["usable"] and np.all(np.isfinite(res.cam_from_world))):
        log.warning("global BA not usable (%s): chained poses kept", res.stats["termination"])
        return GlobalBAResult(None, None, {**stats, "accepted": False,
                                           "rejected": f"solver result not usable ({res.stats['termination']})"})
    # keep the chain unless the adjustment explains the same observations better (no other yardstick
    # exists without ground truth): the solver's own robust cost over the final inliers, chained poses with
    # their DLT points.  Not their RMSE: a few points the solver sent far off (a near-singular step; SUN3D
    # fragment-2 at stride 4, 3 of 3673 observations at up to 2900 px, the median 0.67 -> 0.45 px) make
    # it 54 px and would keep a chain 3 times worse than the adjustment.
    uv0, _ = project_observations(K, cfw, X_k, view_k, track_k)
    uv1, _ = project_observations(K, res.cam_from_world, res.points, view_k, track_k)
    e0 = np.linalg.norm((uv0 - xy_k)[inl], axis=1)
    e1 = np.linalg.norm((uv1 - xy_k)[inl], axis=1)
    e0, e1 = np.where(np.isfinite(e0), e0, 1e6), np.where(np.isfinite(e1), e1, 1e6)
    chain_cost, final_cost = robust_cost(e0, loss, second_scale), robust_cost(e1, loss, second_scale)
    stats.update({"chain_inlier_rmse_px": float(np.sqrt(np.mean(e0 ** 2))),
                  "final_inlier_rmse_px": float(np.sqrt(np.mean(e1 ** 2))),
                  "chain_inlier_median_px": float(np.median(e0)), "final_inlier_median_px": float(np.median(e1)),
                  "chain_robust_cost": chain_cost, "final_robust_cost": final_cost})
    if not final_cost < chain_cost:
        log.warning("global BA did not lower the robust reprojection cost (%.1f -> %.1f; median %.3f -> %.3f "
                    "px): chained poses kept", chain_cost, final_cost, stats["chain_inlier_median_px"],
                    stats["final_inlier_median_px"])
        return GlobalBAResult(None, None, {**stats, "accepted": False,
                                           "rejected": "did not lower the robust reprojection cost"})
    stats["accepted"] = True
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
    return GlobalBAResult(wfc, scale, stats, o[adjusted], (float(loss_scale_px), second_scale))
