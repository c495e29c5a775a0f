"""Triplet engine conventions on hand-composed poses, scale estimation, ICP rejection, failure handling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.camera import Intrinsics
from gasmap.core.transforms import invert, make_T
from gasmap.datasets.base import Frame, FrameInfo
from gasmap.errors import InputError, PredictorFailure, RetryDeferred, TooLittleMotion
from gasmap.geometry.config import GeometryConfig
from gasmap.geometry.engine import (TripletEngine, chain, confidence_filter, estimate_scale, frame_cloud,
                                    mean_pose, read_windows_csv, refine_icp, truncated_cost, write_windows_csv)
from gasmap.geometry.predictor import Predictor, WindowPrediction
from gasmap.io import read_keyframe


def _T(rx, ry, rz, t):
    return make_T(Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix(), t)


def test_chain_is_T_prev_times_E_inverse():
    world_from_first = _T(5, -10, 30, [1.0, 2.0, 0.5])
    world_from_new = _T(-3, 20, 10, [1.3, 1.8, 0.7])
    E = invert(world_from_new) @ world_from_first          # cam_new_from_first, what a predictor returns
    assert np.allclose(chain(world_from_first, E), world_from_new, atol=1e-12)
    # a point seen in the new camera lands at the same world point either way
    p_new = np.array([0.1, -0.2, 2.0, 1.0])
    assert np.allclose(chain(world_from_first, E) @ p_new, world_from_first @ invert(E) @ p_new)
    # an up-to-scale predictor returns E with translation / s; chain(..., s) undoes it
    E_pred = E.copy()
    E_pred[:3, 3] /= 2.5
    assert np.allclose(chain(world_from_first, E_pred, 2.5), world_from_new, atol=1e-12)


def test_mean_pose_of_two_rotations_about_one_axis():
    A = _T(0, 0, 10, [0, 0, 0])
    B = _T(0, 0, 30, [2, 0, 0])
    M = mean_pose([A, B])
    assert np.allclose(M[:3, :3], Rotation.from_euler("z", 20, degrees=True).as_matrix(), atol=1e-9)
    assert np.allclose(M[:3, 3], [1, 0, 0])


def test_estimate_scale_known_factor_with_outliers():
    rng = np.random.default_rng(1)
    pred = rng.uniform(0.5, 3.0, size=(2, 30, 40)).astype(np.float32)
    ref = 2.5 * pred
    ref[0, :3] = rng.uniform(0.1, 10, size=(3, 40))       # 5% garbage
    ref[1, :, :5] = 0                                      # invalid pixels are ignored
    s, info = estimate_scale(list(ref), list(pred), min_pixels=100)
    assert s == pytest.approx(2.5, rel=1e-6)
    assert info["scale_method"] == "depth_ratio"


def test_estimate_scale_falls_back_to_shared_translation():
    # two shared frames 0.6 m apart in the world; the prediction puts them 0.2 apart -> s = 3
    ref_poses = [np.eye(4), make_T(np.eye(3), [0.6, 0, 0])]
    pred = [np.eye(4), invert(make_T(np.eye(3), [0.2, 0, 0]))]   # cam_from_first
    no_depth = [np.zeros((4, 4), np.float32)] * 2
    s, info = estimate_scale(no_depth, no_depth, ref_poses, pred, min_pixels=10)
    assert s == pytest.approx(3.0)
    assert info["scale_method"] == "translation_ratio"
    with pytest.raises(PredictorFailure, match="cannot estimate the window scale"):
        estimate_scale(no_depth, no_depth, min_pixels=10)


def test_estimate_scale_auto_cross_checks_depth_and_translation():
    # shared frames 0.6 m apart in the world, 0.2 apart predicted -> translation ratio 3; depth ratio 3 as well
    ref_poses = [np.eye(4), make_T(np.eye(3), [0.6, 0, 0])]
    pred_E = [np.eye(4), invert(make_T(np.eye(3), [0.2, 0, 0]))]
    rng = np.random.default_rng(2)
    pred = rng.uniform(0.5, 3.0, size=(2, 20, 30)).astype(np.float32)
    conf = np.ones_like(pred)
    ref = 3.0 * pred
    ref[0, :10] = 0.1 * pred[0, :10]            # a third of frame 0's pixels are garbage ...
    conf[0, :10] = 0.01                         # ... and the predictor says so
    kw = dict(min_pixels=50, pred_confs=list(conf), conf_percentile=30, source="auto", max_disagreement=0.1)
    s, info = estimate_scale(list(ref), list(pred), ref_poses, pred_E, **kw)
    assert s == pytest.approx(3.0) and info["scale_method"] == "translation_ratio"
    assert info["scale_depth"] == pytest.approx(3.0, rel=1e-6)        # garbage masked by confidence
    assert info["scale_disagreement"] == pytest.approx(0.0, abs=1e-6)
    # depth says 1.5, translation says 3: an inconsistent window
    with pytest.raises(PredictorFailure, match="scale inconsistent"):
        estimate_scale(list(ref / 2), list(pred), ref_poses, pred_E, **kw)
    # a shared baseline below min_baseline_m is not used: the depth ratio decides
    s, info = estimate_scale(list(ref / 2), list(pred), ref_poses, pred_E, **{**kw, "min_baseline_m": 1.0})
    assert s == pytest.approx(1.5, rel=1e-6) and info["scale_method"] == "depth_ratio"


def test_truncated_cost_by_hand():
    # half the points inliers at 1 cm rms, half outliers at the 5 cm radius: 0.5 * 1e-4 + 0.5 * 25e-4
    assert truncated_cost(0.5, 0.01, 0.05) == pytest.approx(13e-4)
    assert truncated_cost(0.0, float("nan"), 0.05) == pytest.approx(25e-4)


def test_confidence_filter_drops_lowest_percentile():
    depth = np.ones((2, 5), np.float32)
    depth[1, 4] = 0                                            # invalid, not counted
    conf = np.array([[1, 2, 3, 4, 5], [6, 7, 8, 9, 0]], np.float32)
    out = confidence_filter(depth, conf, 50.0)                 # median of 1..9 is 5
    assert (out[0, :4] == 0).all() and (out[0, 4] == 1) and (out[1, :4] == 1).all()
    assert np.array_equal(confidence_filter(depth, conf, 0.0), depth)


def _box_depth(world_from_cam, K, W=64, H=48):
    """Depth of a camera inside a 4×3×3 m box room (ray casting against the six walls)."""
    us, vs = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us, float)], -1)
    R, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
    d_world = rays @ R.T
    lo, hi = np.array([-2.0, -1.5, -1.5]), np.array([2.0, 1.5, 1.5])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - c) / d_world
        t2 = (hi - c) / d_world
    t = np.where(t1 > 0, t1, np.inf)
    t = np.minimum(t, np.where(t2 > 0, t2, np.inf)).min(-1)
    return t.astype(np.float32)                                 # z-depth since rays have z = 1


class FakeMonoPredictor(Predictor):
    """Up-to-scale predictor that knows the truth: exact poses and depth, each window at a random scale.
    Raises PredictorFailure for windows containing ``fail_frames`` (except in 2-frame relocalisation
    windows when ``reloc_ok``)."""

    name = "fake"
    metric = False

    def __init__(self, truth, K, fail_frames=(), reloc_ok=True, seed=0, twist_frames=()):
        self.truth, self.Kmat = truth, K
        self.fail, self.reloc_ok = set(fail_frames), reloc_ok
        self.twist = set(twist_frames)      # 3-frame windows ending here get a 6 deg error on their 2nd frame
        self.rng = np.random.default_rng(seed)
        self.calls = []

    def predict(self, frames, K):
        idx = [f.index for f in frames]
        self.calls.append(idx)
        if self.fail & set(idx) and not (self.reloc_ok and len(frames) == 2 and idx[-1] in self.fail):
            raise PredictorFailure(f"injected failure in window {idx}")
        s = float(self.rng.uniform(0.3, 3.0))                  # the window's unknown scale
        first = self.truth[idx[0]]
        E = np.stack([invert(self.truth[i]) @ first for i in idx])
        E[:, :3, 3] /= s
        if len(frames) == 3 and idx[-1] in self.twist:
            E[1] = _T(0, 6, 0, [0, 0, 0]) @ E[1]
        depth = np.stack([f.depth_m / s for f in frames])
        return WindowPrediction(cam_from_first=E, K=np.tile(self.Kmat, (len(frames), 1, 1)), depth_m=depth,
                                conf=np.ones_like(depth), metric=False)


def _frames(n=8, W=64, H=48):
    K = np.array([[50.0, 0, W / 2 - 0.5], [0, 50.0, H / 2 - 0.5], [0, 0, 1]])
    truth = [_T(0, 8 * i, 2 * i, [0.15 * i, 0.02 * i, 0.0]) for i in range(n)]
    rng = np.random.default_rng(0)
    frames = []
    for i, T in enumerate(truth):
        info = FrameInfo(i, f"f{i}", i / 30, None, None, T)
        color = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)
        frames.append(Frame(info, color, _box_depth(T, K, W, H), Intrinsics.from_K(K, W, H)))
    return frames, truth, K


def test_engine_recovers_trajectory_from_up_to_scale_windows(tmp_path):
    frames, truth, K = _frames()
    pred = FakeMonoPredictor(truth, K)
    conf = GeometryConfig(conf_percentile=0.0, icp=False)      # exact chaining; ICP is checked below
    res = TripletEngine(pred, conf, tmp_path / "kf", K).run(frames)
    assert [c for c in pred.calls[:2]] == [[0, 1, 2], [1, 2, 3]]          # windows of 3 sliding by one
    est = np.stack([k.world_from_cam for k in res.keyframes])
    # world = first camera, scale = the first window's: recover both from frame 0 and 1
    gt_rel = np.stack([invert(truth[0]) @ T for T in truth])
    s0 = np.linalg.norm(est[1][:3, 3]) / np.linalg.norm(gt_rel[1][:3, 3])
    for e, g in zip(est, gt_rel):
        assert np.allclose(e[:3, :3], g[:3, :3], atol=1e-5)
        assert np.allclose(e[:3, 3], s0 * g[:3, 3], atol=1e-4)
    assert res.windows[0].scale_method == "first_window"
    assert all(w.scale_method == "translation_ratio" for w in res.windows[1:])     # geometry.scale_source=auto
    assert all(abs(w.scale_depth / w.scale_translation - 1) < 1e-4 for w in res.windows[1:])
    assert res.failures == 0 and res.segments == 1
    kf = read_keyframe(res.keyframes[5].path)
    assert np.allclose(kf.cam_from_world, invert(est[5]))
    assert kf.frame_index == 5
    # the depth stored is in world scale: s0 times the true depth
    assert np.allclose(kf.depth_m, s0 * frames[5].depth_m, rtol=1e-4)
    # with ICP on (non-metric predictor) the refinement runs on every window after the first, is accepted
    # and keeps the poses within a few millimetres (true scale) at 128×96
    frames, truth, K = _frames(8, 128, 96)
    res_icp = TripletEngine(FakeMonoPredictor(truth, K),
                            GeometryConfig(conf_percentile=0.0, icp=True, icp_voxel_m=0.03),
                            tmp_path / "kf2", K).run(frames)
    # from exact poses a refinement may only be accepted when it lowers the residual; otherwise the
    # (exact) predicted pose is kept and the reason recorded
    assert all(w.icp_status in ("accepted", "rejected") for w in res_icp.windows[1:])
    assert all("no residual reduction" in w.icp_reason for w in res_icp.windows[1:] if w.icp_status == "rejected")
    assert res_icp.failures == 0
    est2 = np.stack([k.world_from_cam for k in res_icp.keyframes])
    s2 = np.linalg.norm(est2[1][:3, 3]) / np.linalg.norm(gt_rel[1][:3, 3])
    assert np.abs(est2[:, :3, 3] / s2 - gt_rel[:, :3, 3]).max() < 0.01


def test_engine_relocalises_then_drops_then_starts_a_segment(tmp_path):
    frames, truth, K = _frames(12)
    conf = GeometryConfig(conf_percentile=0.0, relocalise_keyframes=2)
    # frame 4: the 3-frame window fails, the 2-frame relocalisation works
    res = TripletEngine(FakeMonoPredictor(truth, K, fail_frames={4}), conf, tmp_path / "a", K).run(frames)
    st = {w.new_frame: w.status for w in res.windows}
    assert st[4] == "relocalised" and len(res.keyframes) == 12
    # frames 5 and 6 fail always: dropped twice -> tracking lost -> new segment from frame 7 on
    pred = FakeMonoPredictor(truth, K, fail_frames={5, 6}, reloc_ok=False)
    res = TripletEngine(pred, conf, tmp_path / "b", K).run(frames)
    st = {w.new_frame: w.status for w in res.windows}
    assert st[5] == "dropped" and st[6] == "dropped"
    kept = [k.frame_index for k in res.keyframes]
    assert 5 not in kept and 6 not in kept and len(kept) == 10
    assert res.segments == 2
    assert [k.segment for k in res.keyframes if k.frame_index >= 7] == [1] * 5
    assert any(w.status == "segment_start" for w in res.windows)
    path = write_windows_csv(tmp_path / "windows.csv", res.windows)
    rows = read_windows_csv(path)
    assert [r["status"] for r in rows].count("dropped") == 2
    assert all(r["failure"] for r in rows if r["status"] == "dropped")


def test_engine_relocalises_a_window_that_contradicts_the_stored_shared_rotation(tmp_path):
    frames, truth, K = _frames(8)
    pred = FakeMonoPredictor(truth, K, twist_frames={5})
    res = TripletEngine(pred, GeometryConfig(conf_percentile=0.0, icp=False), tmp_path / "kf", K).run(frames)
    w5 = next(w for w in res.windows if w.new_frame == 5)
    assert w5.status == "relocalised" and "shared_max_rotation_deg" in w5.failure
    assert w5.frames == "4-5"
    ok = [w for w in res.windows if w.status == "ok"]
    assert ok and all(w.shared_rot_err_deg < 1e-3 for w in ok)
    # the twisted window left no trace: the trajectory is exact up to the first window's scale
    est = np.stack([k.world_from_cam for k in res.keyframes])
    gt_rel = np.stack([invert(truth[0]) @ T for T in truth])
    s0 = np.linalg.norm(est[1][:3, 3]) / np.linalg.norm(gt_rel[1][:3, 3])
    assert np.abs(est[:, :3, 3] - s0 * gt_rel[:, :3, 3]).max() < 1e-4
    rows = read_windows_csv(write_windows_csv(tmp_path / "windows.csv", res.windows))
    row5 = next(r for r in rows if r["new_frame"] == "5")
    assert "by 6.00 deg" in row5["failure"] and row5["status"] == "relocalised"


def test_engine_with_too_few_placeable_frames_is_an_input_error(tmp_path):
    frames, truth, K = _frames(3)
    pred = FakeMonoPredictor(truth, K, fail_frames={0, 1, 2}, reloc_ok=False)
    with pytest.raises(InputError, match="keyframe"):
        TripletEngine(pred, GeometryConfig(), tmp_path, K).run(frames)


def test_icp_accepts_a_small_offset_and_rejects_garbage():
    W, H = 64, 48
    K = np.array([[50.0, 0, W / 2 - 0.5], [0, 50.0, H / 2 - 0.5], [0, 0, 1]])
    T = _T(10, 20, 0, [0.3, 0.1, 0.0])
    depth = _box_depth(T, K, W, H)
    conf = GeometryConfig(icp_voxel_m=0.05, icp_max_correspondence_m=0.1)
    target = frame_cloud(depth, K, 0.05, stride=1, world_from_cam=T)
    source = frame_cloud(depth, K, 0.05, stride=1)
    init = T @ _T(0.5, -0.5, 0.3, [0.02, -0.01, 0.015])
    res = refine_icp(source, target, init, conf)
    assert res.accepted, res.reason
    assert np.linalg.norm(res.world_from_cam[:3, 3] - T[:3, 3]) < 0.01
    # already aligned (zero residual): whatever ICP reports, the pose stays where it was
    same = refine_icp(source, target, T, conf)
    assert np.allclose(same.world_from_cam, T, atol=1e-6)
    # garbage: random points far from any surface
    import open3d as o3d
    junk = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).uniform(-5, 5, (500, 3))))
    bad = refine_icp(junk, target, T, conf)
    assert not bad.accepted and "fitness" in bad.reason
    assert np.array_equal(bad.world_from_cam, T)


class RefiningFake(FakeMonoPredictor):
    """Fake whose global refinement moves every keyframe by a known offset and doubles its depth."""

    def refine_trajectory(self, frame_index, world_from_cam, K):
        from gasmap.geometry.predictor import TrajectoryRefinement
        self.refined = (list(frame_index), np.array(world_from_cam))
        out = np.array(world_from_cam)
        out[:, 0, 3] += 0.5
        return TrajectoryRefinement(out, np.full(len(out), 2.0), {"note": "shifted"})


def test_engine_applies_the_predictors_global_refinement(tmp_path):
    frames, truth, K = _frames(6)
    pred = RefiningFake(truth, K)
    res = TripletEngine(pred, GeometryConfig(conf_percentile=0.0, icp=False), tmp_path / "kf", K).run(frames)
    order, chained = pred.refined
    assert order == [0, 1, 2, 3, 4, 5]
    est = np.stack([k.world_from_cam for k in res.keyframes])
    assert np.allclose(est[:, 0, 3], chained[:, 0, 3] + 0.5) and np.allclose(est[:, 1:3, 3], chained[:, 1:3, 3])
    assert res.refinement == [{"segment": 0, "note": "shifted"}]
    # the scratch store holds the refined pose and the rescaled depth: twice the chain's world-scale depth
    s0 = np.linalg.norm(chained[1][:3, 3]) / np.linalg.norm((invert(truth[0]) @ truth[1])[:3, 3])
    kf = read_keyframe(res.keyframes[3].path)
    assert np.allclose(kf.cam_from_world, invert(est[3]))
    assert np.allclose(kf.depth_m, 2.0 * s0 * frames[3].depth_m, rtol=1e-4)
    # odometry edges follow the refined poses
    e = next(e for e in res.edges if e["source"] == 2 and e["target"] == 3)
    assert np.allclose(e["target_from_source"], invert(est[3]) @ est[2])


class RejectingFake(FakeMonoPredictor):
    """Fake whose global refinement ran but was rejected: statistics only, no poses."""

    def refine_trajectory(self, frame_index, world_from_cam, K):
        from gasmap.geometry.predictor import TrajectoryRefinement
        return TrajectoryRefinement(None, None, {"accepted": False, "focal_estimate_px": 510.0,
                                                 "focal_in_use_px": float(K[0, 0])})


def test_engine_keeps_the_chain_but_reports_a_rejected_refinement(tmp_path):
    frames, truth, K = _frames(6)
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    plain = TripletEngine(FakeMonoPredictor(truth, K), conf, tmp_path / "a", K).run(frames)
    res = TripletEngine(RejectingFake(truth, K), conf, tmp_path / "b", K).run(frames)
    assert plain.refinement == [] and plain.focal_check() == {}
    assert np.allclose(np.stack([k.world_from_cam for k in res.keyframes]),
                       np.stack([k.world_from_cam for k in plain.keyframes]))
    assert res.refinement[0]["accepted"] is False and res.refinement[0]["segment"] == 0
    # the focal estimate survives the rejection, so the stage can still refit K
    assert res.focal_check()["focal_estimate_px"] == 510.0
    assert res.refit_K(K, 0.015)[0, 0] == pytest.approx(510.0)
    kf = read_keyframe(res.keyframes[3].path)
    assert np.allclose(kf.cam_from_world, invert(res.keyframes[3].world_from_cam))


class PairwiseOnlyFake(FakeMonoPredictor):
    """Full windows holding both frames of a pair in ``apart`` fail (their views overlap only pairwise);
    everything else is exact."""

    def __init__(self, truth, K, apart):
        super().__init__(truth, K)
        self.apart = [set(p) for p in apart]

    def predict(self, frames, K):
        idx = {f.index for f in frames}
        if len(frames) == 3 and any(p <= idx for p in self.apart):
            raise PredictorFailure(f"views overlap only pairwise in {sorted(idx)}")
        return super().predict(frames, K)


def _exact_up_to_scale(res, truth):
    est = {k.frame_index: k.world_from_cam for k in res.keyframes}
    first = min(est)
    s0 = None
    for i, T in sorted(est.items()):
        g = invert(truth[first]) @ truth[i]
        if i != first:
            s0 = s0 or np.linalg.norm(T[:3, 3]) / np.linalg.norm(g[:3, 3])
            assert np.allclose(T[:3, :3], g[:3, :3], atol=1e-5) and np.allclose(T[:3, 3], s0 * g[:3, 3], atol=1e-4)


def test_engine_bridges_a_failed_window_with_frames_between_keyframes(tmp_path):
    """Keyframes every 4th frame of a 17-frame video; windows holding frames 4 and 12, or 8 and 12, fail.
    With the video at hand the engine places frame 10 (the middle of 8 and 12), then 11 (the middle of
    10 and 12, as [8, 10, 12] still fails), then 12 in the window [10, 11, 12]; without it, frame 12 is
    re-localised by a 2-frame window."""
    video, truth, K = _frames(17)
    keys = video[::4]
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    pred = PairwiseOnlyFake(truth, K, apart=[(4, 12), (8, 12)])
    res = TripletEngine(pred, conf, tmp_path / "a", K, fetch=lambda i: video[i]).run(keys)
    assert [k.frame_index for k in res.keyframes] == [0, 4, 8, 10, 11, 12, 16]
    status = {w.new_frame: w.status for w in res.windows}
    assert status[10] == status[11] == "bridge" and status[12] == "bridged" and status[16] == "ok"
    w12 = next(w for w in res.windows if w.new_frame == 12)
    assert w12.frames == "10-11-12" and "overlap only pairwise" in w12.failure and "[10, 11]" in w12.failure
    assert res.failures == 1 and res.segments == 1
    _exact_up_to_scale(res, truth)
    # one level of bisection is not enough here: 10 is placed, 12 is re-localised against the keyframes
    res1 = TripletEngine(PairwiseOnlyFake(truth, K, apart=[(4, 12), (8, 12)]),
                         GeometryConfig(conf_percentile=0.0, icp=False, bridge_depth=1), tmp_path / "b", K,
                         fetch=lambda i: video[i]).run(keys)
    assert [k.frame_index for k in res1.keyframes] == [0, 4, 8, 10, 12, 16]
    w12 = next(w for w in res1.windows if w.new_frame == 12)
    assert w12.status == "relocalised" and "bridge keyframe(s) [10] placed, the frame still fails" in w12.failure
    _exact_up_to_scale(res1, truth)
    # without the video (or with bridge_depth 0) the keyframes are all there is
    for fetch, depth in ((None, 2), (lambda i: video[i], 0), (lambda i: None, 2)):
        res0 = TripletEngine(PairwiseOnlyFake(truth, K, apart=[(4, 12), (8, 12)]),
                             GeometryConfig(conf_percentile=0.0, icp=False, bridge_depth=depth), tmp_path / "c", K,
                             fetch=fetch).run(keys)
        assert [k.frame_index for k in res0.keyframes] == [0, 4, 8, 12, 16]
        assert {w.new_frame: w.status for w in res0.windows}[12] == "relocalised"
    # frames that are too close already are not bridged: frames between them cannot help

    class TooClose(PairwiseOnlyFake):
        def predict(self, frames, K):
            try:
                return super().predict(frames, K)
            except PredictorFailure as exc:
                raise TooLittleMotion(str(exc)) from None

    fetched = []
    res2 = TripletEngine(TooClose(truth, K, apart=[(4, 12), (8, 12)]), conf, tmp_path / "d", K,
                         fetch=lambda i: fetched.append(i) or video[i]).run(keys)
    assert fetched == [] and {w.new_frame: w.status for w in res2.windows}[12] == "relocalised"


class WeakFake(FakeMonoPredictor):
    """Windows whose last two frames are a pair in ``weak`` are reported weak and place their last frame
    at ``short`` times its true offset from the first; 3-frame windows holding a set in ``fail`` fail."""

    def __init__(self, truth, K, weak, fail=(), short=0.7):
        super().__init__(truth, K)
        self.weak, self.failing, self.short = {tuple(p) for p in weak}, [set(p) for p in fail], short

    def predict(self, frames, K):
        idx = [f.index for f in frames]
        if len(frames) == 3 and any(p <= set(idx) for p in self.failing):
            raise PredictorFailure(f"bundle adjustment diverged in {idx}")
        pred = super().predict(frames, K)
        if tuple(idx[-2:]) in self.weak:
            pred.cam_from_first[-1][:3, 3] *= self.short
            pred.weak = f"frame {idx[-1]}: few matches with {idx[-2]}"
        return pred


def _centre_error(res, truth, frame_index):
    """Distance of a keyframe's centre from the truth, the trajectory aligned on its first two keyframes."""
    est = {k.frame_index: k.world_from_cam for k in res.keyframes}
    a, b = sorted(est)[:2]
    s = np.linalg.norm(truth[b][:3, 3] - truth[a][:3, 3]) / np.linalg.norm(est[b][:3, 3] - est[a][:3, 3])
    g = invert(truth[a]) @ truth[frame_index]
    return float(np.linalg.norm(s * est[frame_index][:3, 3] - g[:3, 3]))


