"""Calibration-free capture: observations → initialisation → staged fit → world space → files.

``fit_observations`` does the work on ``Observations`` (any detector, any number of views);
``Capture`` is its result with a versioned file format (docs/FORMAT.md).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import roma
import torch

from holocap.camera import (Cameras, default_intrinsics, load_cameras_json, refine_rig, rig_from_tracks,
                            save_cameras_json, triangulate_tracks)
from holocap.fit.initialise import (PointPlacement, body_poses_in_view, placement_from_view_poses,
                                    placement_on_points, pose_from_3d_points, rig_from_view_poses)
from holocap.fit.solver import (BODY_VARIABLES, PLACEMENT_VARIABLES, READING_VARIABLES, FitWeights, Prior,
                               SequenceFit, Stage, StageReport, default_stages)
from holocap.fit.mirror import relabel_swapped_readings
from holocap.fit.sync import apply_time_offsets, estimate_time_offsets
from holocap.fit.world import apply_alignment, floor_alignment
from holocap.model import HumanModel, HumanParams, LandmarkSet, packaged_landmark_set
from holocap.model.params import PARAM_GROUP_BY_NAME
from holocap.model.body_joints import body_joint_set
from holocap.model.eyes import EyeContact, eye_contact
from holocap.atomic import write_text_atomic
from holocap.npzfile import read_npz, write_npz_atomic
from holocap.observe import Observations
from holocap.observe.consistency import temporal_consistency

logger = logging.getLogger(__name__)

FILE_FORMAT = "holocap.capture"
FILE_VERSION = 1
# A camera that sees fewer visible landmarks than this over the whole sequence is dropped.
MIN_LANDMARKS_PER_CAMERA = 50
SOLE_POINTS_PER_FOOT = 6
# Tracks of each trial bundle adjustment — those that compare the rig's starts
# (``_self_calibrate_best``) and those that check estimated time offsets: a third of the
# self-calibration's, since trials compare costs and do not keep the rig. One count for both, so
# the offset check's unshifted trial is the PnP start's trial and is not run twice.
TRIAL_TRACKS = 1000
# Relative cost margin by which a later rig start must beat the earlier ones.
START_MARGIN = 0.01
# The initialisation's inverse kinematics runs on every IK_FRAME_STEP-th frame (the rest interpolated).
IK_FRAME_STEP = 2
# Frames of each non-reference view whose PnP builds the initial rig (``_rig_pnp_frames``).
RIG_PNP_FRAMES = 50


class CaptureError(RuntimeError):
    """Capture cannot proceed (no person seen, no usable view); the message says why."""


class CaptureFileError(ValueError):
    """A capture folder that cannot be read; the message names the file and the field."""


@dataclass
class CaptureOptions:
    """Settings of ``fit_observations``.

    iterations: L-BFGS iterations of the placement and camera stages (the body stage gets twice).
    height: the subject's height in metres, when known: it fixes the scale of the scene.
    fps: frame rate of the inputs, for time offsets and the temporal term's weight (None: from the
        observations' timestamps, which image folders take as 30 fps).
    estimate_time_offsets: estimate per-camera offsets from 2D motion (several views).
    intrinsics: (C, 3, 3) known camera matrices, one per input view, instead of the field-of-view
        prior (``holocap.camera.default_intrinsics``); they are then kept fixed.
    fov_deg: each view's field of view across the long image side in degrees, known from the lens
        (one value for every view, or one per input view), instead of the prior's 65°: square pixels
        and a centred principal point (``default_intrinsics``); the focal lengths are then kept fixed.
        Why: a rig of different lenses cannot share the prior's field of view, and the detections do
        not fix a camera's focal length (docs/BENCHMARKS.md, "The face mesh's correlated errors").
    cameras: a known calibration (intrinsics, distortion and extrinsics;
        ``holocap.camera.load_calibration``): the cameras named as the views, or else one camera
        per view in the views' order. The rig is then kept as it is (no rig initialisation,
        self-calibration or camera refinement); the body shape is still fitted, at the
        calibration's scale.
    initialise_from_detector: start from IK on the detector's 3D pose (False: the neutral pose
        facing the reference camera — the paper's "no DNN init" ablation).
    optimise: run the staged L-BFGS (False: keep the initialisation — the "no optimisation" ablation).
    relabel_swaps: undo the detector's left/right swaps (``holocap.fit.mirror``) before initialising.
    self_calibrate: with several views, refine the initial rig's extrinsics by bundle adjustment
        of the detections (``holocap.camera.refine_rig``) before the body fit.
    same_lens: the cameras are of one make and model at one zoom, so their field of view is
        one unknown: the rig's bundle adjustments also refine one factor on every focal length
        (where they come from the field-of-view prior, without ``intrinsics``). Per-camera focal
        lengths follow each view's detector bias and made captures worse; on rigs of different
        lenses one factor cannot fit and ran away (docs/BENCHMARKS.md, "One field of view").
    consistency_check: leave out detections that break from their own track over neighbouring
        frames, and fill the view-frames too uncertain to trust from the frames around them
        (``holocap.observe.consistency``).
    window, overlap: a sequence longer than ``window`` frames is fitted in windows of that many
        frames sharing ``overlap`` (memory bounded by the window; rig and shape from a first pass
        over frames spread across the whole sequence); None fits every frame at once.
    """

    iterations: int = 30
    height: float | None = None
    fps: float | None = None
    estimate_time_offsets: bool = True
    weights: FitWeights = field(default_factory=FitWeights)
    intrinsics: np.ndarray | None = None
    fov_deg: tuple[float, ...] | None = None
    cameras: Cameras | None = None
    initialise_from_detector: bool = True
    optimise: bool = True
    relabel_swaps: bool = True
    self_calibrate: bool = True
    same_lens: bool = False
    consistency_check: bool = True
    window: int | None = 200
    overlap: int = 20


@dataclass
class Capture:
    """One person captured over F frames by C cameras.

    params: fitted parameters (world: y up, floor at y = 0, metres).
    cameras: the cameras in that world, with their time offsets.
    frame_confidence: (F,) in [0, 1] — visible fraction of landmarks times fit quality times the
        share of the body's detections consistent with their tracks (``holocap.observe.consistency``).
    reprojection_error_px: (F, C) mean pixel error of the visible landmarks (NaN: none seen).
    timestamps: (F,) seconds on the reference camera's clock.
    summary: timings per stage, residuals, warnings (also written as summary.json).
    """

    params: HumanParams
    cameras: Cameras
    frame_confidence: np.ndarray
    reprojection_error_px: np.ndarray
    timestamps: np.ndarray
    summary: dict

    def save(self, folder: str | os.PathLike, labels: dict[str, list[str]] | None = None) -> None:
        """Write ``capture.npz``, ``cameras.json`` and ``summary.json`` into ``folder`` (atomically each)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        arrays = {f"params/{name}": value.detach().cpu().numpy() for name, value in self.params.tensors().items()}
        arrays.update({
            "format": np.array(FILE_FORMAT), "version": np.array(FILE_VERSION),
            "camera_names": np.array(self.cameras.names),
            "frame_confidence": self.frame_confidence.astype(np.float32),
            "reprojection_error_px": self.reprojection_error_px.astype(np.float32),
            "timestamps": self.timestamps.astype(np.float64),
        })
        for name, names in (labels or {}).items():
            arrays[f"labels/{name}"] = np.array(names)
        write_npz_atomic(folder / "capture.npz", arrays)
        save_cameras_json(self.cameras, folder / "cameras.json")
        write_text_atomic(folder / "summary.json", json.dumps(self.summary, indent=2, default=float))

    @classmethod
    def load(cls, folder: str | os.PathLike) -> "Capture":
        folder = Path(folder)
        path = folder / "capture.npz"
        arrays = read_npz(path, FILE_FORMAT, FILE_VERSION, CaptureFileError)
        values = {}
        for name in HumanParams.__dataclass_fields__:
            if f"params/{name}" not in arrays:
                raise CaptureFileError(f"{path}: missing field 'params/{name}'")
            values[name] = torch.as_tensor(arrays[f"params/{name}"])
        for key in ("frame_confidence", "reprojection_error_px", "timestamps"):
            if key not in arrays:
                raise CaptureFileError(f"{path}: missing field '{key}'")
        summary_path = folder / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        return cls(HumanParams(**values), load_cameras_json(folder / "cameras.json", dtype=torch.float32),
                   arrays["frame_confidence"], arrays["reprojection_error_px"], arrays["timestamps"], summary)


