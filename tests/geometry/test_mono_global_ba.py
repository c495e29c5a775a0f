"""Global bundle adjustment of a chained monocular trajectory (gasmap/geometry/mono/global_ba.py)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from gasmap.core.transforms import invert, make_T
from gasmap.geometry.mono.global_ba import (FOCAL_OBS_PER_VIEW, MIN_LOSS_SCALE_PX, MatchStore, global_bundle_adjust,
                                            triangulate_tracks)
from scipy.spatial.transform import Rotation

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _scene(n_views=8, n_points=600, seed=0, x_range=(-3.0, 4.5)):
    """Cameras moving along x looking at +z onto points 3-6 m away; world = the first camera."""
    rng = np.random.default_rng(seed)
    wfc = [make_T(Rotation.from_euler("y", 2.0 * i, degrees=True).as_matrix(), [0.2 * i, 0.01 * i, 0.0])
           for i in range(n_views)]
    X = np.c_[rng.uniform(*x_range, n_points), rng.uniform(-2, 2, n_points), rng.uniform(3, 6, n_points)]
    return np.stack(wfc), X


def _store(wfc, X, window=3, noise_px=0.3, seed=1, tail=0.0):
    """The matches a sliding window of 3 records: pairs (i, i+1) and (i, i+2), keypoint = point id.
    ``tail``: the share of each view's keypoints that are 1-3 px off (in a random direction) on top."""
    rng = np.random.default_rng(seed)
    store = MatchStore()
    kp = {}
    for v, T in enumerate(wfc):
        pc = X @ invert(T)[:3, :3].T + invert(T)[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        kp[v] = uv + rng.normal(0, noise_px, uv.shape)
        if tail > 0:
            off = rng.random(len(uv)) < tail
            angle, length = rng.uniform(0, 2 * np.pi, off.sum()), rng.uniform(1.0, 3.0, off.sum())
            kp[v][off] += np.c_[np.cos(angle), np.sin(angle)] * length[:, None]
    for i in range(len(wfc)):
        for j in range(i + 1, min(i + window, len(wfc))):
            vis = np.nonzero((kp[i][:, 0] > 0) & (kp[i][:, 0] < 640) & (kp[j][:, 0] > 0) & (kp[j][:, 0] < 640))[0]
            store.add(("sift", 10 * i), kp[i], ("sift", 10 * j), kp[j], np.c_[vis, vis])
    return store


def test_tracks_join_pairwise_matches_across_windows():
    wfc, X = _scene(n_views=5, n_points=50, x_range=(0.0, 1.0))
    store = _store(wfc, X, noise_px=0.0)
    obs, xy = store.tracks({10 * i: i for i in range(5)})
    track, view = obs[:, 0], obs[:, 1]
    # every point is visible in all views here: one track per point, seen by all five views
    assert track.max() + 1 == 50
    assert np.all(np.bincount(track) == 5)
    # only placed frames take part
    obs3, _ = store.tracks({0: 0, 10: 1, 20: 2})
    assert np.all(np.bincount(obs3[:, 0]) == 3)
    Xt = triangulate_tracks(K, np.stack([invert(T) for T in wfc]), track, view, xy, 50)
    # exact pixels -> exact points (the store's keypoint order is the point order within each view)
    first = np.array([xy[(track == t) & (view == 0)][0] for t in range(50)])
    pc = Xt
    uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    assert np.abs(uv - first).max() < 1e-3


def _drifted(wfc, seed=2, turn_deg=0.3, length_rel=0.05):
    """The chain: each step's rotation off by ``turn_deg`` about z and its length off by up to ``length_rel``."""
    rng = np.random.default_rng(seed)
    drifted = [wfc[0]]
    for i in range(1, len(wfc)):
        step = invert(wfc[i - 1]) @ wfc[i]
        step[:3, 3] *= 1 + rng.uniform(-length_rel, length_rel)
        step = make_T(Rotation.from_euler("z", turn_deg, degrees=True).as_matrix(), [0, 0, 0]) @ step
        drifted.append(drifted[-1] @ step)
    return np.stack(drifted)


@pytest.mark.parametrize("loss,scale_px", [("cauchy", 1.0), ("cauchy", 1.5), ("huber", 1.5)])
def test_global_ba_removes_accumulated_chain_drift(loss, scale_px):
    wfc, X = _scene()
    store = _store(wfc, X)
    drifted = _drifted(wfc)
    # COLMAP's gauge fixes the first pose and one coordinate of the second: compare at the refined scale
    res = global_bundle_adjust(K, drifted, [10 * i for i in range(len(wfc))], store, loss=loss,
                               loss_scale_px=scale_px)
    assert res is not None and res.stats["final_rmse_px"] < 0.6 < res.stats["initial_rmse_px"]
    s = np.linalg.norm(res.world_from_cam[1][:3, 3]) / np.linalg.norm(wfc[1][:3, 3])
    err_before = np.linalg.norm(drifted[:, :3, 3] - wfc[:, :3, 3], axis=1).max()
    err_after = np.linalg.norm(res.world_from_cam[:, :3, 3] / s - wfc[:, :3, 3], axis=1).max()
    assert err_after < 0.3 * err_before and err_after < 0.01
    # the depth factors follow the chain's per-step length errors (a few per cent), never wild
    assert np.all((res.depth_scale > 0.8) & (res.depth_scale < 1.25)) and res.depth_scale.std() > 1e-3
    # the observations the last pass adjusted (view, point, u, v): within the ones kept, every view in them
    o = res.observations
    assert o.shape[1] == 4 and 0 < len(o) <= res.stats["observations"]
    assert set(o[:, 0].astype(int)) == set(range(len(wfc)))


@pytest.mark.parametrize("seed", [0, 1])
def test_global_ba_second_pass_scale_from_the_first_pass_noise_discounts_a_tail(seed):
    """Keypoints good to 0.05 px but 8 % of them 1-3 px off: at the first pass's 1.5 px Cauchy scale the
    tail pulls the poses; at 3x the median residual the first pass leaves, far less."""
    wfc, X = _scene(seed=seed)
    store = _store(wfc, X, noise_px=0.05, seed=seed + 1, tail=0.08)
    drifted = _drifted(wfc)
    err, scales = [], []
    for factor in (0.0, 3.0):
        res = global_bundle_adjust(K, drifted, [10 * i for i in range(len(wfc))], store, loss_scale_px=1.5,
                                   loss_noise_factor=factor)
        assert res is not None and res.stats["accepted"]
        s = np.linalg.norm(res.world_from_cam[1][:3, 3]) / np.linalg.norm(wfc[1][:3, 3])
        err.append(np.linalg.norm(res.world_from_cam[:, :3, 3] / s - wfc[:, :3, 3], axis=1).max())
        scales.append(res.stats["loss_scale_px"])
    assert scales[0] == [1.5, 1.5]
    assert scales[1][0] == 1.5 and 0.15 < scales[1][1] < 0.5      # 3x a median residual of ~0.08 px
    assert err[1] < 0.4 * err[0]
    # noise-free keypoints: the scale stops at its floor
    exact = global_bundle_adjust(K, drifted, [10 * i for i in range(len(wfc))], _store(wfc, X, noise_px=0.0),
                                 loss_scale_px=1.5, loss_noise_factor=3.0)
    assert exact.stats["loss_scale_px"] == [1.5, MIN_LOSS_SCALE_PX]


def test_global_ba_needs_enough_keyframes_and_tracks():
    wfc, X = _scene(n_views=2)
    assert global_bundle_adjust(K, wfc, [0, 10], _store(wfc, X)) is None
    wfc, X = _scene(n_views=4, n_points=20)
    assert global_bundle_adjust(K, wfc, [0, 10, 20, 30], _store(wfc, X)) is None


def test_global_ba_first_pass_on_long_tracks_falls_back_without_them():
    """The first pass adjusts only points seen >= 3 times when every keyframe has enough of them; with
    two-view tracks only (each pair's matches on keypoints of their own) it adjusts all of them."""
    wfc, X = _scene()
    res = global_bundle_adjust(K, wfc, [10 * i for i in range(len(wfc))], _store(wfc, X))
    assert res is not None and res.stats["first_pass_long_tracks_only"]
    assert np.abs(res.world_from_cam[:, :3, 3] - wfc[:, :3, 3]).max() < 0.01
    # pairs (i, i+1) only, each on points of its own: every track has two views
    rng = np.random.default_rng(4)
    store = MatchStore()
    n_views = len(wfc)
    for i in range(n_views - 1):
        P = X[i::n_views - 1]
        kps = []
        for v in (i, i + 1):
            pc = P @ invert(wfc[v])[:3, :3].T + invert(wfc[v])[:3, 3]
            kps.append(pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] + rng.normal(0, 0.3, (len(P), 2)))
        store.add((f"pair{i}", 10 * i), kps[0], (f"pair{i}", 10 * (i + 1)), kps[1], np.c_[np.arange(len(P)),
                                                                                         np.arange(len(P))])
    obs, _ = store.tracks({10 * i: i for i in range(n_views)})
    assert np.all(np.bincount(obs[:, 0]) == 2)
    res2 = global_bundle_adjust(K, wfc, [10 * i for i in range(n_views)], store)
    assert res2 is not None and not res2.stats["first_pass_long_tracks_only"]


