"""A video file (format ``video``, detection priority 10): ``.mp4 .avi .mov .mkv``, frames decoded on demand with
OpenCV."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import cv2
import numpy as np

from ..errors import DataFormatError, DataMissingError
from .base import Frame, Intrinsics, Sequence
from .common import DEFAULT_FPS, camera_for_size, check_fps
from .registry import register_reader

log = logging.getLogger(__name__)

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv")


def is_video(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_EXTENSIONS and path.is_file()


class VideoFrameSource:
    """Decodes frames of one video on demand through a single ``cv2.VideoCapture`` (opened on first use).

    Consecutive reads decode sequentially; any other index seeks with ``CAP_PROP_POS_FRAMES`` first. A lock
    makes concurrent loaders safe.
    """

    def __init__(self, path: Path, n_frames: int):
        self.path = path
        self.n_frames = n_frames
        self._cap: cv2.VideoCapture | None = None
        self._next = 0
        self._lock = threading.Lock()

    def read(self, i: int) -> np.ndarray:
        with self._lock:
            if not self.path.is_file():
                raise DataMissingError(f"video not found: {self.path}")
            if self._cap is None:
                self._cap = cv2.VideoCapture(str(self.path))
                self._next = 0
                if not self._cap.isOpened():
                    self._cap = None
                    raise DataFormatError(self.path, "cannot open the video", expected="a video OpenCV can decode")
            if i != self._next:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, float(i))
            ok, img = self._cap.read()
            if not ok or img is None:
                self._next = -1  # unknown position: seek next time
                raise DataFormatError(self.path, f"cannot decode frame {i} of {self.n_frames}",
                                      expected="a decodable video frame")
            self._next = i + 1
        if img.ndim == 2:
            return np.repeat(img[:, :, None], 3, axis=2)
        return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))

    def close(self) -> None:
        with self._lock:
            if self._cap is not None:
                self._cap.release()
                self._cap = None

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            if self._cap is not None:
                self._cap.release()
        except Exception:
            pass


@register_reader("video", "a video file (.mp4 .avi .mov .mkv), frames decoded on demand", is_video, priority=10)
def read_video(path: str | Path, fps: float | None = None, intrinsics: Intrinsics | dict | None = None,
               name: str | None = None) -> Sequence:
    """Open a video file through OpenCV. Frame count, size and frame rate come from the container (``fps``
    overrides the rate; when the container has none 30 Hz is used with a warning). Timestamps: index / fps.
    Camera: ``intrinsics`` or a guess from the frame size. Frames are decoded when ``rgb()`` is called.
    """
    p = Path(path)
    if not p.is_file():
        raise DataMissingError(f"video not found: {p}")
    cap = cv2.VideoCapture(str(p))
    try:
        if not cap.isOpened():
            raise DataFormatError(p, "cannot open the video (corrupt file or unsupported codec)",
                                  expected="a video OpenCV can decode")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        c_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        if n <= 0:  # container without a frame count: count by demuxing
            n = 0
            while cap.grab():
                n += 1
        if w <= 0 or h <= 0:
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, img = cap.read()
            if not ok:
                raise DataFormatError(p, "cannot decode the first frame", expected="a video OpenCV can decode")
            h, w = img.shape[:2]
    finally:
        cap.release()
    if n <= 0:
        raise DataFormatError(p, "the video has no frames", expected="a non-empty video")
    if fps is not None:
        rate, rate_note = check_fps(fps), "given"
    elif np.isfinite(c_fps) and c_fps > 0:
        rate, rate_note = c_fps, "from the container"
    else:
        rate, rate_note = DEFAULT_FPS, f"the container has no frame rate; assumed {DEFAULT_FPS:g}"
        log.warning("%s: %s", p, rate_note)
    K, cam = camera_for_size(intrinsics, w, h, p)
    src = VideoFrameSource(p, n)
    frames = [Frame(index=i, timestamp_s=i / rate, intrinsics=K, name=f"{i:06d}",
                    rgb_loader=(lambda i=i: src.read(i)), rgb_path=p, extra={"video_frame": i}) for i in range(n)]
    return Sequence(name or p.stem, "video", frames, p, meta={
        "camera": cam, "fps": rate, "fps_source": rate_note, "timestamps": f"frame index / {rate:g} Hz"})
