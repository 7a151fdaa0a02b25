"""`LandmarkSet`: named points defined on the HumanModel mesh.

Every landmark is a sparse affine combination of at most 4 mesh vertices,
``p_l = Σ_k w_lk · v[i_lk]`` with ``Σ_k w_lk = 1``, so it follows the surface through any
shape, expression and pose, and costs only the vertices it touches (see
``HumanModel.forward(..., landmark_sets=...)``).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from holocap.npzfile import read_npz, write_npz_atomic

MAX_VERTICES_PER_LANDMARK = 4
FILE_FORMAT = "holocap.landmark_set"
FILE_VERSION = 1


class LandmarkSetError(ValueError):
    """A landmark set that is malformed; the message names the set (or file) and the field."""


@dataclass(frozen=True, eq=False)
class LandmarkSet:
    """Named mesh points.

    Attributes:
        name: identifier of the set, e.g. ``"body_joints"``.
        labels: (L,) landmark names.
        vertex_indices: (L, 4) int64 mesh vertex indices (unused slots repeat a used index
            with weight 0).
        weights: (L, 4) float64 affine weights, each row summing to 1.
        num_vertices: vertex count of the mesh the set is defined on (checked on use).
    """

    name: str
    labels: tuple[str, ...]
    vertex_indices: np.ndarray
    weights: np.ndarray
    num_vertices: int
    fingerprint: str = field(init=False)

    def __post_init__(self) -> None:
        indices = np.asarray(self.vertex_indices)
        weights = np.asarray(self.weights, dtype=np.float64)
        count = len(self.labels)
        if indices.ndim != 2 or indices.shape[0] != count or indices.shape[1] > MAX_VERTICES_PER_LANDMARK:
            raise LandmarkSetError(
                f"landmark set '{self.name}': vertex_indices must have shape ({count}, ≤{MAX_VERTICES_PER_LANDMARK}), "
                f"got {indices.shape}")
        if not np.issubdtype(indices.dtype, np.integer):
            raise LandmarkSetError(f"landmark set '{self.name}': vertex_indices must be integers, got {indices.dtype}")
        if weights.shape != indices.shape:
            raise LandmarkSetError(
                f"landmark set '{self.name}': weights must have shape {indices.shape}, got {weights.shape}")
        if count and (indices.min() < 0 or indices.max() >= self.num_vertices):
            raise LandmarkSetError(
                f"landmark set '{self.name}': vertex_indices must lie in [0, {self.num_vertices})")
        sums = weights.sum(axis=1)
        if count and not np.allclose(sums, 1.0, atol=1e-6):
            worst = int(np.argmax(np.abs(sums - 1.0)))
            raise LandmarkSetError(
                f"landmark set '{self.name}': weights of '{self.labels[worst]}' sum to {sums[worst]:.6f}, expected 1")
        if len(set(self.labels)) != count:
            raise LandmarkSetError(f"landmark set '{self.name}': labels are not unique")
        object.__setattr__(self, "vertex_indices", indices.astype(np.int64))
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "labels", tuple(self.labels))
        digest = hashlib.sha256()
        digest.update(self.name.encode())
        digest.update(self.vertex_indices.tobytes())
        digest.update(self.weights.tobytes())
        object.__setattr__(self, "fingerprint", digest.hexdigest()[:16])

    def __len__(self) -> int:
        return len(self.labels)

    def index(self, label: str) -> int:
        return self.labels.index(label)

    def points(self, vertices: torch.Tensor) -> torch.Tensor:
        """Landmark positions from full mesh vertices.

        Args:
            vertices: (..., V, 3) with V == ``num_vertices``.
        Returns:
            (..., L, 3)
        """
        if vertices.shape[-2] != self.num_vertices:
            raise LandmarkSetError(
                f"landmark set '{self.name}' is defined on a mesh of {self.num_vertices} vertices, "
                f"got vertices of shape {tuple(vertices.shape)}")
        indices = torch.as_tensor(self.vertex_indices, device=vertices.device)
        weights = torch.as_tensor(self.weights, dtype=vertices.dtype, device=vertices.device)
        return (vertices[..., indices, :] * weights[..., None]).sum(dim=-2)

    def subset(self, labels: list[str] | tuple[str, ...], name: str | None = None) -> "LandmarkSet":
        rows = [self.index(label) for label in labels]
        return LandmarkSet(name or self.name, tuple(labels), self.vertex_indices[rows], self.weights[rows],
                           self.num_vertices)

    def save(self, path: str | os.PathLike) -> None:
        write_npz_atomic(Path(path), {
            "format": np.array(FILE_FORMAT), "version": np.array(FILE_VERSION),
            "name": np.array(self.name), "labels": np.array(self.labels),
            "vertex_indices": self.vertex_indices, "weights": self.weights,
            "num_vertices": np.array(self.num_vertices),
        })

    @classmethod
    def load(cls, path: str | os.PathLike) -> "LandmarkSet":
        arrays = read_npz(Path(path), FILE_FORMAT, FILE_VERSION, LandmarkSetError)
        for key in ("name", "labels", "vertex_indices", "weights", "num_vertices"):
            if key not in arrays:
                raise LandmarkSetError(f"{path}: missing field '{key}'")
        return cls(str(arrays["name"]), tuple(str(label) for label in arrays["labels"]),
                   arrays["vertex_indices"], arrays["weights"], int(arrays["num_vertices"]))


def packaged_landmark_set(name: str) -> LandmarkSet:
    """A landmark set shipped with holocap (``holocap/data/landmarks/<name>.npz``)."""
    resource = resources.files("holocap") / "data" / "landmarks" / f"{name}.npz"
    if not resource.is_file():
        raise LandmarkSetError(f"no packaged landmark set named '{name}' (looked for {resource.name})")
    with resources.as_file(resource) as path:
        return LandmarkSet.load(path)
