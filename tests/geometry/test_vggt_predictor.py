"""The VGGT predictor: dependency errors, preprocessing, the mapping back to the original resolution,
the predictor's plumbing with a stand-in ``vggt`` package, and (opt-in) the real model, randomly
initialised, when the ``vggt`` package is importable."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.camera import project
from gasmap.core.transforms import is_rigid, make_T
from gasmap.datasets.base import Frame, FrameInfo
from gasmap.errors import DependencyError, PredictorFailure
from gasmap.geometry import vggt_predictor as vp
from gasmap.geometry.config import GeometryConfig, VGGTConfig

# ----------------------------------------------------------------------------------------------
# input geometry, preprocessing, intrinsics and maps (hand-computed)


@pytest.mark.parametrize("w, h, expect", [
    (640, 480, (518, 392, 0, 518, 392)),      # 480·518/640/14 = 27.75 -> 28·14 = 392
    (1280, 960, (518, 392, 0, 518, 392)),
    (512, 384, (518, 392, 0, 518, 392)),
    (480, 640, (518, 686, 84, 518, 518)),     # 640·518/480/14 = 49.33 -> 686; crop (686-518)//2 = 84
    (1296, 968, (518, 392, 0, 518, 392)),     # 968·518/1296/14 = 27.64 -> 28
])
def test_input_geometry(w, h, expect):
    g = vp.input_geometry(w, h)
    assert (g.resized_width, g.resized_height, g.crop_top, g.input_width, g.input_height) == expect


def test_input_geometry_rejects_extreme_aspect():
    with pytest.raises(Exception, match="too wide"):
        vp.input_geometry(5000, 50)


def test_preprocess_values_shape_and_crop():
    flat = np.full((480, 640, 3), (51, 102, 204), np.uint8)
    x, geoms = vp.preprocess([flat, flat])
    assert x.shape == (2, 3, 392, 518) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, :, 100, 100], [0.2, 0.4, 0.8], atol=1e-6)  # RGB order, /255
    # portrait: top half red, bottom half blue; resized height 686, boundary at 343, crop 84 -> row 259
    img = np.zeros((640, 480, 3), np.uint8)
    img[:320, :, 0] = 255
    img[320:, :, 2] = 255
    x, (g,) = vp.preprocess([img])
    assert x.shape == (1, 3, 518, 518) and g.crop_top == 84
    assert x[0, 0, 250, 10] == pytest.approx(1.0) and x[0, 2, 250, 10] == pytest.approx(0.0)
    assert x[0, 0, 268, 10] == pytest.approx(0.0) and x[0, 2, 268, 10] == pytest.approx(1.0)


def test_preprocess_mixed_input_sizes_fail_the_window():
    with pytest.raises(PredictorFailure, match="different VGGT input sizes"):
        vp.preprocess([np.zeros((480, 640, 3), np.uint8), np.zeros((640, 480, 3), np.uint8)])


def test_intrinsics_to_original_hand_values():
    g = vp.input_geometry(640, 480)  # sx = 518/640 = 0.809375, sy = 392/480
    K_model = np.array([[400.0, 0, 259.0], [0, 400.0, 196.0], [0, 0, 1]])  # VGGT puts c at (W/2, H/2)
    K = vp.intrinsics_to_original(K_model, g)
    np.testing.assert_allclose(K, [[400 / 0.809375, 0, 259.5 / 0.809375 - 0.5],
                                   [0, 400 * 480 / 392, 196.5 * 480 / 392 - 0.5], [0, 0, 1]])
    assert K[0, 2] == pytest.approx(320.1177606, abs=1e-6) and K[1, 2] == pytest.approx(240.1122449, abs=1e-6)
    gp = vp.input_geometry(480, 640)  # crop 84 rows, sy = 686/640
    Kp = vp.intrinsics_to_original(np.array([[400.0, 0, 259], [0, 400, 259], [0, 0, 1]]), gp)
    assert Kp[1, 2] == pytest.approx((259 + 84 + 0.5) / (686 / 640) - 0.5)


def test_intrinsics_mapping_is_consistent_with_pixel_mapping():
    """A 3D point projects with K_model exactly where its original pixel lands in the model input."""
    rng = np.random.default_rng(0)
    K = np.array([[570.3, 0, 318.2], [0, 565.1, 242.7], [0, 0, 1]])
    for w, h in ((640, 480), (480, 640)):
        g = vp.input_geometry(w, h)
        Km = vp.intrinsics_to_model(K, g)
        np.testing.assert_allclose(vp.intrinsics_to_original(Km, g), K, atol=1e-10)
        pts = rng.uniform([-1, -1, 1], [1, 1, 4], size=(20, 3))
        uv0, _ = project(pts, K)
        uvm, _ = project(pts, Km)
        np.testing.assert_allclose(uvm[:, 0], (uv0[:, 0] + 0.5) * g.sx - 0.5, atol=1e-9)
        np.testing.assert_allclose(uvm[:, 1], (uv0[:, 1] + 0.5) * g.sy - 0.5 - g.crop_top, atol=1e-9)


def test_map_to_original_nearest_and_crop_rows():
    g = vp.input_geometry(640, 480)
    cols = np.broadcast_to(np.arange(518, dtype=np.float32), (392, 518))
    out = vp.map_to_original(cols, g, "nearest")
    assert out.shape == (480, 640)
    # original column u samples model column round((u + 0.5)·0.809375 − 0.5)
    assert out[0, 0] == 0 and out[0, 639] == 517 and out[0, 320] == round(320.5 * 0.809375 - 0.5)
    gp = vp.input_geometry(480, 640)
    outp = vp.map_to_original(np.full((518, 518), 2.0, np.float32), gp, "nearest")
    zero_rows = np.flatnonzero(~outp.any(axis=1))
    # model row (v + 0.5)·686/640 − 0.5 − 84 < −0.5  <=>  v < 77.87; > 517.5 <=> v >= 562
    assert zero_rows.tolist() == list(range(78)) + list(range(562, 640))
    assert np.all(outp[78:562] == 2.0)
    pts = vp.map_to_original(np.ones((518, 518, 3), np.float32), gp, "nearest")
    assert pts.shape == (640, 480, 3) and not pts[0].any() and np.all(pts[300] == 1)


def test_relative_to_first_is_exact():
    rng = np.random.default_rng(1)
    X = [np.eye(4)] + [make_T(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3)) for i in (1, 2)]
    W = make_T(Rotation.random(random_state=7).as_matrix(), [1.0, 2.0, 3.0])  # VGGT's world != first camera
    E = np.stack([(Xi @ W)[:3] for Xi in X])
    rel = vp.relative_to_first(E)
    np.testing.assert_array_equal(rel[0], np.eye(4))
    np.testing.assert_allclose(rel, np.stack(X), atol=1e-12)


# ----------------------------------------------------------------------------------------------
# dependency errors (always run: the package and weights are hidden or faked)

def _hide_vggt(monkeypatch):
    for name in ("vggt", "vggt.models", "vggt.models.vggt", "vggt.utils", "vggt.utils.pose_enc"):
        monkeypatch.setitem(sys.modules, name, None)  # import raises ImportError


def test_missing_package_and_weights_one_line_error(monkeypatch, tmp_path):
    _hide_vggt(monkeypatch)
    with pytest.raises(DependencyError) as exc:
        vp.VGGTPredictor(GeometryConfig())
    msg = str(exc.value)
    assert "\n" not in msg
    assert "pip install git+https://github.com/facebookresearch/vggt" in msg
    assert "geometry.vggt.weights is not set" in msg
    from gasmap.geometry.predictor import get_predictor
    with pytest.raises(DependencyError, match="'vggt' package is not importable"):
        get_predictor("vggt", GeometryConfig(vggt=VGGTConfig(weights=str(tmp_path / "w.safetensors"))))


class _Decoder:
    """Stand-in for ``pose_encoding_to_extri_intri``: our fake pose encoding is the flattened 3×4 extrinsic;
    intrinsics follow VGGT's layout (principal point at W/2, H/2)."""

    def __call__(self, pose_enc, image_size_hw):
        import torch
        H, W = int(image_size_hw[0]), int(image_size_hw[1])
        B, S = pose_enc.shape[:2]
        ext = pose_enc.reshape(B, S, 3, 4)
        K = torch.zeros(B, S, 3, 3)
        K[..., 0, 0] = K[..., 1, 1] = 0.8 * W
        K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = W / 2, H / 2, 1.0
        return ext, K


