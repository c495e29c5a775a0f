"""Tests of the monocular predictor's matching and pose start (gasmap/geometry/mono/features.py,
relpose.initial_pair / pose_from_pair): hand-made descriptors and exactly projected scenes, plus the
low-texture SUN3D fragment-1 window that needed the learned-matcher retry before.
"""

from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from gasmap.config import from_dict
from gasmap.errors import ConfigError
from gasmap.core.transforms import invert, make_T, rotation_angle_deg
from gasmap.datasets import open_sequence
from gasmap.geometry.config import GeometryConfig
from gasmap.datasets.base import Frame, FrameInfo
from gasmap.geometry.mono.features import (Features, OpenCVMatcher, SIFT_OCTAVE_LAYERS, Superset, mutual_ratio_match,
                                          retain_best, strongest, subset)
from gasmap.geometry.mono.relpose import TooFewMatches, TwoViewResult, initial_pair, pose_from_pair
from gasmap.geometry.predictor import get_predictor


def _bf_mutual_ratio(a: np.ndarray, b: np.ndarray, ratio: float) -> set:
    """The reference: OpenCV brute force both ways, ratio test, mutual check."""
    bf = cv2.BFMatcher(cv2.NORM_L2)
    back = {m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(b, a, k=1)}
    return {(m0.queryIdx, m0.trainIdx) for m0, m1 in bf.knnMatch(a, b, k=2)
            if m0.distance < ratio * m1.distance and back[m0.trainIdx] == m0.queryIdx}


def test_mutual_ratio_match_by_hand():
    a = np.array([[0, 0], [10, 0], [5, 5]], np.float32)
    b = np.array([[0, 1], [10, 1.5], [5.2, 5]], np.float32)
    m = mutual_ratio_match(a, b, 0.8)
    assert m.idx.tolist() == [[0, 0], [1, 1], [2, 2]]
    # a[2]: nearest b[2] at 0.2, second b[1] at sqrt(5² + 3.5²) (b[0]: sqrt(41)); score 1 - d1/d2
    assert m.scores[2] == pytest.approx(1 - 0.2 / np.sqrt(37.25), rel=1e-4)
    # two equally near candidates fail the ratio test; a point that is not the mutual best is dropped
    a2 = np.array([[0, 0], [0.1, 0]], np.float32)
    b2 = np.array([[1, 0], [-1, 0], [0.12, 0]], np.float32)
    assert mutual_ratio_match(a2, b2, 0.8).idx.tolist() == [[1, 2]]


@pytest.mark.parametrize("ratio", [0.7, 0.8, 0.9])
def test_mutual_ratio_match_equals_opencv_brute_force(ratio):
    rng = np.random.default_rng(1)
    base = rng.random((300, 128)).astype(np.float32)
    a = base + 0.05 * rng.standard_normal(base.shape).astype(np.float32)
    b = np.vstack([base[::2] + 0.05 * rng.standard_normal(base[::2].shape).astype(np.float32),
                   rng.random((120, 128)).astype(np.float32)])
    got = mutual_ratio_match(a, b, ratio)
    ref = _bf_mutual_ratio(a, b, ratio)
    assert len(ref) > 100 and set(map(tuple, got.idx.tolist())) == ref
    assert np.all((got.scores >= 0) & (got.scores <= 1))


def test_root_sift_descriptors_and_low_contrast_keypoints(sun3d_fragment):
    rgb = cv2.cvtColor(cv2.imread(str(sun3d_fragment / "frame-003160.color.png")), cv2.COLOR_BGR2RGB)
    root = OpenCVMatcher("sift", 2048, 640, contrast_threshold=0.01, root_sift=True).extract(rgb)
    plain = OpenCVMatcher("sift", 2048, 640).extract(rgb)
    assert np.allclose(np.linalg.norm(root.desc, axis=1), 1.0, atol=1e-4) and root.desc.min() >= 0
    # the same keypoints; RootSIFT is a per-descriptor mapping of SIFT
    assert len(root.xy) >= len(plain.xy)
    assert len(root.xy) <= 2048 + 16    # OpenCV keeps ties of the last response



