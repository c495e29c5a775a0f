"""A video file (mp4, avi, mov, mkv, ...) read with ``cv2.VideoCapture`` (FFmpeg backend): monocular.

Options: ``stride`` (keep every Nth source frame, default 1) and ``fps`` (override the container's frame
rate; default: the container's, or 30 with a warning when it reports none).  Frame ``i`` of the sequence
is source frame ``i · stride``; ``frame_id`` is the source frame number and ``timestamp = source frame /
fps``.  Intrinsics: the override, or ``<stem>.intrinsics.txt`` / ``<stem>.intrinsics.json`` beside the
video (formats as for image folders).

Access is lazy: one decoder stays open; asking for the next frames (sequential iteration, any stride)
decodes forward with ``grab`` and never seeks; a jump backwards or far ahead seeks with
``CAP_PROP_POS_FRAMES`` (frame-exact, but far slower than sequential reads: iterate
when you can).  The frame count comes from the container header at open time (cheap, but some
containers over-report it); :meth:`validate` decodes the whole stream and fails if fewer frames decode.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import tempfile
from pathlib import Path

from gasmap.core.camera import Intrinsics
from gasmap.datasets._common import (VIDEO_EXTS, IndexedSequence, make_info, read_intrinsics_json,
                                     read_intrinsics_txt)
from gasmap.datasets.base import Frame, FrameInfo
from gasmap.errors import InputError
from gasmap.progress import progress

#: a forward jump up to this many frames is decoded through instead of seeking
_MAX_GRAB = 64
log = logging.getLogger(__name__)


@contextlib.contextmanager
def _ffmpeg_messages():
    """Catch what FFmpeg writes straight to file descriptor 2 ("moov atom not found", ...) and log it at
    DEBUG, so that a bad video gives one error line, not a page of decoder noise."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode(errors="replace").strip()
            if text:
                log.debug("ffmpeg: %s", text)


class VideoSequence(IndexedSequence):
    """Video file.  Options: ``stride`` (default 1), ``fps`` (default: from the container)."""

    layout = "video"

    def __init__(self, root: Path, intrinsics: Intrinsics | None = None, stride: int = 1,
                 fps: float | None = None):
        super().__init__(root, intrinsics)
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise InputError(f"stride must be an integer >= 1, got {stride!r}", self.root)
        if fps is not None and not fps > 0:
            raise InputError(f"fps must be positive, got {fps}", self.root)
        if not self.root.is_file():
            raise InputError("video file not found", self.root, fix="check the path")
        if self.root.suffix.lower() not in VIDEO_EXTS:
            raise InputError(f"not a video file extension ({', '.join(VIDEO_EXTS)})", self.root)
        self.stride = stride
        self._cap = None
        self._next = 0
        with _ffmpeg_messages():
            self._index(fps)
        self._load_intrinsics_file()

    def _index(self, fps: float | None) -> None:
        import cv2
        cap = self._open()
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        container_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if n <= 0:  # no count in the header: count by decoding
            n = 0
            while cap.grab():
                n += 1
            self._close()
        if n <= 0 or width <= 0 or height <= 0:
            raise InputError("no decodable frames", self.root, fix="re-encode the video (e.g. ffmpeg -i IN -c:v libx264 OUT.mp4)")
        if fps is None:
            if not (math.isfinite(container_fps) and container_fps > 0):
                container_fps = 30.0
                self.warn("the container reports no frame rate; assuming 30 fps (pass fps=... to override)")
            fps = container_fps
        self.fps = float(fps)
        self._size = (width, height)
        self.n_source_frames = n
        self._source = list(range(0, n, self.stride))
        for i, k in enumerate(self._source):
            self.infos.append(make_info(i, f"{k:06d}", k / self.fps, None))

    def _load_intrinsics_file(self) -> None:
        txt = self.root.with_name(self.root.stem + ".intrinsics.txt")
        js = self.root.with_name(self.root.stem + ".intrinsics.json")
        if txt.is_file():
            self._dataset_K = Intrinsics.from_K(read_intrinsics_txt(txt), *self._size)
            self.intrinsics_source = f"file {txt}"
        elif js.is_file():
            K, size = read_intrinsics_json(js)
            self._dataset_K = Intrinsics.from_K(K, *(size or self._size))
            self.intrinsics_source = f"file {js}"
        else:
            self.intrinsics_source = f"none (no {txt.name})"

    # --- decoder ------------------------------------------------------------------------------
    def _open(self):
        import cv2
        if self._cap is None:
            cap = cv2.VideoCapture(str(self.root))
            if not cap.isOpened():
                raise InputError("cannot open video (unsupported codec or corrupt file)", self.root,
                                 fix="re-encode it, e.g. ffmpeg -i IN -c:v libx264 OUT.mp4")
            self._cap, self._next = cap, 0
        return self._cap

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap, self._next = None, 0

    def __del__(self):
        try:
            self._close()
        except Exception:
            pass

    def __getstate__(self):  # picklable for worker processes: the decoder is reopened on demand
        state = self.__dict__.copy()
        state["_cap"], state["_next"] = None, 0
        return state

    def _read_source(self, k: int):
        with _ffmpeg_messages():
            return self._decode(k)

    def _decode(self, k: int):
        import cv2
        cap = self._open()
        if k < self._next or k - self._next > _MAX_GRAB:
            cap.set(cv2.CAP_PROP_POS_FRAMES, k)
            self._next = k
        while self._next < k:
            if not cap.grab():
                break
            self._next += 1
        ok, bgr = cap.read() if self._next == k else (False, None)
        if not ok or bgr is None:
            self._close()
            raise InputError(f"cannot decode frame {k} of {self.n_source_frames}", self.root,
                             fix="the file may be truncated; run `gasmap inspect` on it or re-encode it")
        self._next = k + 1
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    # --- Sequence -----------------------------------------------------------------------------
    @property
    def has_depth(self) -> bool:
        return False

    def output_size(self) -> tuple[int, int]:
        return self._size

    def load(self, info: FrameInfo) -> Frame:
        color = self._read_source(self._source[info.index])
        return Frame(info=info, color=color, intrinsics=self.frame_intrinsics(color.shape[1], color.shape[0]))

    def validate(self, decode: bool = True) -> list[str]:
        """Decode the whole stream once (``grab``, no colour conversion) and check the frame count and
        size; ``decode`` is accepted for symmetry with the other adapters (a video is always decoded)."""
        warnings = super().validate(decode=False)
        with _ffmpeg_messages():
            self._decode_all()
        return warnings

    def _decode_all(self) -> None:
        self._close()
        cap = self._open()
        n = 0
        for _ in progress(range(self.n_source_frames), desc=f"decoding {self.root.name}",
                          total=self.n_source_frames):
            if not cap.grab():
                break
            n += 1
        if n < self.n_source_frames:
            self._close()
            raise InputError(f"the container reports {self.n_source_frames} frames but only {n} decode", self.root,
                             fix="the file is truncated or corrupt; re-encode it (ffmpeg -i IN -c:v libx264 OUT.mp4)")
        self._close()
        ok, bgr = self._open().read()
        if not ok or (bgr.shape[1], bgr.shape[0]) != self._size:
            raise InputError("first frame does not decode at the size in the header", self.root)
        self._next = 1
