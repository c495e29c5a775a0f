"""A sequence without intrinsics (plain image folder, video): the geometry stage self-calibrates on its
first keyframes and reports the camera; the baseline takes that camera.

Measured on the 17 TUM fr3 frames of ../shared/data as a plain image folder (true fx 535.4, fy 539.2):
pycolmap's self-calibration (SIMPLE_PINHOLE) on the 17 keyframes gives 530.2 px; mono_mvs's own estimate
on its first window gave 704 px, and the trajectory then differed from the one with the true camera by
5.8 % of its extent (0.26 % with the self-calibrated camera).
"""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from gasmap.datasets import open_sequence
from gasmap.errors import InputError
from gasmap.geometry.config import ColmapConfig
from gasmap.geometry.stage import self_calibrate_keyframes
from gasmap.report.config import BaselineConfig
from gasmap.scenes import SceneSpec, may_lack_intrinsics

TUM_FX = 535.4
CONF = ColmapConfig(num_threads=2)


@pytest.fixture(scope="module")
def tum_rgb(shared_data):
    path = shared_data / "tum_fr3_long_office_household_superglue" / "rgb"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return path


def test_an_uncalibrated_image_folder_is_self_calibrated_on_its_keyframes(tum_rgb):
    seq = open_sequence(tum_rgb, "images")
    assert seq.intrinsics is None
    K, source = self_calibrate_keyframes(seq, seq.infos, CONF)
    assert abs(K[0, 0] - TUM_FX) / TUM_FX < 0.03 and K[0, 0] == K[1, 1]    # measured 530.2 px
    assert "pycolmap" in source and "17 keyframes" in source


def test_video_frames_are_self_calibrated_from_their_decoded_images(tum_rgb, tmp_path):
    video = tmp_path / "tum.avi"
    images = sorted(tum_rgb.glob("*.png"))
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 1.0, (640, 480))
    for p in images:
        writer.write(cv2.imread(str(p)))
    writer.release()
    seq = open_sequence(video, "video")
    assert seq.intrinsics is None and seq.infos[0].color_path is None
    K, source = self_calibrate_keyframes(seq, seq.infos, CONF)
    assert K is not None and abs(K[0, 0] - TUM_FX) / TUM_FX < 0.05, source


def test_keyframes_of_different_sizes_are_left_to_the_predictor(tmp_path, caplog):
    rng = np.random.default_rng(0)
    # landscape and portrait (the image folder resamples only images of one aspect ratio to one size)
    for i, size in enumerate([(240, 320)] * 3 + [(320, 240)] * 3):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), (rng.random((*size, 3)) * 255).astype(np.uint8))
    seq = open_sequence(tmp_path, "images")
    assert self_calibrate_keyframes(seq, seq.infos, CONF) == (None, "")
    assert "differ in size" in caplog.text


def test_which_scenes_may_need_the_geometry_stages_camera(tmp_path, sun3d_fragment):
    (tmp_path / "000.png").write_bytes(b"")
    assert may_lack_intrinsics(SceneSpec("a", str(tmp_path), "auto", "mono"))
    assert may_lack_intrinsics(SceneSpec("a", str(tmp_path), "image_folder", "mono"))
    assert not may_lack_intrinsics(SceneSpec("a", str(tmp_path), "images", "mono",
                                             (500.0, 500.0, 320.0, 240.0, 640, 480)))
    assert not may_lack_intrinsics(SceneSpec("a", str(sun3d_fragment), "auto", "mono"))
    assert not may_lack_intrinsics(SceneSpec("a", str(tmp_path / "missing"), "auto", "mono"))


def test_the_baseline_takes_the_geometry_stages_camera_where_the_sequence_has_none(tum_rgb, tmp_path):
    from gasmap.baselines.stage import run
    from gasmap.io import read_json, write_json
    from gasmap.subsample import run as subsample
    from gasmap.subsample_config import SubsampleConfig

    folder = tmp_path / "rgb"
    folder.mkdir()
    for p in sorted(tum_rgb.glob("*.png"))[:6]:
        shutil.copy(p, folder)
    spec = SceneSpec("tum", str(folder), "images", "mono")
    frames = subsample(spec.open(), tmp_path / "frames.csv", SubsampleConfig(stride=1))
    with pytest.raises(InputError, match="no camera intrinsics.*--geometry"):
        run(spec, frames, tmp_path / "none", BaselineConfig())
    geometry = tmp_path / "geometry_metrics.json"
    write_json(geometry, {"intrinsics": {"source": "none"}})
    with pytest.raises(InputError, match="the geometry stage reports none"):
        run(spec, frames, tmp_path / "none", BaselineConfig(), geometry)
    write_json(geometry, {"intrinsics": {"fx": 530.6, "fy": 530.6, "cx": 320.0, "cy": 240.0, "width": 1280,
                                         "height": 960, "source": "self-calibrated by pycolmap"}})
    out = run(spec, frames, tmp_path / "baseline", BaselineConfig(), geometry)
    m = read_json(out / "metrics.json")
    assert m["intrinsics_source"] == "geometry stage: self-calibrated by pycolmap"
    assert m["intrinsics"]["fx"] == pytest.approx(265.3)      # scaled from 1280×960 to the 640×480 frames
    assert m["num_keyframes"] == 6


def test_the_geometry_stage_maps_an_uncalibrated_folder_with_the_self_calibrated_camera(tum_rgb, tmp_path):
    from gasmap.geometry.config import GeometryConfig
    from gasmap.geometry.stage import run
    from gasmap.io import list_keyframes, read_json, read_keyframe
    from gasmap.subsample import write_frames_csv

    spec = SceneSpec("tum", str(tum_rgb), "images", "mono")
    seq = spec.open()
    frames = write_frames_csv(tmp_path / "frames.csv", seq.infos[:12])
    out = run(spec, frames, tmp_path / "geometry", GeometryConfig(loop_closure=False))
    m = read_json(out / "metrics.json")
    intr = m["intrinsics"]
    assert intr["source"] == "self-calibrated by pycolmap on the first 12 keyframes"
    assert abs(intr["fx"] - TUM_FX) / TUM_FX < 0.03 and (intr["width"], intr["height"]) == (640, 480)
    assert m["seconds"]["self_calibration"] > 0
    kf = read_keyframe(list_keyframes(out / "keyframes")[0])
    assert kf.K[0, 0] == pytest.approx(intr["fx"])       # the map was built with that camera
    assert m["keyframes"] >= 10 and m["segments"] == 1


def test_self_calibration_gives_the_same_camera_every_run(tum_rgb):
    """pycolmap's multi-threaded mapper does not: 524-569 px on the same SUN3D keyframes."""
    from gasmap.geometry import colmap
    paths = sorted(tum_rgb.glob("*.png"))[::2]
    first = colmap.self_calibrate(paths, conf=ColmapConfig(num_threads=-1))
    assert np.array_equal(colmap.self_calibrate(paths, conf=ColmapConfig(num_threads=-1)), first)
