"""Triplet SLAM engine: sliding windows of keyframes, a predictor per window, chaining, scale, ICP.

What VGGT-SLAM does
-------------------
VGGT-SLAM (Maggio et al., 2025) runs the VGGT feed-forward network on short overlapping submaps of
keyframes, aligns each new submap to the previous one through the frames they share and, because a
monocular reconstruction is only defined up to a projective (SL(4)) ambiguity, estimates a 15-DoF
homography per submap; loop closures add edges to a factor graph optimised on the SL(4) manifold.
Overlapping frames are predicted twice and both copies of their points are kept in the map.

What we do (and where we differ)
--------------------------------
- Windows of ``geometry.window`` keyframes (default 3) slide by **one** keyframe.  Window ``i`` holds
  keyframes ``i .. i+w-1``; all but the last already have poses, the last is new.
- A :class:`~gasmap.geometry.predictor.Predictor` returns ``E_j = cam_j_from_first`` for every frame of the
  window, depth, confidence and ``metric``.  Any backend plugs in unchanged (``rgbd``, ``vggt``,
  ``mono_mvs``): the engine never looks inside it.
- **Chaining convention.**  ``T = world_from_cam`` (4×4, OpenCV camera).  For the window's first frame,
  ``T_first`` comes from the frames the window shares with the past (see below); a frame ``j`` of the window
  then gets ``T_j = T_first · E_j⁻¹`` — i.e. ``T_new = T_prev · E⁻¹`` with ``E = cam_new_from_prev``.
  ``T_first`` is the mean (rotation: chordal mean, translation: arithmetic) of ``T_k · S(E_k)`` over the
  shared frames ``k`` (for ``k = first`` that is just the stored pose).  World = the first keyframe's camera.
- **Per-window scale, Sim(3) instead of SL(4).**  With ``metric = False`` the window's translations and
  depth share one unknown scale.  We estimate it from the shared frames (:func:`estimate_scale`): the median
  ratio of stored depth (world scale) to predicted depth over pixels valid in both and confident in the
  prediction, and the ratio of the shared relative translation.  ``geometry.scale_source = auto`` (default)
  uses the translation ratio — it is what keeps the trajectory's step lengths consistent — when the shared
  baseline is at least ``scale_min_baseline_m``, and fails the window when the two ratios disagree by more
  than ``scale_max_disagreement`` (an inconsistent prediction; the keyframe is re-localised); 2-frame
  windows have only the depth ratio, which is refused when the per-pixel ratios spread wider than
  ``scale_max_rel_mad`` (measured on the synthetic scene: a re-localisation whose two depth maps overlapped
  on 3% of the pixels, only at the edge of one's valid part, gave a ratio 4.4x off with a relative MAD of
  0.29, where good windows stay under 0.06), or when fewer than ``scale_min_overlap`` of the smaller of the
  two valid depth areas is valid in both (handheld seed 7: a re-localisation sharing 2 % of it took a scale
  70 % off with a relative MAD of only 0.11; good windows shared 32-96 %); such a window then takes the
  **motion prior**
  (``scale_motion_prior``: the new step as long per frame as the shared keyframe's previous step,
  ``scale_method = motion_prior``).  ``S(E)`` scales ``E``'s translation, the depth is multiplied by ``s``.
  We use Sim(3) because our predictors return calibrated-camera geometry (known or self-calibrated K), where
  SL(4) only adds degrees of freedom to fit noise.
- **Checks of up-to-scale windows.**  The window must reproduce the stored relative rotation of its shared
  frames within ``shared_max_rotation_deg`` (else re-localised), and the new frame is placed relative to
  the most recent shared frame (``geometry.anchor = last``), as chaining the predictor alone would; metric
  predictors keep the mean over the shared frames.  ``windows.csv`` records both scale ratios, the
  depth ratios' relative MAD and the shared-rotation error per window.
- **ICP refinement** (``geometry.icp``, off by default: on mono_mvs's plane-sweep depth it made the
  trajectory worse, see the option's help; when on, for up-to-scale predictors, for metric ones only with
  ``geometry.icp_metric_predictors``, because dense RGB-D odometry already aligns depth and colour and, on
  SUN3D, ICP on top of it made ATE worse: 3.9 cm instead of 1.5 cm).  The new keyframe's (confidence-filtered,
  voxel-downsampled) points are aligned to the shared frames' points in the world by Open3D point-to-plane
  ICP with a robust kernel (Tukey/Huber).  It is optional and only ever a refinement: accepted only when it
  lowers the truncated squared residual (:func:`truncated_cost`, evaluated by Open3D at the predicted and at
  the refined pose) by ``icp_min_improvement`` and passes the fitness / RMSE / correction-size (divergence)
  checks; otherwise the predicted pose is kept (``icp_status = rejected``, reason in ``icp_reason``; not a
  window failure).  Its thresholds are in world units, which for up-to-scale predictors are the first
  window's (about the first frame's median depth), not metres.
- **Global refinement** (up-to-scale predictors).  After the last window each segment is handed to the
  predictor's :meth:`~gasmap.geometry.predictor.Predictor.refine_trajectory` (``mono_mvs``: a bundle
  adjustment of all keyframes on the feature tracks of every window, :mod:`gasmap.geometry.mono.global_ba`);
  the refined poses replace the chained ones, each keyframe's stored depth is multiplied by the factor the
  predictor returns (its local scale change) and the odometry edges are recomputed from the refined poses.
  Synthetic scene (30 keyframes, stride 10, cached predictions): chain 11.3 cm -> 0.6 cm Sim(3) ATE.
- **Duplicate removal.**  Each keyframe's depth is stored **once** — from the first window that places it —
  and the dense map is fused from the keyframe store with a TSDF and a voxel grid
  (:mod:`gasmap.geometry.fusion`), instead of stacking every window's point cloud.
- **Loop closure** (:mod:`gasmap.geometry.loop`) is our own: appearance + proximity candidates, feature
  RANSAC + ICP verification, Open3D pose-graph optimisation.
- **Failures.**  A window that fails (``PredictorFailure``, no depth, no scale, ICP divergence) is recorded.
  When the stage can load frames of the video (``fetch``) and the failure is not one of too little motion
  (``TooLittleMotion``), **bridge keyframes** come first: the frame midway between the last keyframe and
  the new one is placed in a window of its own, then the new keyframe in a window with it, bisecting
  again where either still fails (``geometry.bridge_depth`` levels; status ``bridge`` / ``bridged`` in
  ``windows.csv``).  Three keyframes whose views overlap only pairwise (a close occluder sweeping past)
  leave the window's scale unobservable from keyframes alone; a frame between them restores the
  3-view tracks (synthetic seed 0, 130-140-150: Sim(3) ATE 1.16 -> 0.29 cm, no more 3.4 % scale jump).
  A window that succeeds but that the predictor reports **weak** (``WindowPrediction.weak``; ``mono_mvs``:
  the new keyframe matched fewer than ``mono.weak_pair_matches`` times with the previous one) is placed
  again through the frame midway (``geometry.bridge_weak``): synthetic handheld scenes (motion blur past
  a close occluder), 120-130-140 turned its new view 7 deg off and the global BA could not pull it back
  (Sim(3) ATE 7.6 -> 3.8 cm).  When the frame fails after the bridge its weak placement is kept and the
  bridge leaves the live window (the next window would take its scale from the two).
  A predictor with a costlier second method (``Predictor.defers_retry``; ``mono_mvs``: the retry matcher,
  DISK + LightGlue at ~1 s per image against SIFT's 0.1 s) is asked to defer it where bridge keyframes
  can be tried: a window whose new keyframe it cannot tie to the last one with its first method raises
  ``RetryDeferred``, the bridges come first, and the window is tried again with the second method only
  when they do not place the frame (handheld synthetic seeds 5 / 6 / 7: no DISK window left).
  Otherwise the new keyframe is **re-localised** against each of the last ``geometry.relocalise_keyframes``
  keyframes (a 2-frame window).  A keyframe that cannot be placed at all is **dropped** (never given a
  guessed pose).  After ``relocalise_keyframes`` consecutive drops tracking is lost and a **new segment**
  starts at the next keyframe; its pose continues from the last pose of the previous segment and is marked
  as such (``segment`` in ``windows.csv``), so evaluation and loop closure know the two are unrelated.
  A keyframe dropped because it is too close to the live keyframes (``TooLittleMotion``: a camera that
  stops, or turns on the spot) does not count towards that: it is redundant, and the segment goes on
  when the camera moves again.  At a segment start such a failure drops the frame after the anchor, not
  the anchor, so a slow start still begins at the first frame.
- **Flat memory.**  Keyframes are streamed to a working keyframe store (uncompressed, same format as
  :func:`gasmap.io.write_keyframe`) as soon as they are placed, and rewritten compressed with the refined
  poses after loop closure; the engine keeps only the frames of the current window plus the re-localisation
  candidates, and a few numbers per keyframe.
"""

