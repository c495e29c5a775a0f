"""Segmenters on rendered frames: the box, depth-seeded GrabCut against the true masks, occlusion."""

import numpy as np
import pytest

from gasmap.errors import ConfigError
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.detectors import Detection, detections_from_masks
from gasmap.semantics.floor import Floor
from gasmap.semantics.segmenters import depth_band, dominant_depth, get_segmenter

from sem_fixtures import K, ROOM, Box, look_at, render


def iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def test_depth_band_by_hand():
    d = np.full((40, 40), 4.0, np.float32)      # wall at 4 m in the corners
    d[8:32, 8:32] = np.linspace(1.8, 2.2, 24)[None, :]  # an object seen obliquely, 1.8 .. 2.2 m
    mode, lo, hi = depth_band(d)
    assert 1.8 <= mode <= 2.2 and lo <= 1.81 and 2.2 <= hi < 2.5
    assert dominant_depth(np.zeros((5, 5))) is None


def test_box_segmenter_fills_the_box():
    img = np.zeros((30, 40, 3), np.uint8)
    m = get_segmenter("box", SemanticsConfig()).segment(img, None, [Detection(np.array([5.2, 3, 20, 10.5]),
                                                                              "chair", 62, 1.0)])[0]
    assert m.sum() == (20 - 5) * (11 - 3) and m[3, 5] and not m[2, 5]


def test_depth_grabcut_matches_true_masks_and_handles_occlusion():
    Twc = look_at((3.2 * np.cos(0.5), 3.2 * np.sin(0.5), 1.5), (0, -0.2, 0.4))
    color, depth, inst, cls = render(ROOM, Twc)
    dets = detections_from_masks(inst, cls)
    assert len(dets) == 4
    floor = (depth > 0) & (inst == 0)
    seg = get_segmenter("depth_grabcut", SemanticsConfig())
    masks = seg.segment(color, depth, dets, floor)
    box_masks = get_segmenter("box", SemanticsConfig()).segment(color, depth, dets)
    ious = []
    for det, m, bm in zip(dets, masks, box_masks):
        # a 2 px ring along each occluder's silhouette deliberately goes to the occluder (at 240×180
        # that ring is a good part of a small, occluded object)
        ious.append(iou(m, det.mask))
        assert ious[-1] > 0.7, det.class_name
        assert ious[-1] > iou(bm, det.mask)
    assert np.mean(ious) > 0.78, ious
    # no pixel goes to two objects
    assert (np.sum(masks, axis=0) <= 1).all()


def test_no_depth_in_box_gives_colour_only_mask():
    img = np.full((60, 80, 3), 30, np.uint8)
    img[20:40, 30:50] = (200, 40, 40)
    m = get_segmenter("depth_grabcut", SemanticsConfig()).segment(
        img, np.zeros((60, 80), np.float32), [Detection(np.array([25, 15, 55, 45.0]), "chair", 62, 0.9)])[0]
    assert m[30, 40] and not m[16, 26]


def test_unknown_segmenter():
    with pytest.raises(ConfigError, match="unknown segmenter"):
        get_segmenter("magic", SemanticsConfig())


def test_grow_along_depth_adds_continuous_parts_only():
    seg = get_segmenter("depth_grabcut", SemanticsConfig())
    depth = np.full((40, 40), 3.4, np.float32)             # a wall 0.2 m behind the object
    depth[5:20, 5:35] = 3.2                                  # a screen (GrabCut's mask)
    depth[20:38, 18:22] = 3.245                              # its pole, 4.5 cm behind the screen
    fg = np.zeros((40, 40), bool)
    fg[5:20, 5:35] = True
    seed = depth < 3.45                                      # the depth band holds the wall too
    out = seg._grow_along_depth(fg, seed, depth)
    pole = np.zeros_like(fg)
    pole[20:38, 18:22] = True
    inner = np.zeros_like(fg)
    inner[20:37, 19:21] = True                               # its pixels not next to the wall
    # the pole continues the screen in depth; its pixels along the step to the wall stay out, as the wall
    assert out[fg].all() and out[inner].all()
    assert not (out & ~fg & ~pole).any()                     # the wall is 20 cm behind
    assert not get_segmenter("depth_grabcut", SemanticsConfig(grabcut_grow_step_m=0.03))._grow_along_depth(
        fg, seed, depth)[pole].any()                         # a smaller step keeps the pole out


def test_depth_grabcut_keeps_a_tv_stand():
    # a TV as the synthetic scenes build it: a grey 3 cm base on the floor, a 7 cm pole, a dark screen
    tv = [Box(5, 72, "tv", (0.0, 0.0, 0.015), (0.45, 0.3, 0.03), 0.0, (78, 78, 82)),
          Box(5, 72, "tv", (0.0, 0.0, 0.43), (0.07, 0.05, 0.8), 0.0, (90, 90, 95)),
          Box(5, 72, "tv", (0.0, 0.045, 1.1), (1.0, 0.05, 0.58), 0.0, (40, 40, 45))]
    Twc = look_at((0.3, 2.2, 1.4), (0.0, 0.0, 0.6))
    color, depth, inst, cls = render(tv, Twc)
    dets = detections_from_masks(inst, cls)
    assert len(dets) == 1
    from gasmap.core.camera import backproject
    from gasmap.core.transforms import transform_points
    pts, idx = backproject(depth, K)
    z = np.zeros(depth.size)
    z[idx] = transform_points(Twc, pts.astype(np.float64))[:, 2]
    z = z.reshape(depth.shape)
    floor = Floor(np.array([0, 0, 1.0]), 0.0, 1.0, 0.0)
    bg = floor.pixel_mask(depth, K, Twc, floor.tolerance(0.04, 3.0, 0.01))
    stand = dets[0].mask & (z < 0.8) & ~bg
    assert (dets[0].mask & (z < 0.04) & ~bg).sum() > 20      # the base's top is not floor at 1 cm
    m = get_segmenter("depth_grabcut", SemanticsConfig()).segment(color, depth, dets, bg)[0]
    assert (m & stand).sum() > 0.6 * stand.sum()
    assert iou(m, dets[0].mask & ~bg) > 0.8