def test_engine_bridges_a_window_the_predictor_reports_weak(tmp_path):
    """Keyframes every 4th frame; the window ending 8 -> 12 is weak (its frame 12 comes out 30 % short).
    With the video, the frame midway (10) is placed first and 12 then in the window [8, 10, 12], exactly;
    with geometry.bridge_weak off (or no video) the weak placement stands."""
    video, truth, K = _frames(17)
    keys = video[::4]
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    res = TripletEngine(WeakFake(truth, K, weak=[(8, 12)]), conf, tmp_path / "a", K,
                        fetch=lambda i: video[i]).run(keys)
    assert [k.frame_index for k in res.keyframes] == [0, 4, 8, 10, 12, 16]
    status = {w.new_frame: w.status for w in res.windows}
    assert status[10] == "bridge" and status[12] == "bridged" and status[16] == "ok"
    w12 = next(w for w in res.windows if w.new_frame == 12)
    assert w12.frames == "8-10-12" and "few matches with 8" in w12.weak and "bridge keyframe 10" in w12.weak
    assert res.failures == 0
    _exact_up_to_scale(res, truth)
    for r in res.windows:       # the weak window's own (discarded) placement is not listed
        assert r.frames != "4-8-12"
    for fetch, on in ((lambda i: video[i], False), (None, True)):
        res0 = TripletEngine(WeakFake(truth, K, weak=[(8, 12)]), GeometryConfig(conf_percentile=0.0, icp=False,
                             bridge_weak=on), tmp_path / "b", K, fetch=fetch).run(keys)
        assert [k.frame_index for k in res0.keyframes] == [0, 4, 8, 12, 16]
        assert "few matches" in next(w for w in res0.windows if w.new_frame == 12).weak
        assert _centre_error(res0, truth, 12) > 0.1 > _centre_error(res, truth, 12) + 0.09