def test_global_ba_estimates_the_focal_length_from_a_wrong_one():
    """Keypoints from the true K (500 px); the BA is given K 6 % off: the focal estimate lands near 500
    (the views turn 40 degrees over points 2-9 m away: enough for the focal to be observable), and
    without estimate_focal there is none."""
    rng = np.random.default_rng(3)
    wfc = np.stack([make_T(Rotation.from_euler("y", 4.0 * i, degrees=True).as_matrix(), [0.25 * i, 0.02 * i, 0.0])
                    for i in range(11)])
    X = np.c_[rng.uniform(-3, 8, 1500), rng.uniform(-2.5, 2.5, 1500), rng.uniform(2, 9, 1500)]
    store = _store(wfc, X, noise_px=0.2)
    K_wrong = K.copy()
    K_wrong[0, 0] = K_wrong[1, 1] = 530.0
    ids = [10 * i for i in range(len(wfc))]
    res = global_bundle_adjust(K_wrong, wfc, ids, store, estimate_focal=True)
    assert res is not None
    assert res.stats["focal_in_use_px"] == 530.0
    assert res.stats["focal_estimate_px"] == pytest.approx(500.0, rel=0.01)
    # on a subset of the tracks: about FOCAL_OBS_PER_VIEW observations per keyframe
    assert 0.5 * FOCAL_OBS_PER_VIEW * len(wfc) < res.stats["focal_estimate_observations"] < res.stats["observations"]
    # each solver pass says what it adjusted and how long it took
    passes = res.stats["passes"]
    assert [p["pass"] for p in passes][:2] == ["focal", "first"] and len(passes) <= 3
    assert passes[0]["observations"] == res.stats["focal_estimate_observations"]
    assert all(p["iterations"] >= 1 and p["seconds"] > 0 for p in passes)
    # with the right K the estimate stays put
    res = global_bundle_adjust(K, wfc, ids, _store(wfc, X, noise_px=0.2), estimate_focal=True)
    assert res.stats["focal_estimate_px"] == pytest.approx(500.0, rel=0.003)
    assert "focal_estimate_px" not in global_bundle_adjust(K, wfc, ids, _store(wfc, X, noise_px=0.2)).stats


