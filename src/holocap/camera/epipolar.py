"""Relative camera poses from 2D point tracks alone: essential matrices (OpenCV) between view pairs.

A person's landmarks seen at the same instant by two cameras are correspondences of a rigid
scene (the rig does not move), pooled over every frame: thousands of them for a short clip. An
essential matrix from them gives a camera's rotation relative to another with no body model in
the loop, so it does not inherit the model's errors as a pose from PnP of the initialised body
does. Neither start is reliable alone on MediaPipe's detections of the synthetic renders (both
were tens of degrees off there; docs/BENCHMARKS.md, "Initial rig"), so the capture adjusts both.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .projection import undistort_pixels
from .triangulation import MIN_DEPTH_M, triangulate

# Fewer correspondences than this give no essential matrix worth trusting.
MIN_CORRESPONDENCES = 16


@dataclass
class EssentialMatrix:
    """A pair's essential matrix E (3, 3) (x₂ᵀ E x₁ = 0 in normalised coordinates), its inliers
    (N,) bool over the correspondences given, or None when there were too few."""

    E: np.ndarray | None
    inliers: np.ndarray


def essential_matrix(first: np.ndarray, second: np.ndarray, K_first: np.ndarray, K_second: np.ndarray,
                     dist_first: np.ndarray | None = None, dist_second: np.ndarray | None = None,
                     threshold_px: float = 8.0) -> EssentialMatrix:
    """Robustly estimated essential matrix of N correspondences (N, 2) pixels between two views with known K (3, 3).

    The pixel threshold is converted to normalised coordinates with the mean focal length of the two.
    """
    if len(first) < MIN_CORRESPONDENCES:
        return EssentialMatrix(None, np.zeros(len(first), dtype=bool))
    return _essential_of_normalised(undistort_pixels(first, K_first, dist_first),
                                    undistort_pixels(second, K_second, dist_second),
                                    _normalised_threshold(threshold_px, K_first, K_second))


def _normalised_threshold(threshold_px: float, K_first: np.ndarray, K_second: np.ndarray) -> float:
    """A pixel threshold in normalised image coordinates, by the mean focal length of the two views."""
    return threshold_px / (0.5 * (K_first[0, 0] + K_second[0, 0]))


def _essential_of_normalised(a: np.ndarray, b: np.ndarray, threshold: float) -> EssentialMatrix:
    """``essential_matrix`` of N ≥ ``MIN_CORRESPONDENCES`` correspondences (N, 2) already in
    normalised coordinates, the inlier threshold in those units too."""
    inliers = np.zeros(len(a), dtype=bool)
    # USAC rather than plain RANSAC: its local optimisation refits the model to the inliers, where plain
    # RANSAC keeps a minimal sample's model (tests/test_epipolar.py: 9° off with RANSAC, < 0.5° with USAC).
    E, mask = cv2.findEssentialMat(a, b, focal=1.0, pp=(0.0, 0.0), method=cv2.USAC_ACCURATE, prob=0.999,
                                   threshold=threshold)
    if E is None or mask is None:
        return EssentialMatrix(None, inliers)
    # With degenerate data OpenCV stacks several 3×3 solutions; the first is its best.
    return EssentialMatrix(E[:3], mask.ravel().astype(bool))


def rig_from_tracks(pixels: np.ndarray, visible: np.ndarray, K: np.ndarray, reference: int,
                    reference_depth: float, dist: np.ndarray | None = None,
                    threshold_px: float = 8.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every camera's pose relative to the reference camera from N tracks seen by C views.

    Each camera's rotation and direction of translation come from its essential matrix with the
    reference view (``cv2.recoverPose``, which keeps the solution with the points in front). Two
    views fix no scale, so each pair's baseline is scaled so that its triangulated points lie at
    ``reference_depth`` (median depth in the reference camera, metres): the same person's distance
    makes the pairs agree with each other and with a body-sized world.

    Args:
        pixels: (N, C, 2) detections (pixels); visible: (N, C) bool; K: (C, 3, 3); dist: (C, 4) or None.
        reference_depth: the median depth of the points in the reference camera, metres.
    Returns:
        R (C, 3, 3), t (C, 3) mapping reference-camera coordinates to each camera (identity and
        zero for the reference), and the number of inlier correspondences behind each camera's
        pose (C,) (0: no pose found; that camera's rows are then identity and zero).
    """
    count = pixels.shape[1]
    dist = np.zeros((count, 4)) if dist is None else np.asarray(dist, np.float64)
    rotations, translations = np.tile(np.eye(3), (count, 1, 1)), np.zeros((count, 3))
    support = np.zeros(count, dtype=int)
    seen = np.asarray(visible, bool) & np.isfinite(pixels).all(-1)
    for camera in range(count):
        if camera == reference:
            support[camera] = int(seen[:, camera].sum())
            continue
        both = seen[:, reference] & seen[:, camera]
        if both.sum() < MIN_CORRESPONDENCES:
            continue
        a = undistort_pixels(pixels[both, reference], K[reference], dist[reference])
        b = undistort_pixels(pixels[both, camera], K[camera], dist[camera])
        essential = _essential_of_normalised(a, b, _normalised_threshold(threshold_px, K[reference], K[camera]))
        if essential.E is None or essential.inliers.sum() < MIN_CORRESPONDENCES:
            continue
        a, b = a[essential.inliers], b[essential.inliers]
        _, R, t, _ = cv2.recoverPose(essential.E, a, b, np.eye(3))
        t = t.ravel()
        # Both views in normalised coordinates: P = [I | 0] and [R | t], unit baseline.
        P = np.stack([np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([R, t[:, None]])])
        points = triangulate(P, np.stack([a, b], axis=1), np.ones((len(a), 2)))
        depth = points[:, 2]
        in_front = (depth > MIN_DEPTH_M) & ((points @ R[2] + t[2]) > MIN_DEPTH_M)
        if in_front.sum() < MIN_CORRESPONDENCES:
            continue
        rotations[camera] = R
        translations[camera] = t * reference_depth / np.median(depth[in_front])
        support[camera] = int(in_front.sum())
    return rotations, translations, support
