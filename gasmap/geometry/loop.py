"""Loop closure and global pose-graph optimisation over the keyframes.

Pose graph (Open3D :class:`~open3d.pipelines.registration.PoseGraph`):

- **nodes**: one per keyframe, ``pose = world_from_cam`` (the front end's estimate);
- **odometry edges**: the front end's relative poses between keyframes of one window
  (``transformation = cam_target_from_cam_source``, Open3D's convention: source points mapped into the
  target frame), ``uncertain = False``; consecutive segments are joined by a weak uncertain edge so the
  graph stays connected without trusting the (unknown) segment jump;
- **loop edges** (``uncertain = True``, prunable by the line process of Choi et al. 2015):
  candidates are keyframes at least ``loop.min_gap`` keyframes apart whose global appearance descriptors
  are similar (cosine >= ``loop.min_similarity``) or whose current camera centres are within
  ``loop.radius_m``, and — within one segment, where the poses are comparable — whose image would see
  at least ``loop.min_view_overlap`` of the new keyframe's depth (a frustum test with the current poses:
  nearby cameras looking elsewhere share nothing); the most similar ``loop.max_candidates`` per keyframe
  are verified geometrically:
  ORB matches (Lowe ratio test) lifted to 3D with the keyframes' depth, RANSAC on the 3D-3D
  correspondences (:func:`rigid_ransac`, deterministic, >= ``loop.min_inliers``), then
  dense refinement with the front end's RGB-D odometry (hybrid photometric + geometric, initialised by
  RANSAC; it must stay within a few RANSAC thresholds of the RANSAC pose) and a geometric ICP-fitness check
  of the two depth maps at the refined pose (``evaluate_registration`` >= ``loop.icp_min_fitness``).  We
  refine densely rather than by point-to-plane ICP because on SUN3D geometric ICP disagrees with the GT by
  more than the odometry does (walls and floor leave it degenerate).  Information matrices of both loop and
  odometry edges come from the same estimator (``compute_odometry_information_matrix``), so the two kinds
  of edges are weighted consistently.
- **optimisation**: ``global_optimization`` with ``GlobalOptimizationLevenbergMarquardt``, convergence
  criteria defaults, ``edge_prune_threshold`` / ``preference_loop_closure`` from the config, reference node
  0 (the world frame stays the first keyframe's camera).  The line-process weight of a loop edge is
  ``preference · line_process_distance² · mean loop information[5, 5]`` against its residual
  ``eᵀ Λ e``: with ``loop.line_process_distance_m = 0.3`` a verified loop correcting a few degrees / several
  cm of drift is kept, a geometrically inconsistent one (metres) is pruned.

The global descriptor is a 32×24 grey thumbnail, mean-removed and L2-normalised (cosine = normalised cross
correlation).  It is cheap (768 floats per keyframe, kept in memory) and recognises revisits from a similar
viewpoint, which is what an indoor scan produces; it is not viewpoint-invariant (a bag of words would be;
none ships with the pinned packages and vocabularies would need downloading).
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gasmap.core.camera import backproject, lift_keypoints
from gasmap.core.transforms import invert, rotation_angle_deg, transform_points
from gasmap.io import read_keyframe

log = logging.getLogger(__name__)


def global_descriptor(color: np.ndarray) -> np.ndarray:
    """768-d appearance descriptor of an RGB image (see the module docstring)."""
    import cv2
    g = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    small = cv2.resize(g, (32, 24), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    small -= small.mean()
    n = float(np.linalg.norm(small))
    return small / n if n > 1e-6 else small


@dataclass
class LoopEdge:
    source: int          # older keyframe id
    target: int          # newer keyframe id
    target_from_source: np.ndarray
    information: np.ndarray
    inliers: int
    fitness: float
    similarity: float


def _orb(color: np.ndarray, n: int):
    import cv2
    g = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    orb = cv2.ORB_create(nfeatures=n)
    kps, des = orb.detectAndCompute(g, None)
    return kps, des


def _lift(kps, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3D points (camera frame) of keypoints with valid depth; returns (points M×3, keypoint index M)."""
    pts = lift_keypoints(np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2), depth, K)
    ok = np.isfinite(pts[:, 2])
    return pts[ok], np.flatnonzero(ok)


def _cloud(depth, K, voxel):
    import open3d as o3d
    pts, _ = backproject(depth, K, stride=2)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    pcd = pcd.voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    return pcd


