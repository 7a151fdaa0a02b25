"""Initialisation: body pose from a 3D pose by inverse kinematics, placement and cameras by PnP.

The paper's "No DNN init" ablation shows the fit needs a good start. holocap starts from the
detector's 3D body pose (MediaPipe's world landmarks, metric, hip-centred): inverse kinematics
on the HumanModel gives pose and proportions; PnP of the posed model's landmarks against each
view's 2D detections then places the body in every view, frame by frame. With several views,
each frame gives every camera's pose relative to the reference camera; robust averaging over
frames (rotations on SO(3), translations by median) gives one rig — the whole body is used, not
only the head, so blurred or small faces still work. Once the rig is known, the body landmarks
triangulated from all views place the body in every frame (``placement_on_points``), and re-pose
it where one view's 3D reading disagrees with them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import roma
import torch

from holocap.camera import PnPError, average_relative_rotations, relative_rotations, solve_pnp, umeyama
from holocap.fit.solver import FitWeights, ParamsOptimizer, Stage
from holocap.model import HumanModel, HumanParams, LandmarkSet
from holocap.model.params import PARAM_GROUP_BY_NAME

logger = logging.getLogger(__name__)

MIN_PNP_LANDMARKS = 6
# A frame is placed on triangulated landmarks when at least this many of them are accepted.
MIN_PLACEMENT_POINTS = 8


class PointFit(ParamsOptimizer):
    """Inverse kinematics: parameters whose landmarks best match 3D target points.

    Targets are compared after removing each frame's mean over visible points when
    ``centred`` (a hip-centred detector pose has no meaningful absolute position).

    Args:
        landmark_set: the model points that correspond to the targets, (L,).
        targets: (F, L, 3) metres, in the model's world axes.
        weights: (F, L) confidence of each target (0 = ignore).
    """

    def __init__(self, model: HumanModel, landmark_set: LandmarkSet, targets: torch.Tensor, weights: torch.Tensor,
                 initial: HumanParams, priors=None, fit_weights: FitWeights | None = None, centred: bool = True) -> None:
        super().__init__(model, initial, priors, fit_weights)
        self.landmark_set = landmark_set
        self.targets = targets.to(model.dtype)
        self.target_weights = weights.to(model.dtype)
        self.centred = centred

    def _centre(self, points: torch.Tensor) -> torch.Tensor:
        if not self.centred:
            return points
        total = self.target_weights.sum(dim=1, keepdim=True).clamp(min=1e-9)
        mean = (points * self.target_weights[..., None]).sum(dim=1, keepdim=True) / total[..., None]
        return points - mean

    def energy(self):
        params = self.params()
        points = self.model(params, landmark_sets=[self.landmark_set], vertices=False,
                            validate=False).landmarks[self.landmark_set.name]
        residual = self._centre(points) - self._centre(self.targets)
        terms = {"points": (self.target_weights * (residual ** 2).sum(-1)).sum() * 1e4}  # per cm²
        terms.update(self.prior_terms(params))
        return sum(terms.values()), terms


def pose_from_3d_points(model: HumanModel, landmark_set: LandmarkSet, targets: torch.Tensor, weights: torch.Tensor,
                        initial: HumanParams, priors=None, iterations: int = 40) -> HumanParams:
    """Body pose, orientation and proportions from a hip-centred 3D pose (inverse kinematics).

    Args:
        targets: (F, L, 3) points matching ``landmark_set``, model world axes (y up), metres.
        weights: (F, L) per-point confidence.
    Returns:
        parameters with body pose, global orientation and body shape fitted (translation is
        left for PnP).
    """
    initial = initial.replace(global_orient=_orientation_onto(model, landmark_set, initial, targets, weights))
    fit = PointFit(model, landmark_set, targets, weights, initial, priors)
    fit.run([Stage("pose", ("global_orient", "body_pose", "body_shape"), 2 * iterations)])
    return fit.params().map(lambda t: t.detach())


def _orientation_onto(model: HumanModel, landmark_set: LandmarkSet, initial: HumanParams, targets: torch.Tensor,
                      weights: torch.Tensor) -> torch.Tensor:
    """(F, 3) per-frame global orientation that best turns the initial pose's points onto the targets.

    Why closed form: with the pose held, PointFit's energy in the orientation alone is a weighted
    rigid registration of centred points, which Kabsch's method (``roma.rigid_points_registration``)
    solves exactly, where L-BFGS took 30 iterations of the whole model for it (with ``RIG_PNP_FRAMES``
    of holocap.fit.capture, the Pose2Sim demo's initialise stage went from 10.6-12.1 to 6.5-8.0 s,
    docs/BENCHMARKS.md). Frames with fewer than 3 weighted points keep their orientation.
    """
    body_frame = initial.replace(global_orient=torch.zeros_like(initial.global_orient))
    with torch.no_grad():
        points = model(body_frame, landmark_sets=[landmark_set], vertices=False).landmarks[landmark_set.name]
    weights = weights.to(points.dtype)
    usable = (weights > 0).sum(dim=1) >= 3
    rotation, _ = roma.rigid_points_registration(points, targets.to(points.dtype), weights=weights + 1e-9)
    found = roma.rotmat_to_rotvec(rotation).to(initial.global_orient.dtype)
    return torch.where(usable[:, None], found, initial.global_orient)


@dataclass
class ViewPoses:
    """Per-frame pose of the model's body frame in one camera: x_cam = R x_body + t.

    R: (F, 3, 3); t: (F, 3); ok: (F,) bool where PnP found a pose.
    """

    R: np.ndarray
    t: np.ndarray
    ok: np.ndarray


def body_poses_in_view(body_points: np.ndarray, pixels: np.ndarray, visible: np.ndarray, K: np.ndarray,
                       dist: np.ndarray | None = None, inlier_fraction: float = 0.015,
                       min_inlier_px: float = 4.0, frames: np.ndarray | None = None) -> ViewPoses:
    """PnP of the posed model against one view's detections, frame by frame.

    Args:
        body_points: (F, L, 3) model landmarks in the body frame (global orientation and
            translation zero), metres.
        pixels: (F, L, 2) detections; visible: (F, L) bool.
        K: (3, 3); dist: (4,) or None.
        inlier_fraction: RANSAC's inlier threshold as a fraction of the diagonal of the frame's
            detections' bounding box, at least ``min_inlier_px``. Why relative: the start's pose
            is centimetres off, so a fixed threshold is too strict for a person filling a
            1920-pixel frame (8 px kept too few inliers for RANSAC to stop before its 1000
            iterations: 30 ms a frame and view on the Pose2Sim demo) and too loose for a small one.
        frames: the frames to solve (default: all); the others are left without a pose.
    """
    count = body_points.shape[0]
    rotations = np.tile(np.eye(3), (count, 1, 1))
    translations = np.zeros((count, 3))
    ok = np.zeros(count, dtype=bool)
    for frame in range(count) if frames is None else frames:
        seen = visible[frame]
        if seen.sum() < MIN_PNP_LANDMARKS:
            continue
        extent = np.linalg.norm(np.ptp(pixels[frame, seen], axis=0))
        try:
            result = solve_pnp(body_points[frame, seen], pixels[frame, seen], K, dist,
                               reprojection_error_px=max(inlier_fraction * extent, min_inlier_px))
        except PnPError as error:
            logger.debug("frame %d: no PnP pose (%s)", frame, error)
            continue
        rotations[frame], translations[frame], ok[frame] = np.asarray(result.R), np.asarray(result.t), True
    return ViewPoses(rotations, translations, ok)


def rig_from_view_poses(views: list[ViewPoses], reference: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One extrinsic per camera, relative to the reference camera, from per-frame body poses.

    For a frame seen by camera c and the reference r, camera c's pose relative to r is
    R_cr = R_c R_rᵀ, t_cr = t_c − R_cr t_r. Rotations are averaged robustly on SO(3), then
    translations by their per-axis median under the averaged rotation.

    Returns:
        R (C, 3, 3), t (C, 3) mapping reference-camera coordinates to each camera, and the
        number of frames supporting each (C,) (0: the camera never saw the body with the reference).
    """
    R_all = np.stack([view.R for view in views], axis=1)  # (F, C, 3, 3)
    t_all = np.stack([view.t for view in views], axis=1)  # (F, C, 3)
    ok = np.stack([view.ok for view in views], axis=1)  # (F, C)
    valid = ok & ok[:, [reference]]
    relative = relative_rotations(torch.as_tensor(R_all), reference=reference).numpy()
    support = valid.sum(axis=0)
    rotations = np.tile(np.eye(3), (len(views), 1, 1))
    translations = np.zeros((len(views), 3))
    usable = support > 0
    if usable.any():
        averaged = average_relative_rotations(torch.as_tensor(relative[:, usable]), torch.as_tensor(valid[:, usable]))
        rotations[usable] = np.asarray(averaged)
    for camera in np.flatnonzero(usable):
        frames = valid[:, camera]
        candidates = t_all[frames, camera] - np.einsum("ij,fj->fi", rotations[camera], t_all[frames, reference])
        translations[camera] = np.median(candidates, axis=0)
    return rotations, translations, support


