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
  ``loop.radius_m``; the most similar ``loop.max_candidates`` per keyframe are verified geometrically:
  ORB matches (Lowe ratio test) lifted to 3D with the keyframes' depth, RANSAC on the 3D-3D
  correspondences (Open3D ``registration_ransac_based_on_correspondence``, >= ``loop.min_inliers``), then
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
import re
from dataclasses import dataclass

import numpy as np

from gasmap.core.camera import backproject, lift_keypoints
from gasmap.core.transforms import invert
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


def feature_ransac(color_s, depth_s, K_s, color_t, depth_t, K_t, conf, seed: int = 0):
    """Relative pose ``cam_t_from_cam_s`` from ORB matches lifted to 3D with depth and RANSAC.

    Returns ``(T 4×4, inliers, "")`` or ``(None, 0, reason)``.  Used to verify loops and to initialise
    wide-baseline RGB-D odometry (dense odometry only converges from a nearby start)."""
    import cv2
    import open3d as o3d
    reg = o3d.pipelines.registration
    lc = conf.loop
    kps_s, des_s = _orb(color_s, lc.orb_features)
    kps_t, des_t = _orb(color_t, lc.orb_features)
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
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_s))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_t))
    corres = o3d.utility.Vector2iVector(np.array(pairs, dtype=np.int32))
    o3d.utility.random.seed(seed)
    ransac = reg.registration_ransac_based_on_correspondence(
        src, tgt, corres, lc.ransac_threshold_m, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnDistance(lc.ransac_threshold_m)],
        reg.RANSACConvergenceCriteria(10000, 0.999))
    T0 = np.asarray(ransac.transformation)
    d = np.asarray(src.transform(T0).points)
    inliers = int((np.linalg.norm(d[[a for a, _ in pairs]] - p_t[[b for _, b in pairs]], axis=1)
                   < lc.ransac_threshold_m).sum())
    if inliers < lc.min_inliers:
        return None, inliers, f"{inliers} RANSAC inliers < {lc.min_inliers}"
    return T0, inliers, ""


def verify_pair(kf_source, kf_target, conf, voxel_m: float = 0.025, seed: int = 0) -> tuple[LoopEdge | None, str]:
    """Geometric verification of a loop candidate between two :class:`gasmap.io.Keyframe` objects.

    Returns ``(edge, "")`` with ``target_from_source`` = ``cam_target_from_cam_source``, or
    ``(None, reason)``."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    lc = conf.loop
    T0, inliers, reason = feature_ransac(kf_source.color, kf_source.depth_m, kf_source.K, kf_target.color,
                                         kf_target.depth_m, kf_target.K, conf, seed)
    if T0 is None:
        return None, reason
    # dense refinement with the front end's own RGB-D odometry (hybrid photometric + geometric), which on
    # SUN3D is more accurate than geometric ICP; initialised by RANSAC
    from gasmap.core.transforms import rotation_angle_deg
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


def find_candidates(centres: np.ndarray, descriptors: np.ndarray, segments: np.ndarray, conf) -> list[tuple[int, int, float]]:
    """Loop candidates ``(older, newer, similarity)`` from appearance and proximity (see module docstring)."""
    lc = conf.loop
    n = len(centres)
    out = []
    if n <= lc.min_gap:
        return out
    for k in range(lc.min_gap, n):
        j = np.arange(0, k - lc.min_gap + 1)
        sim = descriptors[j] @ descriptors[k]      # one row at a time: memory linear in n
        close = (np.linalg.norm(centres[j] - centres[k], axis=1) <= lc.radius_m) & (segments[j] == segments[k])
        ok = np.flatnonzero(close | (sim >= lc.min_similarity))
        if not len(ok):
            continue
        order = ok[np.argsort(-sim[ok])][:lc.max_candidates]
        for jj in order:
            out.append((int(j[jj]), int(k), float(sim[jj])))
    return out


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


def close_loops(keyframes, odometry_edges: list[dict], descriptors: np.ndarray, conf) -> tuple[np.ndarray, dict]:
    """Detect and verify loops among ``keyframes`` (engine KeyframeRecords with ``path`` to the store),
    then optimise the pose graph.  Returns ``(world_from_cam N×4×4 refined, info)``.

    Odometry edges get information matrices from their point clouds (computed here, from the store)."""
    poses = np.stack([k.world_from_cam for k in keyframes])
    segments = np.array([k.segment for k in keyframes])
    info = {"loop_candidates": 0, "loop_verified": 0, "loop_kept": 0, "loop_rejections": {}}
    cands = find_candidates(poses[:, :3, 3], descriptors, segments, conf)
    info["loop_candidates"] = len(cands)
    loops: list[LoopEdge] = []
    cache: dict[int, object] = {}

    def kf(i):
        if i not in cache:
            if len(cache) > 8:
                cache.pop(next(iter(cache)))
            cache[i] = read_keyframe(keyframes[i].path)
        return cache[i]

    last_accept = -10 ** 9
    for j, k, sim in cands:
        if k - last_accept < conf.loop.skip_after_loop and k != last_accept:
            continue
        if len(loops) >= conf.loop.max_loops:
            break
        edge, reason = verify_pair(kf(j), kf(k), conf)
        if edge is None:
            key = re.sub(r"[0-9.]+", "N", reason)
            info["loop_rejections"][key] = info["loop_rejections"].get(key, 0) + 1
            continue
        edge.similarity = sim
        loops.append(edge)
        last_accept = k
    info["loop_verified"] = len(loops)
    if not loops:
        return poses, info
    # odometry information with the same estimator as the loop edges (depth correspondences), so that
    # the two kinds of edges are weighted consistently
    from gasmap.geometry.rgbd import make_rgbd_image, odometry_information, scaled_K
    edges = []
    imgs: dict[int, tuple] = {}
    for e in odometry_edges:
        for i in (e["source"], e["target"]):
            if i not in imgs:
                if len(imgs) > 2 * conf.window + 2:
                    imgs.pop(next(iter(imgs)))
                k_ = read_keyframe(keyframes[i].path)
                H, W = k_.depth_m.shape
                imgs[i] = (make_rgbd_image(k_.color, k_.depth_m, conf.rgbd.odometry_scale),
                           scaled_K(k_.K, W, H, conf.rgbd.odometry_scale))
        (img_s, Ko), (img_t, _) = imgs[e["source"]], imgs[e["target"]]
        inf = odometry_information(img_s, img_t, Ko, e["target_from_source"], conf.rgbd.depth_outlier_trunc_m,
                                   conf.max_depth_m)
        edges.append(dict(e, information=inf))
    refined, kept = optimise_anchored(poses, edges, loops, segments, conf)
    info["loop_kept"] = kept
    info["loops"] = [{"source": l.source, "target": l.target, "inliers": l.inliers, "fitness": l.fitness,
                      "similarity": l.similarity} for l in loops]
    return refined, info
