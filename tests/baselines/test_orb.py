"""ORB baseline: geometric kernels on hand-made data, tracking on a real SUN3D slice, honest failures."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from gasmap.baselines.orb import Tracker, extract_features, solve_pnp, triangulate
from gasmap.core.transforms import make_T
from gasmap.io import read_tum
from gasmap.report.config import BaselineConfig
from gasmap.scenes import SceneSpec

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float) * np.radians(deg) / np.linalg.norm(axis))[0]


def _project(T, X):
    pc = X @ T[:3, :3].T + T[:3, 3]
    return np.stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]], 1)


def test_bucketing_spreads_features_over_the_grid():
    rng = np.random.default_rng(0)
    img = (rng.random((240, 320)) * 255).astype(np.uint8)
    img[:, 160:] = cv2.GaussianBlur(img[:, 160:], (0, 0), 6)      # right half nearly textureless
    conf = BaselineConfig(n_features=400, grid_cols=4, grid_rows=2)
    f = extract_features(np.dstack([img] * 3), None, conf)
    per_cell = int(np.ceil(400 / 8))
    cells = (f.uv[:, 1] * 2 / 240).astype(int) * 4 + (f.uv[:, 0] * 4 / 320).astype(int)
    counts = np.bincount(cells, minlength=8)
    assert len(f.uv) <= 400 + 8                       # compute() may keep a few extra border points
    assert counts.max() <= per_cell + 2
    assert (counts[[0, 1, 4, 5]] >= per_cell - 5).all()   # the textured half fills its cells
    assert np.isnan(f.depth_m).all() and f.desc.shape[1] == 32


def test_pnp_recovers_a_composed_pose_despite_outliers():
    rng = np.random.default_rng(1)
    X = rng.uniform([-2, -1.5, 2], [2, 1.5, 6], (200, 3))
    T = make_T(_rot([0.2, 1, 0.1], 12), [0.3, -0.1, 0.25])
    uv = _project(T, X) + rng.normal(0, 0.3, (200, 2))
    uv[:40] = rng.uniform([0, 0], [640, 480], (40, 2))   # 20 % gross outliers
    T_est, inl = solve_pnp(X, uv, K, BaselineConfig())
    assert T_est is not None
    assert np.abs(T_est[:3, 3] - T[:3, 3]).max() < 0.01
    assert np.degrees(np.arccos((np.trace(T_est[:3, :3].T @ T[:3, :3]) - 1) / 2)) < 0.2
    assert set(range(40, 200)) - set(inl) == set() or len(set(inl) & set(range(40))) <= 2


def test_triangulate_two_views_and_reject_low_parallax():
    X = np.array([[0.0, 0, 4], [1, -0.5, 5], [-1, 0.5, 3]])
    T1 = np.eye(4)
    T2 = make_T(_rot([0, 1, 0], -5), [-0.5, 0, 0])
    xyz, ok = triangulate(T1, T2, _project(T1, X), _project(T2, X), K)
    assert list(ok) == [0, 1, 2]
    np.testing.assert_allclose(xyz, X, atol=1e-6)
    # the same camera twice: no parallax, nothing accepted
    _, ok = triangulate(T1, T1, _project(T1, X), _project(T1, X), K)
    assert len(ok) == 0


def _sun3d_frames(root, stride):
    seq = SceneSpec("s", str(root), "sun3d", "rgbd").open()
    return seq, [seq[i] for i in range(0, len(seq), stride)]


def test_garbage_images_are_counted_failures_not_crashes(sun3d_fragment):
    seq, frames = _sun3d_frames(sun3d_fragment, 5)
    tr = Tracker(seq.intrinsics.K, "rgbd", BaselineConfig(relocalize_tries=1))
    rng = np.random.default_rng(0)
    H, W = frames[0].color.shape[:2]
    stream = [(f.color, f.depth_m) for f in frames[:3]]
    stream += [((rng.random((H, W, 3)) * 255).astype(np.uint8), rng.uniform(1, 3, (H, W)).astype(np.float32)),
               (np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.float32)),
               ((rng.random((H, W, 3)) * 255).astype(np.uint8), np.zeros((H, W), np.float32))]
    stream += [(f.color, f.depth_m) for f in frames[3:6]]
    status = [tr.track(i, c, d).status for i, (c, d) in enumerate(stream)]
    assert tr.stats.tracking_failures == 1           # one loss event ...
    assert tr.stats.lost_frames >= 3                 # ... and the three garbage frames have no pose
    assert status[:3] == ["init", "tracked", "tracked"]
    assert not any(tr.results[i].ok for i in (3, 4, 5))
    assert tr.results[-1].ok                         # relocalised or re-initialised on real frames again
    assert set(tr.poses()) == {i for i, r in enumerate(tr.results) if r.ok}


def test_rgbd_stage_on_sun3d_fragment(sun3d_fragment, tmp_path):
    from gasmap.baselines.stage import run
    from gasmap.subsample import run as subsample
    from gasmap.subsample_config import SubsampleConfig

    spec = SceneSpec("sun3d_f2", str(sun3d_fragment), "sun3d", "rgbd")
    frames = subsample(spec.open(), tmp_path / "frames.csv", SubsampleConfig(stride=3))
    out = run(spec, frames, tmp_path / "baseline", BaselineConfig())
    m = json.loads((out / "metrics.json").read_text())
    # measured 2026-12-16: ATE 0.016 m (SE3), 17/17 tracked, 2.4k map points after ORB-SLAM's fusing and
    # culling (12.9k before the map policy), completion 21 % at 5 cm (43 % before)
    assert m["tracking_failures"] == 0 and m["tracked_keyframes"] == 17
    assert m["ate_rmse_m"] < 0.05
    assert 0.9 < m["sim3_scale"] < 1.1
    assert m["rpe_rot_deg"] < 2.0
    for key in ("ate_sim3_rmse_m", "rpe_trans_m", "recon_accuracy_m", "recon_completion_m",
                "recon_completion_ratio_5cm", "keyframes_per_s", "points"):
        assert m[key] is not None, key
    assert m["recon_reference"] == "gt_depth_fused_with_gt_poses"
    assert 0.0 < m["recon_completion_ratio_5cm"] < 1.0
    stamps, poses = read_tum(out / "trajectory.tum")
    assert len(stamps) == 17
    import open3d as o3d
    assert len(o3d.io.read_point_cloud(str(out / "sparse_map.ply")).points) == m["points"] > 1000
    assert m["points_culled"] > m["points"] and m["points_fused"] > 0
    assert 0 < m["points_pending_cull"] < m["points"]


def test_mono_stage_initialises_and_tracks_or_reports(sun3d_fragment, tmp_path):
    from gasmap.baselines.stage import run
    from gasmap.subsample import run as subsample
    from gasmap.subsample_config import SubsampleConfig

    spec = SceneSpec("sun3d_f2_mono", str(sun3d_fragment), "sun3d", "mono")
    frames = subsample(spec.open(), tmp_path / "frames.csv", SubsampleConfig(stride=3))
    out = run(spec, frames, tmp_path / "baseline", BaselineConfig())
    m = json.loads((out / "metrics.json").read_text())
    assert m["segments"] >= 1                         # the two-view initialisation succeeded
    assert m["tracked_keyframes"] + m["lost_frames"] == 17
    assert m["tracked_keyframes"] >= 10
    # measured 2026-12-12: Sim(3) ATE 0.013-0.024 m over the 0.75 m path (16/17 tracked)
    assert m["ate_sim3_rmse_m"] < 0.12
    assert len(read_tum(out / "trajectory.tum")[0]) == m["tracked_keyframes"]



def test_a_baseline_that_tracks_nothing_writes_an_empty_map(sun3d_fragment, tmp_path):
    """One keyframe (or two without overlap: TUM fr3 at the default stride) cannot initialise a monocular
    map: the stage still writes its outputs, a PLY of 0 vertices included, and says why in its metrics."""
    import open3d as o3d
    from gasmap.baselines.stage import run
    from gasmap.subsample import run as subsample
    from gasmap.subsample_config import SubsampleConfig

    spec = SceneSpec("sun3d_f2_mono", str(sun3d_fragment), "sun3d", "mono")
    frames = subsample(spec.open(), tmp_path / "frames.csv", SubsampleConfig(stride=60))
    out = run(spec, frames, tmp_path / "baseline", BaselineConfig())
    m = json.loads((out / "metrics.json").read_text())
    assert m["tracked_keyframes"] == 0 and m["ate_rmse_m"] is None and m["na_reasons"]
    assert len(o3d.io.read_point_cloud(str(out / "sparse_map.ply")).points) == 0
    assert (out / "sparse_map.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\n")
    assert read_tum(out / "trajectory.tum")[0].size == 0

def test_stage_refuses_bad_inputs(sun3d_fragment, tmp_path):
    from gasmap.baselines.stage import run
    from gasmap.errors import InputError

    spec = SceneSpec("s", str(sun3d_fragment), "sun3d", "rgbd")
    csv = tmp_path / "frames.csv"
    csv.write_text("index,frame_id,timestamp,source_path\n0,a,0.0,x\n999,b,1.0,y\n")
    with pytest.raises(InputError, match="999"):
        run(spec, csv, tmp_path / "out", BaselineConfig())
    assert not (tmp_path / "out").exists()
    csv.write_text("index,frame_id\n0,a\n")
    with pytest.raises(InputError, match="header"):
        run(spec, csv, tmp_path / "out", BaselineConfig())


def test_baseline_config_is_strict():
    from gasmap import config
    from gasmap.errors import ConfigError
    with pytest.raises(ConfigError, match="n_featurez"):
        config.parse_section("baseline", {"n_featurez": 10})
    with pytest.raises(ConfigError):
        config.parse_section("baseline", {"min_depth_m": 7.0})
    assert config.parse_section("baseline", '{"local_window": 4}').local_window == 4


def _ba_scene(rng, n_kf=4, n_pts=150):
    X = rng.uniform([-2, -1.5, 3], [2, 1.5, 6], (n_pts, 3))
    poses = [make_T(_rot([0, 1, 0], 3 * i), [-0.15 * i, 0.02 * i, 0.05 * i]) for i in range(n_kf)]
    obs_kf, obs_pt, obs_uv, obs_z = [], [], [], []
    for i, T in enumerate(poses):
        uv = _project(T, X)
        z = X @ T[2, :3] + T[2, 3]
        obs_kf.append(np.full(n_pts, i)); obs_pt.append(np.arange(n_pts)); obs_uv.append(uv); obs_z.append(z)
    return X, np.stack(poses), [np.concatenate(a) for a in (obs_kf, obs_pt, obs_uv, obs_z)]


def test_bundle_problem_jacobian_matches_finite_differences():
    from scipy.optimize._numdiff import approx_derivative

    from gasmap.baselines.orb import BundleProblem
    rng = np.random.default_rng(3)
    X, poses, (kf, pt, uv, z) = _ba_scene(rng, n_kf=3, n_pts=12)
    z[::3] = np.nan                                         # some observations without depth
    prob = BundleProblem(poses, 1, X + rng.normal(0, 0.02, X.shape), kf, pt, uv, z, K)
    x = prob.x0.copy()
    J = prob.jacobian(x).toarray()
    J_num = approx_derivative(prob.residuals, x, method="3-point")
    np.testing.assert_allclose(J, J_num, atol=1e-4 * np.abs(J_num).max())


def test_bundle_problem_recovers_perturbed_poses_and_points():
    from gasmap.baselines.orb import BundleProblem
    rng = np.random.default_rng(4)
    X, poses, (kf, pt, uv, z) = _ba_scene(rng)
    noisy = poses.copy()
    for i in range(1, len(noisy)):                          # pose 0 stays fixed (the gauge)
        noisy[i] = make_T(_rot(rng.normal(size=3), 0.5), [0.01, -0.01, 0.02]) @ noisy[i]
    X_noisy = X + rng.normal(0, 0.03, X.shape)
    prob = BundleProblem(noisy, 1, X_noisy, kf, pt, uv + rng.normal(0, 0.2, uv.shape), z, K)
    before = np.median(np.linalg.norm(prob.residuals(prob.x0)[:2 * len(kf)].reshape(-1, 2), axis=1))
    T, Xs, err = prob.solve(max_nfev=30)
    assert before > 3 and np.median(err) < 0.5             # pixels
    for i in range(len(poses)):
        assert np.abs(T[i][:3, 3] - poses[i][:3, 3]).max() < 5e-3
    np.testing.assert_allclose(T[0], noisy[0])             # the fixed pose did not move
    assert np.median(np.linalg.norm(Xs - X, axis=1)) < 0.03        # points 3-6 m away, 0.45 m baseline


def _tracker_with_points(first_kf, n_obs, n_visible, n_found):
    """A tracker whose map holds hand-made points of segment 0, all in the recent list."""
    tr = Tracker(K, "rgbd", BaselineConfig())
    tr._segment = 0
    n = len(first_kf)
    for i in range(n):
        tr.map.add(np.zeros((1, 3)), np.zeros((1, 32), np.uint8), np.zeros((1, 3), np.uint8), 0, first_kf[i],
                   n_obs[i])
    tr.map.n_visible[:] = n_visible
    tr.map.n_found[:] = n_found
    tr._recent = np.arange(n)
    return tr


def test_map_culling_follows_orbslam_rule():
    # at keyframe 5: age 5-first_kf; cull when found/visible < 0.25, or age >= 2 with < 3 observing keyframes
    first_kf = [3, 3, 4, 5, 2, 1]
    n_obs = [2, 3, 1, 1, 3, 4]
    n_visible = [3, 3, 2, 1, 4, 5]
    n_found = [2, 3, 1, 1, 3, 1]
    tr = _tracker_with_points(first_kf, n_obs, n_visible, n_found)
    tr._cull_recent_points(5)
    # 0: age 2, 2 keyframes -> culled; 1: age 2, 3 keyframes -> kept; 2, 3: too young -> kept;
    # 4: age 3, kept and no longer tested; 5: found in 1 of 5 visible keyframes (20 %) -> culled
    assert tr.map.culled.tolist() == [True, False, False, False, False, True]
    assert sorted(tr._recent.tolist()) == [1, 2, 3]
    assert tr.map.good().tolist() == [1, 2, 3, 4]
    assert tr.stats.culled_points == 2


def test_sun3d_map_is_one_point_per_landmark_that_survived_culling(sun3d_fragment):
    seq, frames = _sun3d_frames(sun3d_fragment, 10)
    tr = Tracker(seq.intrinsics.K, "rgbd", BaselineConfig())
    n_depth = 0
    for i, f in enumerate(frames):
        assert tr.track(i, f.color, f.depth_m).ok
        n_depth += int(np.isfinite(tr.keyframes[-1].feats.depth_m).sum())
    m, good = tr.map, tr.map.good()
    last = len(tr.keyframes) - 1
    tested = good[last - m.first_kf[good] >= 2]
    # every point old enough to be tested is seen by >= 3 keyframes and found in >= 25 % of those that see it
    assert len(tested) > 100 and (m.n_obs[tested] >= 3).all()
    assert (m.n_found[good] >= 0.25 * m.n_visible[good]).all()
    assert (m.n_obs[good] <= len(tr.keyframes)).all()
    # fused duplicates are out of the map and point at a kept landmark
    assert tr.stats.fused_points > 0 and tr.stats.culled_points > 0
    assert (m.root[good] == good).all()
    assert len(good) + tr.stats.culled_points + tr.stats.fused_points <= len(m)
    # far fewer points than depth-backed keypoints: not every keypoint of every keyframe back-projected
    assert len(good) < 0.5 * n_depth
    assert tr.points_pending_cull == int((last - m.first_kf[good] < 2).sum())
