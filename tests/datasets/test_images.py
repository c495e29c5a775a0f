import json

import numpy as np
import pytest
from PIL import Image

from gasmap.core.camera import Intrinsics
from gasmap.datasets import detect_layout, open_sequence
from gasmap.datasets._common import read_header
from gasmap.datasets.images import ImageFolderSequence
from gasmap.errors import InputError

from dsfix import color_image, write_color


def make_folder(root, names=("img10.png", "img2.png", "img1.png")):
    for i, n in enumerate(names):
        write_color(root / n, color_image(i))
    return root


def test_natural_sort_and_values(tmp_path):
    root = make_folder(tmp_path / "shots")
    assert detect_layout(root) == "images"
    seq = open_sequence(root)
    assert isinstance(seq, ImageFolderSequence)
    assert [i.frame_id for i in seq.infos] == ["img1", "img2", "img10"]
    np.testing.assert_array_equal(seq[2].color, color_image(0))     # img10.png was written first
    assert seq[1].timestamp == pytest.approx(1 / 30)
    assert not seq.has_depth and not seq.has_gt_poses and seq.intrinsics is None


@pytest.mark.parametrize("text", ["4 5 3.5 2.5\n", "4 0 3.5\n0 5 2.5\n0 0 1\n"])
def test_intrinsics_txt(tmp_path, text):
    root = make_folder(tmp_path / "a")
    (root / "intrinsics.txt").write_text(text)
    K = ImageFolderSequence(root).intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (4.0, 5.0, 3.5, 2.5, 8, 6)


def test_intrinsics_json_and_images_subfolder(tmp_path):
    root = tmp_path / "room"
    make_folder(root / "images")
    (root / "intrinsics.json").write_text(json.dumps({"fx": 7, "fy": 7, "cx": 4, "cy": 3, "width": 8, "height": 6}))
    assert detect_layout(root) == "images"
    seq = open_sequence(root)
    assert seq.image_folder == root / "images" and len(seq) == 3
    assert seq.intrinsics.K.tolist() == [[7, 0, 4], [0, 7, 3], [0, 0, 1]]
    assert seq[0].intrinsics == seq.intrinsics


def test_mixed_sizes_are_reported_not_resized(tmp_path):
    root = make_folder(tmp_path / "m", names=("a1.png", "a2.png"))
    write_color(root / "a3.png", color_image(5, w=4, h=4))
    (root / "intrinsics.txt").write_text("4 5 3.5 2.5\n")
    seq = ImageFolderSequence(root)
    warnings = seq.validate()
    assert any("mixed image sizes: 2 frames at 8x6, 1 at 4x4 (e.g. a3.png)" in w for w in warnings)
    assert seq[2].color.shape == (4, 4, 3) and seq[2].intrinsics is None
    assert seq[0].intrinsics is not None


def test_images_of_one_aspect_ratio_are_resampled_to_the_most_common_size(tmp_path):
    """A thumbnail (4x3) among 8x6 images of one camera: resampled to 8x6, and the intrinsics, given for
    the first image's size (the thumbnail's), rescaled to it; a portrait image (6x8) keeps its size and
    gets no intrinsics."""
    root = tmp_path / "t"
    write_color(root / "a1.png", color_image(1, w=4, h=3))
    for k in (2, 3):
        write_color(root / f"a{k}.png", color_image(k))
    write_color(root / "a4.png", color_image(4, w=6, h=8))
    (root / "intrinsics.txt").write_text("4 4 1.5 1\n")       # for 4x3
    seq = ImageFolderSequence(root)
    assert seq.output_size() == (8, 6) and seq.image_size() == (8, 6)
    frame = seq[0]
    assert frame.color.shape == (6, 8, 3)
    assert frame.intrinsics == seq[1].intrinsics == Intrinsics(8, 8, 3.5, 2.5, 8, 6)   # pixel-centre aware
    assert seq[3].color.shape == (8, 6, 3) and seq[3].intrinsics is None
    warnings = seq.validate()
    assert any("2 frames at 8x6" in w and "resampled to it" in w for w in warnings)
    kept = ImageFolderSequence(root, resize="none")
    assert kept[0].color.shape == (3, 4, 3) and kept[0].intrinsics == Intrinsics(4, 4, 1.5, 1, 4, 3)
    assert kept[1].intrinsics is None
    with pytest.raises(InputError, match="resize must be 'aspect' or 'none'"):
        ImageFolderSequence(root, resize="yes")