from __future__ import annotations

import csv
import logging
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
from scipy.spatial.transform import Rotation

from gasmap.core.camera import backproject
from gasmap.core.transforms import invert, make_T, rotation_angle_deg
from gasmap.datasets.base import Frame
from gasmap.errors import InputError, PredictorFailure, RetryDeferred, TooLittleMotion
from gasmap.geometry.predictor import Predictor, WindowPrediction, known_rotation_error_deg
from gasmap.io import Keyframe, atomic_path, write_keyframe

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# pure helpers (unit-tested on hand-composed poses)

def scale_translation(T: np.ndarray, s: float) -> np.ndarray:
    """``S(T)``: the rigid transform with its translation multiplied by ``s``."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] *= s
    return out


def chain(world_from_first: np.ndarray, cam_from_first: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """``world_from_cam = world_from_first · S(cam_from_first)⁻¹`` (the chaining rule ``T_new = T_prev · E⁻¹``)."""
    return np.asarray(world_from_first, dtype=np.float64) @ invert(scale_translation(cam_from_first, scale))


def mean_pose(poses: list[np.ndarray]) -> np.ndarray:
    """Average of rigid transforms: chordal mean rotation, arithmetic mean translation."""
    if len(poses) == 1:
        return np.array(poses[0], dtype=np.float64)
    R = Rotation.from_matrix(np.stack([P[:3, :3] for P in poses])).mean().as_matrix()
    return make_T(R, np.mean([P[:3, 3] for P in poses], axis=0))


def pose_delta(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of ``A⁻¹ B``."""
    D = invert(A) @ B
    return float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D[:3, :3])


def translation_scale(ref_poses: list[np.ndarray], pred_cam_from_first: list[np.ndarray],
                      min_baseline_m: float = 1e-6) -> tuple[float, float] | None:
    """Median ratio of the shared frames' relative translations, world over predicted.

    ``ref_poses``: world_from_cam of the shared frames (world scale); ``pred_cam_from_first``: the
    window's poses of the same frames.  Returns ``(scale, longest world baseline in m)`` or None when no
    pair has a world baseline of at least ``min_baseline_m``."""
    tr, base = [], 0.0
    for a in range(len(ref_poses)):
        for b in range(a + 1, len(ref_poses)):
            d_ref = float(np.linalg.norm(ref_poses[b][:3, 3] - ref_poses[a][:3, 3]))
            d_pred = float(np.linalg.norm((pred_cam_from_first[b] @ invert(pred_cam_from_first[a]))[:3, 3]))
            if d_pred > 1e-9 and d_ref >= min_baseline_m:
                tr.append(d_ref / d_pred)
                base = max(base, d_ref)
    return (float(np.median(tr)), base) if tr else None