def test_a_weak_window_whose_frame_fails_after_its_bridge_keeps_its_placement(tmp_path):
    """When the new frame fails after the bridge keyframe, the weak placement is kept; the bridge stays a
    keyframe but leaves the live window, so the next window is [8, 12, 16], not [10, 12, 16] (here the
    weak placement happens to be exact)."""
    video, truth, K = _frames(17)
    res = TripletEngine(WeakFake(truth, K, weak=[(8, 12)], fail=[(10, 12)], short=1.0),
                        GeometryConfig(conf_percentile=0.0, icp=False), tmp_path, K,
                        fetch=lambda i: video[i]).run(video[::4])
    assert [k.frame_index for k in res.keyframes] == [0, 4, 8, 10, 12, 16]
    by_frame = {w.new_frame: w for w in res.windows}
    assert by_frame[10].status == "bridge" and by_frame[12].status == "ok" and by_frame[12].frames == "4-8-12"
    assert "after bridge keyframe 10: bundle adjustment diverged" in by_frame[12].weak
    assert by_frame[16].frames == "8-12-16" and by_frame[16].status == "ok"
    _exact_up_to_scale(res, truth)


class DeferringFake(FakeMonoPredictor):
    """A predictor with a costlier second method: windows whose last two frames are a pair in ``weak``
    need it (``retries`` lists them), and raise RetryDeferred when asked to defer it; windows holding a
    frame of ``fail_frames`` fail, except in 2-frame windows."""

    defers_retry = True

    def __init__(self, truth, K, weak, fail_frames=()):
        super().__init__(truth, K, fail_frames=fail_frames)
        self.weak, self.retries, self.deferred = {tuple(p) for p in weak}, [], []

    def predict(self, frames, K, defer_retry=False):
        idx = [f.index for f in frames]
        if tuple(idx[-2:]) in self.weak:
            if defer_retry:
                self.deferred.append(idx)
                raise RetryDeferred(f"too few matches {idx[-2]}->{idx[-1]}")
            self.retries.append(idx)
        return super().predict(frames, K)