def _textured(seed=0, size=(480, 640), contrast=1.0) -> np.ndarray:
    """Grey-level texture with blobs of every size (SIFT keypoints of every contrast), as RGB; ``contrast``
    < 1 squeezes it about mid-grey (fewer keypoints pass a contrast threshold)."""
    rng = np.random.default_rng(seed)
    img = sum(cv2.resize(cv2.GaussianBlur(rng.random((size[0] // s, size[1] // s)).astype(np.float32), (0, 0), 1.0),
                         size[::-1], interpolation=cv2.INTER_CUBIC) for s in (2, 4, 8, 16))
    img = 127.5 + contrast * ((img - img.min()) / np.ptp(img) * 255 - 127.5)
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def test_retain_best_keeps_the_n_strongest_and_their_ties():
    r = np.array([5.0, 4.0, 1.0, 2.0, 0.0, 3.0, 3.0, 3.0, 3.0], np.float32)   # a 4-way tie for the 3rd
    got = retain_best(r, 3)
    assert sorted(got.tolist()) == [0, 1, 5, 6, 7, 8]
    assert r[got[2]] == 3.0 and set(got[:2].tolist()) <= {0, 1, 5, 6, 7, 8}  # nth_element: the 3rd strongest 3rd
    assert retain_best(r, 9).tolist() == list(range(9)) and retain_best(r, 20).tolist() == list(range(9))
    assert retain_best(r, 0).tolist() == []
    big = np.random.default_rng(0).random(5000).astype(np.float32)
    got = retain_best(big, 700)
    assert len(got) == 700 and set(got.tolist()) == set(np.argsort(-big)[:700].tolist())


@pytest.mark.parametrize("seed", [0, 1])
def test_one_uncapped_sift_detection_gives_the_capped_detectors_keypoints_in_their_order(seed):
    """strongest() of a detection at 0.01 is, array for array and in order, what OpenCV's SIFT capped
    at 2048 keypoints finds at 0.01 (RANSAC sees the matches in that order); at a higher threshold it
    holds that detector's keypoints in its order, plus at most a rare one it pre-screens away."""
    rgb = _textured(seed)
    every = OpenCVMatcher("sift", 0, 640, contrast_threshold=0.01, root_sift=True).extract(rgb)
    for n, contrast in ((2048, 0.01), (500, 0.01), (800, 0.03), (0, 0.03), (4096, 0.03)):
        own = OpenCVMatcher("sift", n, 640, contrast_threshold=contrast, root_sift=True).extract(rgb)
        got = strongest(every, n, contrast)
        assert len(every.xy) > max(n, 2500) and 0 < len(own.xy) < len(every.xy)
        if contrast == 0.01:
            assert np.array_equal(got.xy, own.xy) and np.array_equal(got.desc, own.desc)
            assert np.array_equal(got.scores, own.scores)
        else:
            key = {tuple(p) for p in got.xy}
            assert all(tuple(p) in key for p in own.xy) and len(got.xy) - len(own.xy) <= 0.005 * len(own.xy)
            assert (np.float32(got.scores) * np.float32(SIFT_OCTAVE_LAYERS) >= np.float32(contrast)).all()


def test_superset_gives_back_its_keypoints_in_order_from_the_base_and_what_it_adds():
    """Superset.of / expand: the full set in its own order, whether its keypoints come from the base
    (which need not lie wholly inside it) or from the extra ones, float descriptors to within float16."""
    rng = np.random.default_rng(3)
    f = Features(rng.uniform(0, 640, (12, 2)), rng.uniform(0, 1, (12, 128)).astype(np.float32), rng.uniform(0, 1, 12),
                 (640, 480))
    base, full = np.array([4, 1, 7, 9]), np.array([7, 0, 4, 11, 2, 1])     # 9: in the base only
    r = Superset.of(f, base, full)
    assert r.order.tolist() == [2, -1, 0, -2, -3, 1] and r.extra.desc.dtype == np.float16
    got = r.expand(subset(f, base))
    assert np.array_equal(got.xy, f.xy[full]) and np.array_equal(got.scores, f.scores[full])
    assert got.desc.dtype == np.float32 and np.abs(got.desc - f.desc[full]).max() <= 2.5e-4
    assert got.image_size == (640, 480) and r.nbytes == 6 * 4 + 3 * (16 + 256 + 8)
    same = Superset.of(f, base, base).expand(subset(f, base))       # nothing added
    assert np.array_equal(same.xy, f.xy[base]) and np.array_equal(same.desc, f.desc[base])


def _sift_predictor(**mono):
    return get_predictor("mono_mvs", from_dict(GeometryConfig, {"mono": {"features": "sift", **mono}}, "geometry"))


def test_the_windows_and_the_global_ba_share_one_sift_detection():
    """With SIFT windows the predictor detects once per keyframe: the windows' features are exactly what
    their capped detector finds (checked once against it), the global BA's those of contrast >= 0.03,
    and the reserve for a detection at global_ba_sparse_contrast (0.015) holds what that detector finds
    (plus at most a rare keypoint it pre-screens away) in the order strongest() gives, without a grey
    copy of the keyframe."""
    from gasmap.geometry.mono_mvs import BA_FEATURES
    m = GeometryConfig().mono
    frame = Frame(FrameInfo(3, "f003", 0.0, None), _textured(2, contrast=0.4))
    grey = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
    pred = _sift_predictor()
    window = pred._feat(frame, pred.matcher)
    pred._keep_ba_features(frame)
    store = pred.match_store
    ba = store.features[(BA_FEATURES, 3)]
    own_window = pred.matcher.extract(frame.color)
    own_ba = pred.ba_matcher(m.global_ba_min_contrast).extract(grey)
    assert len(own_window.xy) == m.max_keypoints and 100 < len(own_ba.xy) < len(own_window.xy)
    assert np.array_equal(window.xy, own_window.xy) and np.array_equal(window.desc, own_window.desc)
    assert np.array_equal(ba.xy, own_ba.xy) and np.array_equal(ba.desc, own_ba.desc)
    assert pred._one_sift is True and len(pred._every) == 1

    assert store.images == {} and list(store.reserves) == [3]
    low = store.reserves[3].expand(ba)
    want = strongest(pred._every_sift(frame), m.global_ba_keypoints, m.global_ba_sparse_contrast)
    own_low = pred.ba_matcher(m.global_ba_sparse_contrast).extract(grey)
    assert len(own_ba.xy) < len(own_low.xy) <= m.global_ba_keypoints
    assert np.array_equal(low.xy, want.xy) and np.array_equal(low.scores, want.scores)
    assert low.desc.dtype == np.float32 and np.abs(low.desc - want.desc).max() < 2.5e-4
    key = {tuple(p) for p in low.xy}
    assert all(tuple(p) in key for p in own_low.xy) and len(low.xy) - len(own_low.xy) <= 0.005 * len(own_low.xy)
    # the reserve holds only what the BA's own keypoints lack, at half the bytes per descriptor
    assert store.reserves[3].nbytes < 0.6 * sum(a.nbytes for a in (want.xy, want.desc, want.scores))

    off = _sift_predictor(global_ba_sparse_contrast=0.005)     # below the windows' detection: detected again
    off._feat(frame, off.matcher)
    off._keep_ba_features(frame)
    assert off.match_store.reserves == {} and np.array_equal(off.match_store.images[3], grey)

    off = _sift_predictor(one_sift_detection=False)
    assert np.array_equal(off._feat(frame, off.matcher).xy, own_window.xy) and not off._every


def test_windows_detect_on_their_own_where_one_detection_disagrees_with_opencv(monkeypatch, caplog):
    """Another standard library orders OpenCV's capped keypoints otherwise: the first capped keyframe's
    check sees it, and from then on the windows and the global BA use their own detectors."""
    import gasmap.geometry.mono_mvs as mono_mvs

    monkeypatch.setattr(mono_mvs, "strongest", lambda f, n, c: strongest(f, n, c) if not n else
                        (lambda s: type(s)(s.xy[::-1], s.desc[::-1], s.scores[::-1], s.image_size))(strongest(f, n, c)))
    frame = Frame(FrameInfo(0, "f000", 0.0, None), _textured(1))
    pred = _sift_predictor()
    with caplog.at_level("WARNING"):
        window = pred._feat(frame, pred.matcher)
    assert pred._one_sift is False and "differ from OpenCV's capped detector" in caplog.text
    assert np.array_equal(window.xy, pred.matcher.extract(frame.color).xy)
    assert not pred._shares_detection(pred.matcher)

def _scene(seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-1.5, 1.5, 150), rng.uniform(-1, 1, 150), rng.uniform(2, 5, 150)]
    Ta = make_T(cv2.Rodrigues(np.array([0.0, 0.05, 0.01]))[0], [-0.2, 0.02, 0.01])
    Tb = make_T(cv2.Rodrigues(np.array([0.01, 0.09, 0.0]))[0], [-0.45, 0.03, 0.05])
    pb = X @ Tb[:3, :3].T + Tb[:3, 3]
    xb = pb[:, :2] / pb[:, 2:] * 500 + [320, 240]
    return K, X, Ta, Tb, xb


def test_pose_from_pair_recovers_the_scale_from_few_points():
    K, X, Ta, Tb, xb = _scene()
    b_from_a = Tb @ invert(Ta)
    unit = b_from_a.copy()
    unit[:3, 3] /= np.linalg.norm(unit[:3, 3])
    # 12 points, 3 of them gross outliers
    x = xb[:12].copy()
    x[:3] += 40.0
    T, inl = pose_from_pair(Ta, unit, X[:12], x, K, ransac_px=2.0, min_inliers=6)
    assert np.allclose(T, Tb, atol=1e-9)
    assert inl.tolist() == [False] * 3 + [True] * 9
    with pytest.raises(TooFewMatches, match="too few 3D points"):
        pose_from_pair(Ta, unit, X[:4], xb[:4], K, min_inliers=6)
    with pytest.raises(TooFewMatches, match="within"):
        pose_from_pair(Ta, unit, X[:12], xb[:12] + 30.0, K, min_inliers=6)


def _two_view(inliers: int, parallax: float) -> TwoViewResult:
    return TwoViewResult(np.eye(4), np.ones(inliers, bool), parallax, inliers)


def test_initial_pair_prefers_parallax_and_inliers():
    # SUN3D fragment-1 (frames 955, 965, 975): 0-1 has 61 inliers at 5.4 px, 0-2 has 147 at 38 px
    assert initial_pair({(0, 1): _two_view(61, 5.37), (0, 2): _two_view(147, 38.2), (1, 2): _two_view(228, 20)},
                        20.0) == 2
    # both well conditioned: the one with more inliers; a tie keeps the consecutive pair
    assert initial_pair({(0, 1): _two_view(300, 25.0), (0, 2): _two_view(200, 60.0)}, 20.0) == 1
    assert initial_pair({(0, 1): _two_view(100, 30.0), (0, 2): _two_view(100, 30.0)}, 20.0) == 1
    assert initial_pair({(0, 1): _two_view(100, 3.0)}, 20.0) == 1


def test_sun3d_fragment1_low_texture_window_without_the_retry(shared_data):
    """Fragment-1 frames 955/965/975 (stride 10): OpenCV's default SIFT (contrast 0.04) found ~400
    keypoints, 29-33 E inliers in the first pair and a failed PnP, so the window needed DISK+LightGlue.
    With low-contrast RootSIFT and the best-conditioned initial pair, SIFT alone places it; measured
    rotation errors 0.4/0.5 deg against SUN3D's poses."""
    path = shared_data / "sun3d_3dmatch_fusion_demo" / "fragment-1-rgbd-frames"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    seq = open_sequence(path, "auto")
    frames = [seq[i] for i in (20, 30, 40)]
    conf = from_dict(GeometryConfig, {"mono": {"retry_features": "none", "global_ba": False}}, "geometry")
    out = get_predictor("mono_mvs", conf).predict(frames, seq.intrinsics.K)
    assert out.info["features"] == "sift" and "retried" not in out.info
    for j in (1, 2):
        gt = invert(frames[j].world_from_cam) @ frames[0].world_from_cam
        assert rotation_angle_deg(gt[:3, :3].T @ out.cam_from_first[j][:3, :3]) < 1.5
    assert all(r > 0.2 for r in out.info["valid_depth_ratio"])


def test_plane_sweep_counts_only_the_sources_that_see_a_pixel():
    """A fronto-parallel plane at z = 2 m: a source 0.08 m to the side sees it shifted by 6 px, one
    0.5 m to the side by 37.5 px, so the reference's left ~40 columns fall outside that source (its
    window of 7 px must fit too) and are matched against the first source alone."""
    from gasmap.geometry.mono.stereo import plane_sweep
    H, W, f, z = 120, 160, 150.0, 2.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    rng = np.random.default_rng(4)
    big = cv2.GaussianBlur(rng.random((H, W + 120)).astype(np.float32), (0, 0), 1.5)
    big = (big - big.min()) / (big.max() - big.min())
    ref = big[:, 80:80 + W]
    srcs, Ts = [], []
    for tx in (0.08, 0.5):
        shift = f * tx / z
        mx, my = np.meshgrid(np.arange(W, dtype=np.float32) + shift + 80, np.arange(H, dtype=np.float32))
        srcs.append(cv2.remap(big, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
        Ts.append(make_T(np.eye(3), [-tx, 0, 0]))
    res = plane_sweep(ref, srcs, K, Ts, 1.0, 5.0, num_planes=48, window=7, aggregation=3)
    inner = res.depth[10:-10] > 0
    assert inner[:, 50:-10].mean() > 0.95 and inner[:, 10:30].mean() > 0.9
    d = res.depth[10:-10, 10:-10]
    assert abs(np.median(d[d > 0]) - z) / z < 0.01
    # columns u with u - 37.5 inside [3, W - 4] are seen by both sources (a margin of 2 px for the
    # parabola's sub-plane offset), the others by the first only
    n = res.n_sources[10:-10]
    assert np.all(n[:, 44:-10][inner[:, 44:-10]] == 2)
    assert np.all(n[:, 10:38][inner[:, 10:38]] == 1)


def test_a_view_without_shared_tracks_fails_the_window_without_a_retry():
    """Pairs 0-1 and 1-2 matched well but no track reaches all three views: the scaled pair pose has
    no points, which another matcher would not change, so the failure is not TooFewMatches."""
    from gasmap.errors import PredictorFailure
    K, X, Ta, Tb, xb = _scene()
    pred = get_predictor("mono_mvs", from_dict(GeometryConfig, {}, "geometry"))
    rel = {(1, 2): _two_view(200, 30.0)}
    rel[(1, 2)].cam_b_from_a = Tb @ invert(Ta)
    poses = np.stack([np.eye(4), Ta, np.eye(4)])
    with pytest.raises(PredictorFailure, match="overlap only pairwise") as info:
        pred._pose_from_neighbour(2, [0, 1], rel, poses, X[:2], xb[:2], K, "frame 2")
    assert not isinstance(info.value, TooFewMatches)
    # with enough points it registers the view from the pair (unit translation, scale from the points)
    unit = Tb @ invert(Ta)
    unit[:3, 3] /= np.linalg.norm(unit[:3, 3])
    rel[(1, 2)].cam_b_from_a = unit
    T, u = pred._pose_from_neighbour(2, [0, 1], rel, poses, X[:20], xb[:20], K, "frame 2")
    assert u == 1 and np.allclose(T, Tb, atol=1e-9)


def _two_views(seed: int, n: int, rotvec, noise_px: float = 0.0):
    """``(K, cam_b_from_a, xa, xb)``: n points 2-5 m in front of camera a (the identity) seen by camera b
    (rotation ``rotvec``, a 30 cm step), b's pixels with Gaussian noise of ``noise_px``."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n), rng.uniform(2, 5, n)]
    T = make_T(cv2.Rodrigues(np.array(rotvec, np.float64))[0], [-0.3, 0.02, 0.05])
    xa = X[:, :2] / X[:, 2:] * 500 + [320, 240]
    Xb = X @ T[:3, :3].T + T[:3, 3]
    xb = Xb[:, :2] / Xb[:, 2:] * 500 + [320, 240]
    if noise_px:
        xb = xb + rng.normal(0, noise_px, xb.shape)
    return K, T, xa, xb


def test_relative_pose_reruns_ransac_when_its_essential_matrix_puts_points_behind(monkeypatch):
    """A RANSAC essential matrix that fits the matches but puts half of them behind a camera (seen on
    synthetic seed 1, frames 240->250) is replaced by a rerun whose decomposition keeps them in front."""
    import gasmap.geometry.mono.relpose as relpose
    K, T, xa, xb = _two_views(5, 200, [0.0, 0.2, 0.02])
    true_E, _ = cv2.findEssentialMat(xa, xb, K, method=cv2.RANSAC, prob=0.9999, threshold=1.0)
    # a wrong E: the true one's rotation with the translation turned by 90 degrees
    t_wrong = np.cross(T[:3, 3], [0.0, 1.0, 0.0])
    wrong_E = np.array([[0, -t_wrong[2], t_wrong[1]], [t_wrong[2], 0, -t_wrong[0]],
                        [-t_wrong[1], t_wrong[0], 0]]) @ T[:3, :3]
    answers = [(wrong_E, np.ones((len(xa), 1), np.uint8)), (true_E[:3], np.ones((len(xa), 1), np.uint8))]
    calls = []

    def fake(*args, **kwargs):
        calls.append(args[0])
        return answers[min(len(calls), 2) - 1]

    monkeypatch.setattr(relpose.cv2, "findEssentialMat", fake)
    r = relpose.relative_pose(xa, xb, K)
    assert len(calls) == 2 and r.inliers.all()
    assert rotation_angle_deg(r.cam_b_from_a[:3, :3].T @ T[:3, :3]) < 0.01
    # the rerun saw the matches in another order
    assert not np.array_equal(calls[0], calls[1]) and np.allclose(np.sort(calls[0], 0), np.sort(calls[1], 0))
    # a good first E is kept without a rerun
    calls.clear()
    answers[0] = answers[1]
    relpose.relative_pose(xa, xb, K)
    assert len(calls) == 1


def test_ransac_seed_permutes_the_matches_ransac_sees(monkeypatch):
    """geometry.mono.ransac_seed: 0 = the matches in their own order, another seed = a fixed permutation
    of them (the same for the same seed); the pose is the same motion either way on clean matches."""
    import gasmap.geometry.mono.relpose as relpose
    K, T, xa, xb = _two_views(6, 300, [0.0, 0.1, 0.02], noise_px=0.3)
    seen = []
    real = relpose.cv2.findEssentialMat

    def spy(*args, **kwargs):
        seen.append(args[0].copy())
        return real(*args, **kwargs)

    monkeypatch.setattr(relpose.cv2, "findEssentialMat", spy)
    poses = {seed: relpose.relative_pose(xa, xb, K, seed=seed).cam_b_from_a for seed in (0, 4, 4)}
    first = [a for a in seen if len(a) == len(xa)]
    assert np.array_equal(first[0], xa)                                    # seed 0: as matched
    assert not np.array_equal(first[1], xa) and np.array_equal(first[1], first[2])
    assert np.allclose(np.sort(first[1], 0), np.sort(xa, 0))              # the same matches
    for P in poses.values():
        assert rotation_angle_deg(P[:3, :3].T @ T[:3, :3]) < 1.0
    with pytest.raises(ConfigError, match="ransac_seed"):
        get_predictor("mono_mvs", from_dict(GeometryConfig, {"mono": {"ransac_seed": -1}}, "geometry"))


def test_sampson_distance_by_hand():
    """Sideways motion, no rotation: epipolar lines are the image rows, and a match whose row differs by
    d px lies d / sqrt(2) px (Sampson, both images' first-order error) from the epipolar geometry."""
    from gasmap.geometry.mono.relpose import sampson_px
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    xa = np.array([[100.0, 50.0], [300.0, 200.0], [10.0, 400.0]])
    xb = xa + [[-40.0, 0.0], [-25.0, 3.0], [-5.0, -2.0]]
    e = sampson_px(np.eye(3), np.array([1.0, 0.0, 0.0]), xa, xb, K)
    assert np.allclose(e, [0.0, 3.0 / np.sqrt(2.0), 2.0 / np.sqrt(2.0)])


def _planar_pair(n_plane: int = 300, n_off: int = 30, seed: int = 3):
    """Matches of a tilted plane (plus ``n_off`` points off it) seen from two views: K, T (b from a), xa, xb."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    x, y = rng.uniform(-1.5, 1.5, n_plane), rng.uniform(-1.0, 1.0, n_plane)
    plane = np.c_[x, y, 3.0 + 0.4 * x + 0.2 * y]
    off = np.c_[rng.uniform(-1.5, 1.5, n_off), rng.uniform(-1, 1, n_off), rng.uniform(1.5, 2.5, n_off)]
    X = np.r_[plane, off]
    T = make_T(cv2.Rodrigues(np.array([0.02, 0.21, -0.03]))[0], [-0.28, 0.03, 0.04])
    Xb = X @ T[:3, :3].T + T[:3, 3]
    return K, T, X[:, :2] / X[:, 2:] * 500 + [320, 240], Xb[:, :2] / Xb[:, 2:] * 500 + [320, 240]


def test_homography_motions_hold_the_true_motion_of_a_plane():
    from gasmap.geometry.mono.relpose import homography_motions
    K, T, xa, xb = _planar_pair(n_off=0)
    motions, n_inl = homography_motions(xa, xb, K, 1.0)
    assert n_inl == len(xa) and 1 <= len(motions) <= 4
    t_true = T[:3, 3] / np.linalg.norm(T[:3, 3])
    assert min(rotation_angle_deg(R.T @ T[:3, :3]) + np.degrees(np.arccos(min(1.0, abs(t @ t_true))))
               for R, t in motions) < 1e-3    # t up to sign


def test_relative_pose_on_a_plane_replaces_ransacs_twin_motion(monkeypatch):
    """On a (nearly) planar scene RANSAC may keep the homography's other motion (synthetic seed 2,
    frames 120->130: 6.4 deg wrong); the motion with the lowest Sampson cost over all matches wins."""
    import gasmap.geometry.mono.relpose as relpose
    K, T, xa, xb = _planar_pair()
    n_plane = 300
    motions, _ = relpose.homography_motions(xa[:n_plane], xb[:n_plane], K, 1.0)
    twin = max(motions, key=lambda m: rotation_angle_deg(m[0].T @ T[:3, :3]))
    assert rotation_angle_deg(twin[0].T @ T[:3, :3]) > 2.0      # the ambiguity this test is about
    tw = twin[1]
    twin_E = np.array([[0, -tw[2], tw[1]], [tw[2], 0, -tw[0]], [-tw[1], tw[0], 0]]) @ twin[0]
    monkeypatch.setattr(relpose.cv2, "findEssentialMat",
                        lambda *a, **k: (twin_E, np.ones((len(xa), 1), np.uint8)))
    r = relpose.relative_pose(xa, xb, K)
    assert rotation_angle_deg(r.cam_b_from_a[:3, :3].T @ T[:3, :3]) < 0.01
    assert r.inliers.sum() >= len(xa) - 1


def test_retry_matcher_at_its_default_size_joins_the_tum_pair_sift_cannot(shared_data):
    """TUM fr3 subsample frames 0 and 10 (10 s apart, the shared scene sheet's two keyframes): the windows'
    SIFT finds too few matches for a window (32 < min_matches), the retry matcher at its default size
    enough (152 at 480 px; at 400 px 50, and the sheet's run failed)."""
    from gasmap.errors import DependencyError
    from gasmap.geometry.mono.features import get_matcher
    rgb = shared_data / "tum_fr3_long_office_household_superglue" / "rgb"
    if not rgb.is_dir():
        pytest.skip(f"{rgb} not found")
    a, b = (cv2.cvtColor(cv2.imread(str(rgb / f"{t}.png")), cv2.COLOR_BGR2RGB)
            for t in ("1341847980.722988", "1341847990.810771"))
    m = GeometryConfig().mono
    sift = _sift_predictor().matcher
    assert len(sift.match(sift.extract(a), sift.extract(b)).idx) < m.min_matches
    try:
        retry = get_matcher(m.retry_features, m.retry_max_keypoints, m.retry_long_side, m.match_threshold, "none")
    except DependencyError as exc:
        pytest.skip(f"retry matcher unavailable: {exc}")
    assert len(retry.match(retry.extract(a), retry.extract(b)).idx) >= 2 * m.min_matches