def estimate_scale(ref_depths: list[np.ndarray], pred_depths: list[np.ndarray],
                   ref_poses: list[np.ndarray] | None = None, pred_cam_from_first: list[np.ndarray] | None = None,
                   min_pixels: int = 500, pred_confs: list[np.ndarray] | None = None, conf_percentile: float = 0.0,
                   source: str = "depth_ratio", min_baseline_m: float = 1e-6,
                   max_disagreement: float = float("inf"), max_rel_mad: float = float("inf"),
                   min_overlap: float = 0.0) -> tuple[float, dict]:
    """Scale ``s`` that maps a window's up-to-scale prediction onto the world: ``depth_world ≈ s · depth_pred``.

    ``ref_depths``: stored (world-scale, already confidence-filtered) depth of the shared frames;
    ``pred_depths``: the window's predicted depth of the same frames (0 = invalid); ``pred_confs``: their
    confidence — pixels below the ``conf_percentile``-th percentile are not used.

    * depth ratio: the median of the per-pixel ratios over pixels valid (and confident) in both, with its
      relative MAD; needs ``min_pixels`` pixels and a relative MAD of at most ``max_rel_mad`` (a wide spread
      means the two depth maps overlap only where one of them is wrong, e.g. at the edge of its valid part),
      and pixels valid in both making at least ``min_overlap`` of the smaller of the two valid areas
      (``scale_overlap``: two depth maps valid on different parts of the frame meet only at the edges,
      where either may be wrong, and their ratios can agree with each other there).
    * translation ratio: the median ratio of relative translations between pairs of shared frames
      (``ref_poses``: world_from_cam; ``pred_cam_from_first``) whose world baseline is ``>= min_baseline_m``.

    ``source``: ``depth_ratio`` (translation ratio only as a fallback), ``translation_ratio`` (depth ratio as
    a fallback) or ``auto`` (the translation ratio when available, cross-checked against the depth ratio:
    a relative disagreement above ``max_disagreement`` raises PredictorFailure — an inconsistent window).
    Raises PredictorFailure when neither estimate exists.
    """
    ratios, shared, smaller = [], 0, 0
    for k, (ref, pred) in enumerate(zip(ref_depths, pred_depths)):
        ok_ref, ok_pred = (ref > 0) & np.isfinite(ref), (pred > 0) & np.isfinite(pred)
        ok = ok_ref & ok_pred
        shared += int(ok.sum())
        smaller += int(min(ok_ref.sum(), ok_pred.sum()))
        if pred_confs is not None and conf_percentile > 0 and ok.any():
            ok &= pred_confs[k] >= np.percentile(pred_confs[k][ok], conf_percentile)
        if ok.any():
            ratios.append((ref[ok] / pred[ok]).astype(np.float64))
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    info: dict = {"scale_pixels": int(len(r)), "scale_rel_mad": float("nan"),
                  "scale_overlap": shared / smaller if smaller else 0.0,
                  "scale_depth": float("nan"), "scale_translation": float("nan")}
    s_d = None
    if len(r) >= min_pixels:
        s_d = float(np.median(r))
        info["scale_depth"] = s_d
        info["scale_rel_mad"] = float(np.median(np.abs(r - s_d))) / max(s_d, 1e-12)
        if info["scale_rel_mad"] > max_rel_mad or info["scale_overlap"] < min_overlap:
            s_d = None
    s_t = None
    if ref_poses is not None and pred_cam_from_first is not None and len(ref_poses) >= 2:
        got = translation_scale(ref_poses, pred_cam_from_first, min_baseline_m)
        if got is not None:
            s_t = got[0]
            info["scale_translation"] = s_t
    if s_d is None and s_t is None:
        raise PredictorFailure(f"cannot estimate the window scale: {len(r)} shared depth pixels "
                               f"(geometry.scale_min_pixels = {min_pixels}), relative MAD of their ratios "
                               f"{info['scale_rel_mad']:.3g} (geometry.scale_max_rel_mad = {max_rel_mad}), "
                               f"{info['scale_overlap']:.0%} of the smaller valid depth area shared "
                               f"(geometry.scale_min_overlap = {min_overlap:.0%}) and no usable shared baseline")
    if source == "auto" and s_d is not None and s_t is not None:
        dis = abs(s_t / s_d - 1.0)
        info["scale_disagreement"] = dis
        if dis > max_disagreement:
            raise PredictorFailure(f"window scale inconsistent: shared depth ratio {s_d:.4g} vs shared translation "
                                   f"ratio {s_t:.4g} ({dis:.0%} > geometry.scale_max_disagreement = "
                                   f"{max_disagreement:.0%})")
    prefer_t = source in ("auto", "translation_ratio")
    if (prefer_t and s_t is not None) or s_d is None:
        return s_t, {**info, "scale_method": "translation_ratio"}
    return s_d, {**info, "scale_method": "depth_ratio"}


def confidence_filter(depth_m: np.ndarray, conf: np.ndarray, percentile: float) -> np.ndarray:
    """Depth with pixels below the ``percentile``-th confidence percentile (of valid pixels) set to 0."""
    out = np.array(depth_m, dtype=np.float32)
    valid = out > 0
    if percentile <= 0 or not valid.any():
        return out
    thr = np.percentile(conf[valid], percentile)
    out[conf < thr] = 0
    return out


# ----------------------------------------------------------------------------------------------
# point clouds and ICP

def frame_cloud(depth_m: np.ndarray, K: np.ndarray, voxel_m: float, stride: int = 2, world_from_cam=None,
                color: np.ndarray | None = None):
    """Open3D legacy PointCloud of a depth map (camera frame, or world with ``world_from_cam``),
    voxel-downsampled, with normals (and colours in [0, 1] when ``color`` H×W×3 uint8 is given)."""
    import open3d as o3d
    pts, pix = backproject(depth_m, K, stride=stride)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    if color is not None and len(pts):
        pcd.colors = o3d.utility.Vector3dVector(color.reshape(-1, 3)[pix].astype(np.float64) / 255.0)
    if len(pts):
        pcd = pcd.voxel_down_sample(voxel_m)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_m, max_nn=30))
        pcd.orient_normals_towards_camera_location(np.zeros(3))
        if world_from_cam is not None:
            pcd.transform(world_from_cam)
    return pcd


def truncated_cost(fitness: float, inlier_rmse: float, radius_m: float) -> float:
    """Mean truncated squared residual (m²) of a registration: inliers count their squared distance,
    the ``1 - fitness`` outliers the squared correspondence radius."""
    rmse = inlier_rmse if np.isfinite(inlier_rmse) else radius_m
    return fitness * rmse ** 2 + (1.0 - fitness) * radius_m ** 2


@dataclass
class ICPResult:
    world_from_cam: np.ndarray
    accepted: bool
    fitness: float
    rmse: float
    correction_m: float
    correction_deg: float
    reason: str = ""


