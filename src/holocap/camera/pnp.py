"""Camera pose from 2D-3D correspondences (OpenCV's PnP solvers, wrapped)."""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from ._arrays import ArrayLike, like, to_numpy64

# Fewest correspondences from which a pose is determined in general position (P3P needs a
# fourth point to pick among its up to four solutions); OpenCV's solvers require it too.
MIN_PNP_POINTS = 4

# Relative singular-value threshold below which a point set counts as collinear.
DEGENERACY_TOLERANCE = 1e-6


class PnPError(ValueError):
    """PnP could not determine a pose: too few points, degenerate geometry, or no consensus."""


class PnPResult(NamedTuple):
    """R: (3, 3) world-to-camera rotation. t: (3,) translation, metres.
    inliers: (N,) bool, correspondences reprojecting within the threshold under the final (R, t)."""

    R: ArrayLike
    t: ArrayLike
    inliers: ArrayLike


def _require_not_collinear(points: np.ndarray, what: str) -> None:
    singular_values = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if singular_values[0] == 0 or singular_values[1] <= DEGENERACY_TOLERANCE * singular_values[0]:
        raise PnPError(f"solve_pnp: {what} are collinear (or coincide); the pose is undetermined")


def solve_pnp(
    object_points: ArrayLike,
    image_points: ArrayLike,
    K: ArrayLike,
    dist: ArrayLike | None = None,
    ransac: bool = True,
    reprojection_error_px: float = 4.0,
    confidence: float = 0.999,
    max_iterations: int = 1000,
) -> PnPResult:
    """Pose of a calibrated camera from world points and their pixels.

    With ``ransac`` it runs ``cv2.solvePnPRansac`` (P3P hypotheses from minimal samples of 4) to find the inliers,
    otherwise ``cv2.solvePnP`` with SQPnP (globally optimal, planar or not) on all points;
    either way it then refines (R, t) by Levenberg-Marquardt (``cv2.solvePnPRefineLM``) on
    the inliers and recomputes the inlier mask with the refined pose.

    Args:
        object_points: (N, 3) world points, metres.
        image_points: (N, 2) pixels (OpenCV convention).
        K: (3, 3) intrinsics. dist: (4,) k1 k2 p1 p2, or None for none.
        ransac: reject outliers by RANSAC (set False when all correspondences are trusted).
        reprojection_error_px: inlier threshold in pixels.
        confidence, max_iterations: RANSAC settings.

    Returns:
        ``PnPResult(R (3, 3), t (3,), inliers (N,) bool)``, as torch tensors (dtype and device
        of ``object_points``) when ``object_points`` is a tensor, else float64 / bool numpy.

    Raises:
        PnPError: fewer than ``MIN_PNP_POINTS`` correspondences (or inliers), collinear points,
            no consensus, or a pose that puts most inliers behind the camera.
        ValueError: wrongly shaped or non-finite inputs.
    """
    world = to_numpy64(object_points, "solve_pnp object_points")
    pixels = to_numpy64(image_points, "solve_pnp image_points")
    camera_matrix = to_numpy64(K, "solve_pnp K")
    coefficients = np.zeros(4) if dist is None else to_numpy64(dist, "solve_pnp dist")
    if world.ndim != 2 or world.shape[1] != 3:
        raise ValueError(f"solve_pnp: object_points must be (N, 3), got {world.shape}")
    if pixels.shape != (world.shape[0], 2):
        raise ValueError(f"solve_pnp: image_points must be (N={world.shape[0]}, 2), got {pixels.shape}")
    if camera_matrix.shape != (3, 3) or coefficients.shape != (4,):
        raise ValueError(
            f"solve_pnp: K must be (3, 3) and dist (4,), got {camera_matrix.shape} and {coefficients.shape}"
        )
    if not all(np.isfinite(array).all() for array in (world, pixels, camera_matrix, coefficients)):
        raise ValueError("solve_pnp: inputs contain non-finite values")
    if len(world) < MIN_PNP_POINTS:
        raise PnPError(f"solve_pnp: needs at least {MIN_PNP_POINTS} correspondences, got {len(world)}")
    _require_not_collinear(world, "object points")
    _require_not_collinear(pixels, "image points")

    if ransac:
        found, rvec, tvec, inlier_indices = cv2.solvePnPRansac(
            world, pixels, camera_matrix, coefficients,
            iterationsCount=max_iterations, reprojectionError=reprojection_error_px,
            # P3P rather than EPnP: its 4-point samples need fewer draws than EPnP's 5 for the same
            # confidence, each cheaper: 0.44 vs 2.13 s for the 250 poses of the Pose2Sim demo's
            # initialisation (57% inliers; a scratch measurement). The poses differ (RANSAC keeps
            # other inliers), the demo's rig after the bundle adjustment does not (docs/BENCHMARKS.md).
            confidence=confidence, flags=cv2.SOLVEPNP_P3P,
        )
        inliers = np.zeros(len(world), dtype=bool)
        if found and inlier_indices is not None:
            inliers[inlier_indices.ravel()] = True
    else:
        found, rvec, tvec = cv2.solvePnP(world, pixels, camera_matrix, coefficients, flags=cv2.SOLVEPNP_SQPNP)
        inliers = np.ones(len(world), dtype=bool)
    if not found or inliers.sum() < MIN_PNP_POINTS:
        raise PnPError(f"solve_pnp: no pose with at least {MIN_PNP_POINTS} inliers among {len(world)} correspondences")

    rvec, tvec = cv2.solvePnPRefineLM(world[inliers], pixels[inliers], camera_matrix, coefficients, rvec, tvec)
    reprojected, _ = cv2.projectPoints(world, rvec, tvec, camera_matrix, coefficients)
    errors = np.linalg.norm(reprojected.reshape(-1, 2) - pixels, axis=1)
    rotation = cv2.Rodrigues(rvec)[0]
    translation = tvec.ravel()
    inliers = errors <= reprojection_error_px
    if inliers.sum() < MIN_PNP_POINTS:
        raise PnPError(
            f"solve_pnp: fewer than {MIN_PNP_POINTS} correspondences reproject within "
            f"{reprojection_error_px} px of the refined pose"
        )
    depth = world @ rotation[2] + translation[2]
    if np.count_nonzero(depth[inliers] > 0) <= inliers.sum() / 2:
        raise PnPError("solve_pnp: the best pose puts most inliers behind the camera (degenerate input)")
    return PnPResult(like(rotation, object_points), like(translation, object_points), like(inliers, object_points))
