"""Similarity alignment of point sets and robust averaging of rotations.

Every function accepts numpy arrays or torch tensors and returns the kind of its first argument
(torch keeps dtype, device and gradients; numpy gives float64).
"""

from __future__ import annotations

import roma
import torch

from ._arrays import ArrayLike, like, to_tensor

# Relative singular-value threshold below which a point set counts as collinear, which
# leaves the rotation about its line undetermined.
COLLINEARITY_TOLERANCE = 1e-9

# Geodesic distances below this (radians) are clamped in the Weiszfeld weights 1/d, so an
# estimate sitting exactly on an input rotation does not divide by zero.
WEISZFELD_MIN_DISTANCE = 1e-9


def umeyama(
    src: ArrayLike, dst: ArrayLike, with_scale: bool = True, weights: ArrayLike | None = None
) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
    """Least-squares similarity so that dst ~= s * R @ src + t (Umeyama 1991).

    Minimises sum_i w_i |s R src_i + t - dst_i|^2. ``roma.rigid_points_registration`` solves
    exactly this problem (with scale and weights, batched, differentiable), so this wraps it
    and adds the input checks.

    Args:
        src, dst: (..., N, 3) corresponding points, N >= 3 and not collinear.
        with_scale: estimate s; otherwise s = 1 (a rigid fit).
        weights: (..., N) non-negative, not all zero; None for uniform.

    Returns:
        ``(s (...,), R (..., 3, 3), t (..., 3))``.
    """
    source = to_tensor(src, "umeyama src")
    target = to_tensor(dst, "umeyama dst").to(source)
    if source.ndim < 2 or source.shape[-1] != 3 or source.shape != target.shape:
        raise ValueError(
            f"umeyama: src and dst must both be (..., N, 3), got {tuple(source.shape)} and {tuple(target.shape)}"
        )
    if source.shape[-2] < 3:
        raise ValueError(f"umeyama: needs at least 3 points, got {source.shape[-2]}")
    if weights is None:
        point_weights = torch.ones(source.shape[:-1], dtype=source.dtype, device=source.device)
    else:
        point_weights = to_tensor(weights, "umeyama weights").to(source)
        if point_weights.shape != source.shape[:-1]:
            raise ValueError(f"umeyama: weights must be {tuple(source.shape[:-1])}, got {tuple(point_weights.shape)}")
        if (point_weights < 0).any() or (point_weights.sum(-1) <= 0).any():
            raise ValueError("umeyama: weights must be non-negative and not all zero")
    with torch.no_grad():
        normalized = point_weights / point_weights.sum(-1, keepdim=True)
        centered = source - (normalized.unsqueeze(-1) * source).sum(-2, keepdim=True)
        spread = torch.linalg.svdvals(centered * normalized.sqrt().unsqueeze(-1))
        if (spread[..., 1] <= COLLINEARITY_TOLERANCE * spread[..., 0]).any():
            raise ValueError("umeyama: src points are collinear (or coincide); the rotation is undetermined")
    if with_scale:
        rotation, translation, scale = roma.rigid_points_registration(
            source, target, weights=point_weights, compute_scaling=True
        )
    else:
        rotation, translation = roma.rigid_points_registration(source, target, weights=point_weights)
        scale = torch.ones(source.shape[:-2], dtype=source.dtype, device=source.device)
    return like(scale, src), like(rotation, src), like(translation, src)


