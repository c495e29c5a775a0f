"""More pairs for the monocular global BA: guided matching, covisibility, track merging
(gasmap/geometry/mono/global_ba.py)."""

from __future__ import annotations

import numpy as np
import pytest

from gasmap.core.transforms import invert, make_T
from gasmap.geometry.mono.features import Features, Superset
from gasmap.geometry.mono.global_ba import (MatchStore, covisibility, epipolar_band_pairs, guided_match,
                                           match_more_pairs)
from gasmap.geometry.mono.relpose import fundamental_matrix
from scipy.spatial.transform import Rotation

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _project(T_world_from_cam, X):
    cfw = invert(T_world_from_cam)
    pc = X @ cfw[:3, :3].T + cfw[:3, 3]
    return pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2], pc[:, 2]


def _views(n_views=6, n_points=400, seed=0):
    rng = np.random.default_rng(seed)
    wfc = np.stack([make_T(Rotation.from_euler("y", 1.5 * i, degrees=True).as_matrix(), [0.15 * i, 0.02 * i, 0.0])
                    for i in range(n_views)])
    X = np.c_[rng.uniform(-2.0, 3.0, n_points), rng.uniform(-1.5, 1.5, n_points), rng.uniform(3, 6, n_points)]
    return wfc, X


def _features(wfc, X, desc, noise_px=0.2, seed=1):
    """Per view the visible points' pixels (with noise) and their descriptors, in a shuffled order."""
    rng = np.random.default_rng(seed)
    out, ids = [], []
    for T in wfc:
        uv, z = _project(T, X)
        vis = np.nonzero((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480))[0]
        vis = rng.permutation(vis)
        out.append(Features(uv[vis] + rng.normal(0, noise_px, (len(vis), 2)), desc[vis].astype(np.float32),
                            np.ones(len(vis)), (640, 480)))
        ids.append(vis)
    return out, ids


def test_guided_match_finds_the_true_matches_despite_repeated_texture():
    wfc, X = _views(n_views=2, n_points=300)
    rng = np.random.default_rng(3)
    # pairs of points share a descriptor (repeated texture): the unguided ratio test cannot tell them apart
    base = rng.normal(size=(150, 32))
    desc = np.repeat(base, 2, axis=0) + rng.normal(0, 0.01, (300, 32))
    (fa, fb), (ia, ib) = _features(wfc, X, desc)
    cam_b_from_a = invert(wfc[1]) @ wfc[0]
    idx = guided_match(fa.xy, fa.desc, fb.xy, fb.desc, K, cam_b_from_a, gate_px=2.0)
    assert len(idx) > 0.6 * len(np.intersect1d(ia, ib))
    # every match is the same 3D point
    assert np.all(ia[idx[:, 0]] == ib[idx[:, 1]])
    # a keypoint's twin (same descriptor) lies off its epipolar line, so the band keeps the true one
    assert len(np.unique(idx[:, 0])) == len(idx) and len(np.unique(idx[:, 1])) == len(idx)


def test_guided_match_with_a_wrong_pose_finds_little():
    wfc, X = _views(n_views=2, n_points=300)
    desc = np.random.default_rng(4).normal(size=(300, 32))
    (fa, fb), (ia, ib) = _features(wfc, X, desc)
    good = guided_match(fa.xy, fa.desc, fb.xy, fb.desc, K, invert(wfc[1]) @ wfc[0], gate_px=2.0)
    wrong = make_T(Rotation.from_euler("x", 5.0, degrees=True).as_matrix(), [0, 0.15, 0]) @ invert(wfc[1]) @ wfc[0]
    bad = guided_match(fa.xy, fa.desc, fb.xy, fb.desc, K, wrong, gate_px=2.0)
    assert len(bad) < 0.2 * len(good)
    assert guided_match(fa.xy[:1], fa.desc[:1], fb.xy, fb.desc, K, wrong).shape == (0, 2)


def _guided_match_by_definition(xa, da, xb, db, cam_b_from_a, gate_px, ratio=0.8):
    """guided_match written out over all N×M pairs (the reference for the banded, sort-free version)."""
    t = cam_b_from_a[:3, 3]
    F = fundamental_matrix(cam_b_from_a[:3, :3], t / np.linalg.norm(t), K)
    lines = np.c_[xa, np.ones(len(xa))] @ F.T
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    band = np.abs(lines @ np.c_[xb, np.ones(len(xb))].T) < gate_px
    D = np.linalg.norm(da[:, None, :].astype(np.float64) - db[None, :, :], axis=2)
    Db = np.where(band, D, np.inf)
    out = []
    for a in range(len(xa)):
        js = np.nonzero(band[a])[0]
        if not len(js):
            continue
        b = js[np.argmin(D[a, js])]
        if np.argmin(Db[:, b]) != a:                         # not mutual within the bands
            continue
        second = np.sort(D[a, js])[1] if len(js) > 1 else np.sort(D[a])[1]
        if D[a, b] < ratio * second:
            out.append((a, b))
    return np.array(out, np.int64).reshape(-1, 2)


