"""Self-calibration of a camera rig from multi-view point tracks (a bundle adjustment).

Landmarks detected in several views at the same instant are points of a rigid scene: whatever
the person does, each one is a 3D point seen by those cameras. ``refine_rig`` moves every
camera's extrinsics (but the reference's) and focal length to minimise the σ-normalised,
robust reprojection error of all such points, each point re-triangulated from the current
cameras at every evaluation (variable projection: the 3D points are eliminated, which leaves
6 extrinsic unknowns per camera, plus its focal length or one factor shared by all, instead of
thousands of points, and makes the problem small enough for a dense Levenberg–Marquardt-like
solver with finite differences).

Why on the raw detections rather than on the body model: the model's landmarks carry the
embedding's systematic errors (centimetres for the body), while a detection is compared here
only with the other views' detections of the same landmark. The body fit refines the rig
again afterwards, with the model in the loop.

Gauges: the reference camera's pose fixes the world's rotation and origin; the scale is held by
keeping the mean distance of the other camera centres to the reference one as it was.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import roma
import torch
from scipy.optimize import least_squares

from holocap.camera.cameras import Cameras
from holocap.camera.triangulation import MIN_DEPTH_M, ideal_pixels, triangulate_tensors


@dataclass
class RigRefinement:
    """Result of ``refine_rig``.

    cameras: the refined cameras (same names, image sizes and time offsets).
    cost_before, cost_after: ½ Σ ρ(r²) of the σ-normalised residuals (ρ: Cauchy) plus ½ Σ of the
        squared focal-prior residuals.
    points: how many point tracks were used.
    detections: how many detections those tracks hold (to compare costs of different track sets).
    evaluations: cost evaluations of the solver.
    """

    cameras: Cameras
    cost_before: float
    cost_after: float
    points: int
    detections: int
    evaluations: int


def refine_rig(cameras: Cameras, pixels: np.ndarray, visible: np.ndarray, sigma: np.ndarray, reference: int = 0,
               refine_focal: bool = True, shared_focal: bool = False, focal_prior_sigma: float = 0.25,
               robust_scale: float = 3.0, max_points: int = 3000, max_evaluations: int = 60,
               seed: int = 0) -> RigRefinement:
    """Refine extrinsics and focal lengths of C cameras from N multi-view point tracks.

    Args:
        cameras: C initial cameras; their distortion is held fixed (the detections are undistorted
            once with the initial intrinsics).
        pixels: (N, C, 2) detections of each track in each view (pixels).
        visible: (N, C) bool; tracks seen by fewer than 2 views are ignored.
        sigma: (N, C) standard deviation of each detection (pixels).
        reference: the camera whose pose stays fixed.
        refine_focal: also refine each camera's focal length (aspect ratio and principal point kept).
        shared_focal: with ``refine_focal``, one factor scales every camera's initial focal length
            (cameras of one make and model, whose intrinsics are the same): one unknown instead of
            C, so each camera's bias averages out.
        focal_prior_sigma: standard deviation of log focal around its initial value (0.25: ±25%),
            so a view that barely constrains its focal length keeps the initial one.
        robust_scale: Cauchy scale of the σ-normalised residuals.
        max_points: tracks used at most (a seeded random subset beyond that).
        max_evaluations: cost evaluations at most.
    Returns:
        the refined cameras and the cost before and after.
    """
    count = len(cameras)
    visible = np.asarray(visible, bool) & np.isfinite(pixels).all(-1) & (np.asarray(sigma) > 0)
    tracks = np.flatnonzero(visible.sum(1) >= 2)
    if count < 2 or len(tracks) < 10:
        raise ValueError(f"refine_rig: needs 2 or more cameras and 10 or more tracks seen twice, "
                         f"got {count} cameras and {len(tracks)} tracks")
    if len(tracks) > max_points:
        tracks = np.sort(np.random.default_rng(seed).choice(tracks, max_points, replace=False))
    visible = visible[tracks]
    weights = np.where(visible, 1.0 / np.where(visible, sigma[tracks], 1.0), 0.0)  # (N, C)

    K0 = cameras.K.detach().cpu().double()
    R0 = cameras.R.detach().cpu().double()
    t0 = cameras.t.detach().cpu().double()
    ideal = torch.from_numpy(ideal_pixels(np.nan_to_num(pixels[tracks]), K0.numpy(),
                                          cameras.dist.detach().cpu().double().numpy()))  # (N, C, 2)
    weights = torch.from_numpy(weights)
    centres0 = -(R0.transpose(1, 2) @ t0[..., None])[..., 0]
    baseline0 = float(_mean_baseline(centres0, reference))
    moving = torch.ones(count, 1, dtype=torch.float64)
    moving[reference] = 0.0

    focal_unknowns = 0 if not refine_focal else 1 if shared_focal else count

    def unpack(x: torch.Tensor):
        extrinsics = x[:6 * count].reshape(count, 6)
        R = roma.rotvec_to_rotmat(extrinsics[:, :3] * moving) @ R0
        centres = centres0 + extrinsics[:, 3:6] * moving
        centres = centres[reference] + (centres - centres[reference]) * (baseline0 / _mean_baseline(centres, reference))
        t = -(R @ centres[..., None])[..., 0]
        log_focal = x[6 * count:].expand(count) if refine_focal else x.new_zeros(count)
        K = torch.cat([torch.cat([K0[:, :2, :2] * torch.exp(log_focal)[:, None, None], K0[:, :2, 2:]], dim=2),
                       K0[:, 2:]], dim=1)
        return K, R, t

    def residuals(x: torch.Tensor) -> torch.Tensor:
        K, R, t = unpack(x)
        P = K @ torch.cat([R, t[:, :, None]], dim=2)  # (C, 3, 4)
        points = triangulate_tensors(P, ideal, weights)
        projected = torch.einsum("cij,nj->nci", P[:, :, :3], points) + P[None, :, :, 3]
        # A point behind a camera is clamped to MIN_DEPTH_M there: its residual is large but finite.
        depth = projected[..., 2:].clamp_min(MIN_DEPTH_M)
        error = ((projected[..., :2] / depth - ideal) * weights[..., None]).reshape(-1)
        # The Cauchy loss is applied here, not by the solver, so that it spares the focal prior
        # (a robust prior would let a poorly constrained focal length run away): each residual r
        # becomes sign(r)·√(s² log(1 + r²/s²)), whose square is the Cauchy cost.
        robust = torch.sign(error) * robust_scale * torch.sqrt(torch.log1p((error / robust_scale) ** 2))
        prior = x[6 * count:] / focal_prior_sigma
        return torch.cat([robust, prior])

    def as_tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(x, dtype=np.float64))

    x0 = np.zeros(6 * count + focal_unknowns)
    scale = np.r_[np.tile(np.r_[[1e-2] * 3, [1e-2 * baseline0] * 3], count), [1e-2] * focal_unknowns]
    # Finite differences: forward-mode differentiation (torch.func.jacfwd) through the batched
    # triangulation took 40 evaluations' time for a Jacobian of 25 unknowns, finite differences 26
    # (a scratch measurement).
    with _torch_threads(1):
        solution = least_squares(lambda x: residuals(as_tensor(x)).numpy(), x0, method="trf", x_scale=scale,
                                 max_nfev=max_evaluations)
        K, R, t = unpack(as_tensor(solution.x))
        cost_before = float(0.5 * (residuals(as_tensor(x0)) ** 2).sum())
    dtype = cameras.dtype
    refined = Cameras(names=list(cameras.names), K=K.to(dtype), dist=cameras.dist, R=R.to(dtype), t=t.to(dtype),
                      image_size=cameras.image_size, time_offset=cameras.time_offset)
    return RigRefinement(refined, cost_before, float(solution.cost), len(tracks), int(visible.sum()),
                         int(solution.nfev))


@contextmanager
def _torch_threads(count: int):
    """Torch's intra-op threads set to ``count`` inside the block. The adjustment's tensors (tens of
    thousands of elements) are too small for a second thread to pay for waking it: one full
    adjustment of the Pose2Sim demo's tracks took 1.65 s on one thread against 2.0-3.0 s on two
    (a scratch measurement, docs/BENCHMARKS.md)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _mean_baseline(centres: torch.Tensor, reference: int) -> torch.Tensor:
    """() mean distance of the other camera centres (C, 3) to the reference one."""
    others = torch.cat([centres[:reference], centres[reference + 1:]])
    return torch.linalg.norm(others - centres[reference], dim=1).mean()
