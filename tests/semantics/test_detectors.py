"""Detectors: the COCO label map, ssd_coco on a real SUN3D frame, oracle boxes from masks, filters
and malformed input (frcnn and sam: test_torch_backends.py)."""

import numpy as np
import pytest

from gasmap.errors import ConfigError, InputError
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.detectors import (Detection, Detector, SSDCocoDetector, box_iou, covered_fraction,
                                        cut_by_inner_border, detections_from_masks, get_detector, grid_starts,
                                        merge_tiled, nms, resolve_detector_name, tile_grid)
from gasmap.semantics.labels import COCO_LABELS, canonical, class_name, coco_id, keep_class


def test_label_map_and_synonyms():
    assert len(COCO_LABELS) == 80 and max(COCO_LABELS) == 90
    assert class_name(62) == "chair" and class_name(63) == "sofa" and class_name(72) == "tv"
    assert class_name(67) == "dining table" and class_name(12) == "class_12"
    assert canonical("Couch") == "sofa" and coco_id("couch") == 63 and coco_id("sofa") == 63
    assert coco_id("unicorn") == 0
    assert keep_class("couch", ("sofa",)) and not keep_class("person", ("chair",)) and keep_class("x", ())


class FixedDetector(Detector):
    name = "fixed"

    def __init__(self, conf, dets):
        super().__init__(conf)
        self.dets = dets

    def _detect(self, color, frame_index):
        return [Detection(np.array(d[0], float), class_name(d[1]), d[1], d[2]) for d in self.dets]


def test_shared_filters():
    img = np.zeros((100, 200, 3), np.uint8)
    det = FixedDetector(SemanticsConfig(), [
        ((10, 10, 60, 60), 62, 0.9),     # kept
        ((10, 10, 60, 60), 62, 0.49),    # below min_score 0.5
        ((10, 10, 60, 60), 1, 0.99),     # person: not an indoor class
        ((10, 10, 20, 60), 62, 0.9),     # 10 px wide < min_box_px 16
        ((150, 50, 260, 140), 63, 0.7),  # clipped to the image, kept
    ])
    out = det.detect(img)
    assert [(d.class_name, round(d.score, 2)) for d in out] == [("chair", 0.9), ("sofa", 0.7)]
    np.testing.assert_array_equal(out[1].box_xyxy, [150, 50, 200, 100])
    with pytest.raises(InputError, match="uint8 RGB"):
        det.detect(np.zeros((100, 200), np.uint8))
    with pytest.raises(InputError):
        det.detect(np.zeros((100, 200, 3), np.float32))


def test_nms_and_tiles():
    a = Detection(np.array([0, 0, 10, 10.0]), "chair", 62, 0.9)
    b = Detection(np.array([1, 1, 11, 11.0]), "chair", 62, 0.8)
    c = Detection(np.array([1, 1, 11, 11.0]), "sofa", 63, 0.8)
    assert box_iou(a.box_xyxy, b.box_xyxy) == pytest.approx(81 / 119)
    assert nms([b, a, c], 0.5) == [a, c]
    tiles = tile_grid(640, 480, 2, 2)
    assert tiles == [(0, 0, 427, 320), (213, 0, 640, 320), (0, 160, 427, 480), (213, 160, 640, 480)]