def rigid_ransac(src: np.ndarray, dst: np.ndarray, threshold: float, seed: int = 0, max_iterations: int = 10000,
                 confidence: float = 0.999, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Rigid ``dst ≈ R·src + t`` from putative 3D-3D correspondences by RANSAC on minimal 3-point samples.

    Hypotheses are drawn and scored in batches (batched Kabsch via one SVD of B 3×3 matrices, inliers of
    all B at once); the best (most inliers, then the lower inlier residual) is refitted on its inliers
    (Umeyama, no scale).  Stops when ``confidence`` says an all-inlier sample has been drawn or after
    ``max_iterations`` hypotheses.  Deterministic for a ``seed`` and independent of thread counts (Open3D's
    ``registration_ransac_based_on_correspondence`` is neither across OpenMP thread counts, which made
    loop verification depend on the machine).  Returns ``(T 4×4, inlier mask)``."""
    from gasmap.core.transforms import umeyama
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = len(src)
    T = np.eye(4)
    if n < 3:
        return T, np.zeros(n, bool)
    rng = np.random.default_rng(seed)
    thr2 = float(threshold) ** 2
    best = (-1, np.inf, None, None)   # (inliers, residual, R, t)
    needed, drawn = max_iterations, 0
    while drawn < min(needed, max_iterations):
        idx = rng.integers(0, n, size=(batch, 3))
        ok = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
        drawn += batch
        a, b = src[idx[ok]], dst[idx[ok]]                          # B×3×3
        # a sample must be congruent (pairwise distances preserved within the threshold) and not collinear
        da = np.linalg.norm(a[:, [0, 0, 1]] - a[:, [1, 2, 2]], axis=2)
        db = np.linalg.norm(b[:, [0, 0, 1]] - b[:, [1, 2, 2]], axis=2)
        area = np.linalg.norm(np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]), axis=1)
        good = (np.abs(da - db) < threshold).all(1) & (area > 1e-6)
        a, b = a[good], b[good]
        if not len(a):
            continue
        ca, cb = a.mean(1, keepdims=True), b.mean(1, keepdims=True)
        H = np.einsum("bki,bkj->bij", b - cb, a - ca)
        U, _, Vt = np.linalg.svd(H)
        d = np.sign(np.linalg.det(U @ Vt))
        U[:, :, 2] *= d[:, None]
        R = U @ Vt                                                   # B×3×3, det +1
        t = cb[:, 0] - np.einsum("bij,bj->bi", R, ca[:, 0])
        r2 = ((np.einsum("bij,nj->bni", R, src) + t[:, None] - dst[None]) ** 2).sum(2)   # B×n
        inl = r2 < thr2
        cnt = inl.sum(1)
        res = np.where(inl, r2, 0).sum(1) / np.maximum(cnt, 1)
        j = int(np.lexsort((res, -cnt))[0])
        if (cnt[j], -res[j]) > (best[0], -best[1]):
            best = (int(cnt[j]), float(res[j]), R[j], t[j])
            w = best[0] / n
            needed = (int(np.ceil(np.log(1 - confidence) / np.log(max(1 - w ** 3, 1e-12)))) if w < 1 else 0)
    if best[2] is None:
        return T, np.zeros(n, bool)
    R, t = best[2], best[3]
    inl = ((src @ R.T + t - dst) ** 2).sum(1) < thr2
    if inl.sum() >= 3:
        _, R2, t2 = umeyama(src[inl], dst[inl], with_scale=False)
        inl2 = ((src @ R2.T + t2 - dst) ** 2).sum(1) < thr2
        if inl2.sum() >= inl.sum():
            R, t, inl = R2, t2, inl2
    T[:3, :3], T[:3, 3] = R, t
    return T, inl


def feature_ransac(color_s, depth_s, K_s, color_t, depth_t, K_t, conf, seed: int = 0, orb=None):
    """Relative pose ``cam_t_from_cam_s`` from ORB matches lifted to 3D with depth and RANSAC.

    Returns ``(T 4×4, inliers, "")`` or ``(None, 0, reason)``.  Used to verify loops and to initialise
    wide-baseline RGB-D odometry (dense odometry only converges from a nearby start).  ``orb``: the two
    images' ``(keypoints, descriptors)`` when already detected."""
    import cv2
    lc = conf.loop
    (kps_s, des_s), (kps_t, des_t) = orb or (_orb(color_s, lc.orb_features), _orb(color_t, lc.orb_features))
    if des_s is None or des_t is None or len(kps_s) < lc.min_inliers or len(kps_t) < lc.min_inliers:
        return None, 0, "too few ORB features"
    p_s, i_s = _lift(kps_s, depth_s, K_s)
    p_t, i_t = _lift(kps_t, depth_t, K_t)
    if len(p_s) < lc.min_inliers or len(p_t) < lc.min_inliers:
        return None, 0, "too few features with depth"
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    knn = matcher.knnMatch(des_s[i_s], des_t[i_t], k=2)
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(pairs) < lc.min_inliers:
        return None, 0, f"{len(pairs)} ORB matches < {lc.min_inliers}"
    pairs = np.array(pairs, dtype=np.int64)
    T0, inl = rigid_ransac(p_s[pairs[:, 0]], p_t[pairs[:, 1]], lc.ransac_threshold_m, seed=seed)
    inliers = int(inl.sum())
    if inliers < lc.min_inliers:
        return None, inliers, f"{inliers} RANSAC inliers < {lc.min_inliers}"
    return T0, inliers, ""


def verify_pair(kf_source, kf_target, conf, voxel_m: float = 0.025, seed: int = 0,
                orb=None) -> tuple[LoopEdge | None, str]:
    """Geometric verification of a loop candidate between two :class:`gasmap.io.Keyframe` objects.

    Returns ``(edge, "")`` with ``target_from_source`` = ``cam_target_from_cam_source``, or
    ``(None, reason)``."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    lc = conf.loop
    T0, inliers, reason = feature_ransac(kf_source.color, kf_source.depth_m, kf_source.K, kf_target.color,
                                         kf_target.depth_m, kf_target.K, conf, seed, orb)
    if T0 is None:
        return None, reason
    # dense refinement with the front end's own RGB-D odometry (hybrid photometric + geometric), which on
    # SUN3D is more accurate than geometric ICP; initialised by RANSAC
    from gasmap.errors import PredictorFailure
    from gasmap.geometry.rgbd import make_rgbd_image, odometry, odometry_information, scaled_K
    s_ = conf.rgbd.odometry_scale
    H, W = kf_source.depth_m.shape
    img_s = make_rgbd_image(kf_source.color, kf_source.depth_m, s_)
    img_t = make_rgbd_image(kf_target.color, kf_target.depth_m, s_)
    Ko = scaled_K(kf_source.K, W, H, s_)
    try:
        T, fit = odometry(img_s, img_t, Ko, T0, conf.rgbd, conf.max_depth_m, "loop refinement")
    except PredictorFailure as exc:
        return None, str(exc)
    D = invert(T0) @ T
    if np.linalg.norm(D[:3, 3]) > 3 * lc.ransac_threshold_m or rotation_angle_deg(D[:3, :3]) > 5.0:
        return None, "dense refinement moved far from the RANSAC pose"
    # geometric check: overlap of the two depth maps at the refined pose (ICP fitness, no iterations)
    cs = _cloud(kf_source.depth_m, kf_source.K, voxel_m)
    ct = _cloud(kf_target.depth_m, kf_target.K, voxel_m)
    ev = reg.evaluate_registration(cs, ct, lc.max_correspondence_m, T)
    if ev.fitness < lc.icp_min_fitness:
        return None, f"ICP fitness {ev.fitness:.2f} < {lc.icp_min_fitness}"
    info = odometry_information(img_s, img_t, Ko, T, conf.rgbd.depth_outlier_trunc_m, conf.max_depth_m)
    return LoopEdge(kf_source.kf, kf_target.kf, T, info, inliers, float(ev.fitness), 0.0), ""


def view_points(depth_m: np.ndarray, K: np.ndarray, step_px: int = 32) -> np.ndarray:
    """A sparse grid (every ``step_px`` pixels) of a keyframe's depth as camera points (M×3 float32): what
    :func:`view_overlap` places in the other cameras."""
    pts, _ = backproject(depth_m, K, stride=step_px)
    return pts


def view_overlap(points_world: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray,
                 size: np.ndarray) -> np.ndarray:
    """Fraction of ``points_world`` (M×3) that each of n cameras (``cam_from_world`` n×4×4, ``K`` n×3×3,
    ``size`` n×2 width, height) sees in front of it inside its image (frustum test, no occlusion: an upper
    bound of the two views' overlap)."""
    if len(points_world) == 0 or len(cam_from_world) == 0:
        return np.zeros(len(cam_from_world))
    P = np.einsum("nij,mj->nmi", cam_from_world[:, :3, :3], points_world) + cam_from_world[:, None, :3, 3]
    z = P[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[:, None, 0, 0] * P[..., 0] / z + K[:, None, 0, 2]
        v = K[:, None, 1, 1] * P[..., 1] / z + K[:, None, 1, 2]
    W, H = size[:, None, 0], size[:, None, 1]
    inside = (z > 1e-6) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
    return inside.mean(axis=1)


def candidates_of(k: int, centres: np.ndarray, descriptors: np.ndarray, segments: np.ndarray,
                  conf, overlap=None) -> list[tuple[int, int, float]]:
    """Loop candidates ``(older, k, similarity)`` of keyframe ``k`` among the keyframes before it (only
    rows ``<= k`` of the arrays are read), most similar first (see the module docstring).  ``overlap``:
    a function of older keyframe indices giving their view overlap with ``k`` (:func:`view_overlap`);
    candidates in ``k``'s segment need ``loop.min_view_overlap`` of it."""
    lc = conf.loop
    if k < lc.min_gap:
        return []
    j = np.arange(0, k - lc.min_gap + 1)
    sim = descriptors[j] @ descriptors[k]      # one row at a time: memory linear in n
    close = (np.linalg.norm(centres[j] - centres[k], axis=1) <= lc.radius_m) & (segments[j] == segments[k])
    similar = sim >= lc.min_similarity
    ok = close | similar
    if overlap is not None and lc.min_view_overlap > 0:
        # same segment: the poses are comparable, so a candidate the new view cannot see is dropped;
        # another segment's poses say nothing, so its appearance candidates stay
        test = np.flatnonzero(ok & (segments[j] == segments[k]))
        if len(test):
            ok[test[overlap(j[test]) < lc.min_view_overlap]] = False
    ok = np.flatnonzero(ok)
    order = ok[np.argsort(-sim[ok])][:lc.max_candidates]
    return [(int(j[jj]), int(k), float(sim[jj])) for jj in order]


def build_pose_graph(world_from_cam: np.ndarray, odometry_edges: list[dict], loop_edges: list[LoopEdge],
                     segments: np.ndarray | None = None):
    """Open3D PoseGraph from node poses, front-end edges and verified loop edges."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    pg = reg.PoseGraph()
    for T in world_from_cam:
        pg.nodes.append(reg.PoseGraphNode(np.asarray(T, dtype=np.float64)))
    have = set()
    for e in odometry_edges:
        s, t = int(e["source"]), int(e["target"])
        info = e.get("information")
        if info is None:
            info = np.eye(6) * 1e4
        pg.edges.append(reg.PoseGraphEdge(s, t, np.asarray(e["target_from_source"], dtype=np.float64),
                                          np.asarray(info, dtype=np.float64), uncertain=False))
        have.add((s, t))
    if segments is not None:
        for k in range(1, len(world_from_cam)):
            if segments[k] != segments[k - 1] and (k - 1, k) not in have:
                rel = invert(world_from_cam[k]) @ world_from_cam[k - 1]
                pg.edges.append(reg.PoseGraphEdge(k - 1, k, rel, np.eye(6) * 1e-6, uncertain=True))
    for le in loop_edges:
        pg.edges.append(reg.PoseGraphEdge(le.source, le.target, le.target_from_source, le.information,
                                          uncertain=True))
    return pg


def optimise(pg, conf):
    """Robust global optimisation (Levenberg–Marquardt, line-process edge pruning); returns N×4×4 poses and
    the number of loop edges kept (confidence above the prune threshold)."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    loop_pairs = {(e.source_node_id, e.target_node_id) for e in pg.edges if e.uncertain}
    option = reg.GlobalOptimizationOption(max_correspondence_distance=conf.loop.line_process_distance_m,
                                          edge_prune_threshold=conf.loop.edge_prune_threshold,
                                          preference_loop_closure=conf.loop.preference_loop_closure,
                                          reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    poses = np.stack([np.asarray(n.pose) for n in pg.nodes])
    # Open3D removes pruned edges from the graph; what is left (uncertain) was kept
    kept = sum(1 for e in pg.edges if e.uncertain and (e.source_node_id, e.target_node_id) in loop_pairs
               and e.confidence >= conf.loop.edge_prune_threshold)
    return poses, kept


def optimise_anchored(poses: np.ndarray, edges: list[dict], loops: list[LoopEdge], segments, conf):
    """Pose-graph optimisation on at most ``loop.max_graph_nodes`` anchor keyframes.

    Open3D's global optimisation is dense (a 6N×6N system: 1000 keyframes take about 1 GB), so long
    sequences are optimised on every ``s``-th keyframe (``s = ceil(N / max_graph_nodes)``): edges between
    consecutive anchors and loop edges moved to the anchors through the front end's relative poses; every
    other keyframe then follows its anchor rigidly.  With N <= max_graph_nodes this is the full graph."""
    n = len(poses)
    step = max(1, int(np.ceil(n / max(conf.loop.max_graph_nodes, 2))))
    if step == 1:
        return optimise(build_pose_graph(poses, edges, loops, segments), conf)
    anchors = np.arange(0, n, step)
    anchor_of = np.minimum(np.arange(n) // step, len(anchors) - 1)
    index = {int(a): i for i, a in enumerate(anchors)}
    # information of a chain edge: the weakest front-end edge inside it (conservative)
    info_by_target = {}
    for e in edges:
        info_by_target.setdefault(int(e["target"]), e["information"])
    a_edges = []
    for i in range(1, len(anchors)):
        s_, t_ = int(anchors[i - 1]), int(anchors[i])
        infos = [info_by_target[k] for k in range(s_ + 1, t_ + 1) if k in info_by_target]
        info = min(infos, key=lambda M: float(np.trace(M))) if infos else np.eye(6)
        a_edges.append({"source": i - 1, "target": i, "target_from_source": invert(poses[t_]) @ poses[s_],
                        "information": info})
    a_loops = []
    for le in loops:
        ja, ka = int(anchors[anchor_of[le.source]]), int(anchors[anchor_of[le.target]])
        if ja == ka:
            continue
        # cam_ka_from_cam_ja = cam_ka_from_cam_k · cam_k_from_cam_j · cam_j_from_cam_ja
        T = (invert(poses[ka]) @ poses[le.target]) @ le.target_from_source @ (invert(poses[le.source]) @ poses[ja])
        a_loops.append(LoopEdge(index[ja], index[ka], T, le.information, le.inliers, le.fitness, le.similarity))
    a_segs = None if segments is None else np.asarray(segments)[anchors]
    a_refined, kept = optimise(build_pose_graph(poses[anchors], a_edges, a_loops, a_segs), conf)
    out = np.empty_like(poses)
    for k in range(n):
        a = int(anchors[anchor_of[k]])
        out[k] = a_refined[anchor_of[k]] @ (invert(poses[a]) @ poses[k])
    log.info("pose graph optimised on %d anchor keyframes (every %d of %d)", len(anchors), step, n)
    return out, kept


class LoopSearch:
    """Loop detection and verification, one keyframe at a time in placement order.

    :meth:`add` takes a keyframe (its store path, ``world_from_cam``, segment, global descriptor) and the
    front end's odometry edges that end at it; it finds the keyframe's candidates among the older ones
    (:func:`candidates_of`) and verifies them at once (:func:`verify_pair`), with the same order and the
    same ``loop.skip_after_loop`` / ``loop.max_loops`` rules as a search over the finished trajectory, so
    feeding it during the front end (:class:`LoopWorker`) or afterwards gives the same loops.  With
    ``edge_information`` the odometry edges' information matrices are computed as the edges arrive
    (the background worker, overlapping the front end); else :meth:`edge_information` computes them
    only when a loop needs the pose graph."""

    def __init__(self, conf, edge_information: bool = False):
        self.conf = conf
        self.eager = bool(edge_information)
        self.paths: list = []
        # per keyframe, in growing buffers (doubling: no O(n) copy per keyframe)
        self._n = 0
        self._centres = np.zeros((0, 3))
        self._desc = np.zeros((0, 0), np.float32)
        self._segarr = np.zeros(0, np.int64)
        self._cam_from_world = np.zeros((0, 4, 4))
        self._K = np.zeros((0, 3, 3))
        self._size = np.zeros((0, 2))
        self.loops: list[LoopEdge] = []
        self.info = {"loop_candidates": 0, "loop_verified": 0, "loop_rejections": {}}
        self.edges: list[dict] = []
        self.edge_infos: dict[tuple[int, int], np.ndarray] = {}
        self._last_accept = -10 ** 9
        self._kfs: dict[int, object] = {}
        self._imgs: dict[int, tuple] = {}
        self._orbs: dict[int, tuple] = {}

    def _keyframe(self, i: int):
        if i not in self._kfs:
            if len(self._kfs) > 8:
                self._kfs.pop(next(iter(self._kfs)))
            self._kfs[i] = read_keyframe(self.paths[i])
        return self._kfs[i]

    def _orb(self, i: int):
        """ORB features of keyframe ``i`` (cached: a keyframe is a candidate of many later ones)."""
        if i not in self._orbs:
            if len(self._orbs) > 64:
                self._orbs.pop(next(iter(self._orbs)))
            self._orbs[i] = _orb(self._keyframe(i).color, self.conf.loop.orb_features)
        return self._orbs[i]

    def _grow(self, descriptor_dim: int) -> None:
        if self._n < len(self._centres):
            return
        cap = max(16, 2 * len(self._centres))

        def grown(a, shape, fill=0.0):
            b = np.full((cap,) + shape, fill, dtype=a.dtype)
            b[:self._n] = a[:self._n]
            return b
        self._centres = grown(self._centres, (3,))
        self._desc = grown(self._desc if self._desc.shape[1] == descriptor_dim
                           else np.zeros((0, descriptor_dim), np.float32), (descriptor_dim,))
        self._segarr = grown(self._segarr, ())
        self._cam_from_world = grown(self._cam_from_world, (4, 4))
        self._K = grown(self._K, (3, 3), np.nan)
        self._size = grown(self._size, (2,))

    def _overlap_with(self, k: int, world_from_cam: np.ndarray, view):
        """View-overlap function of keyframe ``k`` for :func:`candidates_of` (None without its view)."""
        if view is None:
            return None
        pts_cam, K, size = view
        self._K[k], self._size[k] = np.asarray(K, np.float64), np.asarray(size, np.float64)
        pts = transform_points(world_from_cam, np.asarray(pts_cam, np.float64))

        def overlap(js: np.ndarray) -> np.ndarray:
            known = np.isfinite(self._K[js, 0, 0])      # older keyframes added without a view: no test
            out = np.ones(len(js))
            if known.any():
                jk = js[known]
                out[known] = view_overlap(pts, self._cam_from_world[jk], self._K[jk], self._size[jk])
            return out
        return overlap

    def add(self, path, world_from_cam, segment: int, descriptor: np.ndarray, edges=(), view=None) -> None:
        """``view``: ``(camera points M×3 (:func:`view_points`), K, (width, height))`` of the keyframe, for
        the view-overlap test of same-segment candidates (``loop.min_view_overlap``); None skips it."""
        k = len(self.paths)
        T = np.asarray(world_from_cam, dtype=np.float64)
        descriptor = np.asarray(descriptor, dtype=np.float32).ravel()
        self.paths.append(path)
        self._grow(len(descriptor))
        self._centres[k], self._desc[k], self._segarr[k] = T[:3, 3], descriptor, int(segment)
        self._cam_from_world[k] = invert(T)
        self._n = k + 1
        self.edges.extend(edges)
        if self.eager:
            for e in edges:
                self._edge_information(e)
        cands = candidates_of(k, self._centres, self._desc, self._segarr, self.conf,
                              overlap=self._overlap_with(k, T, view))
        self.info["loop_candidates"] += len(cands)
        for j, _, sim in cands:
            if k - self._last_accept < self.conf.loop.skip_after_loop and k != self._last_accept:
                continue
            if len(self.loops) >= self.conf.loop.max_loops:
                break
            edge, reason = verify_pair(self._keyframe(j), self._keyframe(k), self.conf,
                                       orb=(self._orb(j), self._orb(k)))
            if edge is not None and self._segarr[j] == self._segarr[k]:
                # a loop corrects drift; one that turns the camera by more than drift can (symmetric rooms,
                # repeated texture) is a false match, whatever its inliers
                D = invert(self._cam_from_world[k] @ invert(self._cam_from_world[j])) @ edge.target_from_source
                turn = rotation_angle_deg(D[:3, :3])
                if turn > self.conf.loop.max_correction_deg:
                    edge, reason = None, (f"disagrees with the trajectory by {turn:.0f} deg > "
                                          f"loop.max_correction_deg")
            if edge is None:
                key = re.sub(r"[0-9]+(?:\.[0-9]+)?", "N", reason)
                self.info["loop_rejections"][key] = self.info["loop_rejections"].get(key, 0) + 1
                continue
            edge.similarity = sim
            self.loops.append(edge)
            self._last_accept = k
        self.info["loop_verified"] = len(self.loops)

    def _edge_information(self, e: dict) -> np.ndarray:
        """Information matrix of an odometry edge with the loop edges' estimator (depth correspondences), so
        that the two kinds of edges are weighted consistently."""
        from gasmap.geometry.rgbd import make_rgbd_image, odometry_information, scaled_K
        key = (int(e["source"]), int(e["target"]))
        if key in self.edge_infos:
            return self.edge_infos[key]
        conf = self.conf
        for i in key:
            if i not in self._imgs:
                if len(self._imgs) > 2 * conf.window + 2:
                    self._imgs.pop(next(iter(self._imgs)))
                k_ = self._keyframe(i)
                H, W = k_.depth_m.shape
                self._imgs[i] = (make_rgbd_image(k_.color, k_.depth_m, conf.rgbd.odometry_scale),
                                 scaled_K(k_.K, W, H, conf.rgbd.odometry_scale))
        (img_s, Ko), (img_t, _) = self._imgs[key[0]], self._imgs[key[1]]
        self.edge_infos[key] = odometry_information(img_s, img_t, Ko, e["target_from_source"],
                                                    conf.rgbd.depth_outlier_trunc_m, conf.max_depth_m)
        return self.edge_infos[key]

    def edge_information(self) -> list[dict]:
        """The odometry edges with their ``information``."""
        return [dict(e, information=self._edge_information(e)) for e in self.edges]

    def result(self) -> tuple[list[LoopEdge], dict, dict]:
        """``(loops, info, edge information by (source, target))``: what the pose graph needs (picklable)."""
        if self.loops and not self.eager:
            self.edge_information()
        return self.loops, self.info, self.edge_infos


def _worker_stdio(result_fd: int) -> None:
    """Body of the :class:`LoopWorker` process: pickled ``conf``, then keyframe messages, then ``None`` on
    stdin; ``("ok", LoopSearch.result())`` or ``("error", traceback)`` pickled to ``result_fd``."""
    import pickle
    import sys
    import time
    import traceback
    with os.fdopen(result_fd, "wb") as out:
        try:
            stdin = sys.stdin.buffer
            search = LoopSearch(pickle.load(stdin), edge_information=True)
            while (msg := pickle.load(stdin)) is not None:
                search.add(*msg)
            loops, info, infos = search.result()
            info = {**info, "worker_cpu_s": time.process_time()}
            pickle.dump(("ok", (loops, info, infos)), out)
        except BaseException:   # reported to the parent, which falls back to the in-process search
            pickle.dump(("error", traceback.format_exc()), out)


class LoopWorker:
    """:class:`LoopSearch` in a background process fed while the front end runs (``loop.background``).

    Loop verification (ORB RANSAC, dense refinement, ICP check) and the odometry edges' information
    matrices then run beside the front end, as SLAM systems run loop closing in their own thread (a
    process here: Open3D's legacy pipelines, e.g. the ICP check, hold the GIL).  Only for metric
    predictors, whose keyframe poses and depth are final when placed; up-to-scale ones are
    bundle-adjusted after the front end and searched afterwards.  The worker is a fresh interpreter
    (``python -c``, Open3D on one thread; not :mod:`multiprocessing`, whose spawn re-runs the caller's
    main module) fed pickled messages through its stdin by a feeder thread, so the front end never
    blocks on it; it starts once the sequence is long enough to hold a candidate, so short sequences
    never pay for it.  Any failure in it is logged
    and the search re-run in-process.  Same loops as the in-process search (``tests/geometry/test_loop.py``).

    Measured on the idle 2-core box (synthetic, 100 keyframes at stride 10): whole stage 3.20 kf/s with the
    worker vs 3.44 in-process — the front end already uses ~1.6 cores (Open3D OpenMP, OpenCV threads), so
    the worker's core is not free; with Open3D on one thread 3.39.  Hence off by default; for jobs with
    cores to spare."""

    def __init__(self, conf):
        self.conf = conf
        self._queued: list[tuple] = []
        self._proc = None
        self._start_at = max(conf.loop.min_gap // 2, 1)

    def add(self, path, world_from_cam, segment: int, descriptor: np.ndarray, edges=(), view=None) -> None:
        msg = (Path(path), np.asarray(world_from_cam, dtype=np.float64), int(segment), np.asarray(descriptor),
               [dict(e) for e in edges], view)
        self._queued.append(msg)
        if self._proc is not None:
            self._send.put(msg)
        elif len(self._queued) >= self._start_at:
            self._start()   # sends everything queued so far

    def _start(self) -> None:
        import queue
        import subprocess
        import sys
        import threading

        import gasmap
        r, w = os.pipe()
        env = dict(os.environ, OMP_NUM_THREADS="1")
        root = str(Path(gasmap.__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", f"from gasmap.geometry.loop import _worker_stdio; _worker_stdio({w})"],
                stdin=subprocess.PIPE, pass_fds=(w,), env=env)
        except OSError as exc:
            os.close(r)
            log.warning("loop-closure worker could not start (%s): loops are searched after the front end", exc)
            self._proc = None
            self._start_at = 10 ** 12
            return
        finally:
            os.close(w)
        self._result_fd = r
        self._send: queue.Queue = queue.Queue()
        self._send.put(self.conf)
        for msg in self._queued:
            self._send.put(msg)
        self._feeder = threading.Thread(target=self._feed, name="gasmap-loop-feeder", daemon=True)
        self._feeder.start()

    def _feed(self) -> None:
        import pickle
        try:
            while True:
                msg = self._send.get()
                pickle.dump(msg, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                self._proc.stdin.flush()
                if msg is None:
                    break
        except (BrokenPipeError, OSError, ValueError):   # the worker died: result() reports it
            pass
        finally:
            try:
                self._proc.stdin.close()
            except OSError:
                pass

    def result(self) -> tuple[list[LoopEdge], dict, dict]:
        """Wait for the worker (or search in-process when it never started or failed)."""
        import pickle
        if self._proc is not None:
            self._send.put(None)
            with os.fdopen(self._result_fd, "rb") as fh:
                data = fh.read()    # until the worker closes it (done, or died)
            self._feeder.join()
            rc = self._proc.wait()
            status, payload = "error", f"the loop-closure worker exited with status {rc} and no result"
            if data:
                try:
                    status, payload = pickle.loads(data)
                except Exception as exc:   # a truncated result: the worker died while writing
                    payload = f"unreadable result from the loop-closure worker: {exc}"
            if status == "ok":
                return payload
            log.warning("loop-closure worker failed; searching in-process instead:\n%s", payload)
        search = LoopSearch(self.conf)
        for msg in self._queued:
            search.add(*msg)
        return search.result()


def close_loops(keyframes, odometry_edges: list[dict], descriptors: np.ndarray, conf,
                found: tuple[list[LoopEdge], dict, dict] | None = None,
                views: list | None = None) -> tuple[np.ndarray, dict]:
    """Detect and verify loops among ``keyframes`` (engine KeyframeRecords with ``path`` to the store),
    then optimise the pose graph.  Returns ``(world_from_cam N×4×4 refined, info)``.

    ``found``: the result of a :class:`LoopWorker` / :class:`LoopSearch` already fed with these keyframes
    during the front end; without it the search runs here (``views``: each keyframe's ``view`` for
    :meth:`LoopSearch.add`).  Odometry edges get information matrices
    from their depth correspondences (the loop edges' estimator)."""
    poses = np.stack([k.world_from_cam for k in keyframes])
    segments = np.array([k.segment for k in keyframes])
    if found is None:
        search = LoopSearch(conf)
        by_target: dict[int, list[dict]] = {}
        for e in odometry_edges:
            by_target.setdefault(int(e["target"]), []).append(e)
        for i, k in enumerate(keyframes):
            search.add(k.path, poses[i], segments[i], descriptors[i], by_target.get(i, []),
                       views[i] if views is not None else None)
        found = search.result()
    loops, search_info, edge_infos = found
    info = {**search_info, "loop_kept": 0}
    if not loops:
        return poses, info
    missing = [e for e in odometry_edges if (int(e["source"]), int(e["target"])) not in edge_infos]
    if missing:   # every edge reaches the search with its target keyframe: a gap is a bug, not a fallback
        raise RuntimeError(f"loop search returned no information matrix for {len(missing)} odometry edge(s), "
                           f"e.g. {missing[0]['source']} -> {missing[0]['target']}")
    edges = [dict(e, information=edge_infos[(int(e["source"]), int(e["target"]))]) for e in odometry_edges]
    refined, kept = optimise_anchored(poses, edges, loops, segments, conf)
    info["loop_kept"] = kept
    info["loops"] = [{"source": l.source, "target": l.target, "inliers": l.inliers, "fitness": l.fitness,
                      "similarity": l.similarity} for l in loops]
    return refined, info
