"""Pinhole projection with OpenCV's k1 k2 p1 p2 distortion, in differentiable torch.

Conventions: x_cam = R @ X_world + t (metres, camera looks along +z, x right, y down);
normalised coordinates (x/z, y/z) are distorted, then mapped by K to pixels whose origin
is the centre of the top-left pixel (OpenCV's convention).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

# Points nearer to the image plane than this (or behind it) are projected as if they were
# at this depth: the division stays finite and its gradient bounded, so a masked-out point
# cannot poison an optimisation with inf/NaN. 1 mm is far below any real camera distance.
MIN_PROJECTION_DEPTH = 1e-3


class Projection(NamedTuple):
    """Result of a projection.

    pixels: (..., N, 2) pixel coordinates (u right, v down).
    depth: (..., N) camera-frame z in metres; points with ``depth <= 0`` are behind the
        camera and their ``pixels`` are meaningless, so mask them with ``depth > 0``.
    """

    pixels: torch.Tensor
    depth: torch.Tensor


def distort(normalized: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Apply OpenCV's radial-tangential distortion (k1, k2, p1, p2; k3 = 0).

    Args:
        normalized: (..., N, 2) undistorted normalised coordinates (x/z, y/z).
        dist: (..., 4) coefficients k1, k2, p1, p2, broadcast against ``normalized``'s batch.

    Returns:
        (..., N, 2) distorted normalised coordinates.
    """
    k1, k2, p1, p2 = (dist[..., index, None] for index in range(4))
    x, y = normalized[..., 0], normalized[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + k2 * r2)
    xy = x * y
    x_distorted = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    y_distorted = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    return torch.stack([x_distorted, y_distorted], dim=-1)


def project_points(
    X_world: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    dist: torch.Tensor | None = None,
) -> Projection:
    """Project world points into cameras, differentiably in every argument.

    Batch dimensions ``...`` broadcast between all arguments (e.g. points (F, C, N, 3) with
    cameras (C, 3, 3)).

    Args:
        X_world: (..., N, 3) points in the world frame, metres.
        K: (..., 3, 3) intrinsic matrices (the full upper 2x3 block is applied, skew included).
        R: (..., 3, 3) world-to-camera rotations.
        t: (..., 3) world-to-camera translations, metres.
        dist: (..., 4) distortion k1, k2, p1, p2, or None for none.

    Returns:
        ``Projection(pixels (..., N, 2), depth (..., N))``.
    """
    x_cam = torch.matmul(X_world, R.transpose(-1, -2)) + t.unsqueeze(-2)
    depth = x_cam[..., 2]
    normalized = x_cam[..., :2] / depth.clamp(min=MIN_PROJECTION_DEPTH).unsqueeze(-1)
    if dist is not None:
        normalized = distort(normalized, dist)
    pixels = torch.matmul(normalized, K[..., :2, :2].transpose(-1, -2)) + K[..., :2, 2].unsqueeze(-2)
    return Projection(pixels, depth)


def undistort_pixels(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None,
                     as_pixels: bool = False) -> np.ndarray:
    """(N, 2) pixels with the lens distortion removed, OpenCV's model (NumPy, not differentiable).

    Returns normalised camera coordinates (x/z, y/z), or with ``as_pixels`` ideal pinhole pixels
    under the same K.
    """
    import cv2

    points = np.ascontiguousarray(pixels, np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, np.float64)
    dist = None if dist is None else np.asarray(dist, np.float64)
    return cv2.undistortPoints(points, K, dist, P=K if as_pixels else None).reshape(-1, 2)