def test_global_ba_rejected_result_keeps_its_stats_and_focal_estimate(monkeypatch):
    """When the fixed-K adjustment does not lower the reprojection error (here the solver's poses are
    turned 1 degree on the way out), the chain is kept (no poses) but the stats and the focal estimate
    of the focal-free pass stay: a wrong focal is one reason a fixed-K adjustment can fail."""
    from gasmap.geometry import colmap
    real = colmap.bundle_adjust

    def spoiled(K_, cfw, *a, refine_focal_length=False, **kw):
        res = real(K_, cfw, *a, refine_focal_length=refine_focal_length, **kw)
        if refine_focal_length:
            return res
        turn = make_T(Rotation.from_euler("x", 1.0, degrees=True).as_matrix(), [0, 0, 0])
        return res._replace(cam_from_world=np.stack([turn @ T for T in res.cam_from_world]))

    monkeypatch.setattr(colmap, "bundle_adjust", spoiled)
    rng = np.random.default_rng(3)
    wfc = np.stack([make_T(Rotation.from_euler("y", 4.0 * i, degrees=True).as_matrix(), [0.25 * i, 0.02 * i, 0.0])
                    for i in range(11)])
    X = np.c_[rng.uniform(-3, 8, 1500), rng.uniform(-2.5, 2.5, 1500), rng.uniform(2, 9, 1500)]
    res = global_bundle_adjust(K, wfc, [10 * i for i in range(len(wfc))], _store(wfc, X, noise_px=0.2),
                               estimate_focal=True)
    assert res is not None and res.world_from_cam is None and res.depth_scale is None
    assert res.stats["accepted"] is False and "reprojection" in res.stats["rejected"]
    assert res.stats["final_inlier_rmse_px"] > res.stats["chain_inlier_rmse_px"]
    assert res.stats["final_robust_cost"] > res.stats["chain_robust_cost"]
    assert res.stats["focal_estimate_px"] == pytest.approx(500.0, rel=0.003)
    monkeypatch.setattr(colmap, "bundle_adjust", real)
    ok = global_bundle_adjust(K, wfc, [10 * i for i in range(len(wfc))], _store(wfc, X, noise_px=0.2))
    assert ok.stats["accepted"] is True and ok.world_from_cam is not None