def _fake_vggt_package(monkeypatch, poses):
    """Install a stand-in ``vggt`` package whose model returns ``poses`` (S×3×4), depth 2.5, conf 3."""
    import torch

    class FakeVGGT(torch.nn.Module):
        def __init__(self, img_size=518, patch_size=14, embed_dim=1024, enable_camera=True, enable_point=True,
                     enable_depth=True, enable_track=True):
            super().__init__()
            self.scale = torch.nn.Parameter(torch.ones(1))
            self.track_head = torch.nn.Linear(1, 1) if enable_track else None

        def forward(self, images):
            if images.dim() == 4:
                images = images.unsqueeze(0)
            B, S, _, H, W = images.shape
            pose = torch.as_tensor(poses, dtype=torch.float32).reshape(1, S, 12)
            depth = torch.full((B, S, H, W, 1), 2.5) * self.scale
            return {"pose_enc": pose, "depth": depth, "depth_conf": torch.full((B, S, H, W), 3.0),
                    "world_points": torch.zeros(B, S, H, W, 3)}

    pkg, models, mod_vggt = types.ModuleType("vggt"), types.ModuleType("vggt.models"), types.ModuleType("vggt.models.vggt")
    utils, pose_enc = types.ModuleType("vggt.utils"), types.ModuleType("vggt.utils.pose_enc")
    mod_vggt.VGGT = FakeVGGT
    pose_enc.pose_encoding_to_extri_intri = _Decoder()
    for name, mod in (("vggt", pkg), ("vggt.models", models), ("vggt.models.vggt", mod_vggt),
                      ("vggt.utils", utils), ("vggt.utils.pose_enc", pose_enc)):
        monkeypatch.setitem(sys.modules, name, mod)
    return FakeVGGT


