"""The staged L-BFGS fit of HumanParams and cameras to observations (the paper's "Model Fitting").

The whole sequence is fitted jointly: shape is shared by all frames, pose and expression
are per frame, cameras are constant over the sequence. Stages choose which variables move:

1. placement — global orientation and translation per frame (and camera extrinsics when
   asked), from the initialisation;
2. body — pose, shape, expression, gaze and tongue, with placement;
3. cameras — extrinsics of every view but the reference one with several views, the focal
   length with one.

Bounded shape parameters are optimised through smooth maps onto their ranges (a sigmoid for
phenotypes in [0, 1], tanh for local changes in [-1, 1]) so L-BFGS never steps outside the
model's domain; expressions stay free and are held in [0, 1] by the expression prior's
barrier, as in the paper.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import roma
import torch

from holocap.camera import Cameras
from holocap.fit.energies import (camera_drift_energy, detector_pose_energy, eyelid_energy, landmark_energy,
                                  landmark_spread, misread_energy, misread_points, temporal_energy)
from holocap.model import HumanModel, HumanParams, LandmarkSet
from holocap.model.eyes import EyeContact
from holocap.model.human_model import NUM_PHENOTYPES
from holocap.observe import Observations

logger = logging.getLogger(__name__)

# A prior maps the current parameters to a scalar energy (see holocap.prior).
Prior = Callable[[HumanParams], torch.Tensor]

BODY_VARIABLES = ("body_shape", "face_shape", "hand_shape", "expression", "tongue", "body_pose",
                  "left_hand_pose", "right_hand_pose", "eye_pose")
PLACEMENT_VARIABLES = ("global_orient", "transl")
CAMERA_EXTRINSICS = ("camera_rotation", "camera_translation")
CAMERA_FOCAL = ("camera_log_focal",)
# The face mesh's misreading per frame and view (``holocap.fit.energies.misread_points``).
READING_VARIABLES = ("face_misread",)


@dataclass
class FitWeights:
    """Weights of the energy terms (the landmark term has weight 1)."""

    # Per m² of landmark acceleration (second difference over frames; ``temporal_energy``) at 60 fps;
    # the capture scales it to its frame rate (``holocap.fit.capture.temporal_weight_at``). Swept on
    # the Pose2Sim demo (60 fps), body MPJPE 61.5 / 60.4 / 61.1 / 61.9 mm at 300 / 1000 / 3000 / 10000
    # (the velocity term it replaced: 61.8 at 300), and on the synthetic motion set (docs/BENCHMARKS.md).
    temporal: float = 1.0e3
    camera_drift: float = 1.0e2  # per m² of camera-centre motion
    # Per m² of articulation away from the detector's 3D pose (``detector_pose_energy``; single-view
    # captures). Synthetic 1-view PA-MPJPE 90.0 / 85.3 / 84.7 mm at 0 / 1000 / 3000 (docs/BENCHMARKS.md).
    detector_pose: float = 1.0e3
    # Per m² of eyelid sunk into its eyeball beyond the model's own shapes (``eyelid_energy``): a
    # millimetre costs as much as one landmark √2 σ off.
    eyelids: float = 1.0e6
    # The face mesh's σ in the fit, × this: its points' errors are correlated, so 478 of them carry far
    # less than 478 independent readings. At the true bodies of the synthetic motion set their
    # intraclass correlation is 0.45 (the body's 33 points: 0.15), a design effect 1 + (n − 1) ρ of
    # 206 against the body's 5.9; relative to the body, σ × √(206 / 5.9) ≈ 6 (docs/BENCHMARKS.md).
    face_sigma_scale: float = 6.0
    # Prior σ of the face mesh's rigid misreading per frame and view (``misread_points``): rotation
    # in degrees, translation in metres; None counts its points as independent (the paper).
    face_misread_deg: float | None = 5.0
    face_misread_m: float = 0.02
    priors: dict[str, float] = field(default_factory=lambda: {"pose": 1.0, "shape": 1.0, "expression": 1.0})
    robust_scale: float | None = 3.0  # Cauchy scale on σ-normalised residuals; None for plain least squares


@dataclass
class Stage:
    name: str
    variables: tuple[str, ...]
    iterations: int


def default_stages(num_cameras: int, iterations: int = 30) -> list[Stage]:
    """The paper's three stages; the third refines extrinsics with several views, focal with one."""
    refine = CAMERA_EXTRINSICS if num_cameras > 1 else CAMERA_FOCAL
    return [
        Stage("placement", PLACEMENT_VARIABLES, iterations),
        Stage("body", PLACEMENT_VARIABLES + BODY_VARIABLES + READING_VARIABLES, 2 * iterations),
        Stage("cameras", refine + PLACEMENT_VARIABLES + BODY_VARIABLES + READING_VARIABLES, iterations),
    ]


@dataclass
class StageReport:
    name: str
    seconds: float
    energy_before: float
    energy_after: float
    terms: dict[str, float]


