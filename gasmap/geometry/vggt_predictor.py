"""The ``vggt`` predictor: the official VGGT model (facebookresearch/vggt) on one window of keyframes.

VGGT comes from its own Python package ``vggt`` (installed by the user from its public repository; see
docs/VGGT.md) and its weights from the local file ``geometry.vggt.weights`` — nothing is downloaded.
The predictor

1. preprocesses the window itself, as ``vggt.utils.load_fn.load_and_preprocess_images(mode="crop")``
   does (that module imports torchvision, which cannot be installed next to our torch): each image is
   resized (PIL bicubic) to ``geometry.vggt.image_width`` (518) px wide and a height rounded to a multiple
   of 14, then centre-cropped to at most 518 rows; RGB in [0, 1], shape (S, 3, H, W);
2. runs the model (CUDA with bf16 autocast on compute capability >= 8, fp16 below; fp32 on the CPU);
3. decodes the camera head with ``vggt.utils.pose_enc.pose_encoding_to_extri_intri``: extrinsics are
   3×4 ``cam_from_world`` (OpenCV convention) of VGGT's world, which is its first camera; the
   predictor re-expresses them relative to the first frame exactly (``cam_from_first[0] = I``);
4. maps intrinsics, depth and confidence back to the original image resolution (pure functions
   below, pixel centres at integer coordinates); pixels the crop removed get depth 0 and confidence 0;
5. with ``geometry.vggt.use_known_intrinsics`` replaces the predicted K by the dataset's.

VGGT's scale is arbitrary, so ``metric`` is False: the engine estimates the per-window scale.
Written here: only the preprocessing and the coordinate bookkeeping; the network is VGGT's.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from gasmap.core.camera import Intrinsics
from gasmap.core.transforms import invert, orthonormalize
from gasmap.datasets.base import Frame
from gasmap.errors import ConfigError, DependencyError, InputError, PredictorFailure
from gasmap.geometry.predictor import Predictor, WindowPrediction

log = logging.getLogger(__name__)

PATCH_SIZE = 14
VGGT_INSTALL = "pip install git+https://github.com/facebookresearch/vggt"
WEIGHTS_HINT = ("download model.safetensors (or model.pt) of facebook/VGGT-1B on a machine with internet and "
                "set geometry.vggt.weights to its local path")


# ----------------------------------------------------------------------------------------------
# Preprocessing and the mapping back to the original resolution (pure functions)

@dataclass(frozen=True)
class InputGeometry:
    """How one original ``width``×``height`` image maps onto the model input.

    The image is resized to ``resized_width``×``resized_height`` and then ``crop_top`` rows are cut from
    the top (and the rest beyond ``input_height`` from the bottom).  With pixel centres at integer
    coordinates, an original pixel ``(u, v)`` lands at model pixel
    ``((u + 0.5)·sx − 0.5, (v + 0.5)·sy − 0.5 − crop_top)`` with ``sx = resized_width / width``,
    ``sy = resized_height / height`` (the height is rounded to a multiple of 14, so ``sx ≠ sy`` slightly).
    """

    width: int
    height: int
    resized_width: int
    resized_height: int
    crop_top: int
    input_width: int
    input_height: int

    @property
    def sx(self) -> float:
        return self.resized_width / self.width

    @property
    def sy(self) -> float:
        return self.resized_height / self.height


def input_geometry(width: int, height: int, target_width: int = 518) -> InputGeometry:
    """The geometry of ``load_and_preprocess_images(mode="crop")`` for one image size.

    Width becomes ``target_width``; height ``round(height · target_width / width / 14) · 14`` (Python's
    round, as upstream), centre-cropped to ``target_width`` rows when taller.
    """
    if width <= 0 or height <= 0:
        raise InputError(f"image size must be positive, got {width}×{height}")
    if target_width <= 0 or target_width % PATCH_SIZE:
        raise ConfigError(f"geometry.vggt.image_width must be a positive multiple of {PATCH_SIZE}, got {target_width}")
    new_h = round(height * (target_width / width) / PATCH_SIZE) * PATCH_SIZE
    if new_h < PATCH_SIZE:
        raise InputError(f"a {width}×{height} image is too wide for VGGT's crop preprocessing "
                         f"(height would be {new_h} px)", fix="crop the images to a less extreme aspect ratio")
    crop_top = (new_h - target_width) // 2 if new_h > target_width else 0
    return InputGeometry(int(width), int(height), int(target_width), int(new_h), int(crop_top),
                         int(target_width), int(min(new_h, target_width)))


def preprocess(colors: Sequence[np.ndarray], target_width: int = 518) -> tuple[np.ndarray, list[InputGeometry]]:
    """RGB uint8 H×W×3 images -> model input float32 (S, 3, H', W') in [0, 1] and each image's geometry.

    Matches ``load_and_preprocess_images(mode="crop")``: PIL bicubic resize of the 8-bit image, then
    ``/255``, then the centre crop.  All images of a window must give the same input size.
    """
    from PIL import Image

    if len(colors) == 0:
        raise InputError("VGGT needs at least one image")
    out, geoms = [], []
    for i, color in enumerate(colors):
        color = np.asarray(color)
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise InputError(f"image {i}: expected H×W×3 uint8 RGB, got {color.shape} {color.dtype}")
        g = input_geometry(color.shape[1], color.shape[0], target_width)
        img = Image.fromarray(color).resize((g.resized_width, g.resized_height), Image.Resampling.BICUBIC)
        arr = np.asarray(img, dtype=np.float32) / 255.0
        arr = arr[g.crop_top:g.crop_top + g.input_height]
        out.append(arr.transpose(2, 0, 1))
        geoms.append(g)
    shapes = {a.shape for a in out}
    if len(shapes) > 1:
        raise PredictorFailure(f"window images give different VGGT input sizes {sorted(shapes)}; "
                               "VGGT needs one size per window")
    return np.ascontiguousarray(np.stack(out)), geoms


def intrinsics_to_model(K: np.ndarray, g: InputGeometry) -> np.ndarray:
    """3×3 intrinsics of the original image -> intrinsics of the model input (resize, then crop)."""
    out = Intrinsics.from_K(K, g.width, g.height).scaled(g.resized_width, g.resized_height).K
    out[1, 2] -= g.crop_top
    return out


def intrinsics_to_original(K_model: np.ndarray, g: InputGeometry) -> np.ndarray:
    """3×3 intrinsics of the model input (as VGGT predicts them) -> intrinsics of the original image."""
    K_resized = np.array(K_model, dtype=np.float64)
    K_resized[1, 2] += g.crop_top
    return Intrinsics.from_K(K_resized, g.resized_width, g.resized_height).scaled(g.width, g.height).K


def map_to_original(values: np.ndarray, g: InputGeometry, interpolation: str = "nearest") -> np.ndarray:
    """A model-resolution map (H'×W' or H'×W'×C) -> the original H×W(×C) resolution.

    Each original pixel samples the model map at its exact position (see :class:`InputGeometry`);
    pixels outside the model input (rows the crop removed) get 0.  ``interpolation``: ``nearest`` (depth,
    points: no values invented across depth edges) or ``linear`` (confidence).
    """
    import cv2

    values = np.asarray(values, dtype=np.float32)
    if values.shape[:2] != (g.input_height, g.input_width):
        raise ValueError(f"map of shape {values.shape[:2]} does not match the model input "
                         f"{g.input_height}×{g.input_width}")
    u = (np.arange(g.width, dtype=np.float32) + 0.5) * np.float32(g.sx) - 0.5
    v = (np.arange(g.height, dtype=np.float32) + 0.5) * np.float32(g.sy) - 0.5 - g.crop_top
    map_x = np.broadcast_to(u[None, :], (g.height, g.width)).copy()
    map_y = np.broadcast_to(v[:, None], (g.height, g.width)).copy()
    flag = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR}[interpolation]
    # Pixels whose position falls outside the model map (beyond half a pixel) are invalid, not clamped.
    inside = (map_y >= -0.5) & (map_y <= g.input_height - 0.5) & (map_x >= -0.5) & (map_x <= g.input_width - 0.5)
    mx, my = np.clip(map_x, 0, g.input_width - 1), np.clip(map_y, 0, g.input_height - 1)
    out = cv2.remap(values, mx, my, flag, borderMode=cv2.BORDER_REPLICATE)
    if out.ndim == 2 and values.ndim == 3:
        out = out[..., None]
    out[~inside] = 0
    return out


def relative_to_first(extrinsics: np.ndarray) -> np.ndarray:
    """S×3×4 (or S×4×4) ``cam_from_world`` -> S×4×4 ``cam_from_first`` (first one exactly identity).

    Rotations are re-orthonormalised (VGGT's head works in reduced precision on the GPU).
    """
    E = np.asarray(extrinsics, dtype=np.float64)
    S = E.shape[0]
    T = np.tile(np.eye(4), (S, 1, 1))
    T[:, :3, :4] = E[:, :3, :4]
    for i in range(S):
        T[i, :3, :3] = orthonormalize(T[i, :3, :3])
    first_from_world_inv = invert(T[0])
    out = np.stack([T[i] @ first_from_world_inv for i in range(S)])
    out[0] = np.eye(4)
    return out


# ----------------------------------------------------------------------------------------------
# Dependencies: the vggt package, the weights, the device

def _import_vggt():
    """``(torch, VGGT class, pose_encoding_to_extri_intri)`` or a list of what is missing."""
    try:
        import torch
    except ImportError as exc:
        return None, f"torch is not importable ({exc}); install the gasmap environment (make venv)"
    try:
        from vggt.models.vggt import VGGT
        from vggt.utils.pose_enc import pose_encoding_to_extri_intri
    except ImportError as exc:
        return None, (f"the 'vggt' package is not importable ({exc}); install it with: {VGGT_INSTALL} "
                      "(see docs/VGGT.md)")
    return (torch, VGGT, pose_encoding_to_extri_intri), None


def check_available(conf, need_weights: bool = True):
    """Return ``(torch, VGGT, pose_encoding_to_extri_intri)`` or raise one :class:`DependencyError`
    naming everything that is missing (package and weights) and how to fix it."""
    problems = []
    mods, problem = _import_vggt()
    if problem:
        problems.append(problem)
    if need_weights:
        if not conf.weights:
            problems.append(f"geometry.vggt.weights is not set ({WEIGHTS_HINT})")
        elif not Path(conf.weights).expanduser().is_file():
            problems.append(f"VGGT weights file {conf.weights} not found ({WEIGHTS_HINT})")
    if problems:
        raise DependencyError("vggt predictor unavailable: " + "; ".join(problems))
    return mods


def load_state_dict(torch, path: str | Path) -> dict:
    """Weights as a flat state dict: ``.safetensors`` via safetensors, else ``torch.load(weights_only=True)``."""
    path = Path(path).expanduser()
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file
            sd = load_file(str(path), device="cpu")
        else:
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except ImportError as exc:
        raise DependencyError(f"cannot read {path}: {exc}; pip install safetensors") from None
    except Exception as exc:  # corrupt/truncated files raise many types (pickle, safetensors, OSError)
        raise DependencyError(f"cannot read VGGT weights {path} ({type(exc).__name__}: {exc}); "
                              f"download them again ({WEIGHTS_HINT})") from None
    for key in ("model", "state_dict"):
        if isinstance(sd, dict) and isinstance(sd.get(key), dict):
            sd = sd[key]
    if not isinstance(sd, dict) or not sd:
        raise DependencyError(f"{path} holds no state dict ({WEIGHTS_HINT})")
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}


def build_model(VGGT, torch, conf, state_dict: dict | None):
    """VGGT without the tracking head (and without the point head unless ``point_map``), weights loaded
    strictly.  ``state_dict=None`` keeps the random initialisation (tests)."""
    params = inspect.signature(VGGT.__init__).parameters
    kwargs = {}
    if "enable_track" in params:
        kwargs["enable_track"] = False
    if "enable_point" in params:
        kwargs["enable_point"] = bool(conf.point_map)
    model = VGGT(**kwargs)
    if state_dict is not None:
        dropped = tuple(h + "." for h, on in (("track_head", not kwargs.get("enable_track", True)),
                                              ("point_head", not kwargs.get("enable_point", True))) if on)
        sd = {k: v for k, v in state_dict.items() if not (dropped and k.startswith(dropped))}
        result = model.load_state_dict(sd, strict=False)
        if result.missing_keys or result.unexpected_keys:
            first = (result.missing_keys or result.unexpected_keys)[0]
            raise DependencyError(f"{conf.weights} does not fit the installed VGGT model "
                                  f"({len(result.missing_keys)} missing, {len(result.unexpected_keys)} unexpected "
                                  f"keys, e.g. {first!r}); use the VGGT-1B weights of the installed version")
    return model.eval()


def select_device(torch, device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"geometry.vggt.device={device} but CUDA is not available (use auto or cpu)")
        return device
    if device == "cpu":
        return device
    raise ConfigError(f"geometry.vggt.device: expected auto, cpu or cuda[:N], got {device!r}")


def select_dtype(torch, device: str, dtype: str):
    """Autocast dtype: None on the CPU (fp32); on CUDA bf16 for compute capability >= 8, else fp16."""
    if not device.startswith("cuda") or dtype == "fp32":
        if dtype not in ("auto", "fp32"):
            log.info("geometry.vggt.dtype=%s ignored on the CPU (fp32)", dtype)
        return None
    major = torch.cuda.get_device_capability(torch.device(device))[0]
    if dtype == "auto":
        return torch.bfloat16 if major >= 8 else torch.float16
    if dtype == "bf16" and major < 8:
        log.warning("bf16 needs compute capability >= 8 (this GPU: %d.x); using fp16", major)
        return torch.float16
    return torch.bfloat16 if dtype == "bf16" else torch.float16


# ----------------------------------------------------------------------------------------------
# The predictor

class VGGTPredictor(Predictor):
    """VGGT on a window of keyframes; up-to-scale poses, depth and confidence at the original resolution."""

    name = "vggt"
    metric = False
    needs_depth = False

    def __init__(self, conf, model=None):
        """``conf``: :class:`~gasmap.geometry.config.GeometryConfig`.  ``model``: an already built VGGT
        module (tests use a randomly initialised one); without it the weights file is loaded."""
        self.conf = conf.vggt
        self._torch, VGGT, self._decode = check_available(self.conf, need_weights=model is None)
        torch = self._torch
        self.device = select_device(torch, self.conf.device)
        self.autocast_dtype = select_dtype(torch, self.device, self.conf.dtype)
        if model is None:
            model = build_model(VGGT, torch, self.conf, load_state_dict(torch, self.conf.weights))
            log.info("VGGT loaded from %s on %s (%s)", self.conf.weights, self.device,
                     self.autocast_dtype or "fp32")
        self.model = model.eval().to(self.device)

    def _forward(self, images: np.ndarray) -> dict:
        torch = self._torch
        x = torch.from_numpy(images).to(self.device)
        if self.autocast_dtype is not None:
            ctx = torch.autocast(device_type="cuda", dtype=self.autocast_dtype)
        else:
            ctx = contextlib.nullcontext()
        try:
            with torch.inference_mode(), ctx:
                pred = self.model(x)
                extrinsic, intrinsic = self._decode(pred["pose_enc"], x.shape[-2:])
        except RuntimeError as exc:
            if "out of memory" in str(exc).lower():
                raise PredictorFailure(f"VGGT ran out of memory on a window of {len(images)} images at "
                                       f"{images.shape[-1]}×{images.shape[-2]} ({exc})") from None
            raise

        def arr(t):
            return t.detach().float().cpu().numpy()

        out = {"extrinsic": arr(extrinsic)[0], "intrinsic": arr(intrinsic)[0],
               "depth": arr(pred["depth"])[0][..., 0], "depth_conf": arr(pred["depth_conf"])[0]}
        if self.conf.point_map and "world_points" in pred:
            out["world_points"] = arr(pred["world_points"])[0]
        return out

    def predict(self, frames: Sequence[Frame], K: np.ndarray | None) -> WindowPrediction:
        images, geoms = preprocess([f.color for f in frames], self.conf.image_width)
        raw = self._forward(images)
        return self.postprocess(raw, geoms, K)

    def postprocess(self, raw: dict, geoms: Sequence[InputGeometry], K: np.ndarray | None) -> WindowPrediction:
        """Model outputs at the input resolution (``extrinsic`` S×3×4, ``intrinsic`` S×3×3, ``depth`` and
        ``depth_conf`` S×H'×W', optional ``world_points`` S×H'×W'×3) -> a :class:`WindowPrediction`."""
        S = len(geoms)
        ext = np.asarray(raw["extrinsic"], dtype=np.float64)
        if ext.shape[0] != S or not np.all(np.isfinite(ext)):
            raise PredictorFailure("VGGT returned non-finite camera poses for this window")
        cam_from_first = relative_to_first(ext)
        K_pred = np.stack([intrinsics_to_original(raw["intrinsic"][i], geoms[i]) for i in range(S)])
        info = {"focal_pred_px": float(np.mean(K_pred[:, [0, 1], [0, 1]]))}
        if self.conf.use_known_intrinsics and K is not None:
            K_out = np.broadcast_to(np.asarray(K, dtype=np.float64), (S, 3, 3)).copy()
            info["focal_pred_over_known"] = float(info["focal_pred_px"] / np.mean([K[0][0], K[1][1]]))
        else:
            if not np.all(np.isfinite(K_pred)) or np.any(K_pred[:, [0, 1], [0, 1]] <= 0):
                raise PredictorFailure("VGGT predicted a non-finite or non-positive focal length for this "
                                       "window (set geometry.vggt.use_known_intrinsics with known intrinsics)")
            K_out = K_pred
        depth, conf = [], []
        for i, g in enumerate(geoms):
            d = np.asarray(raw["depth"][i], dtype=np.float32)
            c = np.asarray(raw["depth_conf"][i], dtype=np.float32)
            bad = ~np.isfinite(d) | (d <= 0) | ~np.isfinite(c)
            d, c = np.where(bad, 0, d), np.where(bad, 0, c)
            depth.append(map_to_original(d, g, "nearest"))
            conf.append(np.where(depth[-1] > 0, map_to_original(c, g, "linear"), 0).astype(np.float32))
        depth_arr, conf_arr = np.stack(depth), np.stack(conf)
        valid = float((depth_arr > 0).mean())
        if valid == 0.0:
            raise PredictorFailure("VGGT returned no valid depth for this window")
        info["valid_depth_ratio"] = valid
        points = None
        if "world_points" in raw:
            # VGGT's world is its first camera; re-express in the (exactly) first camera frame.
            E0 = np.eye(4)
            E0[:3, :4] = ext[0]
            E0[:3, :3] = orthonormalize(E0[:3, :3])
            pts = []
            for i, g in enumerate(geoms):
                p = np.asarray(raw["world_points"][i], dtype=np.float64)
                p = (p @ E0[:3, :3].T + E0[:3, 3]).astype(np.float32)
                pts.append(map_to_original(p, g, "nearest"))
            points = np.stack(pts)
        return WindowPrediction(cam_from_first=cam_from_first, K=K_out, depth_m=depth_arr, conf=conf_arr,
                                metric=False, points=points, info=info)
