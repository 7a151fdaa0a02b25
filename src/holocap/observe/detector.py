"""The detector interface: anything that turns an RGB frame into landmarks with confidences.

A ``LandmarkDetector`` names its landmark sets (one per region: body, face, hands...) and opens
one stateful ``Tracker`` per camera stream, so video backends can follow the subject from frame
to frame. A tracker returns a ``FrameDetection`` of raw outputs — positions, the detector's own
confidences and the scale of each region — and the σ model (``holocap.observe.sigma``) turns
those into Gaussian uncertainties. Raw outputs are what the cache stores, so a new σ model never
forces detection to run again.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass
class FrameDetection:
    """Raw detector output for one frame.

    Attributes:
        mean: (L, 2) float32 pixels of the frame (x right, y down, origin at the centre of the
            top-left pixel); NaN where not seen.
        confidence: (L,) float32 in [0, 1], the detector's own confidence for each landmark.
        visible: (L,) bool, False where the landmark was not detected.
        region_scale: (R,) float32 pixels, the size of each region (landmark set) in the frame;
            NaN where the region was not detected.
        world: (W, 3) float32 metres, the detector's 3D body pose; NaN where not seen.
        spread: (L,) float32 pixels, how far apart two readings of the landmark fell (a detector
            that also reads the mirrored frame, ``MediaPipeHolistic(mirror_average=True)``);
            NaN where there is no second reading.
    """

    mean: np.ndarray
    confidence: np.ndarray
    visible: np.ndarray
    region_scale: np.ndarray
    world: np.ndarray
    spread: np.ndarray

    @classmethod
    def empty(cls, landmarks: int, regions: int, world_points: int) -> "FrameDetection":
        """A frame where nothing was seen."""
        return cls(np.full((landmarks, 2), np.nan, np.float32), np.zeros(landmarks, np.float32),
                   np.zeros(landmarks, bool), np.full(regions, np.nan, np.float32),
                   np.full((world_points, 3), np.nan, np.float32), np.full(landmarks, np.nan, np.float32))


class Tracker(ABC):
    """Detection over one camera's frames, in order; may keep state between frames."""

    @abstractmethod
    def __call__(self, image: np.ndarray) -> FrameDetection:
        """Detect in one (H, W, 3) uint8 RGB frame."""

    def close(self) -> None:
        """Release resources."""

    def __enter__(self) -> "Tracker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LandmarkDetector(ABC):
    """A landmark detector backend.

    Attributes (set by subclasses):
        name: backend name, e.g. ``"mediapipe_holistic"``.
        version: bumped whenever outputs change; part of every cache key.
        landmark_sets: ordered (set name, count) pairs; each set is one region and matches a
            ``LandmarkSet`` name on the model.
        world_pose_labels: names of the 3D pose points (may be empty).
    """

    name: str = "detector"
    version: str = "0"
    landmark_sets: list[tuple[str, int]] = []
    world_pose_labels: list[str] = []

    @property
    def num_landmarks(self) -> int:
        return sum(count for _, count in self.landmark_sets)

    @property
    def region_slices(self) -> list[slice]:
        slices, start = [], 0
        for _, count in self.landmark_sets:
            slices.append(slice(start, start + count))
            start += count
        return slices

    @property
    def identifier(self) -> str:
        """``name/version`` plus any option that changes the output; used in cache keys."""
        return f"{self.name}/{self.version}"

    @property
    def sigma_name(self) -> str:
        """The name of the shipped σ model that fits this detector's outputs
        (``holocap/data/observe/sigma_<sigma_name>.npz``): options that change how its detections
        err need a σ of their own."""
        return self.name

    @abstractmethod
    def open_track(self, video: bool = True) -> Tracker:
        """A tracker for one stream; ``video=False`` treats every frame as a new image."""

    def empty(self) -> FrameDetection:
        return FrameDetection.empty(self.num_landmarks, len(self.landmark_sets), len(self.world_pose_labels))
