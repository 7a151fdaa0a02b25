"""Choosing the right source for a path."""

from __future__ import annotations

from pathlib import Path

from .frame_source import FrameSource
from .images import DEFAULT_IMAGE_FPS, ImageSequenceSource, is_image_path
from .video import VideoSource


def open_source(path: str | Path, image_fps: float = DEFAULT_IMAGE_FPS) -> FrameSource:
    """Open one camera's frames from a video file, a folder of images or a single image.

    A folder is read as an image sequence, a file with an image extension as a one-frame
    source, and any other file as a video (whatever OpenCV's FFmpeg can decode).
    ``image_fps`` sets the frame rate, hence the timestamps, of image inputs; videos use
    their container's rate and timestamps.
    """
    path = Path(path)
    if path.is_dir():
        return ImageSequenceSource.from_folder(path, image_fps)
    if is_image_path(path):
        return ImageSequenceSource.from_image(path, image_fps)
    return VideoSource(path)
