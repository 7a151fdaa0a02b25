"""Video files, decoded by OpenCV's FFmpeg backend."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from pathlib import Path

import cv2

from .errors import InputError, TruncatedStreamWarning, require_readable_file
from .frame_source import Frame, FrameSource


def _open_capture(path: Path) -> cv2.VideoCapture:
    """Open ``path`` with FFmpeg, frames rotated as the container's display matrix says."""
    # FFmpeg explicitly: it is the backend that reports container timestamps and rotation
    # metadata, and falling through to the other backends only adds confusing log lines.
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not capture.isOpened():
        raise InputError(
            path,
            "OpenCV/FFmpeg cannot open it as a video: unsupported format or damaged file "
            "(an MP4/MOV cut short loses its index and cannot be opened at all)",
        )
    # The opencv-python 4.11 wheel leaves auto-rotation off (CAP_PROP_ORIENTATION_AUTO reads
    # 0), so a phone video with a 90-degree display matrix would decode sideways without this.
    capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return capture


def _count_frames(capture: cv2.VideoCapture) -> int:
    """Count the frames left in ``capture`` by decoding them (containers that declare none)."""
    count = 0
    while capture.grab():
        count += 1
    return count


class VideoSource(FrameSource):
    """The frames of one video file.

    ``frame_count`` is the container's declared count (or, when it declares none, the count
    found by decoding the whole file once at opening). Timestamps are the container's
    presentation times, so variable-frame-rate videos get their true times.
    """

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        require_readable_file(path)
        capture = _open_capture(path)
        try:
            fps = capture.get(cv2.CAP_PROP_FPS)
            declared_count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
            # Decoding the first frame proves the codec works and gives the size after
            # rotation, which the header fields do not reliably report.
            if not capture.grab():
                raise InputError(path, "contains no decodable frames (empty or corrupt video)")
            first_ok, first_image = capture.retrieve()
            if not first_ok:
                raise InputError(path, "its first frame cannot be decoded")
            frame_count = declared_count if declared_count > 0 else 1 + _count_frames(capture)
        finally:
            capture.release()
        if not (math.isfinite(fps) and fps > 0):
            raise InputError(path, f"declares no usable frame rate (got {fps})")
        height, width = first_image.shape[:2]
        super().__init__(path, path.stem, (path,), frame_count, fps, (width, height))

    def _timestamp(self, capture: cv2.VideoCapture, index: int) -> float:
        """Seconds for the frame just grabbed: its container time, else ``index / fps``."""
        seconds = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        # OpenCV reports 0 when a packet carries no timestamp; only frame 0 may truly be at 0.
        if index > 0 and seconds <= 0.0:
            return index / self.fps
        return seconds

    def _iter_frames(self, indices: range) -> Iterator[Frame]:
        self.ended_early = False
        if not indices:
            return
        capture = _open_capture(self.path)
        try:
            # Decode sequentially from frame 0: seeking by frame number in FFmpeg is only
            # exact for constant frame rates, and skipped frames cost a grab without the
            # colour conversion.
            for index in range(indices[-1] + 1):
                wanted = index >= indices.start and (index - indices.start) % indices.step == 0
                decoded = capture.grab()
                if decoded and wanted:
                    decoded, bgr = capture.retrieve()
                if not decoded:
                    self._report_truncation(decoded=index)
                    return
                if wanted:
                    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                    yield Frame(index, self._timestamp(capture, index), rgb)
        finally:
            capture.release()

    def _report_truncation(self, decoded: int) -> None:
        self.ended_early = True
        warnings.warn(
            f"{self.path}: the video stream ended after {decoded} of {self.frame_count} "
            "declared frames (truncated or corrupt file); the frames before were yielded",
            TruncatedStreamWarning,
            stacklevel=3,
        )