def test_engine_tries_bridge_keyframes_before_the_predictors_costlier_retry(tmp_path):
    """Keyframes every 4th frame; 8 -> 12 needs the predictor's second method (mono_mvs: the retry
    matcher).  With the video the engine asks it to defer that, places the frame midway (10), then 12
    in [8, 10, 12] with its first method.  When the bridge keyframe fails, 12 is placed by the retry,
    in [4, 8, 12]; without the video the predictor is never asked to defer."""
    video, truth, K = _frames(17)
    keys = video[::4]
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    pred = DeferringFake(truth, K, weak=[(8, 12)])
    res = TripletEngine(pred, conf, tmp_path / "a", K, fetch=lambda i: video[i]).run(keys)
    assert [k.frame_index for k in res.keyframes] == [0, 4, 8, 10, 12, 16]
    assert pred.deferred == [[4, 8, 12]] and pred.retries == []
    w12 = next(w for w in res.windows if w.new_frame == 12)
    assert w12.frames == "8-10-12" and w12.status == "bridged" and "too few matches 8->12" in w12.failure
    assert res.failures == 1
    _exact_up_to_scale(res, truth)

    pred = DeferringFake(truth, K, weak=[(8, 12)], fail_frames=[9, 10, 11])
    res = TripletEngine(pred, conf, tmp_path / "b", K, fetch=lambda i: video[i]).run(keys)
    assert [k.frame_index for k in res.keyframes] == [0, 4, 8, 12, 16]
    assert pred.deferred == [[4, 8, 12]] and pred.retries == [[4, 8, 12]]
    w12 = next(w for w in res.windows if w.new_frame == 12)
    assert w12.frames == "4-8-12" and w12.status == "ok"
    assert "no bridge keyframe placed; placed by the predictor's retry" in w12.failure
    _exact_up_to_scale(res, truth)

    pred = DeferringFake(truth, K, weak=[(8, 12)])
    res = TripletEngine(pred, conf, tmp_path / "c", K).run(keys)
    assert [k.frame_index for k in res.keyframes] == [0, 4, 8, 12, 16]
    assert pred.deferred == [] and pred.retries == [[4, 8, 12]]
    assert all(not w.failure for w in res.windows)