def sole_landmark_set(model: HumanModel) -> LandmarkSet:
    """Points under each foot (the lowest vertices of each sole at rest), for floor contacts."""
    with torch.no_grad():
        rest = model(model.neutral_params(1)).vertices[0].numpy()
    rows = []
    for side in (1.0, -1.0):  # the subject's left foot has x > 0
        candidates = np.flatnonzero(rest[:, 0] * side > 0.05)
        rows.extend(candidates[np.argsort(rest[candidates, 1])[:SOLE_POINTS_PER_FOOT]])
    rows = np.asarray(rows)[:, None]
    return LandmarkSet("soles", tuple(f"sole_{i}" for i in range(len(rows))), rows, np.ones((len(rows), 1)),
                       model.num_vertices)


def body_height(model: HumanModel, body_shape: torch.Tensor) -> float:
    """Height (m) of the body with ``body_shape`` in the neutral pose (top of the head to the soles)."""
    params = model.neutral_params(1).replace(body_shape=body_shape)
    with torch.no_grad():
        vertices = model(params).vertices[0]
    return float(vertices[:, 1].max() - vertices[:, 1].min())


def shape_for_height(model: HumanModel, height: float) -> torch.Tensor:
    """Average body shape with the ``height`` phenotype set so the body is ``height`` metres tall."""
    body_shape = model.neutral_params(1).body_shape.clone()
    index = model.body_shape_labels.index("height")
    low, high = 0.0, 1.0
    for _ in range(20):  # bisection: the height phenotype grows the body monotonically
        body_shape[index] = 0.5 * (low + high)
        if body_height(model, body_shape) < height:
            low = float(body_shape[index])
        else:
            high = float(body_shape[index])
    return body_shape


def _world_pose_targets(observations: Observations, landmark_sets: list[LandmarkSet], camera: int):
    """The IK problem posed by one view's 3D world pose.

    Returns the model set of the world-pose points (a subset of the set whose labels name
    them), the targets (F, L, 3) and their weights (F, L): visible and finite points count.
    """
    labels = observations.world_pose_labels
    for parent in landmark_sets:
        shared = [label for label in labels if label in parent.labels]
        if len(shared) < 6:
            continue
        targets = torch.as_tensor(observations.world_pose[:, camera, [labels.index(l) for l in shared]])
        rows = observations.set_slice(parent.name)
        visible = observations.visible[:, camera, rows][:, [parent.index(l) for l in shared]]
        weights = torch.as_tensor(visible, dtype=torch.float32) * torch.isfinite(targets).all(-1)
        return parent.subset(shared, name=f"{parent.name}_world"), torch.nan_to_num(targets), weights
    raise CaptureError("the observations' 3D world pose names no landmark of the model's sets")


def _detector_pose_targets(observations: Observations, landmark_sets: list[LandmarkSet]):
    """Every view's 3D world pose as targets of the fit's ``detector_pose`` term: indices (P,) of its
    points in the concatenated landmark sets, targets (F, C, P, 3) and weights (F, C, P); None
    without a world pose."""
    if observations.world_pose is None:
        return None
    per_view = [_world_pose_targets(observations, landmark_sets, c) for c in range(observations.shape[1])]
    world_set = per_view[0][0]
    parent = next(s for s in landmark_sets if set(world_set.labels) <= set(s.labels))
    offset = observations.set_slice(parent.name).start
    indices = torch.as_tensor([offset + parent.index(label) for label in world_set.labels])
    return indices, torch.stack([v[1] for v in per_view], dim=1), torch.stack([v[2] for v in per_view], dim=1)


def _initial_params(model, observations, landmark_sets, reference, options, body_shape, priors,
                    trusted: np.ndarray) -> HumanParams:
    """Pose and proportions by IK from the reference view's 3D pose (neutral when there is none),
    read on the sorted ``trusted`` frames only and interpolated between them.

    Both the detector's world pose and the reference camera use camera-like axes (x right,
    y down, z away), so the start faces the camera: a half turn about x from the model's
    y-up, facing +z rest.
    """
    frames = observations.shape[0]
    facing_camera = torch.tensor([[np.pi, 0.0, 0.0]]).repeat(frames, 1)
    initial = model.neutral_params(frames).replace(body_shape=body_shape, global_orient=facing_camera)
    if observations.world_pose is None or not options.initialise_from_detector:
        return initial
    world_set, targets, weights = _world_pose_targets(observations, landmark_sets, reference)
    pose_prior = {"pose": priors["pose"]} if "pose" in priors else None
    # IK on every other frame, the rest interpolated: it halves the IK's cost (the demo's initialise
    # stage: 20 → 16 s, docs/BENCHMARKS.md) while the fit stages still refine every frame.
    keys = np.unique(np.r_[trusted[::IK_FRAME_STEP], trusted[-1]])
    fitted = pose_from_3d_points(model, world_set, targets[keys], weights[keys], initial.frames(keys), pose_prior,
                                 options.iterations)
    fitted = _interpolate_frames(fitted, keys, frames)
    return fitted.replace(body_shape=body_shape) if options.height is not None else fitted


def _interpolate_frames(params: HumanParams, keys: np.ndarray, frames: int) -> HumanParams:
    """Parameters at every frame from those at the sorted frames ``keys`` (between the two nearest keys)."""
    if len(keys) > 1:
        after = np.clip(np.searchsorted(keys, np.arange(frames)), 1, len(keys) - 1)
    else:
        after = np.zeros(frames, dtype=int)
    before = np.maximum(after - 1, 0)
    span = np.maximum(keys[after] - keys[before], 1)
    weight = torch.as_tensor(np.clip((np.arange(frames) - keys[before]) / span, 0.0, 1.0))
    return _blend_params(params.frames(before), params.frames(after), weight)


