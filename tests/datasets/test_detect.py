import numpy as np
import pytest

from gasmap.datasets import detect_layout, open_sequence
from gasmap.errors import InputError

from dsfix import color_image, write_color, write_u16


def test_detect_rules(tmp_path):
    # replica: many depth images before any frame in directory order must not matter
    r = tmp_path / "replica" / "results"
    for i in range(60):
        write_u16(r / f"depth{i:06d}.png", np.zeros((2, 2)))
    write_color(r / "frame000000.jpg", color_image(0))
    assert detect_layout(tmp_path / "replica") == "replica"
    # scannet needs color/ plus one of pose/, depth/, intrinsic/
    s = tmp_path / "scannet"
    write_color(s / "color" / "0.jpg", color_image(0))
    (s / "intrinsic").mkdir()
    assert detect_layout(s) == "scannet"
    # TUM: rgb/ of timestamp names; a non-timestamp rgb/ folder is not TUM
    write_color(tmp_path / "t" / "rgb" / "12.5.png", color_image(0))
    assert detect_layout(tmp_path / "t") == "tum"
    write_color(tmp_path / "u" / "rgb" / "left.png", color_image(0))
    with pytest.raises(InputError, match="no known dataset layout"):
        detect_layout(tmp_path / "u")


def test_detect_files(tmp_path):
    img = write_color(tmp_path / "one.png", color_image(0))
    with pytest.raises(InputError, match="one.png: a single image is not a sequence"):
        detect_layout(img)
    other = tmp_path / "x.bag"
    other.write_bytes(b"")
    with pytest.raises(InputError, match=r"x.bag: unrecognised file type '.bag'.*--layout"):
        detect_layout(other)
    (tmp_path / "clip.MP4").write_bytes(b"")
    assert detect_layout(tmp_path / "clip.MP4") == "video"
    folder = tmp_path / "vid"
    folder.mkdir()
    (folder / "walk.mov").write_bytes(b"")
    with pytest.raises(InputError, match=r"vid: folder holds a video \(walk.mov\).*pass the video file"):
        detect_layout(folder)
    hidden = tmp_path / "hidden"
    hidden.mkdir()
    (hidden / ".DS_Store").write_bytes(b"")
    with pytest.raises(InputError, match="hidden: folder is empty"):
        detect_layout(hidden)


def test_open_sequence_forced_alias(tmp_path):
    root = tmp_path / "seq"
    write_color(root / "frame-000001.color.png", color_image(0))
    assert open_sequence(root, "7scenes").layout == "sun3d"
    assert open_sequence(root, "images").layout == "images"     # any image folder can be forced to images


def test_detect_real_data(shared_data):
    expect = {"sun3d_3dmatch_fusion_demo/fragment-1-rgbd-frames": "sun3d",
              "sun3d_3dmatch_fusion_demo/fragment-2-rgbd-frames": "sun3d",
              "tum_fr3_long_office_household_superglue": "tum",
              "vggt_examples_room": "images", "vggt_examples_room/images": "images"}
    for rel, layout in expect.items():
        if (shared_data / rel).exists():
            assert detect_layout(shared_data / rel) == layout, rel