class SlowStartFake(FakeMonoPredictor):
    """Windows holding a pair in ``close`` fail with TooLittleMotion (too little parallax); the rest are
    exact."""

    def __init__(self, truth, K, close):
        super().__init__(truth, K)
        self.close = [set(p) for p in close]

    def predict(self, frames, K):
        idx = {f.index for f in frames}
        if any(p <= idx for p in self.close):
            raise TooLittleMotion(f"too small baseline in {sorted(idx)}")
        return super().predict(frames, K)


def test_a_slow_start_keeps_the_first_frame_and_drops_the_frames_too_close_to_it(tmp_path):
    """The camera hardly moves over frames 0-2: every window holding 0 and 1, or 0 and 2, has too little
    parallax.  The segment still starts at frame 0 (its anchor): 1 and 2 are dropped, not 0; a window that
    fails otherwise drops its oldest frame as before."""
    frames, truth, K = _frames(7)
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    res = TripletEngine(SlowStartFake(truth, K, close=[(0, 1), (0, 2)]), conf, tmp_path / "a", K).run(frames)
    assert [k.frame_index for k in res.keyframes] == [0, 3, 4, 5, 6]
    start = [w for w in res.windows if w.status == "dropped"]
    assert [(w.frames, w.new_frame) for w in start] == [("0-1-2", 1), ("0-2-3", 2)]
    assert all("too small baseline" in w.failure for w in start)
    _exact_up_to_scale(res, truth)
    # any other failure still drops the anchor
    res = TripletEngine(FakeMonoPredictor(truth, K, fail_frames=[0], reloc_ok=False), conf, tmp_path / "b",
                        K).run(frames)
    assert [k.frame_index for k in res.keyframes][0] == 1