def placement_from_view_poses(view: ViewPoses, camera_R: np.ndarray | None = None,
                              camera_t: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """global_orient (F, 3) and transl (F, 3) placing the body in the world of the view's camera.

    camera_R (3, 3), camera_t (3,): that camera's world-to-camera pose; None: the world is the
    camera's own frame (a rig still to be built around the reference view). Frames without a pose
    take the nearest frame's placement (fill-in for the fit to refine).
    """
    ok = np.flatnonzero(view.ok)
    if len(ok) == 0:
        raise ValueError("no frame gives a body pose in the reference view")
    nearest = ok[np.abs(np.arange(len(view.ok))[:, None] - ok[None]).argmin(axis=1)]
    rotations, translations = view.R[nearest], view.t[nearest]
    if camera_R is not None:  # x_world = Rᵀ (x_camera − t)
        rotations = camera_R.T @ rotations
        translations = (translations - camera_t) @ camera_R
    return roma.rotmat_to_rotvec(torch.as_tensor(rotations)).float(), torch.as_tensor(translations).float()


@dataclass
class PointPlacement:
    """Result of ``placement_on_points``: the parameters, which frames were placed on the points
    (F,) and which of those were re-posed by inverse kinematics (F,)."""

    params: HumanParams
    placed: np.ndarray
    reposed: np.ndarray


def placement_on_points(model: HumanModel, landmark_set: LandmarkSet, initial: HumanParams, points: np.ndarray,
                        accepted: np.ndarray, priors=None, iterations: int = 30,
                        repose_rms_m: float = 0.06) -> PointPlacement:
    """The start placed on 3D landmarks (triangulated from a rig), frame by frame.

    Each frame with ``MIN_PLACEMENT_POINTS`` accepted points gets the rigid transform of the
    posed body's landmarks onto them (global orientation and translation). Where the posed body
    still misses them by more than ``repose_rms_m`` (RMS) — a pose read wrongly from one view, such
    as a person seen from behind read as facing the camera — orientation and pose are re-fitted to
    the points by inverse kinematics, then placed again. The body shape is left as it is.

    Args:
        points: (F, L, 3) world points matching ``landmark_set``; accepted: (F, L) bool.
    """
    frames = initial.num_frames
    placed = accepted.sum(1) >= MIN_PLACEMENT_POINTS
    reposed = np.zeros(frames, dtype=bool)
    if not placed.any():
        return PointPlacement(initial, placed, reposed)
    params, misfit = _rigid_placement(model, landmark_set, initial, points, accepted, placed)
    reposed = placed & (misfit > repose_rms_m)
    if reposed.any():
        index = np.flatnonzero(reposed)
        targets = torch.as_tensor(np.nan_to_num(points[index]), dtype=model.dtype)
        weights = torch.as_tensor(accepted[index], dtype=model.dtype)
        fit = PointFit(model, landmark_set, targets, weights, params.frames(index), priors)
        fit.run([Stage("pose", ("global_orient", "body_pose"), iterations)])
        refitted = fit.params().map(lambda value: value.detach())
        values = {}
        for name, value in params.tensors().items():
            if PARAM_GROUP_BY_NAME[name].per_frame:
                value = value.clone()
                value[index] = getattr(refitted, name).to(value.dtype)
            values[name] = value
        params, _ = _rigid_placement(model, landmark_set, HumanParams(**values), points, accepted, reposed)
    return PointPlacement(params, placed, reposed)


def _rigid_placement(model: HumanModel, landmark_set: LandmarkSet, params: HumanParams, points: np.ndarray,
                     accepted: np.ndarray, frames: np.ndarray) -> tuple[HumanParams, np.ndarray]:
    """``params`` with the chosen (F,) frames rigidly moved onto the points; RMS misfit (F,) of those (m)."""
    body_frame = params.replace(global_orient=torch.zeros_like(params.global_orient),
                                transl=torch.zeros_like(params.transl))
    with torch.no_grad():
        body = model(body_frame, landmark_sets=[landmark_set], vertices=False).landmarks[landmark_set.name].double()
    index = np.flatnonzero(frames)
    weights = torch.as_tensor(accepted[index], dtype=torch.float64)
    targets = torch.as_tensor(np.nan_to_num(points[index]))
    _, rotation, translation = umeyama(body[index], targets, with_scale=False, weights=weights)
    moved = body[index] @ rotation.transpose(-1, -2) + translation[:, None]
    misfit = np.full(params.num_frames, np.inf)
    misfit[index] = (((moved - targets) ** 2).sum(-1) * weights).sum(1).div(weights.sum(1)).sqrt().numpy()
    global_orient, transl = params.global_orient.clone(), params.transl.clone()
    global_orient[index] = roma.rotmat_to_rotvec(rotation).to(global_orient.dtype)
    transl[index] = translation.to(transl.dtype)
    return params.replace(global_orient=global_orient, transl=transl), misfit