def test_tile_geometry():
    # 3 tiles over 640 px sharing a quarter: size 640 / (3 - 2 * 0.25) = 256, stride 192
    assert grid_starts(640, 3, 0.25) == [(0, 256), (192, 448), (384, 640)]
    assert grid_starts(480, 1, 0.5) == [(0, 480)]
    assert grid_starts(100, 2, 0.0) == [(0, 50), (50, 100)]
    tiles = tile_grid(640, 480, 3, 2, 0.25)   # rows: size 480 / 1.75 = 274.3, stride 205.7
    assert tiles[:3] == [(0, 0, 256, 274), (192, 0, 448, 274), (384, 0, 640, 274)]
    assert tiles[3:] == [(0, 206, 256, 480), (192, 206, 448, 480), (384, 206, 640, 480)]
    # every pixel lies in some tile
    seen = np.zeros((480, 640), bool)
    for x0, y0, x1, y1 in tile_grid(640, 480, 4, 3, 0.5):
        seen[y0:y1, x0:x1] = True
    assert seen.all()
    # cut: near a side of the tile that lies inside the image; the image's own border does not cut
    tile = (213, 160, 640, 480)
    assert cut_by_inner_border(np.array([214.0, 300, 300, 400]), tile, 640, 480, 3)       # left side
    assert cut_by_inner_border(np.array([300.0, 161, 400, 300]), tile, 640, 480, 3)       # top side
    assert not cut_by_inner_border(np.array([300.0, 200, 640, 480]), tile, 640, 480, 3)   # image border
    assert not cut_by_inner_border(np.array([220.0, 170, 400, 300]), tile, 640, 480, 3)
    assert covered_fraction(np.array([0.0, 0, 10, 10]), np.array([5.0, 0, 20, 20])) == pytest.approx(0.5)
    assert covered_fraction(np.array([0.0, 0, 0, 10]), np.array([0.0, 0, 20, 20])) == 0.0


def test_merge_tiled_cut_boxes_sizes_and_nms():
    W, H = 640, 480

    def d(box, cid=62, score=0.8):
        return Detection(np.array(box, float), class_name(cid), cid, score)
    whole = d([100, 100, 200, 300], score=0.9)          # the whole image's chair
    half = d([100, 100, 200, 160], score=0.95)          # a tile's top half of it, cut: covered -> dropped
    lone_cut = d([400, 50, 450, 100], score=0.7)        # cut, nothing covers it -> kept
    cut_sofa = d([110, 110, 190, 150], cid=63)          # cut, but no uncut sofa covers it -> kept
    small = d([300, 20, 340, 90], score=0.6)            # a far chair only a tile sees -> kept
    big = d([200, 0, 500, 300], cid=82, score=0.85)     # a tile's 300 px 'refrigerator' (> 0.3 of 640) -> dropped
    dup = d([302, 22, 342, 92], score=0.55)             # the same far chair from the next tile -> NMS
    out = merge_tiled([whole, half, lone_cut, cut_sofa, small, big, dup],
                      cut=[False, True, True, True, False, False, False],
                      from_tile=[False, True, True, True, True, True, True], width=W, height=H,
                      nms_iou=0.5, cover=0.5, max_box=0.3)
    assert out == [whole, cut_sofa, lone_cut, small]
    # the size limit is for tile boxes only: the whole image's large boxes stay
    big_whole = d([200, 0, 500, 300], cid=82, score=0.85)
    assert merge_tiled([big_whole], [False], [False], W, H, 0.5, 0.5, 0.3) == [big_whole]


class ScriptedSSD(SSDCocoDetector):
    """The ssd_coco tiling with a scripted network: ``rows[view]`` are its raw output rows."""

    def __init__(self, conf, rows):
        Detector.__init__(self, conf)
        self.rows, self.calls = rows, []

    def _forward(self, rgb):
        self.calls.append(rgb.shape[:2])
        return np.array(self.rows.get(len(self.calls) - 1, np.zeros((0, 7))), float).reshape(-1, 7)