@pytest.mark.parametrize("gate_px", [1.0, 3.0, 12.0])
def test_guided_match_is_its_definition(gate_px):
    wfc, X = _views(n_views=2, n_points=500, seed=5)
    rng = np.random.default_rng(6)
    desc = rng.normal(size=(500, 16))
    desc[250:] = desc[:250] + rng.normal(0, 0.3, (250, 16))      # look-alikes: ratio test and mutual check decide
    (fa, fb), _ = _features(wfc, X, desc, noise_px=0.5)
    cam_b_from_a = invert(wfc[1]) @ wfc[0]
    got = guided_match(fa.xy, fa.desc, fb.xy, fb.desc, K, cam_b_from_a, gate_px=gate_px)
    ref = _guided_match_by_definition(fa.xy, fa.desc, fb.xy, fb.desc, cam_b_from_a, gate_px)
    assert len(ref) > 50
    np.testing.assert_array_equal(got, ref)


def test_epipolar_band_pairs_are_all_pairs_in_the_band_by_runs_of_a():
    wfc, X = _views(n_views=2, n_points=400, seed=7)
    (fa, fb), _ = _features(wfc, X, np.zeros((400, 4)))
    T = invert(wfc[1]) @ wfc[0]
    F = fundamental_matrix(T[:3, :3], T[:3, 3] / np.linalg.norm(T[:3, 3]), K)
    lines = np.c_[fa.xy, np.ones(len(fa.xy))] @ F.T
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    i, j, d = epipolar_band_pairs(lines, fb.xy, 5.0)
    assert d is None
    ref = set(zip(*np.nonzero(np.abs(lines @ np.c_[fb.xy, np.ones(len(fb.xy))].T) < 5.0)))
    assert set(zip(i.tolist(), j.tolist())) == ref and len(i) == len(ref)
    # guided_match relies on this: each keypoint of a's pairs come as one contiguous run
    starts = np.r_[True, i[1:] != i[:-1]]
    assert len(np.unique(i)) == int(starts.sum())


def test_covisibility_counts_points_inside_the_other_image():
    # camera 1 is 100 m to the right of camera 0, both looking along +z: each sees only the point ahead of it
    cfw = np.stack([np.eye(4), invert(make_T(np.eye(3), [100.0, 0, 0]))])
    X = np.array([[0.0, 0.0, 5.0], [100.0, 0.0, 5.0], [np.nan, np.nan, np.nan]])
    track, view = np.array([0, 1, 2]), np.array([0, 0, 0])     # view 0 observes all three; the NaN point is skipped
    cov = covisibility(K, cfw, X, track, view, (640, 480))
    assert cov[0, 0] == pytest.approx(0.5) and cov[0, 1] == pytest.approx(0.5)
    assert np.all(cov[1] == 0)                                 # view 1 has no observations


def test_covisibility_matches_projecting_each_point():
    rng = np.random.default_rng(3)
    wfc = np.stack([make_T(Rotation.from_euler("y", a, degrees=True).as_matrix(), [0.5 * a / 60, 0.1, -0.2 * a / 60])
                    for a in np.linspace(-70, 70, 6)])
    X = rng.uniform([-4, -3, -3], [4, 3, 6], (300, 3))                 # some behind some cameras
    X[5] = np.nan
    track, view = rng.integers(0, 300, 900), rng.integers(0, 6, 900)   # views in no order
    cov = covisibility(K, np.stack([invert(T) for T in wfc]), X, track, view, (640, 480))
    for a in range(6):
        P = X[track[view == a]]
        P = P[np.isfinite(P).all(1)]
        for b in range(6):
            uv, z = _project(wfc[b], P)
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
            assert cov[a, b] == pytest.approx(inside.mean())
    assert cov.min() < 0.05 and cov.max() > 0.2 and len(np.unique(cov)) > 20     # not a trivial case