class StillCameraFake(FakeMonoPredictor):
    """A window whose newest frame was taken where another of its frames was fails with TooLittleMotion."""

    def predict(self, frames, K):
        c = [self.truth[f.index][:3, 3] for f in frames]
        if any(np.linalg.norm(c[-1] - ci) < 1e-9 for ci in c[:-1]):
            raise TooLittleMotion(f"too small baseline in {[f.index for f in frames]}")
        return super().predict(frames, K)


def test_a_camera_that_stops_for_a_while_stays_in_its_segment(tmp_path):
    """Frames 3-10 are taken where frame 2 was.  Those too close to every keyframe they could be placed
    against are dropped as redundant and do not count as lost tracking, so when the camera moves again
    frame 11 continues the same segment (it used to start a new one after relocalise_keyframes drops)."""
    frames, truth, K = _frames(14)
    for i in range(3, 11):
        truth[i] = truth[2].copy()
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    res = TripletEngine(StillCameraFake(truth, K), conf, tmp_path / "a", K).run(frames)
    placed = [k.frame_index for k in res.keyframes]
    assert {0, 1, 2, 11, 12, 13} <= set(placed) and len({k.segment for k in res.keyframes}) == 1
    dropped = [w for w in res.windows if w.status == "dropped"]
    assert dropped and all("too small baseline" in w.failure for w in dropped)
    _exact_up_to_scale(res, truth)