def test_missing_weights_file_error(monkeypatch, tmp_path):
    _fake_vggt_package(monkeypatch, np.zeros((1, 3, 4)))
    conf = GeometryConfig(vggt=VGGTConfig(weights=str(tmp_path / "model.safetensors")))
    with pytest.raises(DependencyError) as exc:
        vp.VGGTPredictor(conf)
    assert "model.safetensors not found" in str(exc.value) and "package" not in str(exc.value)
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(DependencyError, match="cannot read VGGT weights"):
        vp.VGGTPredictor(GeometryConfig(vggt=VGGTConfig(weights=str(bad))))


def _frames(n=3, w=640, h=480):
    rng = np.random.default_rng(0)
    return [Frame(FrameInfo(i, str(i), float(i), None), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
            for i in range(n)]


def test_predictor_plumbing_with_standin_model(monkeypatch, tmp_path):
    import torch
    from safetensors.torch import save_file

    W = make_T(Rotation.from_euler("y", 20, degrees=True).as_matrix(), [0.1, 0.0, 0.3])
    X1 = make_T(Rotation.from_euler("x", 5, degrees=True).as_matrix(), [0.2, 0.0, 0.0])
    X2 = make_T(np.eye(3), [0.4, 0.1, 0.0])
    poses = np.stack([W[:3], (X1 @ W)[:3], (X2 @ W)[:3]])
    FakeVGGT = _fake_vggt_package(monkeypatch, poses)
    weights = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in FakeVGGT().state_dict().items()}, str(weights))  # has track_head.*

    from gasmap.geometry.predictor import get_predictor
    pred = get_predictor("vggt", GeometryConfig(vggt=VGGTConfig(weights=str(weights), use_known_intrinsics=False,
                                                                 device="cpu")))
    assert pred.model.track_head is None  # built without the tracking head, weights loaded strictly
    out = pred.predict(_frames(), None)
    assert out.metric is False and out.points is None
    np.testing.assert_array_equal(out.cam_from_first[0], np.eye(4))
    np.testing.assert_allclose(out.cam_from_first[1], X1, atol=1e-6)
    np.testing.assert_allclose(out.cam_from_first[2], X2, atol=1e-6)
    assert out.depth_m.shape == (3, 480, 640) and np.all(out.depth_m == 2.5)
    assert np.allclose(out.conf, 3.0)
    # K: fx = 0.8·518 at the input -> /0.809375 at 640 px; c = (259.5/sx − 0.5, 196.5/sy − 0.5)
    np.testing.assert_allclose(out.K[0], [[0.8 * 518 / 0.809375, 0, 259.5 / 0.809375 - 0.5],
                                          [0, 0.8 * 518 * 480 / 392, 196.5 * 480 / 392 - 0.5], [0, 0, 1]], rtol=1e-6)
    K_known = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    pred.conf = VGGTConfig(weights=str(weights), use_known_intrinsics=True)
    out2 = pred.predict(_frames(), K_known)
    np.testing.assert_array_equal(out2.K, np.broadcast_to(K_known, (3, 3, 3)))
    f_pred = (0.8 * 518 / 0.809375 + 0.8 * 518 * 480 / 392) / 2  # mean of the mapped fx, fy
    assert out2.info["focal_pred_over_known"] == pytest.approx(f_pred / 500, rel=1e-6)
    # non-finite poses fail the window, they do not crash the engine
    bad = poses.copy()
    bad[1, 0, 3] = np.nan
    monkeypatch.setattr(pred, "_forward", lambda images: {
        "extrinsic": bad, "intrinsic": np.tile(np.eye(3), (3, 1, 1)),
        "depth": np.ones((3, 392, 518)), "depth_conf": np.ones((3, 392, 518))})
    with pytest.raises(PredictorFailure, match="non-finite"):
        pred.predict(_frames(), None)
    # a negative predicted focal length is a failed window unless known intrinsics replace it
    neg = np.tile(np.diag([-300.0, -300.0, 1.0]), (3, 1, 1))
    monkeypatch.setattr(pred, "_forward", lambda images: {
        "extrinsic": poses, "intrinsic": neg, "depth": np.ones((3, 392, 518)), "depth_conf": np.ones((3, 392, 518))})
    pred.conf = VGGTConfig(weights=str(weights), use_known_intrinsics=False)
    with pytest.raises(PredictorFailure, match="focal length"):
        pred.predict(_frames(), K_known)
    pred.conf = VGGTConfig(weights=str(weights), use_known_intrinsics=True)
    assert pred.predict(_frames(), K_known).K.shape == (3, 3, 3)
    assert torch.is_tensor(next(pred.model.parameters()))