def test_tracks_drop_only_the_conflicting_view():
    store = MatchStore()
    kp = {v: np.array([[10.0 * v, 0.0], [10.0 * v, 5.0]]) for v in range(3)}
    # one track 0:0 - 1:0 - 2:0, plus a wrong match 1:1 - 2:0 that puts two keypoints of view 1 in it
    store.add(("s", 0), kp[0], ("s", 1), kp[1], np.array([[0, 0]]))
    store.add(("s", 1), kp[1], ("s", 2), kp[2], np.array([[0, 0], [1, 0]]))
    obs, xy = store.tracks({0: 0, 1: 1, 2: 2})
    # view 1's two observations are dropped, views 0 and 2 keep the track
    assert obs[:, 0].tolist() == [0, 0] and sorted(obs[:, 1].tolist()) == [0, 2]
    assert sorted(map(tuple, xy.tolist())) == [(0.0, 0.0), (20.0, 0.0)]


def test_match_more_pairs_lengthens_tracks_and_ignores_a_bad_loop():
    wfc, X = _views(n_views=8, n_points=500)
    desc = np.random.default_rng(5).normal(size=(len(X), 32))
    feats, ids = _features(wfc, X, desc)
    store = MatchStore()
    frame_index = [10 * v for v in range(len(wfc))]
    for v, f in enumerate(feats):
        store.keep_features(("s", frame_index[v]), f)
    rng = np.random.default_rng(6)
    for v in range(len(wfc) - 1):      # what the windows recorded: consecutive pairs only, 40 % of matches lost
        _, a, b = np.intersect1d(ids[v], ids[v + 1], return_indices=True)
        kept = rng.random(len(a)) < 0.6
        store.add(("s", frame_index[v]), feats[v].xy, ("s", frame_index[v + 1]), feats[v + 1].xy,
                  np.c_[a, b][kept])
    views = {f: i for i, f in enumerate(frame_index)}
    before = np.bincount(store.tracks(views)[0][:, 0])
    stats = match_more_pairs(K, wfc, frame_index, store, max_gap=3, loop_pairs=0, min_inliers=20)
    assert stats["pairs_added"] == stats["pairs_tried"] == 6 + 5 + 0  # gaps 2 and 3 (gap 1 was matched)
    obs, xy = store.tracks(views)
    after = np.bincount(obs[:, 0])
    assert after.mean() > 1.3 * before.mean() and len(after) < len(before)
    # every observation of a track is the same 3D point
    for t in np.unique(obs[:, 0]):
        pts = set()
        for _, v, r in obs[obs[:, 0] == t]:
            k = int(np.argmin(np.linalg.norm(feats[v].xy - xy[r], axis=1)))
            pts.add(int(ids[v][k]))
        assert len(pts) == 1
    # a chain whose far frames are off by 10 degrees: loop candidates are matched, then refused
    store2 = MatchStore(features=dict(store.features))
    bad = wfc.copy()
    bad[5:] = make_T(Rotation.from_euler("z", 10, degrees=True).as_matrix(), [0, 0, 0]) @ bad[5:]
    for v in range(len(wfc) - 1):
        store2.pairs[(("s", frame_index[v]), ("s", frame_index[v + 1]))] = store.pairs[
            (("s", frame_index[v]), ("s", frame_index[v + 1]))]
    store2.keypoints = dict(store.keypoints)
    s2 = match_more_pairs(K, bad, frame_index, store2, max_gap=1, loop_pairs=2, min_covisible=0.3, min_inliers=20)
    assert s2["loop_candidates"] == s2["pairs_tried"] > 0
    # the pairs across the break are refused by the rotation check; the loops within each part are kept
    assert s2["rejected_rotation"] > 0 and s2["pairs_added"] > 0
    far = [(a[1], b[1]) for a, b in store2.pairs if abs(a[1] - b[1]) > 10]
    assert len(far) == s2["pairs_added"] and all((a >= 50) == (b >= 50) for a, b in far)
    # matched in two threads: the same pairs, kept in the same order, and the same counts
    for threads in (1, 2):
        store3 = MatchStore(features=dict(store.features), keypoints=dict(store.keypoints),
                            pairs={k: store2.pairs[k] for k in list(store2.pairs)[:len(wfc) - 1]})
        s3 = match_more_pairs(K, bad, frame_index, store3, max_gap=1, loop_pairs=2, min_covisible=0.3,
                              min_inliers=20, threads=threads)
        counts = {k: v for k, v in s3.items() if not k.startswith("seconds")}
        assert counts == {k: v for k, v in s2.items() if not k.startswith("seconds")}
        assert list(store3.pairs) == list(store2.pairs)
        assert all(np.array_equal(store3.pairs[k], store2.pairs[k]) for k in store2.pairs)