def test_ssd_tiles_map_boxes_to_full_image_pixels():
    conf = SemanticsConfig(ssd_tiles=((2, 2),), ssd_tile_overlap=0.5)
    # view 4 is the bottom-right tile (213, 160, 640, 480), 427 x 320: normalised box -> full image
    rows = {0: [[0, 62, 0.9, 0.1, 0.1, 0.3, 0.5]],                     # whole image: 64..192 x 48..240
            4: [[0, 62, 0.8, 0.5, 0.25, 0.6, 0.5]]}                    # tile: 426.5..469.2 x 240..320
    det = ScriptedSSD(conf, rows)
    out = det.detect(np.zeros((480, 640, 3), np.uint8))
    assert det.calls == [(480, 640), (320, 427), (320, 427), (320, 427), (320, 427)]
    assert [d.score for d in out] == [0.9, 0.8]
    np.testing.assert_allclose(out[0].box_xyxy, [64, 48, 192, 240])
    np.testing.assert_allclose(out[1].box_xyxy, [213 + 0.5 * 427, 160 + 0.25 * 320, 213 + 0.6 * 427, 320])
    # whole image only: one forward
    det = ScriptedSSD(SemanticsConfig(ssd_tiles=()), rows)
    assert len(det.detect(np.zeros((480, 640, 3), np.uint8))) == 1 and len(det.calls) == 1
    with pytest.raises(ValueError, match="columns, rows"):
        SemanticsConfig(ssd_tiles=((1, 1),))


def test_detections_from_masks():
    inst = np.zeros((40, 60), np.int32)
    cls = np.zeros((40, 60), np.int32)
    inst[5:15, 10:30], cls[5:15, 10:30] = 3, 62
    inst[20:35, 40:58], cls[20:35, 40:58] = 7, 63
    cls[20, 40] = 62  # one mislabelled pixel: the majority wins
    dets = detections_from_masks(inst, cls)
    by = {d.class_name: d for d in dets}
    np.testing.assert_array_equal(by["chair"].box_xyxy, [10, 5, 30, 15])
    np.testing.assert_array_equal(by["sofa"].box_xyxy, [40, 20, 58, 35])
    assert by["sofa"].coco_id == 63 and by["sofa"].mask.sum() == 15 * 18 and by["chair"].score == 1.0
    assert detections_from_masks(np.zeros((4, 4)), np.zeros((4, 4))) == []


def test_registry_and_auto():
    assert resolve_detector_name("auto", None) == "ssd_coco"

    class Masked:
        has_masks = True
    assert resolve_detector_name("auto", Masked()) == "gt"
    with pytest.raises(ConfigError, match="unknown detector"):
        resolve_detector_name("yolo")
    with pytest.raises(ConfigError):
        get_detector("gt", SemanticsConfig())


def test_ssd_finds_the_chair_in_a_real_sun3d_frame(sun3d_fragment, ssd_model):
    import cv2
    bgr = cv2.imread(str(sun3d_fragment / "frame-003160.color.png"))
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    dets = get_detector("ssd_coco", SemanticsConfig(ssd_tiles=())).detect(rgb)
    chairs = [d for d in dets if d.class_name == "chair"]
    # the office chair in the left foreground (pixels ~85..240 × 127..364), score ~0.98
    assert chairs and chairs[0].score >= 0.9
    x0, y0, x1, y1 = chairs[0].box_xyxy
    assert 60 < x0 < 110 and 215 < x1 < 265 and 100 < y0 < 150 and 340 < y1 < 390
    assert all(d.score >= 0.5 for d in dets)


def test_ssd_tiled_on_a_real_sun3d_frame(sun3d_fragment, ssd_model):
    """Tiled ssd_coco on frame 3160: still the one office chair, as the whole image finds it; the
    cubicle panel that 2×2 tiles call a 0.7-0.8 'refrigerator' (too large for a tile box) is dropped."""
    import cv2
    bgr = cv2.imread(str(sun3d_fragment / "frame-003160.color.png"))
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    det = get_detector("ssd_coco", SemanticsConfig(ssd_tiles=((2, 2),)))
    dets = det.detect(rgb)
    assert [d.class_name for d in dets] == ["chair"]
    x0, y0, x1, y1 = dets[0].box_xyxy
    assert 60 < x0 < 110 and 215 < x1 < 265 and 100 < y0 < 150 and 340 < y1 < 390
    # without the size limit the panel comes through
    loose = get_detector("ssd_coco", SemanticsConfig(ssd_tiles=((2, 2),), ssd_tile_max_box=1.0)).detect(rgb)
    assert "refrigerator" in [d.class_name for d in loose]