class KnownPosesFake(FakeMonoPredictor):
    """Records the engine's poses of the already placed frames that it is given."""

    uses_known_poses = True

    def predict(self, frames, K, known=None):
        self.known = getattr(self, "known", []) + [([f.index for f in frames], known)]
        return super().predict(frames, K)


def test_engine_gives_the_predictor_its_poses_of_the_shared_frames(tmp_path):
    frames, truth, K = _frames(6)
    pred = KnownPosesFake(truth, K)
    TripletEngine(pred, GeometryConfig(conf_percentile=0.0, icp=False), tmp_path / "kf", K).run(frames)
    assert pred.known[0] == ([0, 1, 2], None)           # the first window has nothing placed yet
    idx, known = pred.known[2]
    assert idx == [2, 3, 4] and known.shape == (2, 4, 4) and np.allclose(known[0], np.eye(4))
    gt = invert(truth[3]) @ truth[2]                      # cam 3 from cam 2, up to the chain's scale
    assert np.allclose(known[1][:3, :3], gt[:3, :3], atol=1e-6)
    t = known[1][:3, 3]
    assert np.allclose(t / np.linalg.norm(t), gt[:3, 3] / np.linalg.norm(gt[:3, 3]), atol=1e-6)


class NoisyRelocFake(FakeMonoPredictor):
    """2-frame windows come with depth whose per-pixel ratios are spread wide (scale unobservable)."""

    def predict(self, frames, K):
        out = super().predict(frames, K)
        if len(frames) == 2:
            out.depth_m = out.depth_m * self.rng.uniform(0.2, 5.0, out.depth_m.shape).astype(np.float32)
        return out


def test_engine_scales_an_unobservable_relocalisation_by_the_motion_prior(tmp_path):
    frames, truth, K = _frames(8)          # constant steps: the constant-speed prior is exact here
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    res = TripletEngine(NoisyRelocFake(truth, K, fail_frames={4}), conf, tmp_path / "a", K).run(frames)
    w4 = next(w for w in res.windows if w.new_frame == 4)
    assert w4.status == "relocalised" and w4.scale_method == "motion_prior"
    assert w4.scale_rel_mad != w4.scale_rel_mad or w4.scale_rel_mad > 0.15   # nan: the record of the prior
    est = np.stack([k.world_from_cam for k in res.keyframes])
    gt_rel = np.stack([invert(truth[0]) @ T for T in truth])
    s0 = np.linalg.norm(est[1][:3, 3]) / np.linalg.norm(gt_rel[1][:3, 3])
    assert np.abs(est[:, :3, 3] - s0 * gt_rel[:, :3, 3]).max() < 1e-4
    # without the prior the noisy depth ratio is refused and the frame is dropped
    conf = GeometryConfig(conf_percentile=0.0, icp=False, scale_motion_prior=False)
    res = TripletEngine(NoisyRelocFake(truth, K, fail_frames={4}), conf, tmp_path / "b", K).run(frames)
    w4 = next(w for w in res.windows if w.new_frame == 4)
    assert w4.status == "dropped" and "scale_max_rel_mad" in w4.failure


