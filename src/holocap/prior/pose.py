"""Pose priors for the fitter: the RealNVP flow prior and the simple joint-limit prior.

Both offer the same interface, so capture can swap them (the paper's "no pose prior" ablation is
simply not adding the term):

    prior = load_pose_prior()            # shipped flows; the joint-limit prior, with a warning, if unreadable
    e = prior.energy(params)             # (F,) E_pose per frame, differentiable
    e = prior.energy(params, alpha_body=1.0, alpha_hand=0.5)

``PosePrior.energy`` is the paper's E_pose = -α_b log p(q_b) - α_h [log p(q_lh) + log p(q_rh)],
plus the joint-limit energy (weight ``limit_weight``) of the body joints the flow does not model
(pelvis and toe bones; see ``representation.BODY_SEGMENTS``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import roma
import torch

from holocap.atomic import write_atomic
from holocap.prior.flow import FlowDensity
from holocap.prior.limits import JointLimits
from holocap.prior.representation import MIRROR_ROTVEC, body_features, hand_features

FILE_FORMAT = "holocap.pose_prior"
FILE_VERSION = 1
LIMITS_FORMAT = "holocap.joint_limits"
PRIOR_DIR = Path(__file__).resolve().parents[1] / "data" / "priors"
DEFAULT_POSE_PRIOR = PRIOR_DIR / "pose_prior.pt"
DEFAULT_JOINT_LIMITS = PRIOR_DIR / "joint_limits.pt"


class PriorFileError(ValueError):
    """A prior file that is missing, unreadable, or of another format or version."""


def _pose_tensors(params):
    return params.global_orient, params.body_pose, params.left_hand_pose, params.right_hand_pose


class JointLimitPrior(torch.nn.Module):
    """The simple prior: squared excess of every body and hand joint outside its limits."""

    kind = "joint_limits"

    def __init__(self, limits: JointLimits, weight: float = 100.0) -> None:
        super().__init__()
        self.limits = limits
        self.weight = weight

    def energy(self, params, alpha_body: float = 1.0, alpha_hand: float = 1.0) -> torch.Tensor:
        _, body_pose, left, right = _pose_tensors(params)
        body = self.limits.body_energy(body_pose)
        hands = self.limits.hand_energy(left) + self.limits.hand_energy(right, right=True)
        return self.weight * (alpha_body * body + alpha_hand * hands)

    def sample_body(self, count: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Uniform in the limit boxes, root upright: the "random rotations within limits" baseline."""
        low, high = self.limits.body_low, self.limits.body_high
        body_pose = low + (high - low) * torch.rand((count, *low.shape), generator=generator)
        return {"global_orient": torch.zeros(count, 3), "body_pose": body_pose}

    def sample_hand(self, count: int, generator: torch.Generator | None = None) -> torch.Tensor:
        low, high = self.limits.hand_low, self.limits.hand_high
        return low + (high - low) * torch.rand((count, *low.shape), generator=generator)


