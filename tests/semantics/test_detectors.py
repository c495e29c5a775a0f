"""Detectors: the COCO label map, ssd_coco on a real SUN3D frame, oracle boxes from masks, filters
and malformed input (frcnn and sam: test_torch_backends.py)."""

import numpy as np
import pytest

from gasmap.errors import ConfigError, InputError
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.detectors import (Detection, Detector, box_iou, detections_from_masks, get_detector,
                                        nms, resolve_detector_name, ssd_model_files, tile_grid)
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
    tiles = tile_grid(640, 480, 2)
    assert tiles == [(0, 0, 427, 320), (213, 0, 640, 320), (0, 160, 427, 480), (213, 160, 640, 480)]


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


def test_ssd_finds_the_chair_in_a_real_sun3d_frame(sun3d_fragment):
    import cv2
    bgr = cv2.imread(str(sun3d_fragment / "frame-003160.color.png"))
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    ssd_model_files()
    dets = get_detector("ssd_coco", SemanticsConfig(ssd_tiles=0)).detect(rgb)
    chairs = [d for d in dets if d.class_name == "chair"]
    # the office chair in the left foreground (pixels ~85..240 × 127..364), score ~0.98
    assert chairs and chairs[0].score >= 0.9
    x0, y0, x1, y1 = chairs[0].box_xyxy
    assert 60 < x0 < 110 and 215 < x1 < 265 and 100 < y0 < 150 and 340 < y1 < 390
    assert all(d.score >= 0.5 for d in dets)