def test_match_more_pairs_finds_loops_on_features_no_window_matched():
    """A feature set with no pairs yet (the global BA's own keypoints): the near pairs are matched
    first, and the loop candidates come from the tracks they make."""
    wfc, X = _views(n_views=8, n_points=500)
    feats, ids = _features(wfc, X, np.random.default_rng(7).normal(size=(len(X), 32)))
    store = MatchStore()
    frame_index = [10 * v for v in range(len(wfc))]
    for v, f in enumerate(feats):
        store.keep_features(("s", frame_index[v]), f)
    stats = match_more_pairs(K, wfc, frame_index, store, max_gap=2, loop_pairs=2, min_covisible=0.3, min_inliers=20)
    near = {(v, w) for v in range(8) for w in range(v + 1, min(8, v + 3))}
    pairs = {(a[1] // 10, b[1] // 10) for a, b in store.pairs}
    assert near <= pairs and stats["loop_candidates"] > 0
    assert len(pairs - near) == stats["pairs_added"] - len(near) > 0
    assert stats["pairs_tried"] == len(near) + stats["loop_candidates"]
    for (a, b), idx in store.pairs.items():     # loops included, every match is one 3D point
        assert np.all(ids[a[1] // 10][idx[:, 0]] == ids[b[1] // 10][idx[:, 1]])


def _pair_with_points_behind(n_front, n_behind, seed=8):
    """Two views 0.3 m apart and the features of a pair whose matches all fit the epipolar geometry
    exactly: ``n_front`` true matches and ``n_behind`` whose point lies behind both cameras (as matches
    sliding along the epipolar lines between frames that do not overlap triangulate).  Returns
    (world_from_cam, features a, b, which rows of a are in front)."""
    rng = np.random.default_rng(seed)
    wfc = np.stack([np.eye(4), make_T(Rotation.from_euler("y", 2.0, degrees=True).as_matrix(), [0.3, 0.02, 0.0])])
    b_from_a = invert(wfc[1])
    xa, xb = [], []
    while len(xa) < n_front + n_behind:
        front = len(xa) < n_front
        uv = rng.uniform([0, 0], [640, 480])
        X = (3.0 + 3.0 * rng.random()) * (1.0 if front else -1.0) * (np.linalg.inv(K) @ np.r_[uv, 1.0])
        Xb = b_from_a[:3, :3] @ X + b_from_a[:3, 3]
        ub = (K @ Xb)[:2] / Xb[2]
        if 0 <= ub[0] < 640 and 0 <= ub[1] < 480:
            xa.append(uv)
            xb.append(ub)
    n = len(xa)
    desc = rng.normal(size=(n, 32)).astype(np.float32)
    perm = rng.permutation(n)                    # b's keypoints in another order
    fa = Features(np.array(xa) + rng.normal(0, 0.1, (n, 2)), desc, np.ones(n), (640, 480))
    fb = Features(np.array(xb)[perm] + rng.normal(0, 0.1, (n, 2)), desc[perm], np.ones(n), (640, 480))
    return wfc, fa, fb, np.arange(n) < n_front


@pytest.mark.parametrize("n_front, n_behind", [(60, 140), (160, 40)])
def test_match_more_pairs_refuses_a_pair_whose_matches_land_behind_the_cameras(n_front, n_behind):
    """Guided matching only finds matches on the chain's epipolar lines, so the essential matrix cannot
    tell a wrong pair (frames that do not overlap; handheld synthetic seed 7: 41-60 such matches per
    pair, all hundreds of pixels off) from a right one.  Their triangulation under the chain can: a pair
    mostly behind the cameras is refused; a pair mostly in front is kept whole."""
    wfc, fa, fb, front = _pair_with_points_behind(n_front, n_behind)
    store = MatchStore()
    store.keep_features(("s", 0), fa)
    store.keep_features(("s", 10), fb)
    stats = match_more_pairs(K, wfc, [0, 10], store, max_gap=1, loop_pairs=0, min_inliers=20)
    assert stats["pairs_tried"] == 1
    if n_front < n_behind:
        assert stats["rejected_behind"] == 1 and stats["pairs_added"] == 0 and not store.pairs
        return
    assert stats["pairs_added"] == 1 and stats["rejected_behind"] == 0
    (idx,) = store.pairs.values()
    assert len(idx) > 0.9 * (n_front + n_behind) and front[idx[:, 0]].sum() > 0.9 * n_front


def test_spare_matches_join_only_the_keyframes_no_pair_joins():
    """Views 3 and 4 have no point in common in the BA's own keypoints (3 keeps the even points, 4 the odd
    ones; as on motion-blurred frames, where guided matching finds too few): the windows' matches kept
    spare join them, and no other consecutive pair."""
    wfc, X = _views(n_views=8, n_points=500)
    feats, ids = _features(wfc, X, np.random.default_rng(7).normal(size=(len(X), 32)))
    frame_index = [10 * v for v in range(len(wfc))]
    store = MatchStore()
    for v, f in enumerate(feats):
        own = f
        if v in (3, 4):
            k = ids[v] % 2 == v - 3
            own = Features(f.xy[k], f.desc[k], f.scores[k], f.image_size)
        store.keep_features(("ba", frame_index[v]), own)
        if v:
            _, a, b = np.intersect1d(ids[v - 1], ids[v], return_indices=True)
            store.add(("win", frame_index[v - 1]), feats[v - 1].xy, ("win", frame_index[v]), f.xy, np.c_[a, b],
                      spare=True)
    stats = match_more_pairs(K, wfc, frame_index, store, max_gap=2, loop_pairs=0, min_inliers=20)
    joined = {(a[1] // 10, b[1] // 10) for a, b in store.pairs}
    assert stats["spare_pairs"] == 1 and (3, 4) in joined and ("win", 30) in store.keypoints
    assert [k for k in store.pairs if k[0][0] == "win"] == [(("win", 30), ("win", 40))]
    assert len(store.spare) == len(wfc) - 2                 # the other window pairs stay out
    assert not any(b - a == 1 and (a, b) not in joined for a, b in zip(range(7), range(1, 8)))
    assert store.nbytes() > sum(a.nbytes for a in store.spare.values()) > 0


def test_global_ba_keeps_each_views_longest_tracks():
    pytest.importorskip("pycolmap")
    from gasmap.geometry.mono.global_ba import global_bundle_adjust

    wfc, X = _views(n_views=6, n_points=500)
    desc = np.random.default_rng(7).normal(size=(len(X), 32))
    feats, ids = _features(wfc, X, desc)
    store = MatchStore()
    for v in range(len(wfc)):
        for w in range(v + 1, min(len(wfc), v + 3)):
            _, a, b = np.intersect1d(ids[v], ids[w], return_indices=True)
            store.add(("s", v), feats[v].xy, ("s", w), feats[w].xy, np.c_[a, b])
    # a drifted chain: every step 2 % too long
    chain = wfc.copy()
    chain[:, :3, 3] *= (1 + 0.02 * np.arange(len(wfc)))[:, None]
    full = global_bundle_adjust(K, chain, list(range(len(wfc))), store, max_points_per_view=0)
    capped = global_bundle_adjust(K, chain, list(range(len(wfc))), store, max_points_per_view=60)
    assert capped is not None and full is not None
    assert capped.stats["points"] <= 60 * len(wfc) < full.stats["points"]
    # both remove the drift: the refined centres agree with the truth up to the gauge's scale
    for res in (full, capped):
        c = res.world_from_cam[:, :3, 3]
        s = np.linalg.norm(c[1]) / np.linalg.norm(wfc[1][:3, 3])
        assert np.abs(c / s - wfc[:, :3, 3]).max() < 0.01 < np.abs(chain[:, :3, 3] - wfc[:, :3, 3]).max()


def test_replace_features_drops_the_pairs_that_index_the_old_ones():
    store = MatchStore()
    kp = {v: np.array([[10.0 * v, 0.0], [10.0 * v, 5.0]]) for v in range(3)}
    store.add(("ba", 0), kp[0], ("ba", 1), kp[1], np.array([[0, 0]]))
    store.add(("ba", 1), kp[1], ("ba", 2), kp[2], np.array([[1, 1]]))
    store.add(("s", 0), kp[0], ("s", 1), kp[1], np.array([[0, 1]]), spare=True)
    store.images[1] = np.zeros((4, 5), np.uint8)
    store.reserves[1] = Superset.of(Features(np.zeros((3, 2)), np.zeros((3, 8), np.float32), np.ones(3), (640, 480)),
                                    np.array([0]), np.array([0, 2]))
    assert store.nbytes() >= 20 + store.reserves[1].nbytes > 20
    new = Features(np.zeros((3, 2)), np.zeros((3, 8), np.float32), np.ones(3), (640, 480))
    assert store.replace_features({("ba", 1): new}) == 2    # both pairs of ("ba", 1); the spare "s" pair stays
    assert store.pairs == {} and list(store.spare) == [(("s", 0), ("s", 1))]
    assert store.features[("ba", 1)] is new and ("ba", 1) not in store.keypoints
    store.forget_before(2)
    assert store.images == {} and store.reserves == {} and store.spare == {}
