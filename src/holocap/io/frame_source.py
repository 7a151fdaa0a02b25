"""The per-camera frame stream shared by videos and image sequences."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class Frame:
    """One decoded frame.

    Attributes:
        index: 0-based position of the frame in its source (not in a strided range).
        timestamp: seconds since the start of the source.
        image: ``(H, W, 3)`` uint8 RGB, already rotated upright.
    """

    index: int
    timestamp: float
    image: np.ndarray


class FrameSource(ABC):
    """The frames of one camera, decoded lazily one at a time.

    Attributes:
        path: the video file, image folder or image the frames come from.
        name: a camera name derived from ``path`` (file stem or folder name).
        files: the files whose content the frames come from, in frame order for images.
        frame_count: number of frames (for videos, the count the container declares).
        fps: frames per second.
        size: ``(width, height)`` of every frame after rotation.
        ended_early: True when the most recent iteration to finish ran out of decodable data
            before the frames it was asked for (a truncated video); see ``frames``.
    """

    def __init__(
        self,
        path: Path,
        name: str,
        files: tuple[Path, ...],
        frame_count: int,
        fps: float,
        size: tuple[int, int],
    ) -> None:
        self.path = path
        self.name = name
        self.files = files
        self.frame_count = frame_count
        self.fps = fps
        self.size = size
        self.ended_early = False

    def frames(self, start: int = 0, stop: int | None = None, stride: int = 1) -> Iterator[Frame]:
        """Iterate frames ``start, start + stride, ...`` below ``stop`` (default: all frames).

        ``start`` and ``stop`` are clamped to ``frame_count`` as in slicing. Each call opens
        its own reader, so a source can be iterated several times. When a video ends before
        the requested range is exhausted, the iteration stops after the last decodable frame,
        sets ``ended_early`` and emits a ``TruncatedStreamWarning`` instead of raising.
        """
        if start < 0 or (stop is not None and stop < 0):
            raise ValueError(f"start and stop must be >= 0, got start={start}, stop={stop}")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        end = self.frame_count if stop is None else min(stop, self.frame_count)
        # Validation above runs now; the generator below only runs on the first next().
        return self._iter_frames(range(min(start, end), end, stride))

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def __len__(self) -> int:
        return self.frame_count

    def __repr__(self) -> str:
        width, height = self.size
        return (
            f"{type(self).__name__}(name={self.name!r}, frames={self.frame_count}, "
            f"fps={self.fps:g}, size={width}x{height}, path={str(self.path)!r})"
        )

    @abstractmethod
    def _iter_frames(self, indices: range) -> Iterator[Frame]:
        """Yield the frames at ``indices`` (ascending, within ``frame_count``) in order."""