def _blend_params(a: HumanParams, b: HumanParams, weight: torch.Tensor) -> HumanParams:
    """Per frame, ``a`` (weight 0) to ``b`` (weight 1), (F,) weights: linear for translations and
    expressions, normalised quaternion interpolation for rotations; shape parameters from ``b``."""
    values = {}
    for name, second in b.tensors().items():
        group, first = PARAM_GROUP_BY_NAME[name], getattr(a, name)
        if not group.per_frame:
            values[name] = second
        elif group.rotation:
            values[name] = _blend_rotations(first, second, weight.to(second.dtype))
        else:
            w = weight.to(second.dtype).reshape(-1, *[1] * (second.dim() - 1))
            values[name] = (1 - w) * first + w * second
    return HumanParams(**values)


def fit_observations(model: HumanModel, observations: Observations, image_sizes: np.ndarray,
                     landmark_sets: list[LandmarkSet] | None = None, priors: dict[str, Prior] | None = None,
                     options: CaptureOptions | None = None, progress=None) -> Capture:
    """Cameras and the person's parameters from observations alone (no calibration).

    Args:
        observations: (F, C, L) detections, ideally with a 3D world pose for initialisation.
        image_sizes: (C, 2) (width, height) of each view.
        landmark_sets: model sets matching ``observations.landmark_sets`` (default: the packaged
            sets of the same names).
        progress: optional callable(stage_name) told as each stage starts.
    """
    options = options or CaptureOptions()
    priors = priors or {}
    timings, warnings_list = {}, []
    start_time = time.perf_counter()
    landmark_sets = landmark_sets or [packaged_landmark_set(name) for name, _ in observations.landmark_sets]

    if options.fov_deg is not None:
        options = replace(options, fov_deg=None, intrinsics=_intrinsics_from_fov(options, image_sizes,
                                                                                 len(observations.camera_names)))
    if options.intrinsics is not None and np.shape(options.intrinsics) != (len(observations.camera_names), 3, 3):
        raise CaptureError(f"intrinsics: expected one 3x3 matrix per view ({len(observations.camera_names)}), "
                           f"got an array of shape {np.shape(options.intrinsics)}")
    if options.cameras is not None:
        if options.intrinsics is not None:
            raise CaptureError("give either known intrinsics or a known calibration (cameras), not both")
        if set(observations.camera_names) <= set(options.cameras.names):
            options = replace(options, cameras=options.cameras.select(list(observations.camera_names)))
        elif len(options.cameras) != len(observations.camera_names):
            raise CaptureError(f"the calibration's cameras ({', '.join(options.cameras.names)}) are not named as "
                               f"the views ({', '.join(observations.camera_names)}), and there are "
                               f"{len(options.cameras)} for {len(observations.camera_names)} view(s)")
    if options.window is not None and not 0 <= options.overlap < options.window:
        raise CaptureError(f"window overlap must be in [0, window): got overlap {options.overlap} "
                           f"for a window of {options.window} frames")
    seen_per_camera = observations.visible.sum(axis=(0, 2))
    if seen_per_camera.max() < MIN_LANDMARKS_PER_CAMERA:
        raise CaptureError("no person was seen in any view")
    kept = np.flatnonzero(seen_per_camera >= MIN_LANDMARKS_PER_CAMERA)
    for camera in np.flatnonzero(seen_per_camera < MIN_LANDMARKS_PER_CAMERA):
        _warn(f"camera '{observations.camera_names[camera]}' never sees the person: dropped", warnings_list)
    if len(kept) < len(observations.camera_names):
        observations = observations.select_cameras(kept)
    image_sizes = np.asarray(image_sizes)[kept]
    frames, count, _ = observations.shape
    names = observations.camera_names
    known_rig = None
    if options.cameras is not None:
        known_rig = _calibration_for_views(options.cameras.select(list(kept)), list(names), image_sizes)
    # The reference view: the one that sees the most landmarks (the paper: lowest mean σ).
    reference = int(np.argmax(observations.visible.sum(axis=(0, 2))))
    if known_rig is not None:
        K = known_rig.K
    elif options.intrinsics is not None:
        K = torch.as_tensor(np.asarray(options.intrinsics, dtype=np.float64)[kept])
    else:
        K = torch.stack([default_intrinsics(int(w), int(h)) for w, h in image_sizes])
    swapped = np.zeros(observations.visible.shape[:2], dtype=bool)
    if options.relabel_swaps:
        _tell(progress, "left/right relabelling")
        stage_start = time.perf_counter()
        observations, swapped = relabel_swapped_readings(observations, landmark_sets, K.numpy(), reference)
        timings["left/right relabelling"] = time.perf_counter() - stage_start
    _warn_per_view(swapped, names, "camera '{name}': the detector swapped the subject's left and right in "
                   "{count} frame(s) (seen from behind?); relabelled", warnings_list)
    uncertain = np.zeros((frames, count), dtype=bool)
    consistency = None
    if options.consistency_check:
        _tell(progress, "consistency check")
        stage_start = time.perf_counter()
        consistency = temporal_consistency(observations, body_set=landmark_sets[0].name)
        observations, uncertain = consistency.apply(observations), consistency.uncertain
        timings["consistency check"] = time.perf_counter() - stage_start
    _warn_per_view(uncertain, names, "camera '{name}': {count} frame(s) too uncertain to trust (most of the "
                   "body breaking from its track): left out, filled from the frames around them", warnings_list)

    time_offsets, offset_check = np.zeros(count), None
    fps = options.fps or _fps(observations)
    if options.estimate_time_offsets and count > 1:
        body_set = observations.landmark_sets[0][0]
        estimated, _ = estimate_time_offsets(observations, body_set, fps, reference=reference)
        whole_frames = np.round(estimated * fps)
        if np.any(whole_frames != 0):  # large enough to be checked against the geometry (_SpanProblem.fit)
            offset_check = _OffsetCheck(estimated, apply_time_offsets(observations, whole_frames / fps, fps),
                                        apply_time_offsets(observations, estimated, fps))
        elif np.any(estimated != 0.0):
            observations, time_offsets = apply_time_offsets(observations, estimated, fps), estimated
    body_shape = (shape_for_height(model, options.height) if options.height is not None
                  else model.neutral_params(1).body_shape)
    span = _SpanProblem(model, landmark_sets, priors, options, K, reference, image_sizes, fps, progress,
                        timings, warnings_list, eye_contact(model))
    window = options.window
    if window is None or frames <= window:
        fitted = span.fit(observations, body_shape, uncertain, cameras=known_rig, offset_check=offset_check)
        params, cameras, windows = fitted.params, fitted.cameras, []
    else:
        params, cameras, fitted, windows = _fit_in_windows(span, observations, uncertain, body_shape, window,
                                                           options.overlap, offset_check, known_rig)
    if fitted.offsets_accepted:
        observations, time_offsets = offset_check.applied, offset_check.offsets
    cameras = Cameras(names=list(cameras.names), K=cameras.K, dist=cameras.dist, R=cameras.R, t=cameras.t,
                      image_size=cameras.image_size, time_offset=torch.as_tensor(time_offsets, dtype=cameras.dtype))

    _tell(progress, "world")
    stage_start = time.perf_counter()
    soles, joints = sole_landmark_set(model), body_joint_set()
    points = _landmarks_in_chunks(model, params, [soles, joints], window or frames)
    joint_points = points["body_joints"].double().numpy()
    alignment = floor_alignment(points["soles"].double().numpy(),
                                joint_points[:, joints.index("head")], joint_points[:, joints.index("pelvis")])
    timings["world"] = time.perf_counter() - stage_start

    errors, confidence = _quality_in_chunks(span, observations, cameras, params, window or frames)
    if consistency is not None:
        confidence = confidence * consistency.reliable_share(observations.set_slice(landmark_sets[0].name))
    params, cameras = apply_alignment(alignment, params, cameras.to(dtype=torch.float64))
    timings["total"] = time.perf_counter() - start_time
    summary = {
        "frames": frames, "cameras": list(names), "reference_camera": names[reference],
        "timings_s": timings,
        "stages": [{"name": r.name, "energy_before": r.energy_before, "energy_after": r.energy_after,
                    "terms": r.terms, "seconds": r.seconds} for r in fitted.reports],
        "reprojection_error_px": {name: float(np.nanmedian(errors[:, c])) if np.isfinite(errors[:, c]).any()
                                  else None for c, name in enumerate(names)},
        "time_offsets_s": {name: float(offset) for name, offset in zip(names, time_offsets)},
        "world": {"up_from": alignment.source, "floor_contacts": alignment.contacts},
        "height_m": body_height(model, params.body_shape),
        "unreliable_frames": [int(f) for f in np.flatnonzero(confidence < 0.5)],
        "relabelled_frames": {names[c]: [int(f) for f in np.flatnonzero(swapped[:, c])] for c in range(count)
                              if swapped[:, c].any()},
        "uncertain_frames": {names[c]: [int(f) for f in np.flatnonzero(uncertain[:, c])] for c in range(count)
                             if uncertain[:, c].any()},
        "outlier_detections": ({name: int(consistency.outliers[:, c].sum()) for c, name in enumerate(names)}
                               if consistency is not None else None),
        "warnings": warnings_list,
    }
    if fitted.calibration is not None:
        summary["self_calibration"] = fitted.calibration
    if windows:
        summary["windows"] = windows
    return Capture(params, cameras.to(dtype=torch.float32), confidence, errors,
                   observations.timestamps[:, reference].astype(np.float64), summary)