def test_a_few_points_sent_far_off_do_not_reject_a_better_adjustment(monkeypatch):
    """The solver can send a few near-singular points far off (SUN3D fragment-2 at stride 4: 3 of 3673
    observations at up to 2900 px after it).  Their errors dominate the RMSE, not the robust cost the
    solver minimised: the adjustment, far better everywhere else, is kept."""
    from gasmap.geometry import colmap
    real = colmap.bundle_adjust

    def far_off(*a, **kw):
        res = real(*a, **kw)
        pts = res.points.copy()
        pts[:3] += [0.0, 40.0, 0.0]
        return res._replace(points=pts)

    wfc, X = _scene()
    drifted = _drifted(wfc)
    ids = [10 * i for i in range(len(wfc))]
    monkeypatch.setattr(colmap, "bundle_adjust", far_off)
    res = global_bundle_adjust(K, drifted, ids, _store(wfc, X))
    st = res.stats
    assert st["final_inlier_rmse_px"] > st["chain_inlier_rmse_px"]          # the RMSE would reject it
    assert st["final_inlier_median_px"] < 0.5 * st["chain_inlier_median_px"]
    assert st["final_robust_cost"] < st["chain_robust_cost"] and st["accepted"] is True
    s = np.linalg.norm(res.world_from_cam[1][:3, 3]) / np.linalg.norm(wfc[1][:3, 3])
    assert np.linalg.norm(res.world_from_cam[:, :3, 3] / s - wfc[:, :3, 3], axis=1).max() < 0.01


def _splatted_depths(wfc, X, scales):
    """Each view's depth map (640×480, 0 = invalid) holding the depth of every point at its pixel, times
    ``scales[view]`` (a window's arbitrary scale)."""
    out = []
    for T, s in zip(wfc, scales):
        pc = X @ invert(T)[:3, :3].T + invert(T)[:3, 3]
        uv = np.round(pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        D = np.zeros((480, 640), np.float32)
        D[uv[ok, 1], uv[ok, 0]] = pc[ok, 2] * s
        out.append((D, (640, 480)))
    return out


def _inside_every_view(wfc, X):
    """Ids of the points whose pixels lie inside the 640×480 image in every view."""
    ok = np.ones(len(X), bool)
    for T in wfc:
        pc = X @ invert(T)[:3, :3].T + invert(T)[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < 639.5) & (uv[:, 1] >= 0) & (uv[:, 1] < 479.5)
    return np.nonzero(ok)[0]


def _slid_along_epipolar_lines(wfc, X, store, points, factor=1.3):
    """View 1's keypoints of ``points`` moved to where the same ray from view 0, at ``factor`` times the
    depth, lands: still on their epipolar lines with view 0, at the wrong depth."""
    C0 = wfc[0][:3, 3]
    Xw = C0 + factor * (X[points] - C0)
    pc = Xw @ invert(wfc[1])[:3, :3].T + invert(wfc[1])[:3, 3]
    store.keypoints[("sift", 10)][points] = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]


