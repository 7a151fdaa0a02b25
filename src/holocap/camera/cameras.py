"""The batched pinhole camera type and the intrinsics rule for unknown cameras."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .projection import Projection, project_points

# Tolerance on |R^T R - I| when checking that R is a rotation: loose enough for rotations
# stored in float32, tight enough to catch transposed, scaled or hand-typed matrices.
ROTATION_TOLERANCE = 1e-4

# Fixed change of world axes from a z-up world (Qualisys, most mocap systems) to holocap's
# y-up world: X_yup = Y_UP_FROM_Z_UP @ X_zup, i.e. (x, y, z) -> (x, z, -y), a rotation of
# -90 degrees about x. It keeps x, sends the old up axis z to y and keeps right-handedness.
Y_UP_FROM_Z_UP = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]], dtype=torch.float64)

# Field-of-view prior for cameras whose intrinsics are unknown, across the long image side.
# A phone main camera (~26 mm full-frame equivalent) sees about 67 degrees across the long
# side of its 4:3 sensor; stabilised video crops that to about 60; common webcams are
# 60-70. 65 degrees sits in the middle, so the focal error is typically under ~10%, which
# a later self-calibration refines. Wide action cameras (90+ degrees) are strongly
# distorted anyway and should be given their fov_deg explicitly.
DEFAULT_LONG_SIDE_FOV_DEG = 65.0


def default_intrinsics(width: int, height: int, fov_deg: float | None = None) -> torch.Tensor:
    """The intrinsic matrix assumed for a camera that has no calibration.

    Rule: square pixels; a field of view of ``fov_deg`` (default
    ``DEFAULT_LONG_SIDE_FOV_DEG`` = 65 degrees, a typical phone / webcam main camera) across
    the LONG image side (horizontal for landscape, vertical for portrait), measured between
    the outer pixel edges, so
    ``f = max(width, height) / 2 / tan(fov / 2)``; principal point at the image centre
    ``((width - 1) / 2, (height - 1) / 2)`` under the pixel-centre convention; zero
    distortion (the caller leaves ``Cameras.dist`` at zero).

    Returns:
        (3, 3) float64 K.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"default_intrinsics: image size must be positive, got {width}x{height}")
    fov = DEFAULT_LONG_SIDE_FOV_DEG if fov_deg is None else fov_deg
    if not 0.0 < fov < 180.0:
        raise ValueError(f"default_intrinsics: fov_deg must be in (0, 180), got {fov}")
    focal = 0.5 * max(width, height) / math.tan(math.radians(fov) / 2)
    return torch.tensor(
        [[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )


@dataclass
class Cameras:
    """C pinhole cameras with OpenCV distortion, as batched torch tensors.

    Model: x_cam = R @ X_world + t; (x, y) = distort(x_cam[:2] / x_cam[2]); pixel = K @ (x, y, 1).
    The floating-point fields share one dtype (float32 or float64) and one device.

    Fields:
        names: C unique camera names.
        K: (C, 3, 3) intrinsics in pixels (last row 0 0 1).
        dist: (C, 4) distortion k1, k2, p1, p2.
        R: (C, 3, 3) world-to-camera rotations.
        t: (C, 3) world-to-camera translations, metres.
        image_size: (C, 2) integer (width, height) in pixels.
        time_offset: (C,) seconds to add to a camera's frame times to get the common clock;
            None means zeros.
    """

    names: list[str]
    K: torch.Tensor
    dist: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    image_size: torch.Tensor
    time_offset: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.names, list) or not all(isinstance(name, str) for name in self.names):
            raise ValueError("Cameras.names: expected a list of str")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"Cameras.names: names must be unique, got {self.names}")
        count = len(self.names)
        self._check_field("K", (count, 3, 3), "(C, 3, 3)", floating=True)
        if self.time_offset is None:
            self.time_offset = torch.zeros(count, dtype=self.K.dtype, device=self.K.device)
        for name, shape, text in (
            ("dist", (count, 4), "(C, 4)"),
            ("R", (count, 3, 3), "(C, 3, 3)"),
            ("t", (count, 3), "(C, 3)"),
            ("time_offset", (count,), "(C,)"),
        ):
            self._check_field(name, shape, text, floating=True)
        self._check_field("image_size", (count, 2), "(C, 2)", floating=False)
        with torch.no_grad():
            self._check_values()

    def _check_field(self, name: str, shape: tuple[int, ...], text: str, floating: bool) -> None:
        value = getattr(self, name)
        where = f"Cameras.{name}"
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{where}: expected a torch.Tensor of shape {text}, got {type(value).__name__}")
        if tuple(value.shape) != shape:
            raise ValueError(
                f"{where}: expected shape {text} with C = {len(self.names)}, got {tuple(value.shape)}"
            )
        if value.device != self.K.device:
            raise ValueError(f"{where}: on {value.device}, but K is on {self.K.device}")
        if floating:
            if value.dtype not in (torch.float32, torch.float64):
                raise ValueError(f"{where}: expected dtype float32 or float64, got {value.dtype}")
            if value.dtype != self.K.dtype:
                raise ValueError(f"{where}: dtype {value.dtype} differs from K's {self.K.dtype}")
        elif value.dtype.is_floating_point or value.dtype.is_complex or value.dtype == torch.bool:
            raise ValueError(f"{where}: expected an integer dtype, got {value.dtype}")

    def _check_values(self) -> None:
        for name in ("K", "dist", "R", "t", "time_offset"):
            if not torch.isfinite(getattr(self, name)).all():
                raise ValueError(f"Cameras.{name}: contains non-finite values")
        last_row = torch.tensor([0.0, 0.0, 1.0], dtype=self.K.dtype, device=self.K.device)
        bad_K = (self.K[:, 2] != last_row).any(dim=-1).nonzero().flatten()
        if len(bad_K):
            index = bad_K[0].item()
            raise ValueError(f"Cameras.K[{index}]: last row must be (0, 0, 1), got {self.K[index, 2].tolist()}")
        identity = torch.eye(3, dtype=self.R.dtype, device=self.R.device)
        orthonormality_error = (self.R.transpose(-1, -2) @ self.R - identity).abs().amax(dim=(-2, -1))
        bad_R = ((orthonormality_error > ROTATION_TOLERANCE) | (torch.linalg.det(self.R) <= 0)).nonzero().flatten()
        if len(bad_R):
            raise ValueError(f"Cameras.R[{bad_R[0].item()}]: not a rotation matrix (R^T R != I or det <= 0)")
        if (self.image_size <= 0).any():
            raise ValueError(f"Cameras.image_size: (width, height) must be positive, got {self.image_size.tolist()}")

    def __len__(self) -> int:
        return len(self.names)

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    @property
    def device(self) -> torch.device:
        return self.K.device

    @property
    def centers(self) -> torch.Tensor:
        """(C, 3) camera centres in the world, metres: -R^T t."""
        return -torch.einsum("cji,cj->ci", self.R, self.t)

    @property
    def optical_axes(self) -> torch.Tensor:
        """(C, 3) unit viewing directions in the world (the camera z axis, third row of R)."""
        return self.R[:, 2, :]

    @property
    def focal(self) -> torch.Tensor:
        """(C, 2) focal lengths (fx, fy) in pixels."""
        return torch.stack([self.K[:, 0, 0], self.K[:, 1, 1]], dim=-1)

    @property
    def principal_point(self) -> torch.Tensor:
        """(C, 2) principal points (cx, cy) in pixels."""
        return self.K[:, :2, 2]

    def project(self, points: torch.Tensor) -> Projection:
        """Project world points, each camera its own set.

        Args:
            points: (..., C, N, 3) world points, metres (camera c sees ``points[..., c, :, :]``;
                to project one shared set into all cameras, pass ``X.expand(C, N, 3)``).

        Returns:
            ``Projection(pixels (..., C, N, 2), depth (..., C, N))``, differentiable with
            respect to the points and to K, dist, R and t.
        """
        if points.ndim < 3 or points.shape[-1] != 3 or points.shape[-3] != len(self):
            raise ValueError(f"Cameras.project: points must be (..., C={len(self)}, N, 3), got {tuple(points.shape)}")
        return project_points(points, self.K, self.R, self.t, self.dist)

    def select(self, indices: Sequence[int | str] | torch.Tensor) -> Cameras:
        """The cameras at ``indices`` (integer positions or names), in that order."""
        if isinstance(indices, torch.Tensor):
            positions = indices.tolist()
        else:
            positions = [self.names.index(item) if isinstance(item, str) else int(item) for item in indices]
        index = torch.tensor(positions, dtype=torch.long, device=self.device)
        return Cameras(
            names=[self.names[position] for position in positions],
            K=self.K[index],
            dist=self.dist[index],
            R=self.R[index],
            t=self.t[index],
            image_size=self.image_size[index],
            time_offset=self.time_offset[index],
        )

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Cameras:
        """A copy with the floating-point fields cast to ``dtype`` and everything moved to ``device``."""
        return Cameras(
            names=list(self.names),
            K=self.K.to(device=device, dtype=dtype),
            dist=self.dist.to(device=device, dtype=dtype),
            R=self.R.to(device=device, dtype=dtype),
            t=self.t.to(device=device, dtype=dtype),
            image_size=self.image_size.to(device=device),
            time_offset=self.time_offset.to(device=device, dtype=dtype),
        )

    def transform_world(
        self, rotation: torch.Tensor, translation: torch.Tensor | None = None, scale: float | torch.Tensor = 1.0
    ) -> Cameras:
        """The same physical cameras expressed in a new world frame X' = scale * rotation @ X + translation.

        Every point keeps its pixels: R' = R rotation^T and t' = scale * t - R' translation
        (camera coordinates scale with the world, which projection ignores). Pass an
        ``umeyama`` result to move cameras with an aligned reconstruction, or
        ``Y_UP_FROM_Z_UP`` to convert a z-up world to holocap's y-up one.

        Args:
            rotation: (3, 3). translation: (3,) or None for zero. scale: positive scalar.
        """
        rotation = rotation.to(dtype=self.dtype, device=self.device)
        new_R = self.R @ rotation.T
        new_t = scale * self.t
        if translation is not None:
            new_t = new_t - new_R @ translation.to(dtype=self.dtype, device=self.device)
        return Cameras(list(self.names), self.K, self.dist, new_R, new_t, self.image_size, self.time_offset)
