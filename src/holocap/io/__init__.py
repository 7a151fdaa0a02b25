"""Input layer: one ``FrameSource`` per camera from videos, image folders or single images.

Frames are decoded one at a time as ``Frame(index, timestamp, image)`` with ``image`` of
shape ``(H, W, 3)``, uint8 RGB, rotated upright. See ``docs/INPUTS.md``.
"""

from .dispatch import open_source
from .errors import InputError, TruncatedStreamWarning
from .fingerprint import source_fingerprint
from .frame_source import Frame, FrameSource
from .images import DEFAULT_IMAGE_FPS, IMAGE_EXTENSIONS, ImageSequenceSource
from .video import VideoSource

__all__ = [
    "DEFAULT_IMAGE_FPS",
    "IMAGE_EXTENSIONS",
    "Frame",
    "FrameSource",
    "ImageSequenceSource",
    "InputError",
    "TruncatedStreamWarning",
    "VideoSource",
    "open_source",
    "source_fingerprint",
]
