"""Box-prompted segmenters, chosen by name (``semantics.segmenter``).

``segment(color, depth_m, detections)`` returns one H×W bool mask per detection (an empty mask is
allowed: the stage skips that observation with a logged reason).

- ``depth_grabcut`` (default, no weights): OpenCV GrabCut initialised from the box and seeded with
  depth.  The dominant depth mode inside the box (a centre-weighted histogram) is the object: pixels
  in a band around it are probable foreground, pixels clearly behind it are background.  GrabCut's
  pairwise term sees only colour, so depth discontinuities are applied afterwards as hard boundaries:
  the mask is cut along them and only the component holding the depth seed is kept.
- ``sam``: Segment Anything (``segment_anything`` package + local checkpoint), one image embedding
  per frame shared by all its boxes.
- ``box``: the whole box (the ablation GAS reports as worse).
"""

from __future__ import annotations

import abc
import importlib
import logging

import numpy as np

from gasmap.errors import ConfigError, DependencyError
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.detectors import Detection

log = logging.getLogger(__name__)


def box_pixels(box_xyxy: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    """Integer pixel range ``x0, y0, x1, y1`` (exclusive ends) covered by a float box, clipped."""
    x0 = int(np.clip(np.floor(box_xyxy[0]), 0, width))
    y0 = int(np.clip(np.floor(box_xyxy[1]), 0, height))
    x1 = int(np.clip(np.ceil(box_xyxy[2]), 0, width))
    y1 = int(np.clip(np.ceil(box_xyxy[3]), 0, height))
    return x0, y0, x1, y1


def depth_edges(depth_m: np.ndarray, rel: float, abs_m: float = 0.0) -> np.ndarray:
    """H×W bool: pixels next to a depth discontinuity (a 4-neighbour whose depth differs by more than
    ``rel`` × depth + ``abs_m``) or next to a valid/invalid transition."""
    d = np.asarray(depth_m, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    d = np.where(valid, d, 0.0)
    edges = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        a = d[:-1, :] if axis == 0 else d[:, :-1]
        b = d[1:, :] if axis == 0 else d[:, 1:]
        va = valid[:-1, :] if axis == 0 else valid[:, :-1]
        vb = valid[1:, :] if axis == 0 else valid[:, 1:]
        jump = (va & vb & (np.abs(a - b) > rel * np.minimum(a, b) + abs_m)) | (va ^ vb)
        if axis == 0:
            edges[:-1, :] |= jump
            edges[1:, :] |= jump
        else:
            edges[:, :-1] |= jump
            edges[:, 1:] |= jump
    return edges


def depth_band(depth_box: np.ndarray, bin_m: float = 0.05, floor_frac: float = 0.05,
               max_half_m: float = 1.0, min_mass: float = 0.3) -> tuple[float, float, float] | None:
    """The object's depth mode in a box crop, and the depth interval of its surface.

    A centre-weighted 5 cm histogram of the valid depths (objects are centred in their boxes,
    background fills the corners) is split into clusters: runs of bins above ``floor_frac`` of the
    peak, so a gap in depth separates an object from what is behind it.  The object is the nearest
    cluster holding at least ``min_mass`` of the heaviest cluster's weight (it occludes its background,
    so it is in front); comparing masses rather than peaks keeps an object seen obliquely (spread over
    many bins) ahead of a flat wall behind it (one bin).  Returns ``(mode, lo, hi)`` in metres
    (``lo``/``hi`` at most ``max_half_m`` from the mode), or None with fewer than 10 valid pixels.
    """
    h, w = depth_box.shape
    valid = np.isfinite(depth_box) & (depth_box > 0)
    if valid.sum() < 10:
        return None
    yy, xx = np.mgrid[0:h, 0:w]
    wgt = np.exp(-(((xx + 0.5) / w - 0.5) ** 2 + ((yy + 0.5) / h - 0.5) ** 2) / (2 * 0.25 ** 2))
    d = depth_box[valid]
    lo0 = float(d.min())
    nb = max(1, int(np.ceil((float(d.max()) - lo0) / bin_m)) + 1)
    hist, edges = np.histogram(d, bins=nb, range=(lo0, lo0 + nb * bin_m), weights=wgt[valid])
    if nb >= 3:
        hist = np.convolve(hist, [0.25, 0.5, 0.25], mode="same")
    on = hist > floor_frac * hist.max()
    runs, start = [], None
    for i, flag in enumerate(np.append(on, False)):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            runs.append((start, i - 1, float(hist[start:i].sum())))
            start = None
    heaviest = max(m for _, _, m in runs)
    i0, i1, _ = next(r for r in runs if r[2] >= min_mass * heaviest)
    k = i0 + int(np.argmax(hist[i0:i1 + 1]))
    in_peak = (d >= edges[max(0, k - 1)]) & (d <= edges[min(nb, k + 2)])
    mode = float(np.median(d[in_peak])) if in_peak.any() else float(edges[k] + bin_m / 2)
    lo = max(float(edges[i0]), mode - max_half_m)
    hi = min(float(edges[i1 + 1]), mode + max_half_m)
    return mode, lo, hi


def dominant_depth(depth_box: np.ndarray, bin_m: float = 0.05) -> float | None:
    """Dominant depth (m) of a box crop (see :func:`depth_band`); None without valid depth."""
    band = depth_band(depth_box, bin_m)
    return None if band is None else band[0]


class Segmenter(abc.ABC):
    name: str = ""

    def __init__(self, conf: SemanticsConfig):
        self.conf = conf

    @abc.abstractmethod
    def segment(self, color: np.ndarray, depth_m: np.ndarray | None, detections: list[Detection],
                background: np.ndarray | None = None) -> list[np.ndarray]:
        """One H×W bool mask per detection (same order).  ``background``: optional H×W bool of pixels
        known not to belong to any object (the floor); segmenters that can use it do."""


class BoxSegmenter(Segmenter):
    """The whole box is the object."""

    name = "box"

    def segment(self, color, depth_m, detections, background=None):
        H, W = color.shape[:2]
        masks = []
        for det in detections:
            x0, y0, x1, y1 = box_pixels(det.box_xyxy, W, H)
            m = np.zeros((H, W), dtype=bool)
            m[y0:y1, x0:x1] = True
            masks.append(m)
        return masks


class DepthGrabCutSegmenter(Segmenter):
    """GrabCut from the box, seeded and cut by depth (weight-free)."""

    name = "depth_grabcut"
    #: the foreground depth band is at least mode ± max(band_min_m, band_rel × mode depth)
    band_min_m = 0.15
    band_rel = 0.06
    #: beyond mode + behind_m (+ behind_rel × mode) a pixel is definite background
    behind_m = 0.4
    behind_rel = 0.1
    margin_px = 8
    #: GrabCut keeping less than this share of the (floor-free) depth seed has collapsed onto a colour
    #: mode; the depth seed is used instead
    collapse_ratio = 0.3

    def __init__(self, conf: SemanticsConfig):
        super().__init__(conf)
        import cv2
        self.cv2 = cv2

    def segment(self, color, depth_m, detections, background=None):
        H, W = color.shape[:2]
        edges = depth_edges(depth_m, self.conf.depth_edge_rel) if depth_m is not None else None
        bgr = np.ascontiguousarray(color[:, :, ::-1])
        # Nearest object first: pixels it takes are background for the boxes behind it, so a chair
        # in front of a sofa is not segmented as (part of) the sofa.
        # The order uses each box's depth mode over the pixels no other box covers (when there are
        # enough), because a big box behind a small one is dominated by the small one's pixels.
        order = list(range(len(detections)))
        if depth_m is not None and len(detections) > 1:
            cover = np.zeros((H, W), dtype=np.int32)
            rects = [box_pixels(d.box_xyxy, W, H) for d in detections]
            for x0, y0, x1, y1 in rects:
                cover[y0:y1, x0:x1] += 1

            def near(k):
                x0, y0, x1, y1 = rects[k]
                dbox = depth_m[y0:y1, x0:x1]
                if background is not None:
                    dbox = np.where(background[y0:y1, x0:x1], 0.0, dbox)
                own = cover[y0:y1, x0:x1] == 1
                if own.sum() >= 0.1 * own.size:
                    dbox = np.where(own, dbox, 0.0)
                mode = dominant_depth(dbox) if dbox.size else None
                return np.inf if mode is None else mode
            order.sort(key=near)
        masks: list[np.ndarray | None] = [None] * len(detections)
        taken = np.zeros((H, W), dtype=bool) if background is None else background.copy()
        grow = np.ones((5, 5), np.uint8)  # mixed pixels on an occluder's silhouette are the occluder's
        for k in order:
            masks[k], claimed = self._segment_one(bgr, depth_m, edges, detections[k], taken)
            taken |= self.cv2.dilate((masks[k] | claimed).astype(np.uint8), grow) > 0
        return masks

    def _segment_one(self, bgr, depth_m, edges, det, background) -> tuple[np.ndarray, np.ndarray]:
        """Mask of one box, and the pixels its depth band claims (background for boxes behind it)."""
        cv2 = self.cv2
        H, W = bgr.shape[:2]
        x0, y0, x1, y1 = box_pixels(det.box_xyxy, W, H)
        out = np.zeros((H, W), dtype=bool)
        claimed = np.zeros((H, W), dtype=bool)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return out, claimed
        # work on the box plus a margin (everything outside the box is background anyway)
        X0, Y0 = max(0, x0 - self.margin_px), max(0, y0 - self.margin_px)
        X1, Y1 = min(W, x1 + self.margin_px), min(H, y1 + self.margin_px)
        gc = np.full((Y1 - Y0, X1 - X0), cv2.GC_BGD, dtype=np.uint8)
        bx0, by0, bx1, by1 = x0 - X0, y0 - Y0, x1 - X0, y1 - Y0
        gc[by0:by1, bx0:bx1] = cv2.GC_PR_BGD
        seed = None
        if depth_m is not None:
            dbox = depth_m[y0:y1, x0:x1]
            bg_box = background[y0:y1, x0:x1] if background is not None else None
            band = depth_band(np.where(bg_box, 0.0, dbox) if bg_box is not None else dbox)
            if band is not None:
                mode, lo, hi = band
                margin = max(self.band_min_m, self.band_rel * mode)
                valid = np.isfinite(dbox) & (dbox > 0)
                seed = valid & (dbox >= min(lo, mode - margin)) & (dbox <= max(hi, mode + margin))
                behind = valid & (dbox > max(hi, mode + margin) + self.behind_m + self.behind_rel * mode)
                if bg_box is not None:
                    behind |= bg_box
                    seed &= ~bg_box
                sub = gc[by0:by1, bx0:bx1]
                sub[seed] = cv2.GC_PR_FGD
                sub[behind] = cv2.GC_BGD
        if seed is None:
            # no depth in the box: colour-only GrabCut from the rectangle (the lift step will
            # still skip it if no 3D point survives)
            sub = gc[by0:by1, bx0:bx1]
            ih, iw = sub.shape
            sub[ih // 4: ih - ih // 4, iw // 4: iw - iw // 4] = cv2.GC_PR_FGD
        roi = np.ascontiguousarray(bgr[Y0:Y1, X0:X1])
        fg_init = (gc == cv2.GC_PR_FGD) | (gc == cv2.GC_FGD)
        bg_init = (gc == cv2.GC_BGD) | (gc == cv2.GC_PR_BGD)
        if self.conf.grabcut_iters > 0 and fg_init.sum() >= 10 and bg_init.sum() >= 10:
            bgd_model = np.zeros((1, 65), np.float64)
            fgd_model = np.zeros((1, 65), np.float64)
            # GrabCut's cost grows with the ROI area: run it on a copy at most grabcut_max_px on a side
            # and bring the labels back with nearest-neighbour (the depth cut below is at full size)
            h, w = gc.shape
            f = min(1.0, self.conf.grabcut_max_px / max(h, w))
            small_roi = cv2.resize(roi, (max(1, round(w * f)), max(1, round(h * f))),
                                   interpolation=cv2.INTER_AREA) if f < 1 else roi
            small_gc = cv2.resize(gc, (small_roi.shape[1], small_roi.shape[0]),
                                  interpolation=cv2.INTER_NEAREST) if f < 1 else gc
            cv2.setRNGSeed(0)  # GrabCut's k-means init draws from OpenCV's global RNG: keep runs reproducible
            try:
                cv2.grabCut(small_roi, small_gc, None, bgd_model, fgd_model, self.conf.grabcut_iters,
                            cv2.GC_INIT_WITH_MASK)
                if f < 1:
                    gc = cv2.resize(small_gc, (w, h), interpolation=cv2.INTER_NEAREST)
            except cv2.error as exc:  # degenerate colour models (e.g. a flat image)
                log.debug("grabCut failed (%s); using the depth seed", exc)
        fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        fg[:by0, :] = False
        fg[by1:, :] = False
        fg[:, :bx0] = False
        fg[:, bx1:] = False
        if seed is not None:
            box_fg = fg[by0:by1, bx0:bx1]
            if self.conf.grabcut_iters == 0 or box_fg.sum() < self.collapse_ratio * seed.sum():
                box_fg = seed.copy()  # depth band only (or GrabCut collapsed: trust the depth band)
            if bg_box is not None:
                box_fg &= ~bg_box
            box_fg = self._cut_at_depth_edges(box_fg, seed, edges[y0:y1, x0:x1])
            if self.conf.grabcut_grow_step_m > 0 and box_fg.any():
                box_fg = self._grow_along_depth(box_fg, seed, dbox)
            out[y0:y1, x0:x1] = box_fg
            claimed[y0:y1, x0:x1] = seed
        else:
            out[Y0:Y1, X0:X1] = fg
        return out, claimed


    def _grow_along_depth(self, fg: np.ndarray, seed: np.ndarray, depth_box: np.ndarray) -> np.ndarray:
        """``fg`` plus the depth-seed pixels reachable from it without crossing a depth step (4-neighbours
        whose depths differ by more than ``grabcut_grow_step_m``): GrabCut's smoothness term drops thin
        parts of an object (a TV's pole and stand base, a chair's legs) whose colour is close to the
        background's, while they continue the object in depth (the pole 4.5 cm behind the screen); what
        lies behind the object (the wall 20 cm behind a TV on its stand) is across a step and stays
        out.  The step is metric, not relative: the gaps inside an object are metric."""
        cv2 = self.cv2
        steps = depth_edges(depth_box, 0.0, self.conf.grabcut_grow_step_m)
        region = (fg | seed) & ~steps
        n, labels = cv2.connectedComponents(region.astype(np.uint8), connectivity=4)
        if n <= 1:
            return fg
        reached = np.zeros(n, dtype=bool)
        reached[labels[fg & region]] = True
        reached[0] = False
        return fg | (seed & reached[labels])

    def _cut_at_depth_edges(self, fg: np.ndarray, seed: np.ndarray, edges: np.ndarray) -> np.ndarray:
        """Remove depth-edge pixels from ``fg`` and keep the connected components that hold most of the
        depth seed (the object), dropping regions only connected to it across a discontinuity."""
        cv2 = self.cv2
        cut = fg & ~edges
        n, labels = cv2.connectedComponents(cut.astype(np.uint8), connectivity=4)
        if n <= 1:
            return cut
        lab = labels.ravel()
        seed_counts = np.bincount(lab[seed.ravel() & cut.ravel()], minlength=n)
        seed_counts[0] = 0
        if seed_counts.max() == 0:
            return cut
        # keep components carrying at least 10 % of the largest seed overlap (a chair's legs and seat
        # may be separate components)
        keep = seed_counts >= max(1, 0.1 * seed_counts.max())
        keep[0] = False
        return keep[labels]


#: width of SAM's ViT patch embedding -> model type (how a checkpoint says which ViT it is)
SAM_TYPE_BY_WIDTH = {768: "vit_b", 1024: "vit_l", 1280: "vit_h"}
#: the official checkpoints (facebookresearch/segment-anything)
SAM_CHECKPOINTS = {"vit_b": "sam_vit_b_01ec64.pth", "vit_l": "sam_vit_l_0b3195.pth",
                   "vit_h": "sam_vit_h_4b8939.pth"}


def sam_type_of(state: dict) -> str | None:
    """``vit_b`` / ``vit_l`` / ``vit_h`` from a SAM state dict's patch embedding (None if unknown)."""
    w = state.get("image_encoder.patch_embed.proj.weight")
    return SAM_TYPE_BY_WIDTH.get(int(w.shape[0])) if w is not None and hasattr(w, "shape") else None


class SAMSegmenter(Segmenter):
    """Segment Anything with a local checkpoint; one image embedding per frame, all boxes of the frame
    decoded in one batch.

    Each box gets SAM's single-mask output (``multimask_output=False``): SAM's authors use it for box
    prompts, which are not ambiguous; the three-mask output is meant for single points.
    """

    name = "sam"
    #: boxes decoded per batch
    batch_boxes = 32

    def __init__(self, conf: SemanticsConfig):
        super().__init__(conf)
        from gasmap.semantics.detectors import (TORCH_EXTRAS_DOC, load_state_dict_file, load_weights,
                                                local_checkpoint, torch_device)
        try:
            import torch
            from segment_anything import SamPredictor, sam_model_registry
        except ImportError as exc:
            raise DependencyError(f"segmenter sam needs the segment_anything package ({exc}); it imports "
                                  f"torchvision, which does not install next to the project's torch: see "
                                  f"{TORCH_EXTRAS_DOC}, or use semantics.segmenter=depth_grabcut") from None
        model_type = "vit_h" if conf.sam_model_type == "default" else conf.sam_model_type
        if model_type not in SAM_CHECKPOINTS:
            raise ConfigError(f"semantics.sam_model_type: {conf.sam_model_type!r} is not one of "
                              f"{', '.join(SAM_CHECKPOINTS)}")
        path = local_checkpoint(conf.sam_checkpoint, "semantics.sam_checkpoint", "segmenter sam", "SAM checkpoint",
                                SAM_CHECKPOINTS[model_type])
        self.torch = torch
        device = torch_device(torch, conf.device)
        # segment_anything's own loader calls torch.load without map_location; load the tensors here
        # (weights_only, onto the CPU) and check the ViT size before building a model of the wrong one
        state = load_state_dict_file(torch, path, "semantics.sam_checkpoint")
        found = sam_type_of(state)
        if found is not None and found != model_type:
            raise ConfigError(f"{path}: this is a SAM {found} checkpoint but semantics.sam_model_type is "
                              f"{conf.sam_model_type} (set semantics.sam_model_type={found})")
        model = sam_model_registry[model_type](checkpoint=None)
        load_weights(model, state, path, "semantics.sam_checkpoint", f"SAM {model_type}")
        self.predictor = SamPredictor(model.eval().to(device))

    def segment(self, color, depth_m, detections, background=None):
        H, W = color.shape[:2]
        if not detections:
            return []
        torch = self.torch
        self.predictor.set_image(np.ascontiguousarray(color), image_format="RGB")  # one embedding per frame
        boxes = torch.as_tensor(np.stack([d.box_xyxy for d in detections]), dtype=torch.float32,
                                device=self.predictor.device)
        boxes = self.predictor.transform.apply_boxes_torch(boxes, (H, W))  # to SAM's 1024-px input frame
        out = []
        # in chunks: each box's logits are upsampled to 1024×1024 floats (4 MB) before the crop
        for i in range(0, len(boxes), self.batch_boxes):
            with torch.inference_mode():
                masks, _, _ = self.predictor.predict_torch(None, None, boxes=boxes[i:i + self.batch_boxes],
                                                           multimask_output=False)
            out += [np.asarray(m, dtype=bool) for m in masks[:, 0].cpu().numpy()]  # H×W at the input size
        return out


SEGMENTERS: dict[str, str] = {
    "depth_grabcut": "gasmap.semantics.segmenters:DepthGrabCutSegmenter",
    "sam": "gasmap.semantics.segmenters:SAMSegmenter",
    "box": "gasmap.semantics.segmenters:BoxSegmenter",
}


def get_segmenter(name: str, conf: SemanticsConfig) -> Segmenter:
    if name not in SEGMENTERS:
        raise ConfigError(f"semantics.segmenter: unknown segmenter {name!r} (known: {', '.join(SEGMENTERS)})")
    module, cls = SEGMENTERS[name].split(":")
    return getattr(importlib.import_module(module), cls)(conf)
