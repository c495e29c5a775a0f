"""Photometric refinement of the global BA's track keypoints (gasmap/geometry/mono/refine.py)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from gasmap.core.transforms import invert, make_T
from gasmap.geometry.mono.refine import plane_affine, refine_track_keypoints, track_normals

K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
SIZE = (160, 120)
PLANE_Z = 4.0               # the textured plane z = 4 m (world)
TEXEL = 0.01                # its texture's pixel, in m; the texture covers x, y in -3..3 m


def _texture(seed=0):
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (600, 600)).astype(np.float32), (0, 0), 2.5)
    return ((tex - tex.min()) / (tex.max() - tex.min()) * 220 + 15).astype(np.float32)


def _cameras():
    """world_from_cam of five views of the plane: a reference, two moved sideways and turned, one rolled
    by 15 degrees and one 20 % closer (so their patches differ by rotation and scale)."""
    return np.stack([
        make_T(np.eye(3), [0, 0, 0]),
        make_T(Rotation.from_euler("y", 4, degrees=True).as_matrix(), [0.3, 0.0, 0.0]),
        make_T(Rotation.from_euler("x", -3, degrees=True).as_matrix(), [0.0, -0.2, 0.1]),
        make_T(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [-0.1, 0.1, 0.0]),
        make_T(Rotation.from_euler("y", -2, degrees=True).as_matrix(), [0.1, 0.0, 0.8]),
    ])


def _render(tex, world_from_cam):
    """The plane's texture seen by a camera (bilinear), float32 grey."""
    u, v = np.meshgrid(np.arange(SIZE[0]), np.arange(SIZE[1]))
    rays = np.c_[u.ravel(), v.ravel(), np.ones(u.size)] @ np.linalg.inv(K).T @ world_from_cam[:3, :3].T
    c = world_from_cam[:3, 3]
    s = (PLANE_Z - c[2]) / rays[:, 2]
    p = c + s[:, None] * rays
    mx = ((p[:, 0] + 3) / TEXEL).reshape(u.shape).astype(np.float32)
    my = ((p[:, 1] + 3) / TEXEL).reshape(u.shape).astype(np.float32)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR)


def _project(world_from_cam, X):
    cfw = invert(world_from_cam)
    pc = X @ cfw[:3, :3].T + cfw[:3, 3]
    return pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]


def _on_plane(world_from_cam, xy):
    """The plane points (x, y) that the pixels ``xy`` of a camera see."""
    rays = np.c_[xy, np.ones(len(xy))] @ np.linalg.inv(K).T @ world_from_cam[:3, :3].T
    c = world_from_cam[:3, 3]
    return (c + ((PLANE_Z - c[2]) / rays[:, 2])[:, None] * rays)[:, :2]


def _tracks(wfc, n_points=150, noise_px=1.0, seed=1):
    """Points on the plane seen in every view with their keypoints off by ``noise_px`` (per axis, normal)."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-0.6, 0.6, n_points), rng.uniform(-0.45, 0.45, n_points), np.full(n_points, PLANE_Z)]
    track = np.repeat(np.arange(n_points), len(wfc))
    view = np.tile(np.arange(len(wfc)), n_points)
    true = np.stack([_project(wfc[v], X[t][None])[0] for t, v in zip(track, view)])
    inside = (true > 15).all(1) & (true[:, 0] < SIZE[0] - 15) & (true[:, 1] < SIZE[1] - 15)
    keep = np.bincount(track[inside], minlength=n_points)[track] == len(wfc)   # whole tracks only
    track, view, true = track[keep], view[keep], true[keep]
    return X, track, view, true, true + rng.normal(0, noise_px, true.shape)


def _spread_px(wfc, track, view, xy):
    """Per observation, how far its plane point is from the median of its track's (in pixels at the
    plane's distance)."""
    P = np.stack([_on_plane(wfc[v], x[None])[0] for v, x in zip(view, xy)])
    med = {t: np.median(P[track == t], axis=0) for t in np.unique(track)}
    return np.linalg.norm(P - np.stack([med[t] for t in track]), axis=1) * K[0, 0] / PLANE_Z


def _numeric_affine(wfc, a, b, xb, eps=1e-3):
    """d x_a / d x_b through the plane z = 4, by central differences."""
    J = np.zeros((2, 2))
    for k in range(2):
        d = np.zeros(2)
        d[k] = eps
        on = _on_plane(wfc[b], np.stack([xb + d, xb - d]))
        ua = _project(wfc[a], np.c_[on, np.full(2, PLANE_Z)])
        J[:, k] = (ua[0] - ua[1]) / (2 * eps)
    return J


