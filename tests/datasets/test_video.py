import pickle

import cv2
import numpy as np
import pytest

from gasmap.datasets import detect_layout, open_sequence
from gasmap.datasets.video import VideoSequence
from gasmap.errors import InputError


def frame_value(k: int) -> int:
    return (10 + 12 * k) % 240


def make_video(path, n=20, fps=10.0, size=(32, 24)):
    """MJPG AVI whose frame k is flat grey 10 + 12 k (lossy codec: compare within a few levels)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for k in range(n):
        writer.write(np.full((size[1], size[0], 3), frame_value(k), np.uint8))
    writer.release()
    return path


def test_video_stride_timestamps_and_access(tmp_path):
    path = make_video(tmp_path / "walk.avi")
    assert detect_layout(path) == "video"
    seq = open_sequence(path, stride=3)
    assert isinstance(seq, VideoSequence)
    assert len(seq) == 7                                   # source frames 0, 3, ..., 18
    assert [i.frame_id for i in seq.infos][:3] == ["000000", "000003", "000006"]
    assert seq.infos[2].timestamp == pytest.approx(0.6)   # frame 6 at 10 fps
    values = [int(f.color[12, 16, 0]) for f in seq]       # sequential iteration
    assert values == pytest.approx([frame_value(k) for k in range(0, 20, 3)], abs=3)
    # random access, backwards and forwards
    assert int(seq[5].color[0, 0, 1]) == pytest.approx(frame_value(15), abs=3)
    assert int(seq[1].color[0, 0, 1]) == pytest.approx(frame_value(3), abs=3)
    f = seq[0]
    assert f.color.shape == (24, 32, 3) and f.color.dtype == np.uint8 and f.depth_m is None
    assert seq.validate() != [] and seq.intrinsics is None   # warns: no intrinsics
    clone = pickle.loads(pickle.dumps(seq))
    assert int(clone[4].color[0, 0, 2]) == pytest.approx(frame_value(12), abs=3)


def test_video_intrinsics_sidecar_and_fps_override(tmp_path):
    path = make_video(tmp_path / "walk.avi", n=4)
    (tmp_path / "walk.intrinsics.txt").write_text("30 30 15.5 11.5\n")
    seq = VideoSequence(path, fps=2.0)
    assert seq.infos[3].timestamp == pytest.approx(1.5)
    K = seq.intrinsics
    assert (K.fx, K.cx, K.width, K.height) == (30.0, 15.5, 32, 24)


def test_video_bad_inputs(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match=r"broken.mp4: (cannot open video|no decodable frames)"):
        VideoSequence(bad)
    with pytest.raises(InputError, match="stride must be an integer"):
        VideoSequence(make_video(tmp_path / "ok.avi", n=2), stride=0)
    # truncated file: the header promises more frames than decode
    full = make_video(tmp_path / "long.avi", n=30).read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(full[: len(full) // 2])
    try:
        seq = VideoSequence(cut)
    except InputError:
        return                                             # refused at open: also a clear error
    with pytest.raises(InputError, match=r"cut.avi: the container reports \d+ frames but only \d+ decode"):
        seq.validate()