class ParamsOptimizer:
    """HumanParams (and any extra tensors) as L-BFGS variables, minimised stage by stage.

    Subclasses define ``energy()``; stages name the variables that move.
    """

    def __init__(self, model: HumanModel, initial: HumanParams, priors: dict[str, Prior] | None = None,
                 weights: FitWeights | None = None, extra_variables: dict[str, torch.Tensor] | None = None) -> None:
        self.model = model
        self.priors = priors or {}
        self.weights = weights or FitWeights()
        self.variables: dict[str, torch.Tensor] = dict(extra_variables or {})
        self.variables.update(self._encode(initial))
        for value in self.variables.values():
            value.requires_grad_(True)

    @staticmethod
    def _encode(params: HumanParams) -> dict[str, torch.Tensor]:
        """Optimisation variables from parameters (inverse of the range maps)."""
        tensors = {name: value.detach().clone() for name, value in params.tensors().items()}
        body = tensors["body_shape"]
        phenotypes = body[:NUM_PHENOTYPES].clamp(1e-4, 1 - 1e-4)
        tensors["body_shape"] = torch.cat([torch.logit(phenotypes), torch.atanh(body[NUM_PHENOTYPES:].clamp(-0.999, 0.999))])
        for name in ("face_shape", "hand_shape"):
            tensors[name] = torch.atanh(tensors[name].clamp(-0.999, 0.999))
        return tensors

    def params(self) -> HumanParams:
        """Current parameters (differentiable in the variables)."""
        values = {name: self.variables[name] for name in HumanParams.__dataclass_fields__}
        body = values["body_shape"]
        values["body_shape"] = torch.cat([torch.sigmoid(body[:NUM_PHENOTYPES]), torch.tanh(body[NUM_PHENOTYPES:])])
        values["face_shape"] = torch.tanh(values["face_shape"])
        values["hand_shape"] = torch.tanh(values["hand_shape"])
        return HumanParams(**values)

    def prior_terms(self, params: HumanParams) -> dict[str, torch.Tensor]:
        return {name: self.weights.priors.get(name, 1.0) * prior(params) for name, prior in self.priors.items()}

    def energy(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raise NotImplementedError

    def _mask_gradients(self, stage: Stage) -> None:
        """Zero the gradient of variables that must not move in ``stage`` (none by default)."""

    def run_stage(self, stage: Stage) -> StageReport:
        """Minimise the energy over ``stage.variables`` with L-BFGS (strong Wolfe line search)."""
        active = [self.variables[name] for name in stage.variables]
        optimizer = torch.optim.LBFGS(active, lr=1.0, max_iter=stage.iterations, history_size=20,
                                      line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)

        def closure():
            optimizer.zero_grad()
            total, _ = self.energy()
            total.backward()
            self._mask_gradients(stage)
            return total

        start = time.perf_counter()
        with torch.no_grad():
            before = float(self.energy()[0])
        optimizer.step(closure)
        with torch.no_grad():
            total, terms = self.energy()
        report = StageReport(stage.name, time.perf_counter() - start, before, float(total),
                             {name: float(value) for name, value in terms.items()})
        logger.info("stage %s: energy %.4g -> %.4g in %.1f s", stage.name, before, report.energy_after, report.seconds)
        return report

    def run(self, stages: Sequence[Stage]) -> list[StageReport]:
        return [self.run_stage(stage) for stage in stages]


class SequenceFit(ParamsOptimizer):
    """Variables, energy and L-BFGS stages for one person over F frames and C cameras.

    Args:
        model: the HumanModel.
        landmark_sets: model landmark sets, one per set of ``observations.landmark_sets``,
            in the same order and with the same landmark counts.
        observations: (F, C, L) detections.
        cameras: initial cameras, in the order of ``observations.camera_names``.
        initial: initial parameters (F frames).
        priors: named prior energies (keys of ``FitWeights.priors``).
        reference_camera: the view whose extrinsics stay fixed (it fixes the world's gauge).
        detector_pose: optional (indices (P,) into the concatenated landmarks, targets (F, C, P, 3),
            weights (F, C, P)): each view's detected 3D pose of those landmarks, for the
            ``detector_pose`` term.
        eyes: the eyes' contact geometry (``holocap.model.eyes.eye_contact``) for the ``eyelids``
            term; None leaves it out.
    """

    def __init__(self, model: HumanModel, landmark_sets: Sequence[LandmarkSet], observations: Observations,
                 cameras: Cameras, initial: HumanParams, priors: dict[str, Prior] | None = None,
                 weights: FitWeights | None = None, reference_camera: int = 0,
                 detector_pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
                 eyes: EyeContact | None = None) -> None:
        self.landmark_sets = list(landmark_sets)
        self.eyes = eyes
        for landmark_set, (name, count) in zip(self.landmark_sets, observations.landmark_sets, strict=True):
            if len(landmark_set) != count:
                raise ValueError(f"landmark set '{landmark_set.name}' has {len(landmark_set)} points, "
                                 f"the observations' set '{name}' has {count}")
        if list(cameras.names) != list(observations.camera_names):
            raise ValueError(f"cameras {cameras.names} do not match the observations' {observations.camera_names}")
        dtype = model.dtype
        self.mean = torch.as_tensor(observations.mean, dtype=dtype)
        self.sigma = torch.as_tensor(observations.sigma, dtype=dtype)
        self.visible = torch.as_tensor(observations.visible)
        self.reference_camera = reference_camera
        self.detector_pose = detector_pose
        self.base_cameras = cameras.to(dtype=dtype)
        self.initial_centers = self.base_cameras.centers.detach().clone()
        count = len(cameras)
        faces = [name for name, _ in observations.landmark_sets if "face" in name]
        # The face mesh's rows, whose crop misreadings the fit takes up (``misread_points``).
        self.face_rows = observations.set_slice(faces[0]) if faces else None
        if self.face_rows is not None:  # a new tensor: as_tensor shares the observations' memory
            scale = torch.ones(self.sigma.shape[-1], dtype=dtype)
            scale[self.face_rows] = (weights or FitWeights()).face_sigma_scale
            self.sigma = self.sigma * scale
        super().__init__(model, initial, priors, weights, extra_variables={
            "camera_rotation": torch.zeros(count, 3, dtype=dtype),
            "camera_translation": torch.zeros(count, 3, dtype=dtype),
            "camera_log_focal": torch.zeros(count, dtype=dtype),
            "face_misread": torch.zeros(initial.num_frames, count, 6, dtype=dtype),
        })
        with torch.no_grad():
            self.initial_spread = landmark_spread(self.landmarks(self.params()))

    def camera_tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Current K (C, 3, 3), R (C, 3, 3), t (C, 3)."""
        base = self.base_cameras
        R = roma.rotvec_to_rotmat(self.variables["camera_rotation"]) @ base.R
        t = base.t + self.variables["camera_translation"]
        # Focal refinement scales fx, fy (and skew); the principal point stays at the image centre.
        focal_scale = torch.exp(self.variables["camera_log_focal"])[:, None, None]
        K = torch.cat([torch.cat([base.K[:, :2, :2] * focal_scale, base.K[:, :2, 2:]], dim=2), base.K[:, 2:]], dim=1)
        return K, R, t

    def cameras(self) -> Cameras:
        K, R, t = (value.detach() for value in self.camera_tensors())
        base = self.base_cameras
        return Cameras(names=list(base.names), K=K, dist=base.dist, R=R, t=t, image_size=base.image_size,
                       time_offset=base.time_offset)

    # --------------------------------------------------------------------- energy
    def landmarks(self, params: HumanParams) -> torch.Tensor:
        """(F, L, 3) model landmarks in the observations' order."""
        return self._posed(params, eyes=False)[0]

    def _posed(self, params: HumanParams, eyes: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The landmarks (``landmarks``) and, with ``eyes``, the eyelids' penetration (F, V) into
        the eyeballs, from one pass of the model."""
        extra = [self.eyes.eyeballs, self.eyes.eyelids] if eyes else []
        output = self.model(params, landmark_sets=self.landmark_sets + extra, vertices=False, validate=False)
        points = torch.cat([output.landmarks[s.name] for s in self.landmark_sets], dim=1)
        if not eyes:
            return points, None
        return points, self.eyes.penetration(output.landmarks["eyeballs"], output.landmarks["eyelids"])

    def energy(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        params = self.params()
        with_eyes = self.eyes is not None and self.weights.eyelids > 0
        points, penetration = self._posed(params, with_eyes)
        K, R, t = self.camera_tensors()
        seen_points, terms = points, {}
        if self.face_rows is not None and self.weights.face_misread_deg is not None:
            misread = self.variables["face_misread"]
            seen_points = misread_points(points, self.face_rows, misread, R)
            terms["face_misread"] = misread_energy(misread, math.radians(self.weights.face_misread_deg),
                                                   self.weights.face_misread_m)
        terms.update({
            "landmarks": landmark_energy(seen_points, K, R, t, self.base_cameras.dist, self.mean, self.sigma,
                                         self.visible, self.weights.robust_scale),
            "temporal": self.weights.temporal * temporal_energy(points, self.initial_spread),
            "camera_drift": self.weights.camera_drift * camera_drift_energy(-(R.transpose(1, 2) @ t[..., None])[..., 0],
                                                                              self.initial_centers),
        })
        if self.detector_pose is not None and self.weights.detector_pose > 0:
            indices, targets, target_weights = self.detector_pose
            terms["detector_pose"] = self.weights.detector_pose * detector_pose_energy(points[:, indices], targets,
                                                                                         target_weights)
        if with_eyes:
            terms["eyelids"] = self.weights.eyelids * eyelid_energy(penetration,
                                                                    torch.as_tensor(self.eyes.allowance))
        terms.update(self.prior_terms(params))
        return sum(terms.values()), terms

    def _mask_gradients(self, stage: Stage) -> None:
        """The reference camera defines the world: its extrinsics never move."""
        if any(name in CAMERA_EXTRINSICS for name in stage.variables):
            for name in CAMERA_EXTRINSICS:
                self.variables[name].grad[self.reference_camera] = 0.0
