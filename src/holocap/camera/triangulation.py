"""Multi-view triangulation of point tracks: linear (DLT) least squares, robust to a wrong view.

OpenCV's ``cv2.triangulatePoints`` takes exactly two views and no weights; captures need any
number of views, σ weights and the rejection of a view whose detection is wrong (a detector that
locked onto another person in one camera), so this module solves the DLT itself, batched.
"""

from __future__ import annotations

import numpy as np
import torch

from .cameras import Cameras
from .projection import undistort_pixels

# Smallest depth (metres, camera frame) of a point in front of a camera.
MIN_DEPTH_M = 1e-3


def triangulate(P: np.ndarray, pixels: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(N, 3) points from (C, 3, 4) projections, (N, C, 2) ideal (undistorted) pixels and (N, C) weights.

    NumPy arrays in and out of ``triangulate_tensors``.
    """
    return triangulate_tensors(*(torch.from_numpy(np.asarray(a, dtype=np.float64)) for a in (P, pixels, weights))).numpy()


def triangulate_tensors(P: torch.Tensor, pixels: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """(N, 3) points from (C, 3, 4) projections, (N, C, 2) ideal (undistorted) pixels and (N, C) weights.

    Weighted linear least squares on the DLT rows with the point's last coordinate fixed to 1,
    solved through 3 × 3 normal equations for all points at once: far faster than N SVDs, which
    matters because the rig refinement triangulates every point at every cost evaluation, and
    differentiable (the rig refinement's Jacobian is taken through it). A track needs two views of
    nonzero weight.
    """
    rows_x = pixels[..., 0, None] * P[None, :, 2] - P[None, :, 0]  # (N, C, 4)
    rows_y = pixels[..., 1, None] * P[None, :, 2] - P[None, :, 1]
    rows = torch.cat([rows_x, rows_y], dim=1) * torch.cat([weights, weights], dim=1)[..., None]
    A, b = rows[..., :3], -rows[..., 3]
    normal = A.transpose(1, 2) @ A
    return torch.linalg.solve(normal, (A.transpose(1, 2) @ b[..., None]))[..., 0]


def ideal_pixels(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, C, 2) pixels with each view's lens distortion removed (ideal pinhole pixels, same K)."""
    if not np.any(dist):
        return pixels.astype(np.float64)
    return np.stack([undistort_pixels(pixels[:, c], K[c], dist[c], as_pixels=True)
                     for c in range(pixels.shape[1])], axis=1)


def triangulate_tracks(cameras: Cameras, pixels: np.ndarray, visible: np.ndarray, sigma: np.ndarray,
                       max_normalised_error: float = 4.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3D points of N tracks seen by C cameras, from the views that agree (consensus over view pairs).

    Every pair of views that both see a track proposes a point; the proposal that most views
    reproject within ``max_normalised_error`` σ of (their inliers; ties: the smallest error) wins,
    and the track is re-triangulated from its inliers. A wrong detection in one view thus drops
    out instead of pulling the point, as it would in a plain least-squares triangulation. A track
    is accepted with two or more inlier views, all with the point in front of them. With an
    infinite bound every view that sees a track is used (a plain σ-weighted DLT, no pairs tried).

    Args:
        pixels: (N, C, 2) detections (pixels, with the lens distortion); visible: (N, C) bool;
            sigma: (N, C) standard deviation of each detection (pixels).
    Returns:
        points (N, 3) in the cameras' world (NaN where not accepted), accepted (N,) bool, and
        inliers (N, C) bool: the views each accepted point rests on.
    """
    K = cameras.K.detach().cpu().double().numpy()
    R = cameras.R.detach().cpu().double().numpy()
    t = cameras.t.detach().cpu().double().numpy()
    P = K @ np.concatenate([R, t[:, :, None]], axis=2)
    seen = np.asarray(visible, bool) & np.isfinite(pixels).all(-1) & (np.asarray(sigma) > 0)
    ideal = ideal_pixels(np.nan_to_num(pixels), K, cameras.dist.detach().cpu().double().numpy())
    safe_sigma = np.where(seen, sigma, 1.0)
    count = len(cameras)

    def normalised_errors(points: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """(n, C) reprojection errors in σ of points (n, 3) for tracks ``rows`` (inf: behind a camera)."""
        projected = np.einsum("cij,nj->nci", P[:, :, :3], points) + P[None, :, :, 3]
        depth = projected[..., 2]
        error = np.linalg.norm(projected[..., :2] / np.maximum(depth, MIN_DEPTH_M)[..., None] - ideal[rows], axis=-1)
        return np.where(depth > MIN_DEPTH_M, error / safe_sigma[rows], np.inf)

    best_inliers = seen.copy() if np.isinf(max_normalised_error) else np.zeros(seen.shape, bool)
    best_score = np.full(len(pixels), -np.inf)
    pairs = [] if np.isinf(max_normalised_error) else [(a, b) for a in range(count) for b in range(a + 1, count)]
    for a, b in pairs:  # consensus: each pair of views proposes a point
        rows = np.flatnonzero(seen[:, a] & seen[:, b])
        if len(rows) == 0:
            continue
        weights = np.zeros((len(rows), count))
        weights[:, [a, b]] = 1.0 / safe_sigma[rows][:, [a, b]]
        error = normalised_errors(triangulate(P, ideal[rows], weights), rows)
        inliers = seen[rows] & (error <= max_normalised_error)
        # More inliers first; among equals, the smaller mean inlier error.
        mean_error = np.where(inliers, error, 0.0).sum(1) / np.maximum(inliers.sum(1), 1)
        score = inliers.sum(1) - mean_error / (max_normalised_error + 1.0)
        better = score > best_score[rows]
        best_score[rows[better]] = score[better]
        best_inliers[rows[better]] = inliers[better]
    points = np.full((len(pixels), 3), np.nan)
    rows = np.flatnonzero(best_inliers.sum(1) >= 2)
    if len(rows):
        points[rows] = triangulate(P, ideal[rows], np.where(best_inliers[rows], 1.0 / safe_sigma[rows], 0.0))
        error = normalised_errors(points[rows], rows)
        best_inliers[rows] &= error <= max_normalised_error
    accepted = best_inliers.sum(1) >= 2
    points[~accepted] = np.nan
    best_inliers &= accepted[:, None]
    return points, accepted, best_inliers
