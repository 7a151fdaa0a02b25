"""Data and regularisation energies of the fit (the paper's "Registration Details").

Each energy is a small function of tensors with its shapes documented, so the solver can
compose them per stage and tests can check them alone. Priors over shape, expression and
pose live in ``holocap.prior``; the fitter takes them as callables.
"""

from __future__ import annotations

import roma
import torch

from holocap.camera.projection import project_points

# Points closer than this to a camera's plane are treated as not seen (their projection is
# meaningless and its gradient explodes).
MIN_DEPTH_M = 0.05


def landmark_energy(points: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, dist: torch.Tensor,
                    mean: torch.Tensor, sigma: torch.Tensor, visible: torch.Tensor,
                    robust_scale: float | None = None) -> torch.Tensor:
    """E_ldmks = Σ_{f,c,l} ‖π_c(p_fl) − μ_fcl‖² / (2 σ_fcl²) over visible landmarks.

    With ``robust_scale`` s, each normalised squared residual r² is passed through the
    Cauchy loss s² log(1 + r²/s²): equal to r² for small residuals, logarithmic for detector
    outliers (a hand assigned to the wrong side, a face found in the background).

    Args:
        points: (F, L, 3) model landmarks in world coordinates, or (F, C, L, 3) where each view
            sees its own (``misread_points``).
        K, R, t, dist: (C, 3, 3), (C, 3, 3), (C, 3), (C, 4) cameras.
        mean: (F, C, L, 2) observed pixels; sigma: (F, C, L) pixels; visible: (F, C, L) bool.
    Returns:
        () energy.
    """
    projection = project_points(points if points.dim() == 4 else points[:, None], K, R, t, dist)  # (F, C, L, 2)
    seen = visible & (projection.depth > MIN_DEPTH_M)
    # Unseen landmarks may hold NaN (Observations allow it): replace them before any arithmetic,
    # since torch.where passes NaN gradients from the branch it does not select.
    mean = torch.where(seen[..., None], mean, projection.pixels.detach())
    safe_sigma = torch.where(seen, sigma, torch.ones_like(sigma))
    squared = ((projection.pixels - mean) ** 2).sum(-1) / safe_sigma ** 2
    squared = torch.where(seen, squared, torch.zeros_like(squared))
    if robust_scale is not None:
        squared = robust_scale ** 2 * torch.log1p(squared / robust_scale ** 2)
    return 0.5 * squared.sum()


def landmark_spread(points: torch.Tensor) -> torch.Tensor:
    """() mean squared distance (m²) of (F, L, 3) points to each frame's centroid: the body's size²."""
    return ((points - points.mean(dim=1, keepdim=True)) ** 2).sum(-1).mean()


def temporal_energy(points: torch.Tensor, reference_spread: torch.Tensor | float | None = None) -> torch.Tensor:
    """E_temp = Σ_f ‖p_{f+1} − 2 p_f + p_{f−1}‖²: the 3D landmarks' acceleration, against jitter.

    The paper penalises the frame-to-frame distance (velocity) of its vertices. That pulls every
    moving landmark towards stillness: on the synthetic motion set (people walking, running,
    kicking, turning at 24–60 fps) it made the fit worse than no temporal term at all, while the
    second difference leaves steady motion free and still damps detector noise, whose second
    differences are larger than its first (variance 6σ² against 2σ² for independent noise per frame);
    docs/BENCHMARKS.md. holocap uses the 3D landmarks rather than projected points, which does the
    same job without counting each motion once per camera. With ``reference_spread`` (the body's
    ``landmark_spread`` at the start), the energy is measured relative to the body's size —
    × reference_spread / current spread — so that shrinking the body cannot lower it: with a
    Cauchy-saturated landmark term it otherwise did (synthetic sequences shrank from 1.6 to 0.6 m).

    Args:
        points: (F, L, 3).
    Returns:
        () energy, 0 for fewer than 3 frames.
    """
    if points.shape[0] < 3:
        return points.new_zeros(())
    acceleration = ((points[2:] - 2.0 * points[1:-1] + points[:-2]) ** 2).sum()
    if reference_spread is None:
        return acceleration
    return acceleration * reference_spread / landmark_spread(points).clamp(min=1e-6)