def _weighted_median(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """(...,) weighted median of (..., M) values with (..., M) non-negative weights."""
    sorted_values, order = values.sort(dim=-1)
    cumulative = weights.gather(-1, order).cumsum(dim=-1)
    index = (cumulative < 0.5 * cumulative[..., -1:]).sum(dim=-1, keepdim=True)
    return sorted_values.gather(-1, index).squeeze(-1)


def _tangent_residuals(estimate: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
    """(..., M, 3) rotation vectors v_i with matrices_i = estimate @ exp(v_i); |v_i| is the geodesic distance."""
    return roma.rotmat_to_rotvec(estimate.unsqueeze(-3).transpose(-1, -2) @ matrices)


def _weiszfeld(
    estimate: torch.Tensor, matrices: torch.Tensor, weights: torch.Tensor, max_iterations: int, tolerance: float
) -> torch.Tensor:
    """Weiszfeld iterations for the weighted geodesic L1 median, from ``estimate`` (..., 3, 3)."""
    for _ in range(max_iterations):
        residuals = _tangent_residuals(estimate, matrices)
        pull = weights / residuals.norm(dim=-1).clamp(min=WEISZFELD_MIN_DISTANCE)
        step = (pull.unsqueeze(-1) * residuals).sum(-2) / pull.sum(-1, keepdim=True)
        estimate = estimate @ roma.rotvec_to_rotmat(step)
        if step.norm(dim=-1).max() < tolerance:
            break
    return estimate


def average_rotations(
    rotations: ArrayLike,
    weights: ArrayLike | None = None,
    outlier_factor: float | None = 3.0,
    max_iterations: int = 100,
    tolerance: float = 1e-12,
) -> ArrayLike:
    """Robust mean of rotations: a trimmed weighted geodesic L1 median on SO(3).

    1. Start from the chordal L2 mean (the weighted sum of matrices projected onto SO(3)
       by SVD).
    2. Weiszfeld's iteratively reweighted update in the tangent space (Hartley, Aftab &
       Trumpf, "L1 rotation averaging using the Weiszfeld algorithm", CVPR 2011): each
       input pulls with weight w_i / d_i, d_i its geodesic distance to the estimate, so a
       gross outlier pulls no harder than an inlier; the median survives any minority of
       outliers (breakdown point 50%).
    3. The median is still biased by a fraction of the inlier spread when the outliers
       agree with each other (e.g. one consistently wrong solution), so inputs farther
       than ``outlier_factor`` times the weighted median distance are dropped and step 2
       is repeated on the rest. For Gaussian inlier noise the threshold 3 keeps all but
       ~0.03% of inliers (the chi(3) median is 1.54 sigma). None skips this step.

    Args:
        rotations: (..., M, 3, 3) rotation matrices.
        weights: (..., M) non-negative, at least one positive per batch entry; None for
            uniform. Entries of weight zero are ignored entirely (they may hold garbage).
        outlier_factor: trimming threshold of step 3, in weighted-median distances.
        max_iterations, tolerance: Weiszfeld stops when its step is below ``tolerance`` rad.

    Returns:
        (..., 3, 3) the robust mean rotation.
    """
    matrices = to_tensor(rotations, "average_rotations rotations")
    if matrices.ndim < 3 or matrices.shape[-2:] != (3, 3) or matrices.shape[-3] < 1:
        raise ValueError(
            f"average_rotations: rotations must be (..., M, 3, 3) with M >= 1, got {tuple(matrices.shape)}"
        )
    if weights is None:
        sample_weights = torch.ones(matrices.shape[:-2], dtype=matrices.dtype, device=matrices.device)
    else:
        sample_weights = to_tensor(weights, "average_rotations weights").to(matrices)
        if sample_weights.shape != matrices.shape[:-2]:
            raise ValueError(
                f"average_rotations: weights must be {tuple(matrices.shape[:-2])}, got {tuple(sample_weights.shape)}"
            )
        if (sample_weights < 0).any() or (sample_weights.sum(-1) <= 0).any():
            raise ValueError("average_rotations: weights must be non-negative with a positive sum per batch entry")
    identity = torch.eye(3, dtype=matrices.dtype, device=matrices.device)
    matrices = torch.where((sample_weights > 0)[..., None, None], matrices, identity)

    chordal_mean = roma.special_procrustes((sample_weights[..., None, None] * matrices).sum(-3))
    estimate = _weiszfeld(chordal_mean, matrices, sample_weights, max_iterations, tolerance)
    if outlier_factor is not None:
        distances = _tangent_residuals(estimate, matrices).norm(dim=-1)
        threshold = outlier_factor * _weighted_median(distances, sample_weights)
        kept_weights = sample_weights * (distances <= threshold.unsqueeze(-1))
        estimate = _weiszfeld(estimate, matrices, kept_weights, max_iterations, tolerance)
    return like(estimate, rotations)


def relative_rotations(world_to_camera: ArrayLike, reference: int = 0) -> ArrayLike:
    """Each camera's rotation relative to a reference camera: R_c @ R_reference^T.

    The result maps reference-camera coordinates to camera-c coordinates, and is
    independent of the world frame, so it can be averaged across frames whose world
    (e.g. a per-frame body-centred frame) differs.

    Args:
        world_to_camera: (..., C, 3, 3) world-to-camera rotations.
        reference: index of the reference camera (its result is the identity).

    Returns:
        (..., C, 3, 3).
    """
    matrices = to_tensor(world_to_camera, "relative_rotations world_to_camera")
    if matrices.ndim < 3 or matrices.shape[-2:] != (3, 3) or not -matrices.shape[-3] <= reference < matrices.shape[-3]:
        raise ValueError(
            "relative_rotations: expected (..., C, 3, 3) and a reference camera index, "
            f"got {tuple(matrices.shape)} and {reference}"
        )
    return like(matrices @ matrices[..., reference : reference + 1, :, :].transpose(-1, -2), world_to_camera)


def average_relative_rotations(per_frame: ArrayLike, valid: ArrayLike | None = None) -> ArrayLike:
    """One robust estimate per camera from per-frame estimates of its relative rotation.

    Args:
        per_frame: (F, C, 3, 3) per-frame estimates of each camera's rotation relative to the
            reference (see ``relative_rotations``).
        valid: (F, C) bool, False where a frame gave no (or an untrusted) estimate for a
            camera; None for all valid.

    Returns:
        (C, 3, 3) the geodesic median over frames for each camera (``average_rotations``).
    """
    matrices = to_tensor(per_frame, "average_relative_rotations per_frame")
    if matrices.ndim != 4 or matrices.shape[-2:] != (3, 3):
        raise ValueError(f"average_relative_rotations: per_frame must be (F, C, 3, 3), got {tuple(matrices.shape)}")
    if valid is None:
        mask = torch.ones(matrices.shape[:2], dtype=torch.bool, device=matrices.device)
    else:
        mask = torch.as_tensor(valid, dtype=torch.bool, device=matrices.device)
        if mask.shape != matrices.shape[:2]:
            raise ValueError(
                f"average_relative_rotations: valid must be {tuple(matrices.shape[:2])}, got {tuple(mask.shape)}"
            )
    unseen = (~mask.any(dim=0)).nonzero().flatten().tolist()
    if unseen:
        raise ValueError(f"average_relative_rotations: cameras {unseen} have no valid frame")
    median = average_rotations(matrices.transpose(0, 1), weights=mask.T.to(matrices.dtype))
    return like(median, per_frame)
