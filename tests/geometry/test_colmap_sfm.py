"""pycolmap SfM, self-calibration, bundle adjustment and the colmap stage.

Bounds on real data were measured on SUN3D fragment 2, every 5th frame (10 keyframes, known K,
2 threads): all 10 registered, Sim(3) ATE against the provided poses 0.010 m (incremental and global
mappers alike); self-calibrated SIMPLE_RADIAL focal 542 px against the true 570 px.  The asserted
bounds leave about 3× margin.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.transforms import invert, make_T
from gasmap.errors import InputError
from gasmap.eval.trajectory import trajectory_metrics
from gasmap.geometry import colmap
from gasmap.geometry.config import ColmapConfig, GeometryConfig

CONF = ColmapConfig(num_threads=2)


@pytest.fixture(scope="module")
def sun3d_every5(sun3d_fragment):
    from gasmap.datasets import open_sequence
    seq = open_sequence(sun3d_fragment)
    infos = seq.infos[::5]
    return seq, infos


def test_run_sfm_sun3d_known_K(sun3d_every5, tmp_path):
    seq, infos = sun3d_every5
    paths = [i.color_path for i in infos]
    res = colmap.run_sfm(paths, seq.intrinsics.K, tmp_path, CONF)
    registered, cam_from_world, K, stats = res
    assert stats["failure"] is None
    assert registered.sum() >= 8 and stats["registered_ratio"] >= 0.8
    np.testing.assert_allclose(K, seq.intrinsics.K)  # fixed PINHOLE camera stays fixed
    assert stats["camera_model"] == "PINHOLE"
    assert np.all(np.isnan(cam_from_world[~registered]))
    est = np.stack([invert(T) for T in cam_from_world[registered]])
    gt = np.stack([i.world_from_cam for i, r in zip(infos, registered) if r])
    m = trajectory_metrics(est, gt)
    assert m["ate_sim3_rmse_m"] < 0.03
    assert stats["mean_reprojection_error_px"] < 2.0
    # the model written to sfm/ reads back with the same poses
    model = colmap.read_text_model(tmp_path / "sfm")
    order = [stats["image_names"].index(n) for n in model.image_names]
    np.testing.assert_allclose(model.cam_from_world, cam_from_world[order], atol=1e-9)


def test_self_calibrate_sun3d(sun3d_every5):
    seq, infos = sun3d_every5
    K = colmap.self_calibrate([i.color_path for i in infos], conf=CONF)
    assert abs(K[0, 0] - 570.34) / 570.34 < 0.15
    assert K[0, 0] == K[1, 1]  # SIMPLE_RADIAL: one focal length
    np.testing.assert_allclose(K[:2, 2], [320.0, 240.0])  # principal point stays at the centre


def test_self_calibrate_refuses_too_few_views(sun3d_every5):
    seq, infos = sun3d_every5
    with pytest.raises(InputError, match="registered only 3 of 3 images"):
        colmap.self_calibrate([i.color_path for i in infos[:3]], conf=CONF)


def test_run_sfm_blank_images_report_failure(tmp_path):
    paths = []
    for i in range(4):
        p = tmp_path / f"blank_{i}.png"
        cv2.imwrite(str(p), np.full((120, 160, 3), 128, np.uint8))
        paths.append(p)
    K = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    registered, cam_from_world, K_out, stats = colmap.run_sfm(paths, K, tmp_path / "w", CONF)
    assert not registered.any()
    assert np.all(np.isnan(cam_from_world))
    assert stats["failure"] and stats["num_registered"] == 0
    assert stats["num_images_with_features"] == 0
    assert stats["mappers_tried"] == ["incremental", "global"]  # the global fallback was tried too


def test_run_sfm_too_few_images_and_missing_file(tmp_path):
    p = tmp_path / "one.png"
    cv2.imwrite(str(p), np.zeros((10, 10, 3), np.uint8))
    res = colmap.run_sfm([p], None, tmp_path / "w", CONF)
    assert res.stats["failure"].startswith("SfM needs at least 2 images")
    assert res.registered.tolist() == [False]
    with pytest.raises(InputError, match="image not found"):
        colmap.run_sfm([p, tmp_path / "missing.png"], None, tmp_path / "w", CONF)
    q = tmp_path / "other.png"
    cv2.imwrite(str(q), np.zeros((12, 10, 3), np.uint8))
    K = np.array([[10.0, 0, 5], [0, 10, 5], [0, 0, 1]])
    with pytest.raises(InputError, match="known intrinsics need one image size"):
        colmap.run_sfm([p, q], K, tmp_path / "w", CONF)


# ----------------------------------------------------------------------------------------------
# bundle adjustment

def _synthetic_ba(seed=0, n_images=4, n_points=80):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    P = rng.uniform([-2, -2, 4], [2, 2, 8], size=(n_points, 3))
    poses = np.stack([make_T(Rotation.from_euler("xyz", rng.normal(scale=0.05, size=3)).as_matrix(),
                             [-0.3 * i, 0.05 * i, 0.02 * i]) for i in range(n_images)])
    obs = []
    for i, T in enumerate(poses):
        pc = P @ T[:3, :3].T + T[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * 500.0 + [320, 240]
        obs += [(i, j, *uv[j]) for j in range(n_points)]
    return K, poses, np.array(obs), P, rng


def test_bundle_adjust_recovers_exact_solution_and_keeps_gauge():
    K, poses, obs, P, rng = _synthetic_ba()
    noisy = poses.copy()
    noisy[2:, :3, 3] += rng.normal(scale=0.03, size=(2, 3))
    res = colmap.bundle_adjust(K, noisy, obs, P + rng.normal(scale=0.03, size=P.shape), loss="trivial")
    assert res.stats["initial_rmse_px"] > 1.0
    assert res.stats["final_rmse_px"] < 1e-4
    assert res.stats["usable"]
    np.testing.assert_allclose(res.cam_from_world[0], noisy[0], atol=1e-14)  # first pose fixed (up to quaternion round-off)
    np.testing.assert_allclose(res.cam_from_world, poses, atol=1e-6)  # scale kept by the gauge
    np.testing.assert_allclose(res.points, P, atol=1e-5)
    np.testing.assert_array_equal(res.K, K)


def test_cpu_threads_follow_the_affinity_not_the_node(monkeypatch):
    import os
    assert colmap.cpu_threads(3) == 3
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 5}, raising=False)
    assert colmap.cpu_threads(-1) == 2 and colmap.cpu_threads(0) == 2
    # -1 reaches Ceres as that count (two threads), and the adjustment is the same as on one
    K, poses, obs, P, rng = _synthetic_ba()
    noisy = poses.copy()
    noisy[2:, :3, 3] += rng.normal(scale=0.03, size=(2, 3))
    one, two = (colmap.bundle_adjust(K, noisy, obs, P, loss="cauchy", num_threads=n) for n in (1, -1))
    np.testing.assert_allclose(one.cam_from_world, two.cam_from_world, atol=1e-9)


def test_bundle_adjust_leaves_single_view_points_unchanged():
    K, poses, obs, P, _ = _synthetic_ba(n_points=30)
    P2 = np.vstack([P, [[0.5, 0.5, 5.0]]])
    extra = np.array([[1, len(P), 300.0, 200.0]])  # a point seen once, off its true projection
    res = colmap.bundle_adjust(K, poses, np.vstack([obs, extra]), P2, loss="cauchy")
    assert res.stats["num_skipped_points"] == 1 and res.stats["num_points"] == len(P)
    np.testing.assert_array_equal(res.points[-1], P2[-1])
    assert res.stats["final_rmse_px"] < 1e-6  # over the adjusted points' observations only


@pytest.mark.parametrize("bad", ["index", "duplicate", "pose", "loss", "one_image"])
def test_bundle_adjust_rejects_malformed_input(bad):
    K, poses, obs, P, _ = _synthetic_ba(n_points=10)
    kwargs = {}
    if bad == "index":
        obs = obs.copy()
        obs[0, 1] = len(P)
    elif bad == "duplicate":
        obs = np.vstack([obs, obs[:1]])
    elif bad == "pose":
        poses = poses.copy()
        poses[1, :3, :3] *= 2
    elif bad == "loss":
        kwargs["loss"] = "l2"
    elif bad == "one_image":
        poses, obs = poses[:1], obs[obs[:, 0] == 0]
    with pytest.raises(InputError):
        colmap.bundle_adjust(K, poses, obs, P, **kwargs)


# ----------------------------------------------------------------------------------------------
# the stage

def _geometry_dir(tmp_path, seq, infos, world_change):
    """A geometry stage output built from GT poses expressed in another (rigidly moved) world frame."""
    from gasmap.io import Keyframe, write_keyframe
    from gasmap.subsample import write_frames_csv

    geo = tmp_path / "geometry"
    poses, stamps, index = [], [], []
    for k, info in enumerate(infos):
        frame = seq.load(info)
        cam_from_world = invert(world_change @ info.world_from_cam)
        write_keyframe(geo / "keyframes", Keyframe(
            kf=k, frame_index=info.index, frame_id=info.frame_id, timestamp=info.timestamp, color=frame.color,
            depth_m=np.zeros(frame.color.shape[:2], np.float32), conf=np.ones(frame.color.shape[:2], np.float32),
            K=seq.intrinsics.K, cam_from_world=cam_from_world))
        poses.append(cam_from_world)
        stamps.append(info.timestamp)
        index.append(info.index)
    np.savez(geo / "cam_from_world.npz", cam_from_world=np.stack(poses), timestamps=np.array(stamps),
             frame_index=np.array(index))
    frames = write_frames_csv(tmp_path / "frames.csv", infos)
    return geo, frames


def test_colmap_stage_sun3d(sun3d_fragment, sun3d_every5, tmp_path):
    from gasmap.scenes import SceneSpec

    seq, infos = sun3d_every5
    world_change = make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [1.0, -2.0, 0.5])
    geo, frames = _geometry_dir(tmp_path, seq, infos, world_change)
    spec = SceneSpec("sun3d_f2", str(sun3d_fragment), "sun3d")
    conf = json.dumps({"colmap": {"num_threads": 2}})
    rc = colmap.main(["--scene", json.dumps(spec.to_dict()), "--frames", str(frames), "--geometry", str(geo),
                      "-o", str(tmp_path / "colmap"), "--conf", conf])
    assert rc == 0
    m = json.loads((tmp_path / "colmap" / "metrics.json").read_text())
    assert m["colmap_failure"] is None
    assert m["colmap_registered_ratio"] >= 0.8
    assert m["colmap_intrinsics_known"] is True
    assert m["colmap_ate_sim3_rmse_m"] < 0.03
    # our trajectory is the GT in a rigidly moved frame: Sim(3) agreement equals pycolmap's ATE vs GT
    assert m["colmap_agreement_ate_m"] == pytest.approx(m["colmap_ate_sim3_rmse_m"], rel=1e-6, abs=1e-9)
    assert m["geometry_ate_sim3_rmse_m_on_registered"] < 1e-6
    reg_ids = {int(r.split(",")[1]) for r in
               (tmp_path / "colmap" / "sfm" / "image_names.csv").read_text().splitlines()[1:] if r.endswith(",1")}
    c = np.stack([i.world_from_cam[:3, 3] for i in infos if i.index in reg_ids])
    spread = np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, axis=1)))  # a rigid world change keeps it
    assert m["colmap_agreement_ate_rel"] == pytest.approx(m["colmap_agreement_ate_m"] / spread, rel=1e-6)
    assert m["colmap_runtime_s"] > 0
    model = colmap.read_text_model(tmp_path / "colmap" / "sfm")
    assert len(model.image_names) == m["colmap_num_registered"]
    rows = (tmp_path / "colmap" / "sfm" / "image_names.csv").read_text().splitlines()
    assert rows[0] == "sfm_name,frame_index,frame_id,registered" and len(rows) == len(infos) + 1


def test_colmap_stage_missing_inputs_and_disabled(tmp_path):
    from gasmap.scenes import SceneSpec
    from gasmap.subsample import write_frames_csv
    from gasmap.datasets.base import FrameInfo

    frames = write_frames_csv(tmp_path / "frames.csv", [FrameInfo(0, "0", 0.0, None)])
    spec = SceneSpec("x", str(tmp_path / "nowhere"))
    with pytest.raises(InputError, match="keyframe folder not found"):
        colmap.run(spec, frames, tmp_path / "geometry", tmp_path / "out", GeometryConfig())
    assert not (tmp_path / "out").exists()
    colmap.run(spec, frames, tmp_path / "geometry", tmp_path / "out", GeometryConfig(colmap_check=False))
    assert json.loads((tmp_path / "out" / "metrics.json").read_text()) == {"colmap_skipped": True}


def test_colmap_stage_accepts_bridge_keyframes_that_windows_csv_lists(sun3d_fragment, sun3d_every5, tmp_path,
                                                                      monkeypatch):
    """A keyframe that frames.csv does not list is refused (stale geometry), unless the geometry stage's
    windows.csv records it as a bridge keyframe (a frame it placed between listed ones)."""
    from gasmap.geometry.engine import WindowRecord, write_windows_csv
    from gasmap.scenes import SceneSpec
    from gasmap.subsample import write_frames_csv

    seq, infos = sun3d_every5
    geo, _ = _geometry_dir(tmp_path, seq, infos[:4], np.eye(4))
    frames = write_frames_csv(tmp_path / "listed.csv", [infos[0], infos[1], infos[3]])
    spec = SceneSpec("sun3d_f2", str(sun3d_fragment), "sun3d")

    class Reached(Exception):
        pass

    def stop(*a, **k):
        raise Reached

    monkeypatch.setattr(colmap, "run_sfm", stop)
    with pytest.raises(InputError, match=f"frame {infos[2].index}, which listed.csv does not list"):
        colmap.run(spec, frames, geo, tmp_path / "out", GeometryConfig())
    write_windows_csv(geo / "windows.csv", [WindowRecord(2, f"{infos[0].index}-{infos[1].index}-{infos[2].index}",
                                                         infos[2].index, 2, "bridge", 0)])
    with pytest.raises(Reached):      # past the check, into pycolmap
        colmap.run(spec, frames, geo, tmp_path / "out", GeometryConfig())