def test_weights_that_do_not_fit(monkeypatch, tmp_path):
    import torch
    from safetensors.torch import save_file

    _fake_vggt_package(monkeypatch, np.zeros((1, 3, 4)))
    weights = tmp_path / "other.safetensors"
    save_file({"something.else": torch.zeros(2)}, str(weights))
    with pytest.raises(DependencyError, match="does not fit the installed VGGT model"):
        vp.VGGTPredictor(GeometryConfig(vggt=VGGTConfig(weights=str(weights))))


# ----------------------------------------------------------------------------------------------
# the real model, randomly initialised (opt-in: ~75 s and ~7 GB on 2 CPU cores)

@pytest.mark.slow
def test_real_vggt_random_init_end_to_end():
    pytest.importorskip("vggt")
    import torch
    from vggt.models.vggt import VGGT

    torch.manual_seed(0)
    conf = GeometryConfig(vggt=VGGTConfig(device="cpu"))
    model = vp.build_model(VGGT, torch, conf.vggt, None)
    pred = vp.VGGTPredictor(conf, model=model)
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    out = pred.predict(_frames(3, 320, 240), K)  # random weights: the predicted focal may be anything
    assert out.cam_from_first.shape == (3, 4, 4) and out.K.shape == (3, 3, 3)
    assert out.depth_m.shape == (3, 240, 320) and out.conf.shape == (3, 240, 320)
    np.testing.assert_array_equal(out.cam_from_first[0], np.eye(4))
    assert all(is_rigid(T, tol=1e-5) for T in out.cam_from_first)
    assert np.all(np.isfinite(out.depth_m)) and np.all(np.isfinite(out.conf)) and np.all(np.isfinite(out.K))
    assert np.all(out.depth_m >= 0) and np.all(out.conf >= 0)
    np.testing.assert_array_equal(out.K[0], K)
    assert np.isfinite(out.info["focal_pred_px"])
    assert 0 < out.info["valid_depth_ratio"] <= 1