class PosePrior(torch.nn.Module):
    """The neural pose prior: RealNVP flows over the body and hand pose representations."""

    kind = "flow"

    def __init__(self, body: FlowDensity, hand: FlowDensity, limits: JointLimits,
                 limit_weight: float = 100.0, metadata: dict | None = None) -> None:
        super().__init__()
        self.body = body
        self.hand = hand
        self.limits = limits
        self.limit_weight = limit_weight
        self.metadata = metadata or {}
        skeleton = body.skeleton
        modelled_bones = {skeleton.bones[i] for segment in skeleton.segments for i in segment}
        # body_pose index = skeleton bone index - 1 (bone 0 is the root).
        self.unmodelled_body_joints = [i - 1 for i, b in enumerate(skeleton.bones) if i and b not in modelled_bones]

    @property
    def body_joint_labels(self) -> list[str]:
        return self.body.skeleton.bones[1:]

    def body_log_prob(self, global_orient: torch.Tensor, body_pose: torch.Tensor) -> torch.Tensor:
        """(F,) log p(q_b)."""
        return self.body.log_prob_q(body_features(self.body.skeleton, global_orient, body_pose))

    def hand_log_prob(self, hand_pose: torch.Tensor, right: bool = False) -> torch.Tensor:
        """(F,) log p(q_h) of a left (or, mirrored, a right) hand pose (F, 19, 3)."""
        return self.hand.log_prob_q(hand_features(self.hand.skeleton, hand_pose, right=right))

    def energy(self, params, alpha_body: float = 1.0, alpha_hand: float = 1.0) -> torch.Tensor:
        global_orient, body_pose, left, right = _pose_tensors(params)
        body = -self.body_log_prob(global_orient, body_pose)
        body = body + self.limit_weight * self.limits.body_energy(body_pose, self.unmodelled_body_joints)
        # Both hands in one pass of the flow (the right mirrored onto the left): half the flow's
        # operator calls, which dominate its cost at a capture's batch sizes.
        skeleton = self.hand.skeleton
        both = torch.cat([hand_features(skeleton, left), hand_features(skeleton, right, right=True)])
        hands = -self.hand.log_prob_q(both).reshape(2, -1).sum(0)
        return alpha_body * body + alpha_hand * hands

    # ------------------------------------------------------------ sampling
    def sample_body(self, count: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Poses drawn from the body flow: ``global_orient`` (facing +z) and ``body_pose``."""
        skeleton = self.body.skeleton
        q = self.body.sample_q(count, generator)
        joints = len(skeleton.modelled)
        local = roma.special_gramschmidt(q[:, :6 * joints].reshape(count, joints, 2, 3).transpose(-1, -2))
        body_pose = torch.zeros(count, len(skeleton.bones) - 1, 3)
        for j, name in enumerate(skeleton.modelled):  # on the bone CMU drives; the split bones stay at rest
            body_pose[:, skeleton.bones.index(name) - 1] = roma.rotmat_to_rotvec(local[:, j])
        # The root: G_spine05 = R_root D_spine05, G read from q's global rotations.
        start = 6 * joints + 3 * (joints + len(skeleton.points))
        world = roma.special_gramschmidt(q[:, start:].reshape(count, joints, 2, 3).transpose(-1, -2))
        first = [j for j, segment in enumerate(skeleton.segments) if skeleton.parents[segment[0]] == 0
                 and len(segment) == 1][0]
        root = world[:, first] @ local[:, first].transpose(-1, -2)
        return {"global_orient": roma.rotmat_to_rotvec(root), "body_pose": body_pose}

    def sample_hand(self, count: int, generator: torch.Generator | None = None, right: bool = False) -> torch.Tensor:
        """(count, 19, 3) hand poses drawn from the hand flow (left, or mirrored to the right)."""
        q = self.hand.sample_q(count, generator)
        joints = len(self.hand.skeleton.modelled)
        local = roma.special_gramschmidt(q[:, :6 * joints].reshape(count, joints, 2, 3).transpose(-1, -2))
        pose = roma.rotmat_to_rotvec(local)
        return pose * pose.new_tensor(MIRROR_ROTVEC) if right else pose

    # ------------------------------------------------------------ persistence
    def state(self) -> dict:
        return {"format": FILE_FORMAT, "version": FILE_VERSION, "body": self.body.state(),
                "hand": self.hand.state(), "limits": self.limits.state(), "limit_weight": self.limit_weight,
                "metadata": dict(self.metadata)}

    def save(self, path: str | Path) -> None:
        _save_atomic(self.state(), Path(path))

    @classmethod
    def load(cls, path: str | Path) -> "PosePrior":
        state = _load_checked(Path(path), FILE_FORMAT)
        try:
            prior = cls(FlowDensity.from_state(state["body"]), FlowDensity.from_state(state["hand"]),
                        JointLimits.from_state(state["limits"]), float(state["limit_weight"]),
                        dict(state.get("metadata", {})))
        except (KeyError, RuntimeError, TypeError, ValueError) as error:
            raise PriorFileError(f"{path}: malformed pose prior ({type(error).__name__}: {error})") from error
        # A loaded prior is a constant of the fits that use it: without this every backward pass of
        # a fit also computed (and accumulated) the gradient of the flows' 200k weights.
        return prior.requires_grad_(False)


def _save_atomic(state: dict, path: Path) -> None:
    write_atomic(path, lambda temporary: torch.save(state, temporary))


def _load_checked(path: Path, file_format: str) -> dict:
    if not path.is_file():
        raise PriorFileError(f"{path}: no such file")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as error:  # noqa: BLE001 - any unreadable file is reported the same way
        raise PriorFileError(f"{path}: unreadable ({type(error).__name__}: {error})") from error
    if not isinstance(state, dict) or state.get("format") != file_format:
        raise PriorFileError(f"{path}: not a {file_format} file")
    if state.get("version") != FILE_VERSION:
        raise PriorFileError(f"{path}: {file_format} version {state.get('version')} is not supported "
                             f"(expected {FILE_VERSION})")
    return state


def save_joint_limits(limits: JointLimits, path: str | Path) -> None:
    _save_atomic({"format": LIMITS_FORMAT, "version": FILE_VERSION, **limits.state()}, Path(path))


def load_joint_limits(path: str | Path | None = None) -> JointLimits:
    """The shipped joint limits; generic (±3.2 rad, i.e. none) with a warning if unreadable."""
    try:
        return JointLimits.from_state(_load_checked(Path(path or DEFAULT_JOINT_LIMITS), LIMITS_FORMAT))
    except (PriorFileError, KeyError) as error:
        warnings.warn(f"joint limits unavailable ({error}); using generic limits", RuntimeWarning, stacklevel=2)
        return JointLimits.generic()


def load_pose_prior(path: str | Path | None = None, model=None) -> PosePrior | JointLimitPrior:
    """The flow pose prior from ``path`` (default: the shipped weights).

    A missing, corrupt or incompatible file (or one built for another skeleton than ``model``'s)
    gives the simple joint-limit prior instead, with a ``RuntimeWarning`` naming the problem.
    """
    path = Path(path) if path is not None else DEFAULT_POSE_PRIOR
    try:
        prior = PosePrior.load(path)
        if model is not None and (prior.body_joint_labels != list(model.body_joint_labels)
                                  or prior.hand.skeleton.bones[1:] != list(model.left_hand_joint_labels)):
            raise PriorFileError(f"{path}: built for another skeleton than this model's")
        return prior
    except PriorFileError as error:
        warnings.warn(f"pose prior unavailable ({error}); falling back to the joint-limit prior",
                      RuntimeWarning, stacklevel=2)
        return JointLimitPrior(load_joint_limits())