def _intrinsics_from_fov(options: CaptureOptions, image_sizes: np.ndarray, views: int) -> np.ndarray:
    """(C, 3, 3) camera matrices of the views' known fields of view (``CaptureOptions.fov_deg``)."""
    if options.intrinsics is not None or options.cameras is not None:
        raise CaptureError("give the fields of view, known intrinsics or a known calibration: only one of them")
    fields = list(options.fov_deg)
    if len(fields) not in (1, views):
        raise CaptureError(f"fields of view: give one for every view or one per view ({views}), got {len(fields)}")
    if not all(0.0 < fov < 180.0 for fov in fields):
        raise CaptureError(f"fields of view must lie between 0 and 180 degrees, got {', '.join(map(str, fields))}")
    fields = fields * views if len(fields) == 1 else fields
    return np.stack([default_intrinsics(int(w), int(h), float(fov)).numpy()
                     for (w, h), fov in zip(np.asarray(image_sizes), fields)])


# A calibration's image size may differ from its video's by this fraction per axis and be used
# as it is: the Pose2Sim demo's Qualisys cameras read out 1088 sensor columns for 1080-wide videos.
CALIBRATION_SIZE_TOLERANCE = 0.01


def _calibration_for_views(calibration: Cameras, names: list[str], image_sizes: np.ndarray) -> Cameras:
    """The calibration's cameras (float64) named as the views they belong to, with intrinsics
    scaled where a view's frames are a uniformly resized version of the calibrated images."""
    K = calibration.K.double().clone()
    for index, (calibrated, size) in enumerate(zip(calibration.image_size.tolist(), np.asarray(image_sizes).tolist())):
        ratio = np.asarray(size, dtype=float) / np.asarray(calibrated, dtype=float)
        if np.abs(ratio - 1).max() <= CALIBRATION_SIZE_TOLERANCE:
            continue
        if abs(ratio[0] - ratio[1]) > CALIBRATION_SIZE_TOLERANCE * ratio.mean():
            raise CaptureError(f"calibration camera '{calibration.names[index]}' is for {calibrated[0]}x{calibrated[1]} "
                               f"images, its view '{names[index]}' is {size[0]}x{size[1]} (a different aspect ratio)")
        K[index, :2] *= float(ratio.mean())
    return Cameras(names=names, K=K, dist=calibration.dist.double(), R=calibration.R.double(),
                   t=calibration.t.double(), image_size=torch.as_tensor(np.asarray(image_sizes)))


@dataclass
class _SpanFit:
    """One fitted span of frames: parameters (detached), cameras, stage reports, self-calibration,
    and whether the time offsets under check were accepted (then the span was fitted with them)."""

    params: HumanParams
    cameras: Cameras
    reports: list[StageReport]
    calibration: dict | None
    offsets_accepted: bool = False


@dataclass
class _OffsetCheck:
    """Time offsets estimated from motion, to be checked against the rig's geometry before use.

    offsets: (C,) seconds; rounded: the observations shifted by the offsets rounded to whole
    frames (no interpolation, whose smoothing would lower the residuals by itself); applied: the
    observations with the offsets applied as estimated.
    """

    offsets: np.ndarray
    rounded: Observations
    applied: Observations

    def select_frames(self, index) -> "_OffsetCheck":
        return _OffsetCheck(self.offsets, self.rounded.select_frames(index), self.applied.select_frames(index))


