"""RGB-D predictor on real SUN3D frames against their GT relative pose; failure checks; pair cache; the
window bundle adjustment on exact synthetic tracks and its gate on SUN3D."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gasmap.core.transforms import invert, rotation_angle_deg
from gasmap.errors import PredictorFailure
from gasmap.geometry.config import GeometryConfig
from gasmap.geometry.predictor import get_predictor
from gasmap.geometry.rgbd import depth_confidence


@pytest.fixture(scope="module")
def seq(sun3d_fragment):
    from gasmap.datasets import open_sequence
    return open_sequence(sun3d_fragment)


@pytest.fixture(scope="module")
def seq_f1(shared_data):
    from gasmap.datasets import open_sequence
    path = shared_data / "sun3d_3dmatch_fusion_demo" / "fragment-1-rgbd-frames"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return open_sequence(path)


def test_depth_confidence_hand_computed():
    d = np.array([[2.0, 2.0, 2.0, 0.0],
                  [2.0, 2.0, 3.0, 3.0]], np.float32)
    c = depth_confidence(d, edge_rel=0.05)
    assert c[0, 3] == 0.0                                     # invalid
    assert c[0, 0] == pytest.approx(1.0)                      # flat neighbourhood
    assert c[1, 1] == pytest.approx(np.exp(-0.5 / 0.05))      # 2 -> 3 m jump: 0.5 relative
    assert c[0, 2] == pytest.approx(np.exp(-1 / 0.05))        # invalid neighbour counts as a jump of 1
    # with a floor, jumps up to it are smooth (confidence 1); larger ones lose only the excess
    d2 = np.array([[2.0, 2.1, 3.0]], np.float32)               # jumps 0.05 (2 -> 2.1) and 0.3 / 0.43
    cf = depth_confidence(d2, edge_rel=0.05, floor_rel=0.06)
    assert cf[0, 0] == pytest.approx(1.0)
    assert cf[0, 1] == pytest.approx(np.exp(-(0.9 / 2.1 - 0.06) / 0.05), rel=1e-5)
    assert cf[0, 2] == pytest.approx(np.exp(-(0.9 / 3.0 - 0.06) / 0.05), rel=1e-5)


def test_rgbd_window_matches_gt_relative_poses(seq):
    pred = get_predictor("rgbd", GeometryConfig())
    frames = [seq[0], seq[3], seq[6]]
    out = pred.predict(frames, seq.intrinsics.K)
    assert out.metric and out.cam_from_first.shape == (3, 4, 4)
    assert np.allclose(out.cam_from_first[0], np.eye(4))
    for j in (1, 2):
        gt = invert(frames[j].world_from_cam) @ frames[0].world_from_cam       # cam_j_from_cam_0
        err = invert(gt) @ out.cam_from_first[j]
        assert np.linalg.norm(err[:3, 3]) < 0.02, f"frame {j}: {np.linalg.norm(err[:3, 3]):.3f} m"
        assert rotation_angle_deg(err[:3, :3]) < 1.0
    assert out.depth_m.shape == (3, 480, 640) and np.array_equal(out.depth_m[1] > 0, out.conf[1] > 0)
    # the next window [3, 6, 9] reuses the consecutive pair (3, 6)
    before = dict(pred.stats)
    pred.predict([seq[3], seq[6], seq[9]], seq.intrinsics.K)
    assert pred.stats["pairs_cached"] == before["pairs_cached"] + 1
    assert pred.stats["pairs_computed"] == before["pairs_computed"] + 2


def test_rgbd_failures_are_predictor_failures(seq):
    pred = get_predictor("rgbd", GeometryConfig())
    a, b = seq[0], seq[5]
    no_depth = dataclasses.replace(b, depth_m=None)
    with pytest.raises(PredictorFailure, match="no depth"):
        pred.predict([a, no_depth], seq.intrinsics.K)
    sparse = dataclasses.replace(b, depth_m=np.where(np.arange(b.depth_m.size).reshape(b.depth_m.shape) % 50 == 0,
                                                     b.depth_m, 0))
    with pytest.raises(PredictorFailure, match="valid depth"):
        pred.predict([a, sparse], seq.intrinsics.K)
    # a frame of another scene region: odometry must not return a confident wrong pose
    strict = get_predictor("rgbd", GeometryConfig(rgbd=dataclasses.replace(GeometryConfig().rgbd, min_fitness=0.6)))
    flipped = dataclasses.replace(b, info=dataclasses.replace(b.info, index=999), color=b.color[::-1, ::-1].copy(),
                                  depth_m=b.depth_m[::-1, ::-1].copy())
    with pytest.raises(PredictorFailure):
        strict.predict([a, flipped], seq.intrinsics.K)


def _pair_error(T, src, dst):
    gt = invert(dst.world_from_cam) @ src.world_from_cam        # cam_dst_from_cam_src
    err = invert(gt) @ T
    return float(np.linalg.norm(err[:3, 3])), rotation_angle_deg(err[:3, :3]), float(np.linalg.norm(gt[:3, 3]))


def test_rgbd_pair_ten_frames_apart_matches_gt(seq):
    """GAS keyframe spacing (stride 10): frames 0 and 10 of fragment 2 are 15 cm apart.  Measured: 1.9 cm /
    0.4 deg from the SUN3D pose (whose own pairwise error is of the same order); ORB-init odometry gave 2.1 cm
    here but 44 cm on fragment 1."""
    pred = get_predictor("rgbd", GeometryConfig())
    a, b = seq[0], seq[10]
    T, fitness = pred.pair(a, b, seq.intrinsics.K)
    dt, dr, motion = _pair_error(T, a, b)
    assert motion > 0.1
    assert dt < 0.03 and dr < 1.0, f"{dt:.3f} m, {dr:.2f} deg"
    assert fitness >= GeometryConfig().rgbd.min_fitness
    names = [c[0] for c in pred.last_candidates]
    assert "features" in names and "features + hybrid" in names


def test_feature_pose_alone_wide_baseline(seq):
    """The feature stage alone (no dense refinement), frames 0 and 20 of fragment 2."""
    from gasmap.geometry.rgbd import feature_pose, sift_features
    rconf = GeometryConfig().rgbd
    a, b = seq[0], seq[20]                        # 30 cm apart
    T, inliers, reason = feature_pose(sift_features(a.color, rconf.feature_count), a.depth_m,
                                      sift_features(b.color, rconf.feature_count), seq.intrinsics.K, rconf)
    assert T is not None, reason
    dt, dr, motion = _pair_error(T, a, b)
    assert motion > 0.2 and inliers >= rconf.feature_min_inliers
    assert dt < 0.07 and dr < 1.5, f"{dt:.3f} m, {dr:.2f} deg"    # measured 5.2 cm, 1.1 deg
    # a textureless frame has no features: a reason, not an exception
    blank = np.full_like(b.color, 128)
    T, inliers, reason = feature_pose(sift_features(a.color, rconf.feature_count), a.depth_m,
                                      sift_features(blank, rconf.feature_count), seq.intrinsics.K, rconf)
    assert T is None and "SIFT" in reason


def test_sift_at_reduced_scale_reports_full_resolution_pixels(seq):
    """Keypoints of an image upsampled 2x and detected at scale 0.5 land where the original's keypoints are,
    mapped to the upsampled pixel grid (u_up = 2 u + 0.5: pixel centres)."""
    import cv2

    from gasmap.geometry.rgbd import sift_features
    img = seq[0].color
    up = cv2.resize(img, (img.shape[1] * 2, img.shape[0] * 2), interpolation=cv2.INTER_LINEAR)
    uv, des = sift_features(img, 1000)
    uv_up, des_up = sift_features(up, 1000, scale=0.5)
    m = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(des, des_up)
    d = np.array([uv_up[x.trainIdx] - (2 * uv[x.queryIdx] + 0.5) for x in m])
    close = np.linalg.norm(d, axis=1) < 2.0
    assert close.sum() > 300
    assert np.all(np.abs(np.median(d[close], axis=0)) < 0.15), np.median(d[close], axis=0)


def test_early_exit_when_two_starts_agree(seq):
    """Consecutive pairs skip the remaining dense starts when the feature start and the motion prior agree;
    with ``agreement_m = 0`` every start competes.  Both stay on the GT pose (frames 2 apart: dense odometry
    from rest converges)."""
    a, b = seq[0], seq[2]
    for agreement_m, skipped in ((0.005, True), (0.0, False)):
        rconf = dataclasses.replace(GeometryConfig().rgbd, agreement_m=agreement_m)
        pred = get_predictor("rgbd", GeometryConfig(rgbd=rconf))
        T, _ = pred.pair(a, b, seq.intrinsics.K)
        names = [c[0] for c in pred.last_candidates]
        dt, dr, _ = _pair_error(T, a, b)
        assert dt < 0.03 and dr < 1.0, f"{dt:.3f} m, {dr:.2f} deg"
        assert ("point-to-plane + hybrid" not in names) == skipped == (pred.stats.get("pairs_early_exit", 0) == 1)


def test_alignment_residual_hand_computed():
    from gasmap.geometry.rgbd import alignment_residual
    K = np.array([[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]])
    depth = np.full((24, 32), 2.0, np.float32)
    gray = np.tile(np.linspace(0, 1, 32, dtype=np.float32), (24, 1))
    assert alignment_residual(depth, gray, depth, gray, K, np.eye(4), stride=1) == (0.0, 0.0)
    # the target plane 5 cm further and 0.1 brighter: both medians are exactly those offsets
    geo, photo = alignment_residual(depth, gray, depth + 0.05, gray + 0.1, K, np.eye(4), stride=1)
    assert geo == pytest.approx(0.05, abs=1e-6) and photo == pytest.approx(0.1, abs=1e-6)
    # moved fully out of view: no overlap -> inf
    T = np.eye(4)
    T[0, 3] = 10.0
    assert alignment_residual(depth, gray, depth, gray, K, T, stride=1) == (float("inf"), float("inf"))


def _track_lists(tracks):
    """``track_arrays`` output as ``[[(frame, keypoint), ...] per track]``."""
    t, f, k = tracks
    return [list(zip(f[t == i].tolist(), k[t == i].tolist())) for i in range(int(t.max(initial=-1)) + 1)]


def test_track_arrays_join_pairs_and_drop_inconsistent():
    from gasmap.geometry.rgbd import track_arrays
    matches = {(0, 1): np.array([[0, 5], [1, 6], [2, 7]]),
               (1, 2): np.array([[5, 3], [7, 4]]),
               (0, 2): np.array([[0, 3], [2, 8]])}   # (2, 8) joins keypoints 4 and 8 of frame 2 into one track
    tracks = sorted(_track_lists(track_arrays(matches, [3, 8, 9])))
    assert tracks == [[(0, 0), (1, 5), (2, 3)], [(0, 1), (1, 6)]]


def test_track_arrays_on_permuted_keypoints_feed_the_adjustment():
    """Keypoints in a different order per frame, one inconsistent match: every track is one true point seen
    in distinct frames, sorted by track and frame, and the adjustment on them recovers the poses."""
    from gasmap.geometry.rgbd import track_arrays, window_bundle_adjust
    rng = np.random.default_rng(3)
    K = np.array([[570.0, 0, 320], [0, 570.0, 240], [0, 0, 1]])
    C, uv, z = _synthetic_window(rng, K, n_pts=120)
    for f in range(3):
        z[f][rng.random(120) < 0.3] = np.nan
    perm = [rng.permutation(120) for _ in range(3)]                # keypoint order differs per frame
    uv = [u[p] for u, p in zip(uv, perm)]
    z = [d[p] for d, p in zip(z, perm)]
    inv = [np.argsort(p) for p in perm]
    matches = {}
    for a, b in ((0, 1), (1, 2), (0, 2)):
        pts = rng.choice(120, 90, replace=False)
        matches[(a, b)] = np.stack([inv[a][pts], inv[b][pts]], 1)
    matches[(1, 2)] = np.vstack([matches[(1, 2)], [[inv[1][0], inv[2][1]]]])   # an inconsistent match
    t, f, k = track_arrays(matches, [120, 120, 120])
    assert np.all(np.diff(t) >= 0) and np.all(np.diff(f)[np.diff(t) == 0] > 0)
    lists = _track_lists((t, f, k))
    assert all(len({fr for fr, _ in tr}) == len(tr) >= 2 for tr in lists)
    assert all(len({int(perm[fr][kp]) for fr, kp in tr}) == 1 for tr in lists)   # one true point each
    start = C.copy()
    start[2, 0, 3] += 0.05
    out, _, info = window_bundle_adjust((t, f, k), uv, z, K, start, 1.0, 0.003)
    assert info["cost_after"] < info["cost_before"]
    assert np.abs(out[2, :3, 3] - C[2, :3, 3]).max() < 1e-4


def test_reprojection_shift_hand_computed():
    from gasmap.geometry.rgbd import reprojection_shift_px
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    pts = np.array([[0.0, 0, 2], [0.5, 0.2, 4], [-1, 0.3, 4]])
    T = np.eye(4)
    T[0, 3] = 0.04                                      # 4 cm sideways: f t / z = 10 px at 2 m, 5 px at 4 m
    assert reprojection_shift_px(pts, K, np.eye(4), T) == pytest.approx(5.0)
    assert reprojection_shift_px(pts, K, T, T) == 0.0


def _synthetic_window(rng, K, n_pts=150):
    """Three cameras looking at points 2-5 m away; their exact pixels and depths."""
    from gasmap.core.transforms import make_T
    from scipy.spatial.transform import Rotation
    X = np.column_stack([rng.uniform(-2, 2, n_pts), rng.uniform(-1.5, 1.5, n_pts), rng.uniform(2, 5, n_pts)])
    C = np.stack([np.eye(4),
                  make_T(Rotation.from_euler("xyz", [1, 4, 0.5], degrees=True).as_matrix(), [-0.15, 0.02, 0.05]),
                  make_T(Rotation.from_euler("xyz", [2, 9, -1], degrees=True).as_matrix(), [-0.3, 0.03, 0.08])])
    uv, z = [], []
    for c in C:
        Q = X @ c[:3, :3].T + c[:3, 3]
        uv.append(np.column_stack([K[0, 0] * Q[:, 0] / Q[:, 2] + K[0, 2], K[1, 1] * Q[:, 1] / Q[:, 2] + K[1, 2]]))
        z.append(Q[:, 2].copy())
    return C, uv, z


def test_window_bundle_adjust_recovers_poses_from_a_wrong_start():
    """Exact pixels and depths, every point seen in all three frames: from poses 8 cm / 1.5 deg off, the
    adjustment returns the true poses; a quarter of the depths missing and a few gross outlier matches
    (robust loss) change that by under a millimetre."""
    from scipy.spatial.transform import Rotation

    from gasmap.core.transforms import make_T
    from gasmap.geometry.rgbd import reprojection_shift_px, window_bundle_adjust
    rng = np.random.default_rng(0)
    K = np.array([[570.0, 0, 320], [0, 570.0, 240], [0, 0, 1]])
    C, uv, z = _synthetic_window(rng, K)
    n_pts = len(z[0])
    tracks = (np.repeat(np.arange(n_pts), 3), np.tile(np.arange(3), n_pts), np.repeat(np.arange(n_pts), 3))
    off = make_T(Rotation.from_rotvec([0.0, 0.026, 0.0]).as_matrix(), [0.08, 0.0, 0.0])
    start = C.copy()
    start[1], start[2] = off @ C[1], off @ C[2]
    for holes in (False, True):
        if holes:
            for f in range(3):
                z[f][rng.random(len(z[f])) < 0.25] = np.nan
            uv[2][:8] += rng.uniform(30, 60, (8, 2))                 # 8 wrong matches in frame 2
        out, X, info = window_bundle_adjust(tracks, uv, z, K, start, sigma_px=1.0, sigma_z_rel2=0.003)
        with_depth = int(np.isfinite(np.stack(z)).any(axis=0).sum())     # a track without any depth is left out
        assert info["tracks"] == with_depth and info["cost_after"] < info["cost_before"]
        for j in (1, 2):
            err = invert(C[j]) @ out[j]
            assert np.linalg.norm(err[:3, 3]) < (1e-3 if holes else 1e-5)
            assert rotation_angle_deg(err[:3, :3]) < (0.02 if holes else 1e-3)
        assert reprojection_shift_px(X, K, start[2], out[2]) > 3.0      # the start was visibly off
    # poses held: only the points move, the poses stay where they were
    held, _, _ = window_bundle_adjust(tracks, uv, z, K, start, 1.0, 0.003, optimise_poses=False)
    assert np.allclose(held, start)


def test_rgbd_stride_ten_window_feature_gate(seq_f1):
    """SUN3D fragment 1 at stride 10, window of frames 0, 10, 20: dense odometry of the direct pair 0-20
    lands 10.1 cm from the SUN3D pose although its alignment residual is the lowest; the depth-backed SIFT
    tracks of the window disagree with it by ~4 px and the bundle-adjusted poses replace it (measured
    3.1 cm).  Frames 20, 30, 40 of fragment 2, where odometry and tracks agree, keep the odometry poses."""
    pred = get_predictor("rgbd", GeometryConfig())
    frames = [seq_f1[0], seq_f1[10], seq_f1[20]]
    out = pred.predict(frames, seq_f1.intrinsics.K)
    assert out.info["pose_source"] == "bundle adjustment"
    assert out.info["bundle_adjustment"]["shift_px"] > GeometryConfig().rgbd.window_refine_gate_px
    gt = invert(frames[2].world_from_cam) @ frames[0].world_from_cam
    err = invert(gt) @ out.cam_from_first[2]
    assert np.linalg.norm(err[:3, 3]) < 0.05, f"{np.linalg.norm(err[:3, 3]):.3f} m"


def test_rgbd_window_keeps_odometry_when_tracks_agree(seq):
    pred = get_predictor("rgbd", GeometryConfig())
    frames = [seq[20], seq[30], seq[40]]
    out = pred.predict(frames, seq.intrinsics.K)
    assert out.info["pose_source"] == "odometry"
    assert out.info["bundle_adjustment"]["shift_px"] <= GeometryConfig().rgbd.window_refine_gate_px
    for j in (1, 2):
        gt = invert(frames[j].world_from_cam) @ frames[0].world_from_cam
        err = invert(gt) @ out.cam_from_first[j]
        assert np.linalg.norm(err[:3, 3]) < 0.03 and rotation_angle_deg(err[:3, :3]) < 1.0