def test_exif_orientation_header_matches_decode(tmp_path):
    path = tmp_path / "r" / "rot.jpg"
    path.parent.mkdir()
    exif = Image.Exif()
    exif[0x0112] = 6                                   # rotate 90° CW on display
    Image.fromarray(color_image(0, w=8, h=6)).save(path, exif=exif)
    hdr = read_header(path)
    frame = ImageFolderSequence(path.parent)[0]
    assert (hdr.width, hdr.height) == (6, 8) == (frame.color.shape[1], frame.color.shape[0])


def test_images_bad_inputs(tmp_path):
    root = make_folder(tmp_path / "b")
    (root / "intrinsics.txt").write_text("4 5 3.5\n")
    with pytest.raises(InputError, match=r"intrinsics.txt:1: expected 'fx fy cx cy' or a 3x3 matrix"):
        ImageFolderSequence(root)
    (root / "intrinsics.txt").write_text("-4 5 3.5 2.5\n")
    with pytest.raises(InputError, match=r"intrinsics.txt: focal lengths must be positive"):
        ImageFolderSequence(root)
    (root / "intrinsics.txt").unlink()
    (root / "intrinsics.json").write_text('{"fx": 1, "fy": 1}')
    with pytest.raises(InputError, match=r"intrinsics.json: missing key\(s\) cx, cy"):
        ImageFolderSequence(root)
    (root / "intrinsics.json").unlink()
    (root / "img2.png").write_bytes(b"not a png at all")
    with pytest.raises(InputError, match=r"img2.png: cannot read image header"):
        ImageFolderSequence(root).validate()


def test_vggt_room_real(shared_data):
    root = shared_data / "vggt_examples_room"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    for path in (root, root / "images"):
        assert detect_layout(path) == "images"
        seq = open_sequence(path)
        assert len(seq) == 8
        assert [i.frame_id for i in seq.infos] == [f"no_overlap_{k}" for k in range(1, 9)]
    warnings = seq.validate()
    assert any("mixed image sizes: 7 frames at 1280x960, 1 at 512x384 (e.g. no_overlap_1.png)" in w
               for w in warnings)
    # the thumbnail has the others' aspect ratio: resampled to their size, unless resize=none
    assert seq[0].color.shape == (960, 1280, 3) and seq[1].color.shape == (960, 1280, 3)
    assert any("resampled to it" in w for w in warnings)
    assert open_sequence(root, resize="none")[0].color.shape == (384, 512, 3)


@pytest.mark.parametrize("ext", ["png", "webp"])
def test_exif_orientation_png_webp(tmp_path, ext):
    path = tmp_path / f"rot.{ext}"
    exif = Image.Exif()
    exif[0x0112] = 8
    Image.fromarray(color_image(0, w=8, h=6)).save(path, exif=exif, **({"lossless": True} if ext == "webp" else {}))
    frame = ImageFolderSequence(tmp_path)[0]
    hdr = read_header(path)
    assert (hdr.width, hdr.height) == (6, 8) == (frame.color.shape[1], frame.color.shape[0])


def test_override_for_another_size_is_reported(tmp_path):
    root = make_folder(tmp_path / "o")
    seq = ImageFolderSequence(root, intrinsics=Intrinsics(10, 10, 5, 5, 20, 12))
    assert any("intrinsics are for 20x12 but no image has that size" in w for w in seq.validate())
    assert seq[0].intrinsics is None
    seq = ImageFolderSequence(root, intrinsics=Intrinsics(4, 4, 3.5, 2.5, 8, 6))
    assert seq[0].intrinsics == Intrinsics(4, 4, 3.5, 2.5, 8, 6) and seq.validate() == []