@dataclass
class _SpanProblem:
    """What every span of a capture shares: model, landmark sets, priors, options, intrinsics, reference."""

    model: HumanModel
    landmark_sets: list[LandmarkSet]
    priors: dict[str, Prior]
    options: CaptureOptions
    K: torch.Tensor
    reference: int
    image_sizes: np.ndarray
    frame_rate: float  # of the inputs (frames per second)
    progress: object
    timings: dict
    warnings: list[str]
    eyes: EyeContact

    def fit(self, observations: Observations, body_shape: torch.Tensor, uncertain: np.ndarray,
            cameras: Cameras | None = None, fixed_shape: bool = False, frame_gap: float = 1.0,
            offset_check: _OffsetCheck | None = None) -> _SpanFit:
        """Initialise and fit one span of frames.

        ``uncertain`` (F, C) marks the view-frames too uncertain to trust
        (``holocap.observe.consistency``; the observations no longer see them): the reference view's
        give no IK or PnP start (which is interpolated there from the trusted frames around them).

        Without ``cameras``, the rig is initialised (PnP, rotation averaging) and self-calibrated,
        then kept (or, without self-calibration, refined with the body in stage 3). ``cameras`` (a
        known calibration, or the rig of a long capture's first pass) stay fixed. The body shape is
        fitted unless ``fixed_shape`` (a window of a long capture) or the height fixes it. ``frame_gap``:
        the mean number of video frames between consecutive frames of the span, which divides the
        frame rate the temporal term's weight is scaled to (``temporal_weight_at``).
        ``offset_check``: time offsets to accept only if the initial rig's bundle adjustment explains
        the detections shifted by them better than unshifted ones (``observations``).
        """
        options, reference, K = self.options, self.reference, self.K
        frames, count, _ = observations.shape
        names = observations.camera_names
        self._tell("initialise")
        stage_start = time.perf_counter()
        # The reference view's flags only: time offsets, relative to it, never shift its frames.
        trusted = np.flatnonzero(~uncertain[:, reference])
        if len(trusted) == 0:  # the view then sees nothing, and placing the body below says so
            trusted = np.arange(frames)
        initial = _initial_params(self.model, observations, self.landmark_sets, reference, options, body_shape,
                                  self.priors, trusted)
        if fixed_shape:
            initial = initial.replace(body_shape=body_shape)
        body_frame = initial.replace(global_orient=torch.zeros_like(initial.global_orient),
                                     transl=torch.zeros_like(initial.transl))
        with torch.no_grad():
            output = self.model(body_frame, landmark_sets=self.landmark_sets, vertices=False)
        body_points = torch.cat([output.landmarks[s.name] for s in self.landmark_sets], dim=1).double().numpy()
        views_to_place = range(count) if cameras is None else [reference]
        rig_visible = _rig_visible(observations)
        views = {c: body_poses_in_view(body_points, observations.mean[:, c], rig_visible[:, c], K[c].numpy(),
                                       None if cameras is None else cameras.dist[c].numpy(),
                                       frames=None if c == reference else _rig_pnp_frames(frames))
                 for c in views_to_place}
        if not views[reference].ok.any():
            raise CaptureError(f"the body could not be placed in the reference view '{names[reference]}'")
        calibration = None
        if cameras is None:
            R, t, support = rig_from_view_poses([views[c] for c in range(count)], reference=reference)
            for camera in np.flatnonzero(support == 0):
                if camera != reference:
                    self._warn(f"camera '{names[camera]}' shares no frame with the reference view: its pose is a guess")
            cameras = Cameras(names=list(names), K=K, dist=torch.zeros(count, 4, dtype=torch.float64),
                              R=torch.as_tensor(R), t=torch.as_tensor(t),
                              image_size=torch.as_tensor(self.image_sizes))
            fixed = False
        else:
            fixed = True
        global_orient, transl = placement_from_view_poses(views[reference], cameras.R[reference].double().numpy(),
                                                          cameras.t[reference].double().numpy())
        initial = initial.replace(global_orient=global_orient, transl=transl)
        if len(trusted) < frames:
            initial = _interpolate_frames(initial.frames(trusted), trusted, frames)
        self._time("initialise", stage_start)
        offsets_accepted, pnp_trial = False, None
        if offset_check is not None:
            self._tell("check time offsets")
            stage_start = time.perf_counter()
            offsets_accepted, unshifted_trial = self._offsets_agree(observations, offset_check, cameras)
            observations = offset_check.applied if offsets_accepted else observations
            pnp_trial = None if offsets_accepted else unshifted_trial  # the same adjustment as the PnP start's trial
            self._time("check time offsets", stage_start)
        if not fixed and options.self_calibrate and count > 1:
            self._tell("calibrate")
            stage_start = time.perf_counter()
            depth = float(np.median(views[reference].t[views[reference].ok, 2]))
            starts = {"body PnP": cameras, "essential matrices": _epipolar_rig(observations, cameras, reference, depth)}
            cameras, calibration = _self_calibrate_best(observations, starts, reference, self._shared_focal,
                                                        {"body PnP": pnp_trial} if pnp_trial else {})
            self._time("calibrate", stage_start)

        # A rig settled by the bundle adjustment of the detections is kept: refining it again through
        # the body model (stage 3) pulls it towards the embedding's errors — on the Pose2Sim demo
        # it took the largest rotation error from 1.5° to 2.4° (docs/BENCHMARKS.md).
        rig_settled = fixed or (calibration is not None and "skipped" not in calibration)
        placed_on_points = False
        if count > 1 and options.initialise_from_detector:
            self._tell("place on triangulation")
            stage_start = time.perf_counter()
            placement = self._placed_on_triangulation(observations, cameras, initial)
            initial = placement.params
            # Placed on the triangulated body, most frames need no placement stage: on the Pose2Sim
            # demo skipping it changed the body MPJPE by 0.5 mm and saved 4-7 s (docs/BENCHMARKS.md).
            placed_on_points = placement.placed.mean() >= 0.5
            self._time("place on triangulation", stage_start)
        weights = replace(options.weights, temporal=temporal_weight_at(options.weights.temporal,
                                                                       self.frame_rate / frame_gap))
        # The detector's 3D pose holds the articulation only where one view leaves depth free: with
        # several, the views fix it better than the detector does (Pose2Sim demo, body MPJPE 61.4 mm
        # without the term, 70.6 mm with it; docs/BENCHMARKS.md).
        detector_pose = _detector_pose_targets(observations, self.landmark_sets) if count == 1 else None
        fit = SequenceFit(self.model, self.landmark_sets, observations, cameras, initial, self.priors,
                          weights, reference_camera=reference, detector_pose=detector_pose, eyes=self.eyes)
        reports: list[StageReport] = []
        for stage in default_stages(count, options.iterations) if options.optimise else []:
            if placed_on_points and stage.name == "placement":
                continue
            if rig_settled and stage.name == "cameras":
                stage = Stage("refine", PLACEMENT_VARIABLES + BODY_VARIABLES + READING_VARIABLES, stage.iterations)
            if options.height is not None or fixed_shape:
                stage = _without(stage, "body_shape")
            if options.intrinsics is not None:
                stage = _without(stage, "camera_log_focal")
            self._tell(stage.name)
            reports.append(fit.run_stage(stage))
            self.timings[stage.name] = self.timings.get(stage.name, 0.0) + reports[-1].seconds
        params = fit.params().map(lambda value: value.detach())
        params = params.replace(expression=params.expression.clamp(0.0, 1.0))
        return _SpanFit(params, cameras if rig_settled else fit.cameras(), reports, calibration, offsets_accepted)

    def _placed_on_triangulation(self, observations: Observations, cameras: Cameras,
                                 initial: HumanParams) -> PointPlacement:
        """The start moved onto the body landmarks triangulated from every view (``placement_on_points``).

        The reference view's PnP and 3D reading alone can be wrong by metres in frames where the
        detector misread the person (on a synthetic sequence, 1.2 m in the frames a view saw the
        person from behind), from which the fit does not recover: its robust reprojection term
        saturates. The other views' agreement settles where the body is.
        """
        body = self.landmark_sets[0]
        rows = observations.set_slice(body.name)
        frames, landmarks = observations.shape[0], rows.stop - rows.start
        points, accepted, _ = triangulate_tracks(cameras, *(_as_tracks(array[:, :, rows]) for array in (
            observations.mean, observations.visible, observations.sigma)))
        pose_prior = {"pose": self.priors["pose"]} if "pose" in self.priors else None
        # Half the iterations re-pose as well from the monocular IK's start: on the Pose2Sim demo (every
        # frame re-posed) body MPJPE 61.05 vs 60.96 mm in 1.6 instead of 3.2 s; synthetic 4-view
        # PA-MPJPE 65.3 vs 66.6 mm (docs/BENCHMARKS.md).
        placement = placement_on_points(self.model, body, initial, points.reshape(frames, landmarks, 3),
                                        accepted.reshape(frames, landmarks), pose_prior, self.options.iterations // 2)
        logger.info("placed %d of %d frames on triangulated landmarks, %d re-posed", placement.placed.sum(), frames,
                    placement.reposed.sum())
        return placement

    @property
    def _shared_focal(self) -> bool:
        """Whether the rig's bundle adjustments refine a focal factor shared by all views."""
        return self.options.same_lens and self.options.intrinsics is None

    def _offsets_agree(self, observations: Observations, check: _OffsetCheck,
                       cameras: Cameras) -> tuple[bool, tuple[Cameras, dict]]:
        """Whether the rig fits the detections better shifted by the offsets (in whole frames) than
        not, and the trial adjustment (``_self_calibrate``) of the unshifted detections.

        Motion cross-correlation finds an offset on any rig, synchronised or not (+39 ms on the
        synchronised Pose2Sim demo); a wrong one misaligns every moving landmark across views, so
        the bundle adjustment's cost per detection, unshifted vs shifted, decides.
        """
        trials = [_self_calibrate(candidate, cameras, self.reference, TRIAL_TRACKS, self._shared_focal)
                  for candidate in (observations, check.rounded)]
        costs = [report["cost_after"] / report["detections"] if "detections" in report else np.inf
                 for _, report in trials]
        names = observations.camera_names
        offsets = ", ".join(f"{name} {1000 * offset:+.0f} ms" for name, offset in zip(names, check.offsets) if offset)
        if costs[1] < costs[0]:
            logger.info("time offsets %s confirmed by the geometry (cost per detection %.3f vs %.3f unshifted)",
                        offsets, costs[1], costs[0])
            return True, trials[0]
        self._warn(f"time offsets estimated from motion ({offsets}) disagree with the cameras' geometry "
                   f"(cost per detection {costs[1]:.3f} shifted vs {costs[0]:.3f} unshifted): not applied")
        return False, trials[0]

    def _tell(self, stage: str) -> None:
        _tell(self.progress, stage)

    def _time(self, stage: str, since: float) -> None:
        self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - since

    def _warn(self, message: str) -> None:
        _warn(message, self.warnings)


# The frame rate at which ``FitWeights.temporal`` applies as it is: the Pose2Sim demo's, on which it was swept.
TEMPORAL_REFERENCE_FPS = 60.0


def temporal_weight_at(weight: float, frame_rate: float) -> float:
    """The temporal term's weight for frames ``frame_rate`` per second: ``weight`` × (rate / 60)³.

    Why the cube: the term is a prior on the motion's acceleration, ∫ ‖a‖² dt over the sequence,
    which over frames Δt = 1 / rate apart is Σ_f ‖Δ²p_f‖² rate³ (a = Δ²p · rate², dt = 1 / rate).
    A per-frame weight fixed at the demo's 60 fps charged the same second of motion (60/24)³ ≈ 15.6
    times harder at 24 fps and dragged a spin's limbs (synthetic motion set, docs/BENCHMARKS.md).
    """
    return weight * (frame_rate / TEMPORAL_REFERENCE_FPS) ** 3


def window_spans(frames: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """[start, stop) of overlapping windows covering ``frames``: each ``window`` long (the last may
    be shorter), consecutive windows sharing ``overlap`` frames."""
    if not 0 <= overlap < window:
        raise ValueError(f"window overlap must be in [0, window), got overlap {overlap} for window {window}")
    spans, start = [], 0
    while True:
        stop = min(start + window, frames)
        spans.append((start, stop))
        if stop == frames:
            return spans
        start = stop - overlap


def _fit_in_windows(span: _SpanProblem, observations: Observations, uncertain: np.ndarray, body_shape: torch.Tensor,
                    window: int, overlap: int, offset_check: _OffsetCheck | None, known_rig: Cameras | None
                    ) -> tuple[HumanParams, Cameras, _SpanFit, list[dict]]:
    """A long capture with memory bounded by the window.

    A first pass fits ``window`` frames spread evenly over the whole sequence, which gives the
    rig (unless ``known_rig``) and the body shape (one person, one rig, all of the motion seen). Then consecutive
    windows of ``window`` frames sharing ``overlap`` are fitted with those kept fixed, and cross-
    faded over each overlap (rotations by normalised quaternion interpolation).
    """
    frames = observations.shape[0]
    spread = np.unique(np.linspace(0, frames - 1, window).round().astype(int))
    calibration = span.fit(observations.select_frames(spread), body_shape, uncertain[spread], cameras=known_rig,
                           frame_gap=(frames - 1) / (len(spread) - 1),
                           offset_check=None if offset_check is None else offset_check.select_frames(spread))
    if calibration.offsets_accepted:
        observations = offset_check.applied
    pieces, summaries = [], []
    for start, stop in window_spans(frames, window, overlap):
        frames_in_window = np.arange(start, stop)
        fitted = span.fit(observations.select_frames(frames_in_window), calibration.params.body_shape,
                          uncertain[frames_in_window], cameras=calibration.cameras, fixed_shape=True)
        pieces.append((start, stop, fitted.params))
        summaries.append({"frames": [start, stop],
                          "energy": fitted.reports[-1].energy_after if fitted.reports else None})
    return _crossfade(pieces, frames), calibration.cameras, calibration, summaries


def _crossfade(pieces: list[tuple[int, int, HumanParams]], frames: int) -> HumanParams:
    """One parameter sequence from overlapping windows: each overlap blends linearly from the
    earlier window to the later one."""
    first = pieces[0][2]
    merged = {name: value.new_zeros((frames, *value.shape[1:])) if PARAM_GROUP_BY_NAME[name].per_frame else value
              for name, value in first.tensors().items()}
    for index, (start, stop, params) in enumerate(pieces):
        previous_stop = pieces[index - 1][1] if index > 0 else start
        shared = previous_stop - start  # frames overlapping the previous window
        weight = torch.ones(stop - start, dtype=params.transl.dtype)
        if shared > 0:
            weight[:shared] = torch.linspace(0.0, 1.0, shared + 2, dtype=weight.dtype)[1:-1]
        current = HumanParams(**merged).frames(slice(start, stop))
        for name, value in _blend_params(current, params, weight).tensors().items():
            if PARAM_GROUP_BY_NAME[name].per_frame:
                merged[name][start:stop] = value  # in place: each window costs its own frames only
            else:
                merged[name] = value
    return HumanParams(**merged)


def _blend_rotations(a: torch.Tensor, b: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """(F, ..., 3) axis-angle rotations blended from ``a`` (weight 0) to ``b`` (weight 1) per frame,
    by normalised linear interpolation of unit quaternions on the same hemisphere (exact at the
    ends, close to slerp for the small differences between overlapping windows)."""
    qa, qb = roma.rotvec_to_unitquat(a), roma.rotvec_to_unitquat(b)
    qb = torch.where((qa * qb).sum(-1, keepdim=True) < 0, -qb, qb)
    w = weight.reshape(-1, *[1] * (a.dim() - 1))
    blended = torch.nn.functional.normalize((1 - w) * qa + w * qb, dim=-1)
    return roma.unitquat_to_rotvec(blended)


def _landmarks_in_chunks(model: HumanModel, params: HumanParams, landmark_sets: list[LandmarkSet],
                         chunk: int) -> dict[str, torch.Tensor]:
    """Model landmarks (F, L, 3) per set, evaluated ``chunk`` frames at a time (bounded memory)."""
    frames = params.num_frames
    parts: dict[str, list[torch.Tensor]] = {s.name: [] for s in landmark_sets}
    with torch.no_grad():
        for start in range(0, frames, chunk):
            output = model(params.frames(slice(start, start + chunk)), landmark_sets=landmark_sets, vertices=False)
            for name in parts:
                parts[name].append(output.landmarks[name])
    return {name: torch.cat(values) for name, values in parts.items()}


def _quality_in_chunks(span: _SpanProblem, observations: Observations, cameras: Cameras, params: HumanParams,
                       chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """``_quality`` of the final parameters and cameras, ``chunk`` frames at a time."""
    errors, confidence = [], []
    for start in range(0, observations.shape[0], chunk):
        index = np.arange(start, min(start + chunk, observations.shape[0]))
        part = observations.select_frames(index)
        fit = SequenceFit(span.model, span.landmark_sets, part, cameras, params.frames(index), None,
                          span.options.weights, reference_camera=span.reference)
        e, c = _quality(fit, part, span.options.weights.robust_scale)
        errors.append(e)
        confidence.append(c)
    return np.concatenate(errors), np.concatenate(confidence)


def _rig_pnp_frames(frames: int) -> np.ndarray:
    """The frames whose PnP in a view other than the reference builds the initial rig: all of a short
    span, ``RIG_PNP_FRAMES`` spread evenly over a longer one. Why: those views' per-frame poses only
    feed the rig's robust averaging (the reference view's place the body in every frame), and RANSAC
    PnP runs one frame and view at a time (with the IK's closed-form start, the Pose2Sim demo's
    initialise stage went from 10.6-12.1 to 6.5-8.0 s, docs/BENCHMARKS.md)."""
    return np.unique(np.linspace(0, frames - 1, min(frames, RIG_PNP_FRAMES)).round().astype(int))


def _as_tracks(array: np.ndarray) -> np.ndarray:
    """(F, C, L, ...) per-view arrays → (F·L, C, ...): one track per landmark and frame."""
    frames, count, landmarks = array.shape[:3]
    return np.swapaxes(array, 1, 2).reshape(frames * landmarks, count, *array.shape[3:])


def _rig_visible(observations: Observations) -> np.ndarray:
    """(F, C, L) visibility of the landmarks that build the rig (PnP, bundle adjustment): all but the
    face mesh's. Why: its 478 points outnumber the body's and hands' 75 six to one wherever a face
    is found, and they span a head — a small, nearly flat cluster that pins a camera's pose far less
    than the whole body does. On a synthetic sequence with faces seen, the capture's rig was 108°
    off with them and 36° without (docs/BENCHMARKS.md, "Initial rig")."""
    visible = observations.visible.copy()
    for name, _ in observations.landmark_sets:
        if "face" in name:
            visible[:, :, observations.set_slice(name)] = False
    return visible


def _self_calibrate(observations: Observations, cameras: Cameras, reference: int,
                    max_points: int = 3000, shared_focal: bool = False) -> tuple[Cameras, dict]:
    """The rig's extrinsics refined by bundle adjustment of the body and hand landmarks seen in two or more
    views at once (``_rig_visible``), and with ``shared_focal`` one factor on all focal lengths.

    Each camera's own focal length stays as it is: refining each from MediaPipe's detections made
    captures worse (docs/BENCHMARKS.md, "Self-calibration"): the detections' own optimum puts them
    7–13% off on the Pose2Sim demo even from the true calibration (benchmarks/calibration_bound.py).
    One shared factor averages those biases: from the prior's −10% on the demo it reaches −6%.
    """
    try:
        result = refine_rig(cameras, _as_tracks(observations.mean), _as_tracks(_rig_visible(observations)),
                            _as_tracks(observations.sigma), reference=reference, refine_focal=shared_focal,
                            shared_focal=shared_focal, max_points=max_points)
    except ValueError as error:  # too few landmarks seen twice: keep the PnP rig
        logger.warning("self-calibration skipped: %s", error)
        return cameras, {"skipped": str(error)}
    return result.cameras, {"cost_before": result.cost_before, "cost_after": result.cost_after,
                            "points": result.points, "detections": result.detections,
                            "evaluations": result.evaluations,
                            "focal_lengths": "one factor refined for all cameras" if shared_focal else "kept"}


def _epipolar_rig(observations: Observations, cameras: Cameras, reference: int, depth: float) -> Cameras:
    """The rig from each view's essential matrix with the reference view (``rig_from_tracks``), the
    body ``depth`` metres from the reference camera; intrinsics and names from ``cameras``."""
    R, t, _ = rig_from_tracks(_as_tracks(observations.mean), _as_tracks(_rig_visible(observations)),
                              cameras.K.double().numpy(), reference, depth)
    return replace(cameras, R=torch.as_tensor(R, dtype=cameras.R.dtype), t=torch.as_tensor(t, dtype=cameras.t.dtype))


def _self_calibrate_best(observations: Observations, starts: dict[str, Cameras], reference: int,
                         shared_focal: bool, done: dict[str, tuple[Cameras, dict]]) -> tuple[Cameras, dict]:
    """Of several initial rigs, the one whose bundle adjustment (``_self_calibrate``) ends at the
    lowest cost, refined on the full track set. Why several: the adjustment is local, and neither
    start is always near the truth — PnP of the initialised body inherits the body's errors, an
    essential matrix the detector's left/right confusions (docs/BENCHMARKS.md, "Initial rig").
    The starts are compared on a third of the tracks, which costs less than adjusting each fully;
    ``done`` holds trials of some starts already run (same observations, reference and tracks)."""
    trials = {name: done[name] if name in done else _self_calibrate(observations, start, reference, TRIAL_TRACKS,
                                                                     shared_focal)
              for name, start in starts.items()}
    finished = {name: trial for name, trial in trials.items() if "skipped" not in trial[1]}
    if not finished:
        return next(iter(trials.values()))
    # A later start must end clearly lower to win: starts that reach the same minimum (the demo's do,
    # to 1e-12) differ in the gauge they keep, the mean baseline, so a tie must not hand the world's
    # scale to whichever rounding favours (fitted height 1.50 vs 1.58 m on the demo).
    best = next(iter(finished))
    for name, (_, report) in finished.items():
        if report["cost_after"] < (1.0 - START_MARGIN) * finished[best][1]["cost_after"]:
            best = name
    cameras, report = _self_calibrate(observations, finished[best][0], reference, shared_focal=shared_focal)
    return cameras, {**report, "start": best,
                     "trial_cost_by_start": {name: trial[1]["cost_after"] for name, trial in finished.items()}}


def _tell(progress, stage: str) -> None:
    logger.info("capture: %s", stage)
    if progress is not None:
        progress(stage)


def _warn_per_view(flags: np.ndarray, names: list[str], message: str, warnings_list: list[str]) -> None:
    """One warning for each view with flagged frames in (F, C) ``flags``: ``message`` with the
    view's ``{name}`` and its ``{count}`` of frames."""
    for camera in np.flatnonzero(flags.any(axis=0)):
        _warn(message.format(name=names[camera], count=int(flags[:, camera].sum())), warnings_list)


def _warn(message: str, warnings_list: list[str]) -> None:
    """Warn, and keep the message for ``summary.json``."""
    warnings.warn(message)
    warnings_list.append(message)


def _without(stage: Stage, variable: str) -> Stage:
    return Stage(stage.name, tuple(v for v in stage.variables if v != variable), stage.iterations)


def _fps(observations: Observations) -> float:
    steps = np.diff(observations.timestamps[:, 0])
    steps = steps[steps > 0]
    return float(1.0 / np.median(steps)) if len(steps) else 30.0


def _quality(fit: SequenceFit, observations: Observations, robust_scale: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and view mean pixel error (F, C), and per-frame confidence (F,) in [0, 1].

    Confidence = (how much of the person is seen) × (share of seen landmarks fitted within 3 σ):
    low where the person is hidden or the fit disagrees with the detections. "How much is seen"
    averages, over the landmark sets (body, face, each hand), the visible fraction of each set in
    the view that sees most of it, so 478 face points do not outweigh the 33 of the body.
    """
    from holocap.camera.projection import project_points

    with torch.no_grad():
        points = fit.landmarks(fit.params())
        K, R, t = fit.camera_tensors()
        pixels = project_points(points[:, None], K, R, t, fit.base_cameras.dist).pixels.numpy()
    distance = np.linalg.norm(pixels - observations.mean, axis=-1)
    visible = observations.visible
    with np.errstate(invalid="ignore"):
        errors = np.where(visible, distance, 0.0).sum(-1) / visible.sum(-1)
        within = np.where(visible, distance <= 3.0 * observations.sigma, False).sum(axis=(1, 2)) / visible.sum(axis=(1, 2))
    seen_fraction = np.mean([visible[:, :, observations.set_slice(name)].mean(axis=2).max(axis=1)
                             for name, _ in observations.landmark_sets], axis=0)
    confidence = np.nan_to_num(within) * seen_fraction
    return np.where(visible.any(-1), errors, np.nan), confidence


def default_priors() -> dict[str, Prior]:
    """The shipped priors (holocap.prior): RealNVP pose flow (joint limits if its file is
    unreadable), GMM shape prior, expression L1 + quartic barrier."""
    from holocap.prior.energies import expression_energy, pose_energy, shape_energy

    return {
        "pose": lambda params: pose_energy(params).sum(),
        "shape": shape_energy,
        "expression": lambda params: expression_energy(params.expression).sum(),
    }


def capture_inputs(inputs: list[Path], out: Path, options: CaptureOptions | None = None,
                   model: HumanModel | None = None, progress: bool = True, stop: int | None = None,
                   detector=None) -> Capture:
    """The main job: observe every input (one camera each), fit, and write ``out/``.

    Writes ``observations.npz`` as soon as detection is done (detections are also cached per
    input, so an interrupted run resumes), then ``capture.npz``, ``cameras.json`` and
    ``summary.json``. ``stop`` limits every input to its first frames; ``detector`` (a
    ``LandmarkDetector``) defaults to MediaPipe Holistic, mirror-averaged (its cameras and body are
    better for it, docs/BENCHMARKS.md, "Mirror averaging in capture").
    """
    from holocap.io import open_source
    from holocap.observe import observe

    out = Path(out)
    sources = [open_source(path) for path in inputs]  # bad paths fail before any work
    observe_start = time.perf_counter()
    if detector is None:
        from holocap.observe.mediapipe_holistic import MediaPipeHolistic

        detector = MediaPipeHolistic(mirror_average=True)
    observations, report = observe(inputs, detector, stop=stop, progress=progress)
    observe_seconds = time.perf_counter() - observe_start
    out.mkdir(parents=True, exist_ok=True)
    observations.save(out / "observations.npz")
    image_sizes = np.array([source.size for source in sources])
    key = fit_key(observations, image_sizes, options or CaptureOptions())
    finished = _finished_fit(out, key)
    if finished is not None:
        logger.info("%s: reusing the finished fit of these observations and options", out)
        return finished
    model = model or HumanModel()
    capture = fit_observations(model, observations, image_sizes, priors=default_priors(), options=options,
                               progress=(lambda stage: logger.info("stage %s", stage)) if progress else None)
    capture.summary["fit_key"] = key
    capture.summary["timings_s"] = {"observe": observe_seconds, **capture.summary["timings_s"]}
    capture.summary["timings_s"]["total"] += observe_seconds
    capture.summary["observe"] = report.lines()
    capture.summary["detector"] = observations.detector  # with its options (mirror averaging) and σ model
    capture.summary["inputs"] = [str(path) for path in inputs]
    capture.save(out, labels=model.param_labels)
    return capture


def fit_key(observations: Observations, image_sizes: np.ndarray, options: CaptureOptions) -> str:
    """A digest of everything a fit depends on: the observations' contents, image sizes, options
    and holocap itself (its code and its packaged priors and landmark sets, so that a changed
    checkout fits again even at the same version number)."""
    digest = hashlib.sha256()
    rig = () if options.cameras is None else tuple(
        getattr(options.cameras, name).detach().cpu().numpy() for name in ("K", "dist", "R", "t", "image_size"))
    for array in (observations.mean, observations.sigma, observations.visible, observations.timestamps,
                  observations.world_pose, np.asarray(image_sizes), *rig):
        if array is not None:
            digest.update(np.ascontiguousarray(array).tobytes())
    digest.update(repr((observations.camera_names, observations.landmark_sets, observations.detector,
                        options)).encode())
    package = Path(__file__).resolve().parents[1]
    for path in sorted([*package.rglob("*.py"), *(package / "data" / "priors").rglob("*"),
                        *(package / "data" / "landmarks").rglob("*")]):
        if path.is_file():
            digest.update(path.relative_to(package).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:32]


def _finished_fit(out: Path, key: str) -> Capture | None:
    """The capture already in ``out`` if it was fitted from exactly this (``fit_key``), else None."""
    try:
        if json.loads((out / "summary.json").read_text()).get("fit_key") != key:
            return None
        return Capture.load(out)
    except (OSError, ValueError):  # CaptureFileError is a ValueError
        return None  # absent, unreadable or of another version: fit again