def test_depth_outliers_finds_observations_at_the_wrong_depth_along_their_epipolar_line():
    from gasmap.geometry.mono.global_ba import depth_outliers
    wfc, X = _scene(n_views=4, n_points=300)
    store = _store(wfc, X, noise_px=0.0)
    wrong = _inside_every_view(wfc, X)[::8]
    _slid_along_epipolar_lines(wfc, X, store, wrong)
    views = {10 * i: i for i in range(4)}
    obs, xy = store.tracks(views)
    track, view = obs[:, 0], obs[:, 1]
    cfw = np.stack([invert(T) for T in wfc])
    depths = _splatted_depths(wfc, X, [0.5, 2.0, 1.3, 0.8])
    bad = depth_outliers(K, cfw, track, view, xy, depths, gate_px=2.0)
    is_wrong = np.zeros(len(xy), bool)
    for p in wrong:     # the slid keypoints: view 1's observation at the moved pixel
        is_wrong |= (view == 1) & np.all(np.isclose(xy, store.keypoints[("sift", 10)][p]), axis=1)
    assert is_wrong.sum() == len(wrong) > 10
    assert bad[is_wrong].all()
    # the tracks' own, true observations stay (those of the slid tracks too: their point is the median)
    assert bad[~is_wrong].mean() < 0.02
    # a view without depth takes part through the others; no depth at all finds nothing
    assert bad[is_wrong].all() == depth_outliers(K, cfw, track, view, xy, [depths[0], None, depths[2], depths[3]],
                                                 2.0)[is_wrong].all()
    assert not depth_outliers(K, cfw, track, view, xy, [None] * 4, 2.0).any()


def test_global_ba_depth_check_drops_the_slid_observations_and_store_keeps_depths_bounded():
    """The check runs under the chained poses: on a chain off by 0.05 deg and 1 % a step (a chain the
    windows leave a few mm off) it drops the slid observations and few others.  On one off by 0.3 deg and
    5 % a step it would drop a quarter of the true ones too, which is why it is measured per scene."""
    wfc, X = _scene(n_views=6, n_points=400)
    store = _store(wfc, X, noise_px=0.2)
    wrong = _inside_every_view(wfc[:2], X)[::6]
    _slid_along_epipolar_lines(wfc, X, store, wrong)
    frames = [10 * i for i in range(6)]
    for f, d in zip(frames, _splatted_depths(wfc, X, [1.0, 0.7, 1.4, 1.1, 0.9, 1.2])):
        store.depths[f] = d
    chain = _drifted(wfc, turn_deg=0.05, length_rel=0.01)
    plain = global_bundle_adjust(K, chain, frames, store)
    checked = global_bundle_adjust(K, chain, frames, store, depth_check_px=2.0)
    assert "depth_check_dropped" not in plain.stats
    assert 0.9 * len(wrong) <= checked.stats["depth_check_dropped"] < len(wrong) + 0.03 * plain.stats["observations"]
    assert checked.world_from_cam is not None
    far_off = global_bundle_adjust(K, _drifted(wfc), frames, store, depth_check_px=2.0)
    assert far_off.stats["depth_check_dropped"] > 0.2 * plain.stats["observations"]
    assert store.nbytes() > sum(d.nbytes for d, _ in store.depths.values())
    store.forget_before(30)
    assert sorted(store.depths) == [30, 40, 50]