def refine_icp(source_cam, target_world, init_world_from_cam: np.ndarray, conf) -> ICPResult:
    """Point-to-plane ICP of ``source_cam`` (camera frame) onto ``target_world`` starting at ``init``.

    Rejected (``accepted = False``, ``world_from_cam = init``) when there are too few points, the truncated
    residual (:func:`truncated_cost`) is not lower than at ``init``, fitness < ``icp_min_fitness``, inlier RMSE > ``icp_max_rmse_m`` or the correction exceeds
    ``icp_max_correction_m`` / ``icp_max_correction_deg`` (divergence)."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    init = np.asarray(init_world_from_cam, dtype=np.float64)
    if len(source_cam.points) < 50 or len(target_world.points) < 50:
        return ICPResult(init, False, 0.0, float("nan"), 0.0, 0.0, "too few points")
    kernel = {"tukey": lambda: reg.TukeyLoss(k=conf.icp_kernel_k_m),
              "huber": lambda: reg.HuberLoss(k=conf.icp_kernel_k_m),
              "none": lambda: reg.L2Loss()}[conf.icp_kernel]()
    criteria = reg.ICPConvergenceCriteria(max_iteration=conf.icp_iterations)
    if conf.icp_method == "colored" and source_cam.has_colors() and target_world.has_colors():
        res = reg.registration_colored_icp(source_cam, target_world, conf.icp_max_correspondence_m, init,
                                           reg.TransformationEstimationForColoredICP(lambda_geometric=0.968,
                                                                                     kernel=kernel), criteria)
    else:
        res = reg.registration_icp(source_cam, target_world, conf.icp_max_correspondence_m, init,
                                   reg.TransformationEstimationPointToPlane(kernel), criteria)
    T = np.asarray(res.transformation)
    dt, dr = pose_delta(init, T)
    fitness, rmse = float(res.fitness), float(res.inlier_rmse)
    reason = ""
    # the refinement must lower a residual it did not choose itself: the truncated squared distance of
    # every source point (inliers: their distance, outliers: the correspondence radius) at init vs after
    before = reg.evaluate_registration(source_cam, target_world, conf.icp_max_correspondence_m, init)
    cost_before = truncated_cost(float(before.fitness), float(before.inlier_rmse), conf.icp_max_correspondence_m)
    cost_after = truncated_cost(fitness, rmse, conf.icp_max_correspondence_m)
    if not np.all(np.isfinite(T)):
        reason = "non-finite result"
    elif fitness < conf.icp_min_fitness:
        reason = f"fitness {fitness:.2f} < {conf.icp_min_fitness}"
    elif rmse > conf.icp_max_rmse_m:
        reason = f"rmse {rmse:.3f} m > {conf.icp_max_rmse_m}"
    elif cost_after > (1.0 - conf.icp_min_improvement) * cost_before:
        # also catches sliding along planes (walls, floor): the pose moves, the residual barely changes
        reason = (f"no residual reduction (truncated rms {np.sqrt(cost_before) * 1000:.1f} -> "
                  f"{np.sqrt(cost_after) * 1000:.1f} mm, < geometry.icp_min_improvement = "
                  f"{conf.icp_min_improvement:.0%})")
    elif dt > conf.icp_max_correction_m or dr > conf.icp_max_correction_deg:
        reason = f"correction {dt:.3f} m / {dr:.2f} deg too large (divergence)"
    if reason:
        return ICPResult(init, False, fitness, rmse, dt, dr, reason)
    return ICPResult(T, True, fitness, rmse, dt, dr)


# ----------------------------------------------------------------------------------------------
# the engine

@dataclass
class WindowRecord:
    """One row of ``windows.csv``."""

    window: int
    frames: str                     # sequence indices of the window, '-'-joined
    new_frame: int
    kf: int                         # keyframe id given to the new frame (-1 = dropped)
    status: str                     # ok | bridge | bridged | relocalised | dropped | segment_start | init
    segment: int
    scale: float = 1.0
    scale_method: str = ""
    icp_status: str = ""            # accepted | rejected | off
    icp_fitness: float = float("nan")
    icp_rmse_m: float = float("nan")
    icp_correction_m: float = float("nan")
    icp_reason: str = ""            # why a refinement was rejected (the predicted pose is kept)
    scale_depth: float = float("nan")          # non-metric: shared depth ratio (world / predicted)
    scale_translation: float = float("nan")    # non-metric: shared relative-translation ratio
    scale_rel_mad: float = float("nan")        # relative MAD of the per-pixel depth ratios
    scale_overlap: float = float("nan")        # shared valid depth / the smaller valid area (scale_min_overlap)
    shared_rot_err_deg: float = float("nan")   # non-metric: predicted vs stored rotation between shared frames
    failure: str = ""
    weak: str = ""                  # why the predictor found the new frame weakly tied (see bridge_weak)
    predict_s: float = 0.0
    icp_s: float = 0.0


WINDOW_COLUMNS = [f for f in WindowRecord.__dataclass_fields__]


@dataclass
class KeyframeRecord:
    """What the engine keeps per keyframe (small: no images)."""

    kf: int
    frame_index: int
    frame_id: str
    timestamp: float
    world_from_cam: np.ndarray
    segment: int
    path: Path


@dataclass
class _Live:
    """A recent keyframe kept in memory for the next windows."""

    frame: Frame
    rec: KeyframeRecord
    depth_world: np.ndarray          # confidence-filtered depth in world scale
    K: np.ndarray
    cloud_world: object              # open3d PointCloud (downsampled, normals) for ICP targets


@dataclass
class EngineResult:
    keyframes: list[KeyframeRecord]
    windows: list[WindowRecord]
    edges: list[dict] = field(default_factory=list)   # odometry edges for the pose graph
    seconds: dict = field(default_factory=dict)
    predictor: str = ""
    metric: bool = True
    refinement: list[dict] = field(default_factory=list)   # global refinement per segment (non-metric)

    @property
    def segments(self) -> int:
        return len({k.segment for k in self.keyframes})

    @property
    def failures(self) -> int:
        return sum(1 for w in self.windows if w.failure)

    def focal_check(self) -> dict:
        """``focal_in_use_px`` / ``focal_estimate_px`` of the longest refined segment that estimated the
        focal length (the global refinement's ``estimate_focal``); empty without one."""
        est = [r for r in self.refinement if r.get("focal_estimate_px")]
        if not est:
            return {}
        best = max(est, key=lambda r: r.get("keyframes", 0))
        return {f: best[f] for f in ("focal_in_use_px", "focal_estimate_px") if f in best}

    def refit_K(self, K: np.ndarray | None, rel_tol: float) -> np.ndarray | None:
        """K with the focal length of :meth:`focal_check` (principal point and aspect kept), when it
        differs from ``K``'s by more than ``rel_tol``; else None (also without an estimate, or with
        ``rel_tol`` <= 0)."""
        est = self.focal_check().get("focal_estimate_px")
        if K is None or rel_tol <= 0 or not est:
            return None
        ratio = est / float(K[0, 0])
        if not (np.isfinite(ratio) and ratio > 0) or abs(ratio - 1.0) <= rel_tol:
            return None
        out = np.array(K, dtype=np.float64)
        out[0, 0] *= ratio
        out[1, 1] *= ratio
        return out

class TripletEngine:
    """Runs a predictor over sliding windows and streams placed keyframes to ``store``.

    ``predictor``: any :class:`Predictor`; ``conf``: GeometryConfig; ``K``: known 3×3 intrinsics or None;
    ``store``: the keyframe folder (``keyframes/``); ``on_keyframe(frame, rec, depth_world, K)``: called for
    each placed keyframe (loop-closure descriptors); ``fetch(index)``: the sequence's frame ``index`` (or
    None), for bridge keyframes (``geometry.bridge_depth``); without it a failed window goes straight to
    re-localisation.
    """

    def __init__(self, predictor: Predictor, conf, store: Path, K: np.ndarray | None = None, on_keyframe=None,
                 fetch=None):
        if conf.window < 2:
            raise InputError(f"geometry.window must be >= 2, got {conf.window}")
        if not 0.0 <= conf.scale_min_overlap <= 1.0:
            raise InputError(f"geometry.scale_min_overlap must be within 0..1, got {conf.scale_min_overlap}")
        self.predictor = predictor
        self.conf = conf
        self.store = Path(store)
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self.on_keyframe = on_keyframe
        self.fetch = fetch
        self.live: deque[_Live] = deque(maxlen=max(conf.window - 1, conf.relocalise_keyframes, 1))
        self.keyframes: list[KeyframeRecord] = []
        self.windows: list[WindowRecord] = []
        self.edges: list[dict] = []
        self.segment = 0
        self.dropped_in_a_row = 0
        self.seconds = {"predict": 0.0, "icp": 0.0, "store": 0.0}
        self.refinement: list[dict] = []     # per refined segment: the predictor's statistics
        self.metric = bool(getattr(predictor, "metric", True))

    # --- placement ------------------------------------------------------------------------------
    @staticmethod
    def _known_poses(known: list[_Live]) -> np.ndarray:
        """cam_from_first of the window's already placed frames, from their stored poses."""
        first = known[0].rec.world_from_cam
        return np.stack([invert(lv.rec.world_from_cam) @ first for lv in known])

    def _predict(self, frames: list[Frame], known: list[_Live], defer_retry: bool = False
                 ) -> tuple[WindowPrediction, float]:
        t0 = time.perf_counter()
        kw = {}
        if getattr(self.predictor, "uses_known_poses", False) and len(known) >= 2:
            kw["known"] = self._known_poses(known)
        if defer_retry and getattr(self.predictor, "defers_retry", False):
            kw["defer_retry"] = True
        try:
            pred = self.predictor.predict(frames, self.K, **kw)
        finally:
            dt = time.perf_counter() - t0
            self.seconds["predict"] += dt
        n = len(frames)
        H, W = frames[0].color.shape[:2]
        if (pred.cam_from_first.shape != (n, 4, 4) or pred.depth_m.shape != (n, H, W)
                or pred.conf.shape != (n, H, W) or pred.K.shape != (n, 3, 3)):
            raise PredictorFailure(f"predictor {self.predictor.name} returned wrong shapes "
                                   f"(poses {pred.cam_from_first.shape}, depth {pred.depth_m.shape})")
        if not np.all(np.isfinite(pred.cam_from_first)):
            raise PredictorFailure("predictor returned non-finite poses")
        if not (pred.depth_m > 0).any(axis=(1, 2)).all():
            raise PredictorFailure("predictor returned a frame without any valid depth")
        self.metric = bool(pred.metric)
        return pred, dt

    def _place(self, frames: list[Frame], known: list[_Live], rec: WindowRecord, defer_retry: bool = False):
        """Place the window's frames after ``len(known)`` already-placed ones (``defer_retry``: see
        :meth:`_step`).

        Returns ``[(frame, world_from_cam, depth_world, conf, K)]`` for the new frames.  Raises
        PredictorFailure on any failure (the caller re-localises)."""
        pred, dt = self._predict(frames, known, defer_retry)
        rec.predict_s += dt
        rec.weak = pred.weak
        m = len(known)
        if m == 0:
            s, sinfo = 1.0, {"scale_method": "first_window"}
            world_from_first = np.eye(4) if not self.keyframes else self.keyframes[-1].world_from_cam
        else:
            if pred.metric:
                s, sinfo = 1.0, {"scale_method": "metric"}
            else:
                try:
                    s, sinfo = estimate_scale([lv.depth_world for lv in known], list(pred.depth_m[:m]),
                                              [lv.rec.world_from_cam for lv in known],
                                              list(pred.cam_from_first[:m]),
                                              self.conf.scale_min_pixels, pred_confs=list(pred.conf[:m]),
                                              conf_percentile=self.conf.conf_percentile,
                                              source=self.conf.scale_source,
                                              min_baseline_m=self.conf.scale_min_baseline_m,
                                              max_disagreement=self.conf.scale_max_disagreement,
                                              max_rel_mad=self.conf.scale_max_rel_mad,
                                              min_overlap=self.conf.scale_min_overlap)
                except PredictorFailure as exc:
                    prior = self._motion_prior_scale(frames, known, pred) if m == 1 else None
                    if prior is None:
                        raise
                    s, sinfo = prior, {"scale_method": "motion_prior", "scale_depth": float("nan"),
                                       "scale_translation": float("nan"), "scale_rel_mad": float("nan"),
                                       "scale_overlap": float("nan")}
                    rec.failure = (rec.failure + "; " if rec.failure else "") + f"scale from the motion prior ({exc})"
                if not (np.isfinite(s) and s > 0):
                    raise PredictorFailure(f"invalid window scale {s}")
                rec.scale_depth, rec.scale_translation = sinfo["scale_depth"], sinfo["scale_translation"]
                rec.scale_rel_mad, rec.scale_overlap = sinfo["scale_rel_mad"], sinfo["scale_overlap"]
                if m >= 2:   # the window must reproduce the stored relative rotation of the shared frames
                    worst = known_rotation_error_deg(self._known_poses(known), pred.cam_from_first)
                    rec.shared_rot_err_deg = worst
                    if worst > self.conf.shared_max_rotation_deg:
                        raise PredictorFailure(f"window's relative rotation of the shared frames differs from the "
                                               f"stored one by {worst:.2f} deg (> geometry.shared_max_rotation_deg "
                                               f"= {self.conf.shared_max_rotation_deg})")
            cands = [lv.rec.world_from_cam @ scale_translation(pred.cam_from_first[k], s)
                     for k, lv in enumerate(known)]
            # up-to-scale windows: the new frame relative to the most recent shared frame (its own baseline is
            # the one the window measures best); metric ones: the mean over the shared frames
            world_from_first = cands[-1] if (not pred.metric and self.conf.anchor == "last") else mean_pose(cands)
            # consistency of the shared frames = a tracking-loss check independent of the predictor
            for k, c in enumerate(cands[1:], 1):
                dt_, dr_ = pose_delta(cands[0], c)
                if dt_ > self.conf.icp_max_correction_m * 2 or dr_ > self.conf.icp_max_correction_deg * 2:
                    raise PredictorFailure(f"window disagrees with the stored pose of frame "
                                           f"{known[k].frame.frame_id} by {dt_:.3f} m / {dr_:.1f} deg (tracking loss)")
        rec.scale, rec.scale_method = float(s), str(sinfo.get("scale_method", ""))
        out = []
        for j in range(m, len(frames)):
            T = chain(world_from_first, pred.cam_from_first[j], s)
            depth = confidence_filter(pred.depth_m[j] * np.float32(s), pred.conf[j], self.conf.conf_percentile)
            out.append([frames[j], T, depth, pred.conf[j], pred.K[j]])
        # ICP: refine the last new frame against the known frames' clouds (not for the first window)
        use_icp = self.conf.icp and (not pred.metric or self.conf.icp_metric_predictors)
        if m > 0 and use_icp:
            t0 = time.perf_counter()
            import open3d as o3d
            target = o3d.geometry.PointCloud()
            for lv in known:
                if lv.cloud_world is None:   # placed before ICP was known to be needed
                    lv.cloud_world = frame_cloud(lv.depth_world, lv.K, self.conf.icp_voxel_m,
                                                 world_from_cam=lv.rec.world_from_cam, color=lv.frame.color)
                target += lv.cloud_world
            frame, T, depth, _, K = out[-1]
            source = frame_cloud(depth, K, self.conf.icp_voxel_m, color=frame.color)
            res = refine_icp(source, target, T, self.conf)
            dt = time.perf_counter() - t0
            self.seconds["icp"] += dt
            rec.icp_s += dt
            rec.icp_status = "accepted" if res.accepted else "rejected"
            rec.icp_fitness, rec.icp_rmse_m, rec.icp_correction_m = res.fitness, res.rmse, res.correction_m
            if not res.accepted:   # the predicted pose is kept: a note, not a window failure
                log.debug("window %d: ICP rejected (%s)", rec.window, res.reason)
                rec.icp_reason = res.reason
            out[-1][1] = res.world_from_cam
        elif m > 0:
            rec.icp_status = "off"
        return out

    def _motion_prior_scale(self, frames: list[Frame], known: list[_Live], pred: WindowPrediction) -> float | None:
        """Scale of a 2-frame window whose shared depth cannot fix it: the new step as long (per frame of the
        sequence) as the segment moved per frame over the shared keyframe's last steps, their median over up
        to three (``geometry.scale_motion_prior``; one short step, e.g. a bridge keyframe two frames after its
        neighbour placed almost on it, must not set the speed: synthetic seed 1 with motion blur, 140->142
        came out 11x too short and the rest of the sequence 11x too small, Sim(3) ATE 60 cm).  None when off,
        or without a previous keyframe in the segment."""
        if not self.conf.scale_motion_prior:
            return None
        ref = known[0].rec
        recs = [k for k in self.keyframes[max(0, ref.kf - 3):ref.kf + 1] if k.segment == ref.segment]
        if len(recs) < 2:
            return None
        speeds = [np.linalg.norm(b.world_from_cam[:3, 3] - a.world_from_cam[:3, 3])
                  / max(b.frame_index - a.frame_index, 1) for a, b in zip(recs[:-1], recs[1:])]
        speed = float(np.median(speeds))
        gap_new = max(frames[-1].index - ref.frame_index, 1)
        t = float(np.linalg.norm(pred.cam_from_first[1][:3, 3]))
        if speed <= 0 or t <= 1e-12:
            return None
        return speed * gap_new / t

    def _store(self, frame: Frame, T: np.ndarray, depth: np.ndarray, conf: np.ndarray, K: np.ndarray,
               neighbours: list[_Live]) -> _Live:
        t0 = time.perf_counter()
        kf_id = len(self.keyframes)
        kf = Keyframe(kf=kf_id, frame_index=frame.index, frame_id=frame.frame_id, timestamp=frame.timestamp,
                      color=frame.color, depth_m=depth, conf=conf, K=K, cam_from_world=invert(T))
        path = write_scratch_keyframe(self.store, kf)
        rec = KeyframeRecord(kf_id, frame.index, frame.frame_id, frame.timestamp, T, self.segment, path)
        self.keyframes.append(rec)
        # ICP targets only where ICP runs (building clouds costs as much as the odometry)
        cloud = (frame_cloud(depth, K, self.conf.icp_voxel_m, world_from_cam=T, color=frame.color)
                 if self._icp_needed() else None)
        lv = _Live(frame, rec, depth, K, cloud)
        for nb in neighbours:   # odometry edges of the pose graph: the front end's relative pose
            self.edges.append({"source": nb.rec.kf, "target": kf_id,
                               "target_from_source": invert(T) @ nb.rec.world_from_cam})
        self.live.append(lv)
        if self.on_keyframe is not None:
            self.on_keyframe(frame, rec, depth, K)
        self.seconds["store"] += time.perf_counter() - t0
        return lv

    def _icp_needed(self) -> bool:
        return self.conf.icp and (not self.metric or self.conf.icp_metric_predictors)

    # --- main loop ------------------------------------------------------------------------------
    def run(self, frames: Iterable[Frame], total: int | None = None) -> EngineResult:
        from gasmap.progress import progress

        w = self.conf.window
        self.pending: list[Frame] = []   # frames of the first window of a segment, not yet placed
        n_win = 0
        for frame in progress(frames, desc="geometry", total=total):
            if not self.live:
                self.pending.append(frame)
                if len(self.pending) >= w:
                    self._start_segment(n_win)
                    n_win += 1
                continue
            self._step(frame, n_win)
            n_win += 1
        if self.pending:
            if len(self.pending) >= 2:
                self._start_segment(n_win)
            elif self.live:
                self._step(self.pending.pop(), n_win)
            if self.pending:
                for f in self.pending:
                    log.warning("frame %s could not be placed at the end of the sequence: dropped", f.frame_id)
                    self.windows.append(WindowRecord(n_win, str(f.index), f.index, -1, "dropped", self.segment,
                                                     failure="left over at the end of the sequence"))
        if len(self.keyframes) < 2:
            raise InputError(f"only {len(self.keyframes)} keyframe(s) could be placed "
                             f"({sum(1 for r in self.windows if r.failure)} failed windows; first failure: "
                             f"{next((r.failure for r in self.windows if r.failure), 'none')})",
                             fix="check the input frames (depth, overlap) or use a smaller subsample stride")
        if not self.metric:
            self._refine_segments()
        return EngineResult(self.keyframes, self.windows, self.edges, dict(self.seconds),
                            self.predictor.name, self.metric, self.refinement)

    def _refine_segments(self) -> None:
        """Global refinement of each segment by the predictor (mono: bundle adjustment on its tracks).

        Poses, odometry edges and the scratch keyframes (pose, depth times the keyframe's depth factor)
        are updated in place; a segment the predictor does not refine, or whose refinement it rejected,
        keeps its chained poses (a rejected one is still listed in ``refinement``)."""
        from gasmap.io import read_keyframe

        t0 = time.perf_counter()
        applied = False
        for seg in sorted({k.segment for k in self.keyframes}):
            recs = [k for k in self.keyframes if k.segment == seg]
            if len(recs) < 3:
                continue
            before = np.stack([k.world_from_cam for k in recs])
            ref = self.predictor.refine_trajectory([k.frame_index for k in recs], before, self.K)
            if ref is None:
                continue
            self.refinement.append({"segment": seg, **ref.stats})
            if ref.world_from_cam is None:      # rejected by the predictor: the chain stays
                continue
            applied = True
            for k, T, s in zip(recs, ref.world_from_cam, ref.depth_scale):
                k.world_from_cam = np.asarray(T, dtype=np.float64)
                kf = read_keyframe(k.path)
                kf.depth_m = (kf.depth_m * np.float32(s)).astype(np.float32)
                kf.cam_from_world = invert(k.world_from_cam)
                write_scratch_keyframe(self.store, kf)
        if applied:
            poses = {k.kf: k.world_from_cam for k in self.keyframes}
            for e in self.edges:
                e["target_from_source"] = invert(poses[e["target"]]) @ poses[e["source"]]
        self.seconds["refine"] = time.perf_counter() - t0

    def _start_segment(self, n_win: int) -> None:
        """First window of a segment (``self.pending``): all frames are new, the first is the anchor.

        On failure the oldest pending frame is dropped and the rest wait for the next frame; when the
        frames are too close (``TooLittleMotion``), the anchor stays and the frame after it is dropped
        instead (it adds nothing the anchor does not have): a slow start then begins the segment at the
        first frame, not at the first that moved (SUN3D fragment-1 at stride 3: 935 stays, 938 goes)."""
        frames = self.pending
        ids = "-".join(str(f.index) for f in frames)
        rec = WindowRecord(n_win, ids, frames[-1].index, -1, "init" if not self.keyframes else "segment_start",
                           self.segment)
        try:
            placed = self._place(frames, [], rec)
        except PredictorFailure as exc:
            drop = 1 if isinstance(exc, TooLittleMotion) and len(frames) > 2 else 0
            rec.failure = str(exc)
            rec.status = "dropped"
            rec.new_frame = frames[drop].index
            log.warning("window %d (%s) failed at the start of a segment: %s; dropping frame %s",
                        n_win, ids, exc, frames[drop].frame_id)
            self.windows.append(rec)
            self.pending = frames[:drop] + frames[drop + 1:]
            return
        self.pending = []
        prev: list[_Live] = []
        for frame, T, depth, conf, K in placed:
            lv = self._store(frame, T, depth, conf, K, prev[-(self.conf.window - 1):])
            prev.append(lv)
        rec.kf = self.keyframes[-1].kf
        self.windows.append(rec)
        self.dropped_in_a_row = 0

    def _known(self) -> list[_Live]:
        """The live keyframes that a full window with a new frame starts with."""
        return list(self.live)[-(self.conf.window - 1):]

    def _window(self, frame: Frame, known: list[_Live], n_win: int, status: str, defer_retry: bool = False):
        """``frame`` in a full window after the live keyframes ``known`` (:meth:`_known`):
        ``(record, placed, None)``, or ``(record, None, the PredictorFailure)``."""
        frames = [lv.frame for lv in known] + [frame]
        rec = WindowRecord(n_win, "-".join(str(f.index) for f in frames), frame.index, -1, status, self.segment)
        try:
            return rec, self._place(frames, known, rec, defer_retry), None
        except PredictorFailure as exc:
            rec.failure = str(exc)
            return rec, None, exc

    def _keep(self, rec: WindowRecord, placed: list, known: list[_Live]) -> None:
        (frame_, T, depth, conf, K), = placed
        self._store(frame_, T, depth, conf, K, known)
        rec.kf = self.keyframes[-1].kf
        self.windows.append(rec)
        self.dropped_in_a_row = 0

    def _place_new(self, frame: Frame, n_win: int, status: str) -> PredictorFailure | None:
        """``frame`` in a full window after the live keyframes, stored when it succeeds (returns None);
        else returns the failure."""
        known = self._known()
        rec, placed, exc = self._window(frame, known, n_win, status)
        if placed is not None:
            self._keep(rec, placed, known)
        return exc

    def _midway(self, frame: Frame) -> Frame | None:
        """The video frame halfway between the last live keyframe and ``frame`` (a bridge keyframe), or
        None: no frame loader, nothing live, no frame in between, or it cannot be loaded."""
        if not self._frames_between(frame):
            return None
        return self.fetch((self.live[-1].frame.index + frame.index) // 2)

    def _frames_between(self, frame: Frame) -> bool:
        """Whether the video has frames between the last live keyframe and ``frame`` that can be loaded."""
        return self.fetch is not None and bool(self.live) and frame.index - self.live[-1].frame.index >= 2

    def _bridge(self, frame: Frame, n_win: int, depth: int, bridges: list[int], status: str = "bridged") -> bool:
        """Place ``frame`` through frames of the video between it and the last keyframe: their middle
        first (itself through its own middles when it fails too, ``depth`` levels in all), then ``frame``
        in a window with it.  Bridge keyframes that were placed stay, even when ``frame`` still fails.
        Returns whether ``frame`` was placed; ``bridges`` collects the frames inserted."""
        mid = self._midway(frame) if depth > 0 else None
        if mid is None:
            return False
        exc = self._place_new(mid, n_win, "bridge")
        if exc is not None and (isinstance(exc, TooLittleMotion)
                                or not self._bridge(mid, n_win, depth - 1, bridges, "bridge")):
            return False
        bridges.append(mid.index)
        exc = self._place_new(frame, n_win, status)
        return exc is None or (not isinstance(exc, TooLittleMotion)
                               and self._bridge(frame, n_win, depth - 1, bridges, status))

    def _step(self, frame: Frame, n_win: int) -> None:
        known = self._known()
        # Where bridge keyframes can be tried, a predictor with a costlier second method (mono_mvs: the
        # retry matcher, DISK + LightGlue, ~1 s per image here against SIFT's 0.1) leaves it for after them
        # when the new frame is too weakly tied to the last keyframe (RetryDeferred)
        defer = self.conf.bridge_depth > 0 and self._frames_between(frame)
        rec, placed, exc = self._window(frame, known, n_win, "ok", defer_retry=defer)
        if placed is not None and rec.weak and self._bridge_weak(frame, n_win, rec):
            return
        if placed is None:
            bridges: list[int] = []
            # frames in between cannot help frames that are too close already
            if not isinstance(exc, TooLittleMotion) and self._bridge(frame, n_win, self.conf.bridge_depth, bridges):
                # the frame's own record (the last one): its first failure, and what placed it
                self.windows[-1].failure = f"{rec.failure}; placed after bridge keyframe(s) {sorted(bridges)}"
                log.info("window %d: frame %s placed after bridge keyframe(s) %s", n_win, frame.frame_id,
                         sorted(bridges))
                return
            note = f"bridge keyframe(s) {sorted(bridges)} placed, the frame still fails" if bridges else ""
            if isinstance(exc, RetryDeferred):
                # the bridges did not place it: the window again (after those placed), with the second method
                note = note or "no bridge keyframe placed"
                known = self._known()
                again, placed, exc = self._window(frame, known, n_win, "bridged" if bridges else "ok")
                if placed is not None:
                    again.failure = f"{rec.failure}; {note}; placed by the predictor's retry"
                    self._keep(again, placed, known)
                    return
                note += f"; then {exc}"
            if note:
                rec.failure += f"; {note}"
            placed = self._relocalise(frame, rec)
            if placed is None:
                rec.status = "dropped"
                self.windows.append(rec)
                # a frame too close to the live keyframes is redundant, not lost: a camera that stops for
                # a while continues its segment when it moves again
                if not isinstance(exc, TooLittleMotion):
                    self.dropped_in_a_row += 1
                log.warning("window %d: frame %s dropped (%s)", n_win, frame.frame_id, rec.failure)
                if self.dropped_in_a_row >= max(self.conf.relocalise_keyframes, 1):
                    log.warning("tracking lost after %d dropped keyframes: starting segment %d",
                                self.dropped_in_a_row, self.segment + 1)
                    self.segment += 1
                    self.live.clear()
                    self.dropped_in_a_row = 0
                return
            rec.status = "relocalised"
            known = [placed.pop(0)]
        self._keep(rec, placed, known)

    def _bridge_weak(self, frame: Frame, n_win: int, rec: WindowRecord) -> bool:
        """``frame`` placed through the frame midway after its window came out weak (``geometry.bridge_weak``):
        True when both were placed.  When the bridge fails nothing is stored and the caller keeps the weak
        placement; when only ``frame`` fails after it, the caller too keeps the weak placement (its pose
        does not depend on the bridge), and the bridge keyframe leaves the live window.  A note goes to
        ``rec.weak``."""
        mid = self._midway(frame) if self.conf.bridge_weak else None
        if mid is None:
            return False
        exc = self._place_new(mid, n_win, "bridge")
        if exc is not None:
            rec.weak += f"; bridge keyframe {mid.index} failed ({exc})"
            return False
        known = self._known()
        sub, placed, exc = self._window(frame, known, n_win, "bridged")
        if placed is None:
            # the bridge stays in the map (and the global refinement) but leaves the live window: the next
            # one would otherwise take its scale from the short baseline between two keyframes placed by
            # different windows
            self.live.remove(known[-1])
            rec.weak += f"; after bridge keyframe {mid.index}: {exc}"
            return False
        sub.weak = f"{rec.weak}; placed after bridge keyframe {mid.index}" + (f"; still {sub.weak}" if sub.weak else "")
        log.info("window %d: weak (%s): frame %s placed after bridge keyframe %d", n_win, rec.weak,
                 frame.frame_id, mid.index)
        self._keep(sub, placed, known)
        return True

    def _relocalise(self, frame: Frame, rec: WindowRecord):
        """Try 2-frame windows ``[recent keyframe, frame]``, most recent first."""
        for lv in reversed(list(self.live)[-self.conf.relocalise_keyframes:]):
            sub = WindowRecord(rec.window, f"{lv.frame.index}-{frame.index}", frame.index, -1, "", self.segment)
            try:
                placed = self._place([lv.frame, frame], [lv], sub)
            except PredictorFailure as exc:
                rec.failure += f"; relocalise vs {lv.frame.frame_id}: {exc}"
                rec.predict_s += sub.predict_s
                continue
            rec.frames = sub.frames
            if sub.failure:     # e.g. why the scale came from the motion prior
                rec.failure += f"; relocalised vs {lv.frame.frame_id}: {sub.failure}"
            rec.scale, rec.scale_method = sub.scale, sub.scale_method
            rec.scale_depth, rec.scale_translation = sub.scale_depth, sub.scale_translation
            rec.scale_rel_mad, rec.shared_rot_err_deg = sub.scale_rel_mad, sub.shared_rot_err_deg
            rec.scale_overlap = sub.scale_overlap
            rec.icp_status, rec.icp_fitness, rec.icp_rmse_m = sub.icp_status, sub.icp_fitness, sub.icp_rmse_m
            rec.icp_correction_m, rec.icp_reason = sub.icp_correction_m, sub.icp_reason
            rec.predict_s += sub.predict_s
            rec.icp_s += sub.icp_s
            log.info("frame %s re-localised against %s", frame.frame_id, lv.frame.frame_id)
            return [lv] + placed
        return None


def write_scratch_keyframe(folder: str | Path, kf: Keyframe) -> Path:
    """:func:`gasmap.io.write_keyframe` uncompressed (fast): the engine's working store, read back with
    :func:`gasmap.io.read_keyframe` and rewritten compressed, with refined poses, at the end."""
    return write_keyframe(folder, kf, compresslevel=0)


def write_windows_csv(path: str | Path, windows: list[WindowRecord]) -> Path:
    """Per-window diagnostics (``windows.csv``)."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=WINDOW_COLUMNS)
            wr.writeheader()
            for w in windows:
                row = asdict(w)
                for k, v in row.items():
                    if isinstance(v, float):
                        row[k] = "" if not np.isfinite(v) else f"{v:.6g}"
                wr.writerow(row)
    return Path(path)


def read_windows_csv(path: str | Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise InputError("windows.csv not found", path, fix="re-run the geometry stage")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if rows and set(rows[0]) != set(WINDOW_COLUMNS):
        raise InputError(f"unexpected columns {sorted(rows[0])}", path, fix="re-run the geometry stage")
    return rows