def misread_points(points: torch.Tensor, rows: slice, misread: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Each view's copy of the landmarks, the ``rows`` of one detector crop (the face mesh) moved
    rigidly as that view's detector misread them.

    Why: a crop detector's errors are not independent per point. MediaPipe's face mesh places its
    478 points by one reading of the head's pose; when that reading is off by a few degrees, every
    point moves together. Counted as 478 independent errors of σ ~1–2 px, that one misreading
    outweighed the body's 33 points many times over, and the fit turned and moved the head to
    follow it: with the true cameras on the synthetic motion set, the head joint ended 52 mm off,
    44 mm without the face, and on its walk the face landmarks fitted closer than the true body's
    (energy 7.6k vs 17.4k; docs/BENCHMARKS.md). A nuisance rigid motion per view and frame, held near zero by
    ``misread_energy``, takes up the shared part; the rest of the pattern (expression, face shape,
    the parallax of a turning head) still fits.

    Args:
        points: (F, L, 3) world landmarks.
        rows: the crop's landmarks within L.
        misread: (F, C, 6) per frame and view a rotation vector (radians) about the crop's centroid
            and a translation (metres), both in the camera's axes.
        R: (C, 3, 3) world-to-camera rotations.
    Returns:
        (F, C, L, 3) world landmarks as each view sees them.
    """
    frames, count = misread.shape[:2]
    crop = points[:, rows]  # (F, N, 3)
    centre = crop.mean(dim=1, keepdim=True)[:, None]  # (F, 1, 1, 3)
    # The misreading's rotation in world axes: Rᵀ Rot(ω) R, and its translation Rᵀ τ.
    turn = R.transpose(-1, -2) @ roma.rotvec_to_rotmat(misread[..., :3]) @ R  # (F, C, 3, 3)
    shift = (R.transpose(-1, -2) @ misread[..., 3:, None])[..., 0]  # (F, C, 3)
    moved = (crop[:, None] - centre) @ turn.transpose(-1, -2) + centre + shift[:, :, None]
    seen = points[:, None].expand(frames, count, *points.shape[1:]).clone()
    seen[:, :, rows] = moved
    return seen


def misread_energy(misread: torch.Tensor, rotation_sigma: float, translation_sigma: float) -> torch.Tensor:
    """E_misread = ½ Σ_{f,c} ‖ω_fc‖² / σ_r² + ‖τ_fc‖² / σ_t²: a Gaussian prior on the crop misreadings of
    ``misread_points`` ((F, C, 6): rotation vector in radians, translation in metres), with σ_r in
    radians and σ_t in metres. Returns () energy."""
    return 0.5 * ((misread[..., :3] ** 2).sum() / rotation_sigma ** 2
                  + (misread[..., 3:] ** 2).sum() / translation_sigma ** 2)


def camera_drift_energy(centers: torch.Tensor, initial_centers: torch.Tensor) -> torch.Tensor:
    """E_cam = ‖Q − Q_init‖²: camera centres (C, 3) held near their initial positions."""
    return ((centers - initial_centers) ** 2).sum()


def detector_pose_energy(points: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """E_3d = Σ_{f,c,l} w_fcl ‖s R p_fl + T − q_fcl‖²: the body's articulation held near the detector's
    own 3D pose of each view, after the best similarity (s, R, T) per frame and view.

    Why: a single view leaves each limb's depth free, and the reprojection term alone lets the fit
    bend limbs along the rays to follow the detections' errors (on synthetic renders, one view's
    optimisation made the body worse than its detector-based start; docs/BENCHMARKS.md). The
    similarity makes the term blind to where the body is, how it is turned and how large it is —
    which the detector's hip-centred, roughly metric 3D pose does not know or gets wrong — so it
    constrains the articulation alone. The model's points are aligned onto the targets, not the reverse, so
    the residual is in the detector's metres and shrinking the body cannot lower it.

    Args:
        points: (F, L, 3) model points matching the targets.
        targets: (F, C, L, 3) each view's detected 3D pose (any axes, metres).
        weights: (F, C, L) ≥ 0; frames and views with fewer than 4 weighted points are skipped.
    Returns:
        () energy (m²).
    """
    frames, count, landmarks, _ = targets.shape
    source = points[:, None].expand(frames, count, landmarks, 3).reshape(-1, landmarks, 3)
    target = targets.reshape(-1, landmarks, 3).to(points.dtype)
    weight = weights.reshape(-1, landmarks).to(points.dtype)
    usable = (weight > 0).sum(-1) >= 4
    if not usable.any():
        return points.new_zeros(())
    source, target, weight = source[usable], target[usable], weight[usable]
    rotation, translation, scale = roma.rigid_points_registration(source, target, weights=weight + 1e-9,
                                                                  compute_scaling=True)
    aligned = scale[:, None, None] * source @ rotation.transpose(-1, -2) + translation[:, None]
    return (weight * ((aligned - target) ** 2).sum(-1)).sum()


def eyelid_energy(penetration: torch.Tensor, allowance: torch.Tensor) -> torch.Tensor:
    """E_eyes = Σ_{f,v} max(0, d_fv − a_v)²: eyelid vertices sunk into their eyeball's sphere deeper
    than the model's own shapes sink them (the paper's eyelid/eyeball part of E_intsct).

    Args:
        penetration: (F, V) metres each eyelid vertex lies inside its eyeball's sphere
            (``holocap.model.eyes.EyeContact.penetration``).
        allowance: (V,) metres it may (``EyeContact.allowance``: the deepest Anny's artists made it).
    Returns:
        () energy (m²).
    """
    return (torch.relu(penetration - allowance.to(penetration)) ** 2).sum()