def test_plane_affine_is_the_jacobian_of_the_plane_homography():
    wfc = _cameras()
    cfw = np.stack([invert(T) for T in wfc])
    X = np.array([[0.2, -0.1, PLANE_Z]])
    for a, b in [(0, 3), (0, 4), (1, 2), (3, 4), (2, 1), (4, 0)]:
        xa, xb = _project(wfc[a], X), _project(wfc[b], X)
        J = _numeric_affine(wfc, a, b, xb[0])
        # with the plane's normal in camera a's frame: exact for every pair
        n = (cfw[a, :3, :3] @ [0, 0, 1.0])[None]
        A = plane_affine(K, cfw, X, np.array([a]), np.array([b]), xa, n)[0]
        np.testing.assert_allclose(A, J, atol=1e-4)
        # without: the plane that faces camera a, the world plane only where camera a looks along z
        A0 = plane_affine(K, cfw, X, np.array([a]), np.array([b]), xa)[0]
        if np.allclose(wfc[a][:3, :3] @ [0, 0, 1], [0, 0, 1]):
            np.testing.assert_allclose(A0, J, atol=1e-4)
        else:
            assert np.abs(A0 - J).max() > 1e-4     # 2-4 degrees off the plane: a little off
    # camera 3 is rolled 15 degrees about its axis: its patch maps into camera 0 turned by -15 degrees
    A = plane_affine(K, cfw, X, np.array([0]), np.array([3]), _project(wfc[0], X))[0]
    assert abs(np.degrees(np.arctan2(A[1, 0], A[0, 0])) - 15) < 1.0


def test_track_normals_fit_the_plane_of_the_anchors_neighbours():
    wfc = _cameras()
    cfw = np.stack([invert(T) for T in wfc])
    X, track, view, true, _ = _tracks(wfc, n_points=200)
    n_tracks = track.max() + 1
    # anchors: each track's observation in view (track mod 5)
    anchor_of = np.array([np.nonzero((track == t) & (view == t % 5))[0][0] for t in range(n_tracks)])
    n = track_normals(cfw, X, track, view, true, anchor_of)
    expect = np.stack([cfw[t % 5, :3, :3] @ [0, 0, 1.0] for t in range(n_tracks)])   # the plane's, in a
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", n, expect)), 1.0, atol=1e-9)
    # with too few neighbours (a radius of 1 px: only the anchor's own point) the plane faces the camera
    n1 = track_normals(cfw, X, track, view, true, anchor_of, radius_px=1.0)
    np.testing.assert_array_equal(n1, np.tile([0, 0, 1.0], (n_tracks, 1)))
    # a cloud of points with no plane through them faces the camera too
    rng = np.random.default_rng(5)
    cloud = X.copy()
    cloud[:, 2] = PLANE_Z + rng.uniform(-1.5, 1.5, len(cloud))
    nc = track_normals(cfw, cloud, track, view, true, anchor_of, max_flatness=0.3)
    assert np.mean(np.all(nc == [0, 0, 1.0], axis=1)) > 0.8


def test_refinement_moves_every_observation_onto_one_scene_point_under_roll_scale_and_gain():
    tex, wfc = _texture(), _cameras()
    images = [_render(tex, T) for T in wfc]
    images[2] = images[2] * 0.6 + 40            # another exposure: ZNCC patches do not mind
    X, track, view, true, noisy = _tracks(wfc)
    cfw = np.stack([invert(T) for T in wfc])
    before = _spread_px(wfc, track, view, noisy)
    ref = refine_track_keypoints(images, K, cfw, X, track, view, noisy)
    after = _spread_px(wfc, track, view, ref.xy)
    assert np.median(before) > 0.7
    assert np.median(after) < 0.05 and np.percentile(after, 95) < 0.2
    # one anchor per track stays where it was detected, the others moved (all their patches match)
    assert np.array_equal(np.bincount(track[ref.anchor]), np.ones(track.max() + 1))
    np.testing.assert_array_equal(ref.xy[ref.anchor], noisy[ref.anchor])
    assert ref.stats["tried"] == np.sum(~ref.anchor) and ref.moved.sum() >= 0.95 * ref.stats["tried"]
    assert not np.any(ref.moved & ref.anchor) and ref.stats["moved"] == ref.moved.sum()


def test_a_centred_motion_blur_does_not_bias_the_alignment():
    """Detections on a blurred view that are all 1.5 px off along the blur end up on their anchors' points:
    their mean error is gone, what is left is noise.  (Longer blurs leave the alignment poorly conditioned
    along them: at 9 px across this 11 px patch the mean was still 0.6 px, as it stops short.)"""
    tex, wfc = _texture(seed=3), _cameras()
    images = [_render(tex, T) for T in wfc]
    images[1] = cv2.filter2D(images[1], -1, np.ones((1, 5), np.float32) / 5)    # 5 px, centred
    X, track, view, true, noisy = _tracks(wfc, seed=4)
    blurred = view == 1
    noisy[blurred, 0] = true[blurred, 0] + 1.5
    cfw = np.stack([invert(T) for T in wfc])
    ref = refine_track_keypoints(images, K, cfw, X, track, view, noisy)
    xy = ref.xy
    assert not np.any(ref.anchor & blurred)         # the sharper views hold the anchors
    errors = []
    for t in range(track.max() + 1):
        a = np.nonzero((track == t) & ref.anchor)[0]
        o = np.nonzero((track == t) & blurred & ref.moved)[0]
        if len(o) == 1:
            # where the anchor's pixel sees the plane, projected into the blurred view
            on_plane = np.c_[_on_plane(wfc[view[a[0]]], noisy[a]), [PLANE_Z]]
            errors.append(xy[o[0]] - _project(wfc[1], on_plane)[0])
    errors = np.array(errors)
    assert len(errors) > 0.9 * blurred.sum()
    assert np.all(np.abs(errors.mean(axis=0)) < 0.06)
    assert np.all(errors.std(axis=0) < 0.3)


