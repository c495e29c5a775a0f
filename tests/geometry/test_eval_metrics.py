"""Trajectory and reconstruction metrics against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.transforms import invert, make_T
from gasmap.eval.recon import (fused_depth_reference, recon_metrics, visible_mask, visible_mesh_reference,
                               voxel_downsample)
from gasmap.eval.trajectory import trajectory_metrics


def _square_traj(e=0.0):
    """Four poses at the corners of a 2 m square in the xy plane; z offsets +e,-e,+e,-e (a saddle that
    no rigid or similarity alignment can remove: it is orthogonal to every plane tilt)."""
    corners = [(1, 1), (-1, 1), (-1, -1), (1, -1)]
    signs = [1, -1, 1, -1]
    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    return np.stack([make_T(R, [x, y, s * e]) for (x, y), s in zip(corners, signs)])


def test_ate_saddle_is_exact():
    gt = _square_traj(0.0)
    est = _square_traj(0.05)
    m = trajectory_metrics(est, gt)
    assert m["ate_rmse_m"] == pytest.approx(0.05, abs=1e-9)
    # Sim(3) may shrink the estimate: s = Σ gt·est / Σ|est|² = 8 / (8 + 4e²); each residual is
    # (1 - s)·gt - s·e·z with |gt|² = 2.
    e = 0.05
    s = 8 / (8 + 4 * e ** 2)
    assert m["sim3_scale"] == pytest.approx(s, abs=1e-9)
    assert m["ate_sim3_rmse_m"] == pytest.approx(np.sqrt(2 * (1 - s) ** 2 + s ** 2 * e ** 2), abs=1e-9)
    assert np.allclose(m["gt_from_world_se3"], np.eye(4), atol=1e-9)


def test_rigid_and_similarity_offsets_are_removed():
    rng = np.random.default_rng(0)
    gt = np.stack([make_T(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3)) for i in range(6)])
    world_from_gt = make_T(Rotation.from_euler("z", 40, degrees=True).as_matrix(), [1.0, -2.0, 0.5])
    est = np.stack([world_from_gt @ T for T in gt])
    m = trajectory_metrics(est, gt, timestamps=np.arange(6) * 0.1)
    assert m["ate_rmse_m"] < 1e-9
    assert m["rpe_trans_m"] < 1e-9 and m["rpe_rot_deg"] < 1e-6
    assert np.allclose(m["gt_from_world_se3"], invert(world_from_gt), atol=1e-9)
    assert m["sim3_scale"] == pytest.approx(1.0, abs=1e-9)


def test_scaled_translation_rpe_and_sim3():
    # GT walks 1 m along x per frame, the estimate 2 m: each relative step is 1 m wrong.
    gt = np.stack([make_T(np.eye(3), [i, 0, 0]) for i in range(4)])
    est = np.stack([make_T(np.eye(3), [2 * i, 0, 0]) for i in range(4)])
    m = trajectory_metrics(est, gt)
    assert m["rpe_trans_m"] == pytest.approx(1.0, abs=1e-9)
    assert m["sim3_scale"] == pytest.approx(0.5, abs=1e-9)
    assert m["ate_sim3_rmse_m"] < 1e-9
    assert m["rpe_trans_sim3_m"] < 1e-9
    # SE(3): centred positions -3,-1,1,3 vs -1.5,-0.5,0.5,1.5 -> errors 1.5,0.5,0.5,1.5 -> rmse sqrt(1.25)
    assert m["ate_rmse_m"] == pytest.approx(np.sqrt(1.25), abs=1e-9)


def test_trajectory_metrics_rejects_bad_input():
    gt = _square_traj()
    with pytest.raises(ValueError, match="3 ground-truth"):
        trajectory_metrics(_square_traj()[:4], gt[:3])
    with pytest.raises(ValueError, match="at least 3"):
        trajectory_metrics(gt[:2], gt[:2])
    bad = gt.copy()
    bad[1, :3, :3] *= 2
    with pytest.raises(ValueError, match="pose 1 is not a rigid"):
        trajectory_metrics(bad, gt)


def test_recon_metrics_hand_computed():
    ref = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    pred = np.array([[0.0, 0, 0.02], [1.0, 0, 0.10]])
    m = recon_metrics(pred, ref)
    assert m["recon_accuracy_m"] == pytest.approx((0.02 + 0.10) / 2)
    # ref -> pred: 0.02, 0.10, sqrt(1 + 0.01)
    assert m["recon_completion_m"] == pytest.approx((0.02 + 0.10 + np.sqrt(1.01)) / 3)
    assert m["recon_completion_ratio_5cm"] == pytest.approx(1 / 3)
    assert m["recon_precision_ratio_5cm"] == pytest.approx(1 / 2)
    with pytest.raises(ValueError, match="N×3"):
        recon_metrics(np.zeros((3, 2)), ref)


def _plane_view(depth_value=2.0, W=40, H=30):
    K = np.array([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]])
    return K, np.eye(4), np.full((H, W), depth_value, np.float32)


def test_visible_mask_keeps_first_surface_only():
    K, T, depth = _plane_view()
    pts = np.array([[0.0, 0, 2.0],      # on the seen plane
                    [0.0, 0, 3.0],      # behind it: occluded
                    [10.0, 0, 2.0],     # outside the image
                    [0.0, 0, -2.0]])    # behind the camera
    seen = visible_mask(pts, [(K, T, depth)])
    assert seen.tolist() == [True, False, False, False]
    # a second view that looks along -z from z = 5 sees the point at z = 3 first
    T2 = make_T(np.diag([1.0, -1.0, -1.0]), [0, 0, 5.0])
    seen2 = visible_mask(pts, [(K, T, depth), (K, T2, np.full_like(depth, 2.0))])
    assert seen2.tolist() == [True, True, False, False]


def test_visible_mesh_reference_on_a_box(tmp_path):
    import trimesh
    box = trimesh.creation.box(extents=[2.0, 2.0, 2.0])
    box.apply_translation([0, 0, 3.0])          # faces at z = 2 and z = 4
    path = tmp_path / "mesh.ply"
    box.export(path)
    K, T, depth = _plane_view(2.0)
    ref = visible_mesh_reference(path, [(K, T, depth)], spacing_m=0.05)
    assert len(ref) > 50
    # only the front face (and the rim of the side faces within the depth tolerance) is visible
    assert ref[:, 2].max() <= 2.0 + 0.04 + 1e-9
    assert np.mean(ref[:, 2] < 2.0 + 1e-6) > 0.9


def test_fused_depth_reference_plane():
    K, T, depth = _plane_view(2.0)
    ref = fused_depth_reference([(K, T, depth), (K, T, depth)], voxel_m=0.05, stride=1)
    assert np.allclose(ref[:, 2], 2.0, atol=1e-6)
    # the same view twice adds nothing
    once = fused_depth_reference([(K, T, depth)], voxel_m=0.05, stride=1)
    assert len(once) == len(ref)


def test_voxel_downsample_centroids():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.11, 0.0, 0.0]])
    out = voxel_downsample(pts, 0.1)
    out = out[np.argsort(out[:, 0])]
    assert np.allclose(out, [[0.02, 0.02, 0.02], [0.11, 0, 0]])
