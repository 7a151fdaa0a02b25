"""`Observations`: 2D landmark detections with uncertainty, per frame, camera and landmark.

The contract between detection and fitting. Whatever produced them (MediaPipe, holocap's own
networks, synthetic ground truth), observations are Gaussian: a mean μ in pixels of the
original frame and an isotropic standard deviation σ in pixels. A landmark that was not seen
has ``visible = False`` (and its μ, σ are meaningless). Landmarks are grouped into named
sets that match ``LandmarkSet`` names on the model (``landmark_sets``), so the fitter knows
which mesh point each observation constrains.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from holocap.npzfile import read_npz, write_npz_atomic

FILE_FORMAT = "holocap.observations"
FILE_VERSION = 1


class ObservationsError(ValueError):
    """Observations that are malformed; the message names the file (if any) and the field."""


@dataclass
class Observations:
    """Landmark detections over F frames, C cameras and L landmarks.

    Attributes:
        camera_names: (C,) camera names, matching ``Cameras.names``.
        landmark_sets: ordered (set name, landmark count) pairs; their counts sum to L, and
            landmark l belongs to the set whose range covers it.
        mean: (F, C, L, 2) float32 pixel coordinates (x right, y down, origin at the centre
            of the top-left pixel).
        sigma: (F, C, L) float32 standard deviation in pixels, > 0 where visible.
        visible: (F, C, L) bool, False where the landmark was not detected.
        timestamps: (F, C) float64 seconds of each camera's frame (cameras may differ).
        detector: name and version of what produced them, for cache keys and reports.
        world_pose: optional (F, C, W, 3) float32 3D body pose per frame and camera, in metres,
            in the detector's own body-centred frame (MediaPipe: origin between the hips, axes
            of the camera: x right, y down, z away), for initialisation; NaN where not seen.
        world_pose_labels: (W,) names of the world-pose points (empty without a world pose).
    """

    camera_names: list[str]
    landmark_sets: list[tuple[str, int]]
    mean: np.ndarray
    sigma: np.ndarray
    visible: np.ndarray
    timestamps: np.ndarray
    detector: str = "unknown"
    world_pose: np.ndarray | None = None
    world_pose_labels: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.mean = np.asarray(self.mean, dtype=np.float32)
        self.sigma = np.asarray(self.sigma, dtype=np.float32)
        self.visible = np.asarray(self.visible, dtype=bool)
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
        self.landmark_sets = [(str(name), int(count)) for name, count in self.landmark_sets]
        self.camera_names = [str(name) for name in self.camera_names]
        if self.mean.ndim != 4 or self.mean.shape[-1] != 2:
            raise ObservationsError(f"field 'mean' must have shape (F, C, L, 2), got {self.mean.shape}")
        frames, cameras, landmarks, _ = self.mean.shape
        for name, value in (("sigma", self.sigma), ("visible", self.visible)):
            if value.shape != (frames, cameras, landmarks):
                raise ObservationsError(f"field '{name}' must have shape {(frames, cameras, landmarks)}, "
                                        f"got {value.shape}")
        if self.timestamps.shape != (frames, cameras):
            raise ObservationsError(f"field 'timestamps' must have shape {(frames, cameras)}, got {self.timestamps.shape}")
        if len(self.camera_names) != cameras or len(set(self.camera_names)) != cameras:
            raise ObservationsError(f"field 'camera_names' must hold {cameras} unique names, got {self.camera_names}")
        if sum(count for _, count in self.landmark_sets) != landmarks:
            raise ObservationsError(f"field 'landmark_sets' counts {self.landmark_sets} do not sum to L = {landmarks}")
        seen = self.visible
        if not np.isfinite(self.mean[seen]).all():
            raise ObservationsError("field 'mean' holds NaN or infinite values at visible landmarks")
        if not (np.isfinite(self.sigma[seen]).all() and (self.sigma[seen] > 0).all()):
            raise ObservationsError("field 'sigma' must be finite and > 0 at visible landmarks")
        self.world_pose_labels = [str(label) for label in self.world_pose_labels]
        if self.world_pose is not None:
            self.world_pose = np.asarray(self.world_pose, dtype=np.float32)
            if (self.world_pose.ndim != 4 or self.world_pose.shape[:2] != (frames, cameras)
                    or self.world_pose.shape[-1] != 3):
                raise ObservationsError(f"field 'world_pose' must have shape ({frames}, {cameras}, W, 3), "
                                        f"got {self.world_pose.shape}")
            if len(self.world_pose_labels) != self.world_pose.shape[2]:
                raise ObservationsError(f"field 'world_pose_labels' must hold {self.world_pose.shape[2]} names, "
                                        f"got {len(self.world_pose_labels)}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(F, C, L)."""
        return self.sigma.shape

    def set_slice(self, name: str) -> slice:
        """The landmark range of one set."""
        start = 0
        for set_name, count in self.landmark_sets:
            if set_name == name:
                return slice(start, start + count)
            start += count
        raise KeyError(f"no landmark set '{name}' in these observations: {[n for n, _ in self.landmark_sets]}")

    def select_cameras(self, cameras) -> "Observations":
        """The observations of the cameras at the given indices, in that order."""
        cameras = np.asarray(cameras, dtype=np.int64)
        return Observations(
            camera_names=[self.camera_names[c] for c in cameras], landmark_sets=self.landmark_sets,
            mean=self.mean[:, cameras], sigma=self.sigma[:, cameras], visible=self.visible[:, cameras],
            timestamps=self.timestamps[:, cameras], detector=self.detector,
            world_pose=None if self.world_pose is None else self.world_pose[:, cameras],
            world_pose_labels=self.world_pose_labels)

    def select_frames(self, frames) -> "Observations":
        """The observations of the frames at the given indices (or slice), in that order."""
        return Observations(
            camera_names=list(self.camera_names), landmark_sets=self.landmark_sets, mean=self.mean[frames],
            sigma=self.sigma[frames], visible=self.visible[frames], timestamps=self.timestamps[frames],
            detector=self.detector, world_pose=None if self.world_pose is None else self.world_pose[frames],
            world_pose_labels=self.world_pose_labels)

    def save(self, path: str | os.PathLike) -> None:
        """Write the versioned ``.npz`` file (docs/FORMAT.md), atomically."""
        write_npz_atomic(Path(path), {
            "format": np.array(FILE_FORMAT), "version": np.array(FILE_VERSION),
            "camera_names": np.array(self.camera_names),
            "landmark_set_names": np.array([name for name, _ in self.landmark_sets]),
            "landmark_set_counts": np.array([count for _, count in self.landmark_sets], dtype=np.int64),
            "mean": self.mean, "sigma": self.sigma, "visible": self.visible, "timestamps": self.timestamps,
            "detector": np.array(self.detector),
            **({} if self.world_pose is None else {
                "world_pose": self.world_pose, "world_pose_labels": np.array(self.world_pose_labels)}),
        })

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Observations":
        arrays = read_npz(Path(path), FILE_FORMAT, FILE_VERSION, ObservationsError)
        fields = ("camera_names", "landmark_set_names", "landmark_set_counts", "mean", "sigma", "visible",
                  "timestamps", "detector")
        for key in fields:
            if key not in arrays:
                raise ObservationsError(f"{path}: missing field '{key}'")
        try:
            return cls(camera_names=list(arrays["camera_names"]),
                       landmark_sets=list(zip(arrays["landmark_set_names"], arrays["landmark_set_counts"])),
                       mean=arrays["mean"], sigma=arrays["sigma"], visible=arrays["visible"],
                       timestamps=arrays["timestamps"], detector=str(arrays["detector"]),
                       world_pose=arrays.get("world_pose"),
                       world_pose_labels=list(arrays.get("world_pose_labels", [])))
        except ObservationsError as error:
            raise ObservationsError(f"{path}: {error}") from error
