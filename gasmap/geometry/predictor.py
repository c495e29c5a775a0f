"""The predictor interface of the triplet engine.

A predictor looks at one window of ``geometry.window`` consecutive keyframes (default 3) and returns
each frame's pose relative to the window's first frame plus dense depth and confidence.  The engine
(:mod:`gasmap.geometry.engine`) chains windows into the world frame, estimates per-window scale when
``metric`` is False, refines by ICP, filters by confidence and fuses; it never looks inside a predictor.

Backends register by name (``rgbd``, ``vggt``, ``mono_mvs``) and import heavy dependencies lazily.
"""

from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from gasmap.core.transforms import invert, rotation_angle_deg
from gasmap.datasets.base import Frame
from gasmap.errors import ConfigError


@dataclass
class WindowPrediction:
    """What a predictor returns for a window of ``n`` frames (all at the original colour resolution H×W).

    ``cam_from_first``: n×4×4, each frame's camera-from-(first camera) transform, OpenCV convention;
    ``cam_from_first[0]`` is the identity.  With ``metric=False`` the translation and the depth share
    one arbitrary per-window scale (the engine estimates it).
    ``K``: n×3×3 intrinsics.  ``depth_m``: n×H×W float32 z-depth (0 = invalid).  ``conf``: n×H×W float32,
    higher is better (the engine drops points below ``geometry.conf_percentile``).
    ``points``: optional n×H×W×3 point map in the first camera's frame (VGGT's world points head).
    ``info``: diagnostics for the metrics (inliers, residuals, ...), JSON-serialisable.
    ``weak``: why the last frame is only weakly tied to the window's others (empty: it is not); the engine
    then tries a bridge keyframe before it (``geometry.bridge_weak``).
    """

    cam_from_first: np.ndarray
    K: np.ndarray
    depth_m: np.ndarray
    conf: np.ndarray
    metric: bool
    points: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    weak: str = ""


@dataclass
class TrajectoryRefinement:
    """What :meth:`Predictor.refine_trajectory` returns for one segment of ``N`` keyframes.

    ``world_from_cam``: N×4×4 refined poses in the engine's world frame and scale, or None when the
    refinement ran but its result was rejected (the chained poses are kept; ``stats`` still reports it);
    ``depth_scale``: N factors for each keyframe's stored depth (the local scale the refinement changed);
    ``stats``: JSON-serialisable diagnostics."""

    world_from_cam: np.ndarray | None
    depth_scale: np.ndarray | None
    stats: dict[str, Any] = field(default_factory=dict)


class Predictor(abc.ABC):
    """One geometry backend.  ``predict`` raises :class:`~gasmap.errors.PredictorFailure` when a window
    cannot be handled (no depth, too few matches, pure rotation, ...): the engine reports it and
    re-localises or starts a new segment."""

    name: str = ""
    #: True when poses/depth come out in metres (sensor depth); False for up-to-scale predictors
    metric: bool = False
    #: True when the predictor needs sensor depth in the frames
    needs_depth: bool = False
    #: True when ``predict`` takes ``known=``: the engine's stored poses of the window's already placed
    #: frames (cam_from_first, world scale)
    uses_known_poses: bool = False
    #: True when the predictor needs intrinsics it cannot predict (multi-view geometry from matches): for
    #: a sequence without any, the geometry stage self-calibrates its first keyframes with pycolmap
    wants_intrinsics: bool = False
    #: True when ``predict`` takes ``defer_retry=``: a window whose new frame is too weakly tied to the
    #: frame before it for the predictor's first method then raises :class:`~gasmap.errors.RetryDeferred`
    #: instead of trying a costlier one, so that the engine can try bridge keyframes first
    defers_retry: bool = False

    @abc.abstractmethod
    def predict(self, frames: Sequence[Frame], K: np.ndarray | None) -> WindowPrediction:
        """Predict geometry for ``frames`` (a window).  ``K``: known 3×3 intrinsics or None."""

    def refine_trajectory(self, frame_index: Sequence[int], world_from_cam: np.ndarray,
                          K: np.ndarray | None) -> TrajectoryRefinement | None:
        """Optional global refinement of one chained segment (keyframes ``frame_index``, poses
        ``world_from_cam`` N×4×4) from what the predictor saw in its windows; None = keep the chain."""
        return None


def known_rotation_error_deg(known: np.ndarray, cam_from_first: np.ndarray) -> float:
    """Largest rotation (deg) between ``known`` (m×4×4: the engine's stored cam_from_first of a window's
    first m frames) and a prediction's ``cam_from_first`` of the same frames, taken relative to its first
    one; 0 with fewer than two.  The engine refuses a window above ``geometry.shared_max_rotation_deg``."""
    worst = 0.0
    for k in range(1, len(known)):
        pr = cam_from_first[k] @ invert(cam_from_first[0])
        worst = max(worst, rotation_angle_deg(known[k][:3, :3].T @ pr[:3, :3]))
    return worst


#: predictor name -> "module:class"; the class is built as ``cls(conf: GeometryConfig)``.
PREDICTORS: dict[str, str] = {
    "rgbd": "gasmap.geometry.rgbd:RGBDPredictor",
    "vggt": "gasmap.geometry.vggt_predictor:VGGTPredictor",
    "mono_mvs": "gasmap.geometry.mono_mvs:MonoMVSPredictor",
}


def get_predictor(name: str, conf) -> Predictor:
    """Build the predictor called ``name`` from the geometry config."""
    if name not in PREDICTORS:
        raise ConfigError(f"geometry.predictor: unknown predictor {name!r} (known: {', '.join(PREDICTORS)})")
    module, cls = PREDICTORS[name].split(":")
    return getattr(importlib.import_module(module), cls)(conf)