class EdgeRelocFake(FakeMonoPredictor):
    """The new frame of a 3-frame window has depth on the left 35 % of the image only; a 2-frame window has
    its shared frame's depth on columns 32-70 %, and a third of the true depth where the two meet (32-35 %):
    they share an edge strip where the new depth is wrong, and agree with each other there."""

    def predict(self, frames, K):
        out = super().predict(frames, K)
        W = out.depth_m.shape[2]
        if len(frames) == 3:
            out.depth_m[-1][:, int(0.35 * W):] = 0
        else:
            d = out.depth_m[0]
            d[:, :int(0.32 * W)] = 0
            d[:, int(0.70 * W):] = 0
            d[:, int(0.32 * W):int(0.35 * W)] /= 3
        return out


def test_a_relocalisation_whose_depth_meets_the_stored_depth_only_at_an_edge_takes_the_motion_prior(tmp_path):
    """Handheld synthetic seed 7 in RANSAC order 4: the re-localisation 140->150 shared 2 % of the smaller
    valid depth area with the stored depth of 140, and its depth ratio (relative MAD 0.11) made the rest of
    the trajectory 70 % too small.  Here the shared strip is 9 % of it and the ratios there agree exactly."""
    frames, truth, K = _frames(8, W=200, H=150)       # constant steps: the motion prior is exact
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    gt_rel = np.stack([invert(truth[0]) @ T for T in truth])

    def run(folder, **kw):
        res = TripletEngine(EdgeRelocFake(truth, K, fail_frames={4}), dataclasses.replace(conf, **kw),
                            tmp_path / folder, K).run(frames)
        w4 = next(w for w in res.windows if w.new_frame == 4)
        est = np.stack([k.world_from_cam for k in res.keyframes])
        s0 = np.linalg.norm(est[1][:3, 3]) / np.linalg.norm(gt_rel[1][:3, 3])
        return w4, np.abs(est[:, :3, 3] - s0 * gt_rel[:, :3, 3]).max() / np.linalg.norm(s0 * gt_rel[1][:3, 3])

    w4, err = run("a")
    assert w4.status == "relocalised" and w4.scale_method == "motion_prior"
    assert "scale_min_overlap" in w4.failure and err < 1e-4
    w4, err = run("b", scale_min_overlap=0.0)          # the depth ratio of the edge strip is taken
    assert w4.scale_method == "depth_ratio" and w4.scale_rel_mad < 1e-6 and 0.05 < w4.scale_overlap < 0.1
    assert err > 0.5                                    # the steps after frame 3 a third as long
    with pytest.raises(InputError, match="scale_min_overlap must be within 0..1"):
        TripletEngine(EdgeRelocFake(truth, K), dataclasses.replace(conf, scale_min_overlap=10.0), tmp_path / "c", K)


class ShortStepFake(NoisyRelocFake):
    """As NoisyRelocFake, and the full window ending at ``short`` places that frame a tenth of the way from
    the window's middle frame (a bridge keyframe collapsed onto its neighbour)."""

    short = 3

    def predict(self, frames, K):
        out = super().predict(frames, K)
        if len(frames) == 3 and frames[-1].index == self.short:
            E = out.cam_from_first
            mid_from_new = E[1] @ invert(E[2])
            mid_from_new[:3, 3] *= 0.1
            E[2] = invert(mid_from_new) @ E[1]
        return out


def test_the_motion_prior_takes_the_median_speed_of_the_last_steps(tmp_path):
    """Keyframe 3 comes out a tenth of its step from 2 and frame 4 can only be re-localised by the motion
    prior: the median speed of the steps 0-1, 1-2, 2-3 is the true one, so the rest of the sequence keeps its
    scale (the last step alone made every later step 10x too short)."""
    frames, truth, K = _frames(8)          # constant steps
    conf = GeometryConfig(conf_percentile=0.0, icp=False)
    res = TripletEngine(ShortStepFake(truth, K, fail_frames={4}), conf, tmp_path / "a", K).run(frames)
    w4 = next(w for w in res.windows if w.new_frame == 4)
    assert w4.status == "relocalised" and w4.scale_method == "motion_prior"
    c = {k.frame_index: k.world_from_cam[:3, 3] for k in res.keyframes}
    first, last = np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[7] - c[6])
    assert np.linalg.norm(c[3] - c[2]) < 0.2 * first       # the collapsed step
    assert abs(last / first - 1) < 0.02


def test_refit_K_from_the_refinement_focal_estimate():
    from gasmap.geometry.engine import EngineResult

    K = np.array([[500.0, 0, 320.0], [0, 510.0, 240.0], [0, 0, 1]])
    res = EngineResult(keyframes=[], windows=[])
    assert res.refit_K(K, 0.015) is None                                   # no estimate
    assert res.focal_check() == {}
    res.refinement = [{"keyframes": 5, "focal_estimate_px": 400.0, "focal_in_use_px": 500.0},
                      {"keyframes": 30, "focal_estimate_px": 505.0, "focal_in_use_px": 500.0}]
    assert res.focal_check() == {"focal_in_use_px": 500.0, "focal_estimate_px": 505.0}   # the longest segment
    assert res.refit_K(K, 0.015) is None                                   # the longest segment: within 1 %
    res.refinement[1]["focal_estimate_px"] = 475.0
    out = res.refit_K(K, 0.015)
    np.testing.assert_allclose(out, [[475.0, 0, 320.0], [0, 484.5, 240.0], [0, 0, 1]])   # aspect, centre kept
    assert res.refit_K(K, 0.0) is None and res.refit_K(None, 0.015) is None