def test_patches_that_match_nothing_and_views_without_an_image_keep_their_keypoints():
    """View 4 sees another texture (every one of its observations a wrong match), view 3 has no image."""
    tex, wfc = _texture(), _cameras()
    images = [_render(tex, T) for T in wfc]
    images[4] = _render(_texture(seed=9), wfc[4])
    images[3] = None
    X, track, view, true, noisy = _tracks(wfc)
    cfw = np.stack([invert(T) for T in wfc])
    ref = refine_track_keypoints(images, K, cfw, X, track, view, noisy)
    np.testing.assert_array_equal(ref.xy[view == 3], noisy[view == 3])
    assert not np.any(ref.anchor[view == 3] | ref.failed[view == 3])     # not tried: neither moved nor failed
    # every observation tried either moved or failed
    tried = ~ref.anchor & (view != 3)
    np.testing.assert_array_equal(ref.moved | ref.failed, tried)
    assert not np.any(ref.moved & ref.failed) and ref.failed.sum() == ref.stats["tried"] - ref.stats["moved"]
    # ZNCC 0.6 lets a third of these smooth unrelated patches through (0.7 a fifth, 0.8 a twentieth); they
    # were wrong matches before and stay within max_shift_px of where they were
    wrong = (view == 4) & ~ref.anchor
    assert np.mean(ref.moved[wrong]) < 0.4
    assert np.all(np.linalg.norm(ref.xy[wrong] - noisy[wrong], axis=1) < 5.0)
    # the tracks whose anchor is right meet on it; those anchored in view 4 keep their detections
    good = np.isin(track, track[ref.anchor & (view < 3)]) & (view < 3)
    assert np.median(_spread_px(wfc, track[good], view[good], ref.xy[good])) < 0.05
    bad = np.isin(track, track[ref.anchor & (view == 4)])
    assert bad.any() and np.mean(ref.moved[bad]) < 0.4


def test_global_ba_leaves_out_the_observations_that_do_not_align_when_asked():
    """mono.global_ba_refine_drop_failed: view 4 sees another texture, so most of its patches align with
    nothing; kept where detected by default, left out of the adjustment with refine_drop_failed."""
    import pytest

    pytest.importorskip("pycolmap")
    from gasmap.geometry.mono.global_ba import MatchStore, global_bundle_adjust

    tex, wfc = _texture(), _cameras()
    images = [_render(tex, T) for T in wfc]
    images[4] = _render(_texture(seed=9), wfc[4])
    X, track, view, true, noisy = _tracks(wfc, n_points=400, noise_px=0.3)
    n = len(np.unique(track))
    store = MatchStore()
    kp = [noisy[view == v] for v in range(len(wfc))]          # row i of every view: the i-th track
    for a in range(len(wfc)):
        store.images[10 * a] = images[a]
        for b in range(a + 1, len(wfc)):
            store.add(("sift", 10 * a), kp[a], ("sift", 10 * b), kp[b], np.c_[np.arange(n), np.arange(n)])
    ids = [10 * v for v in range(len(wfc))]
    kept = global_bundle_adjust(K, wfc, ids, store, refine_radius=5, max_points_per_view=0)
    dropped = global_bundle_adjust(K, wfc, ids, store, refine_radius=5, max_points_per_view=0,
                                   refine_drop_failed=True)
    assert kept is not None and dropped is not None
    assert "dropped" not in kept.stats["refined_keypoints"]
    n_failed = kept.stats["refined_keypoints"]["tried"] - kept.stats["refined_keypoints"]["moved"]
    # the failed observations go, and the anchors of the tracks anchored in view 4, whose other
    # observations all failed (a track keeps two observations or none)
    n_dropped = dropped.stats["refined_keypoints"]["dropped"]
    assert n_failed > 0.5 * n and n_failed <= n_dropped < n_failed + 0.5 * n
    assert dropped.stats["observations"] == kept.stats["observations"] - n_dropped
    in_view4 = [int(np.sum(r.observations[:, 0] == 4)) for r in (kept, dropped)]
    assert in_view4[1] < 0.5 * in_view4[0]
