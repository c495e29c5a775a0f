"""RGB-D predictor (``geometry.predictor: rgbd``): sensor depth plus Open3D RGB-D odometry.

For a window of frames ``f0 .. f(n-1)`` it returns ``cam_from_first[j] = cam_j_from_cam_0`` from Open3D's
multi-scale RGB-D odometry (:func:`open3d.t.pipelines.odometry.rgbd_odometry_multi_scale`, hybrid
photometric + geometric Jacobian with Huber losses, coarse-to-fine iteration schedule
``geometry.rgbd.iterations``).  Open3D's result maps the *source* camera into the *target* camera,
so odometry with source ``f0`` and target ``fj`` is exactly ``cam_j_from_cam_0``.

- Consecutive pairs ``(f(j-1), fj)`` start from rest, from constant velocity (the previous consecutive
  motion) and from a geometric point-to-plane odometry result, and keep the hybrid result whose median
  depth disagreement (source depth moved into the target) is lowest: on textured synthetic scenes the
  hybrid term locks onto a wrong minimum (≈4 cm off) from rest in a few percent of pairs, with the same
  fitness as the right one, so fitness cannot choose.
- Consecutive pairs are computed once and cached (a sliding window shares all but its
  last pair with the previous one); their composition initialises the direct pair ``(f0, fj)``, which is
  what the window reports (a wider baseline than chaining, so less accumulated drift).
- When odometry from the default start fails its checks (a wide baseline), it is retried from an ORB +
  3D-RANSAC initialisation (:func:`gasmap.geometry.loop.feature_ransac`, ``rgbd.feature_init``).
- Each pair is checked: Open3D's success flag, a finite rigid result, fitness (the fraction of pixels with
  a valid correspondence) >= ``rgbd.min_fitness``, and motion within ``rgbd.max_translation_m`` /
  ``rgbd.max_rotation_deg``; a failed check raises :class:`~gasmap.errors.PredictorFailure` with the reason.
- Depth is the sensor depth (metres, beyond ``geometry.max_depth_m`` set to 0), so ``metric = True``.
- Confidence: 0 where depth is invalid, otherwise ``exp(-g / rgbd.edge_rel)`` with ``g`` the largest
  relative depth jump to a 4-neighbour (an invalid neighbour counts as a jump of 1): depth edges and
  mixed pixels at object boundaries get low confidence and are dropped first by ``conf_percentile``.

Odometry runs at ``rgbd.odometry_scale`` of the image size (default 0.5): on SUN3D it is as accurate as
full resolution and about six times faster.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from typing import Sequence

import numpy as np

from gasmap.core.camera import Intrinsics
from gasmap.core.transforms import is_rigid, rotation_angle_deg
from gasmap.datasets.base import Frame
from gasmap.errors import PredictorFailure
from gasmap.geometry.predictor import Predictor, WindowPrediction

log = logging.getLogger(__name__)


def depth_confidence(depth_m: np.ndarray, edge_rel: float) -> np.ndarray:
    """Per-pixel confidence in [0, 1] from depth validity and depth edges (see the module docstring)."""
    d = depth_m.astype(np.float32)
    valid = d > 0
    pad = np.pad(d, 1, mode="edge")
    centre = np.where(valid, d, 1.0)
    jump = np.zeros_like(d)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + d.shape[0], dx:dx + d.shape[1]]
        rel = np.where(nb > 0, np.abs(nb - d) / centre, 1.0)
        jump = np.maximum(jump, rel)
    conf = np.exp(-jump / np.float32(edge_rel)).astype(np.float32)
    conf[~valid] = 0.0
    return conf


def _resize_intrinsics(K: np.ndarray, width: int, height: int, new_w: int, new_h: int) -> np.ndarray:
    return Intrinsics.from_K(K, width, height).scaled(new_w, new_h).K


def make_rgbd_image(color: np.ndarray, depth_m: np.ndarray, scale: float):
    """Open3D tensor RGBDImage (colour as float RGB in [0, 1], depth float metres) resized by ``scale``."""
    import cv2
    import open3d as o3d
    if scale != 1.0:
        H, W = depth_m.shape
        size = (int(round(W * scale)), int(round(H * scale)))
        color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
        depth_m = cv2.resize(depth_m, size, interpolation=cv2.INTER_NEAREST)
    return o3d.t.geometry.RGBDImage(
        o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(color.astype(np.float32) / 255.0))),
        o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth_m.astype(np.float32)))))


def odometry(img_s, img_t, K_scaled: np.ndarray, init: np.ndarray, rconf, max_depth_m: float,
             where: str = "RGB-D odometry", method: str = "hybrid") -> tuple[np.ndarray, float]:
    """Multi-scale RGB-D odometry (``method`` hybrid or point_to_plane); ``(cam_t_from_cam_s, fitness)`` or
    PredictorFailure."""
    import open3d as o3d
    odo = o3d.t.pipelines.odometry
    meth = odo.Method.Hybrid if method == "hybrid" else odo.Method.PointToPlane
    criteria = [odo.OdometryConvergenceCriteria(int(n)) for n in rconf.iterations]
    params = odo.OdometryLossParams(rconf.depth_outlier_trunc_m, rconf.depth_huber_delta_m,
                                    rconf.intensity_huber_delta)
    try:
        res = odo.rgbd_odometry_multi_scale(img_s, img_t, o3d.core.Tensor(np.asarray(K_scaled, np.float64)),
                                            o3d.core.Tensor(np.asarray(init, np.float64)), 1.0, float(max_depth_m),
                                            criteria, meth, params)
    except RuntimeError as exc:  # Open3D raises when the system is singular (no texture/geometry)
        raise PredictorFailure(f"{where} failed: {exc}") from None
    T = res.transformation.numpy().astype(np.float64)
    fitness = float(res.fitness)
    if not is_rigid(T, tol=1e-4):
        raise PredictorFailure(f"{where}: result is not a finite rigid transform")
    if fitness < rconf.min_fitness:
        raise PredictorFailure(f"{where}: fitness {fitness:.2f} < rgbd.min_fitness {rconf.min_fitness}")
    return T, fitness


def odometry_information(img_s, img_t, K_scaled: np.ndarray, T: np.ndarray, dist_m: float,
                         max_depth_m: float) -> np.ndarray:
    """6×6 information matrix of an RGB-D alignment (Open3D, from the depth correspondences)."""
    import open3d as o3d
    info = o3d.t.pipelines.odometry.compute_odometry_information_matrix(
        img_s.depth, img_t.depth, o3d.core.Tensor(np.asarray(K_scaled, np.float64)),
        o3d.core.Tensor(np.asarray(T, np.float64)), float(dist_m), 1.0, float(max_depth_m))
    return info.numpy().astype(np.float64)


def depth_residual(depth_s: np.ndarray, depth_t: np.ndarray, K: np.ndarray, T: np.ndarray, stride: int = 2) -> float:
    """Median |z_t(projected) - z_projected| (m) of source pixels moved into the target by ``T``
    (``cam_t_from_cam_s``); inf when under 10% of the pixels land on valid target depth."""
    from gasmap.core.camera import backproject, project
    from gasmap.core.transforms import transform_points
    pts, _ = backproject(depth_s, K, stride=stride)
    if len(pts) == 0:
        return float("inf")
    pt = transform_points(T, pts.astype(np.float64))
    uv, z = project(pt, K)
    H, W = depth_t.shape
    ok = z > 0
    u = np.round(uv[:, 0]).astype(np.int64)
    v = np.round(uv[:, 1]).astype(np.int64)
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d = depth_t[v[ok], u[ok]]
    good = d > 0
    if good.sum() < 0.1 * len(pts):
        return float("inf")
    return float(np.median(np.abs(d[good] - z[ok][good])))


def scaled_K(K: np.ndarray, width: int, height: int, scale: float) -> np.ndarray:
    if scale == 1.0:
        return np.asarray(K, dtype=np.float64)
    return _resize_intrinsics(K, width, height, int(round(width * scale)), int(round(height * scale)))


class RGBDPredictor(Predictor):
    """Sensor depth + cached pairwise RGB-D odometry.  ``conf``: the GeometryConfig."""

    name = "rgbd"
    metric = True
    needs_depth = True

    def __init__(self, conf):
        import open3d as o3d  # heavy: imported when the predictor is built

        self._o3d = o3d
        self.conf = conf
        self.rconf = conf.rgbd
        self._pairs: OrderedDict[tuple[int, int], tuple[np.ndarray, float]] = OrderedDict()
        self._images: OrderedDict[int, object] = OrderedDict()
        # bounded caches keep memory flat in sequence length
        self._max_pairs = 4 * max(conf.window, 2) + 8
        self._max_images = max(conf.window, 2) + 2
        self.stats = {"pairs_computed": 0, "pairs_cached": 0}
        self._last_motion: np.ndarray | None = None

    # --- helpers ------------------------------------------------------------------------------
    def _depth(self, frame: Frame) -> np.ndarray:
        if frame.depth_m is None:
            raise PredictorFailure(f"frame {frame.frame_id} has no depth (the rgbd predictor needs RGB-D input; "
                                   "use modality mono for colour-only sequences)")
        d = np.asarray(frame.depth_m, dtype=np.float32).copy()
        d[~np.isfinite(d)] = 0
        d[d > self.conf.max_depth_m] = 0
        if d.shape != frame.color.shape[:2]:
            raise PredictorFailure(f"frame {frame.frame_id}: depth {d.shape} is not registered to colour "
                                   f"{frame.color.shape[:2]}")
        valid = float((d > 0).mean())
        if valid < self.rconf.min_valid_depth:
            raise PredictorFailure(f"frame {frame.frame_id}: only {valid:.0%} valid depth pixels "
                                   f"(rgbd.min_valid_depth = {self.rconf.min_valid_depth:.0%})")
        return d

    def _odometry_K(self, K: np.ndarray, frame: Frame) -> np.ndarray:
        H, W = frame.color.shape[:2]
        return scaled_K(K, W, H, self.rconf.odometry_scale)

    def _image(self, frame: Frame, depth: np.ndarray):
        """Open3D tensor RGBDImage at odometry resolution (cached per frame index)."""
        if frame.index in self._images:
            self._images.move_to_end(frame.index)
            return self._images[frame.index]
        img = make_rgbd_image(frame.color, depth, self.rconf.odometry_scale)
        self._images[frame.index] = img
        while len(self._images) > self._max_images:
            self._images.popitem(last=False)
        return img

    def pair(self, src: Frame, dst: Frame, K: np.ndarray, init: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """``(cam_dst_from_cam_src 4×4, fitness)`` by RGB-D odometry (cached by frame index)."""
        key = (src.index, dst.index)
        if key in self._pairs:
            self._pairs.move_to_end(key)
            self.stats["pairs_cached"] += 1
            return self._pairs[key]
        img_s = self._image(src, self._depth(src))
        img_d = self._image(dst, self._depth(dst))
        Ko = self._odometry_K(K, src)
        where = f"RGB-D odometry {src.frame_id} -> {dst.frame_id}"
        self.stats["pairs_computed"] += 1
        if init is None:
            # two starts: rest and constant velocity (the previous consecutive motion); the hybrid term can
            # lock onto a wrong minimum from one of them (repeated texture), the higher fitness wins
            inits = [np.eye(4)] + ([self._last_motion] if self._last_motion is not None else [])
        else:
            inits = [np.asarray(init, dtype=np.float64)]
        try:
            best, first_exc = None, None
            ds = img_s.depth.as_tensor().numpy()[..., 0] if init is None else None
            dd = img_d.depth.as_tensor().numpy()[..., 0] if init is None else None

            def score(T_):   # lower is better: median depth disagreement after the move
                return depth_residual(ds, dd, Ko, T_) if ds is not None else 0.0

            for start in inits:
                try:
                    T_, f_ = odometry(img_s, img_d, Ko, start, self.rconf, self.conf.max_depth_m, where)
                except PredictorFailure as exc:
                    first_exc = first_exc or exc
                    continue
                sc = score(T_)
                if best is None or sc < best[2]:
                    best = (T_, f_, sc)
            if init is None:
                # third start: geometric (point-to-plane) odometry, which has no photometric local minima,
                # refined by the hybrid term
                try:
                    T_g, _ = odometry(img_s, img_d, Ko, np.eye(4), self.rconf, self.conf.max_depth_m, where,
                                      method="point_to_plane")
                    T_, f_ = odometry(img_s, img_d, Ko, T_g, self.rconf, self.conf.max_depth_m, where)
                    sc = score(T_)
                    if best is None or sc < best[2]:
                        best = (T_, f_, sc)
                except PredictorFailure as exc:
                    first_exc = first_exc or exc
            if best is None:
                raise first_exc
            T, fitness, _ = best
        except PredictorFailure as first:
            if not self.rconf.feature_init:
                raise
            # wide baseline: dense odometry only converges from a nearby start; start from ORB + RANSAC
            from gasmap.geometry.loop import feature_ransac
            T0, _, reason = feature_ransac(src.color, self._depth(src), K, dst.color, self._depth(dst), K, self.conf)
            if T0 is None:
                raise PredictorFailure(f"{first}; feature initialisation: {reason}") from None
            T, fitness = odometry(img_s, img_d, Ko, T0, self.rconf, self.conf.max_depth_m, where + " (feature init)")
            self.stats["feature_init"] = self.stats.get("feature_init", 0) + 1
        dt, dr = float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])
        if dt > self.rconf.max_translation_m or dr > self.rconf.max_rotation_deg:
            raise PredictorFailure(f"{where}: implausible motion {dt:.2f} m / {dr:.1f} deg "
                                   f"(limits {self.rconf.max_translation_m} m / {self.rconf.max_rotation_deg} deg)")
        self._pairs[key] = (T, fitness)
        if init is None:
            self._last_motion = T
        while len(self._pairs) > self._max_pairs:
            self._pairs.popitem(last=False)
        return T, fitness

    # --- the Predictor interface --------------------------------------------------------------
    def predict(self, frames: Sequence[Frame], K: np.ndarray | None) -> WindowPrediction:
        if len(frames) < 2:
            raise PredictorFailure("a window needs at least 2 frames")
        if K is None:
            intr = frames[0].intrinsics
            if intr is None:
                raise PredictorFailure("the rgbd predictor needs intrinsics (give them in the scene sheet)")
            K = intr.K
        K = np.asarray(K, dtype=np.float64)
        depths = [self._depth(f) for f in frames]
        n = len(frames)
        cam_from_first = np.tile(np.eye(4), (n, 1, 1))
        fitness = {}
        chained = np.eye(4)
        for j in range(1, n):
            T_step, fit_step = self.pair(frames[j - 1], frames[j], K)
            fitness[f"{j - 1}-{j}"] = fit_step
            chained = T_step @ chained           # cam_j_from_cam_0 through the consecutive pairs
            if j == 1 or not self.rconf.direct_pairs:
                cam_from_first[j] = chained
                continue
            try:
                T_direct, fit_direct = self.pair(frames[0], frames[j], K, init=chained)
                fitness[f"0-{j}"] = fit_direct
                cam_from_first[j] = T_direct
            except PredictorFailure as exc:
                # the wider baseline failed but the chain of consecutive pairs holds: use the chain
                log.debug("direct pair failed (%s); using the chained consecutive pairs", exc)
                fitness[f"0-{j}"] = None
                cam_from_first[j] = chained
        confs = np.stack([depth_confidence(d, self.rconf.edge_rel) for d in depths])
        return WindowPrediction(cam_from_first=cam_from_first, K=np.tile(K, (n, 1, 1)),
                                depth_m=np.stack(depths), conf=confs, metric=True,
                                info={"odometry_fitness": fitness})
