"""Joint limits and the simple (joint-limit) pose prior.

Limits are per joint and per axis-angle component (the model's world-aligned rest axes), a box
[low, high]. ``joint_limit_energy`` is the squared distance outside the box, summed: zero inside,
quadratic outside, finite gradients everywhere.

* Body joints CMU drives: the component-wise 0.5-99.5 % range of the mocap library (both mirror
  copies; the extreme 0.5 % are retargeting or mocap glitches), widened by ``BODY_MARGIN`` radians.
* Body joints CMU never moves (the split twist bones, pelvis bones, 28 toe bones): anatomical
  allowances around the rest pose, ``SPLIT_BONE_RANGE`` (twist bones and split spine/neck/shoulder
  bones), ``PELVIS_RANGE``, ``TOE_RANGE``.
* Hand joints: the component-wise range of the anatomically sampled hand library
  (``holocap.prior.hands``), widened by ``HAND_MARGIN``.
"""

from __future__ import annotations

import torch

BODY_MARGIN = 0.15
BODY_QUANTILE = 0.005  # mocap glitches (flipped heads, hyperextended knees) fall outside
HAND_MARGIN = 0.1
SPLIT_BONE_RANGE = 0.35
PELVIS_RANGE = 0.1
TOE_RANGE = 0.35
GENERIC_RANGE = 3.2  # used only when no limits file can be read: effectively no limit


def body_limits_from_library(body_labels: list[str], body_pose: torch.Tensor,
                             driven: set[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """(63, 3) low and high for every body joint from a pose library (N, 63, 3)."""
    low = torch.quantile(body_pose.double(), BODY_QUANTILE, dim=0) - BODY_MARGIN
    high = torch.quantile(body_pose.double(), 1.0 - BODY_QUANTILE, dim=0) + BODY_MARGIN
    for index, label in enumerate(body_labels):
        if label in driven:
            continue
        width = TOE_RANGE if label.startswith("toe") else PELVIS_RANGE if label.startswith("pelvis") else SPLIT_BONE_RANGE
        low[index], high[index] = -width, width
    return low.float(), high.float()


def hand_limits_from_library(hand_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return (hand_pose.amin(dim=0) - HAND_MARGIN).float(), (hand_pose.amax(dim=0) + HAND_MARGIN).float()


def box_energy(values: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Σ over the trailing (J, 3) of the squared excess outside [low, high]; (N,) for (N, J, 3)."""
    low, high = low.to(values), high.to(values)
    excess = torch.relu(low - values) + torch.relu(values - high)
    return (excess * excess).flatten(1).sum(dim=1)


class JointLimits(torch.nn.Module):
    """Per-joint boxes for the body (63, 3) and the left hand (19, 3; right hands are mirrored)."""

    def __init__(self, body_low, body_high, hand_low, hand_high) -> None:
        super().__init__()
        self.register_buffer("body_low", torch.as_tensor(body_low).float())
        self.register_buffer("body_high", torch.as_tensor(body_high).float())
        self.register_buffer("hand_low", torch.as_tensor(hand_low).float())
        self.register_buffer("hand_high", torch.as_tensor(hand_high).float())

    @classmethod
    def generic(cls, body_joints: int = 63, hand_joints: int = 19) -> "JointLimits":
        return cls(torch.full((body_joints, 3), -GENERIC_RANGE), torch.full((body_joints, 3), GENERIC_RANGE),
                   torch.full((hand_joints, 3), -GENERIC_RANGE), torch.full((hand_joints, 3), GENERIC_RANGE))

    def state(self) -> dict:
        return {k: v.clone() for k, v in self.state_dict().items()}

    @classmethod
    def from_state(cls, state: dict) -> "JointLimits":
        return cls(state["body_low"], state["body_high"], state["hand_low"], state["hand_high"])

    def body_energy(self, body_pose: torch.Tensor, joints: list[int] | None = None) -> torch.Tensor:
        if joints is None:
            return box_energy(body_pose, self.body_low, self.body_high)
        return box_energy(body_pose[:, joints], self.body_low[joints], self.body_high[joints])

    def hand_energy(self, hand_pose: torch.Tensor, right: bool = False) -> torch.Tensor:
        if right:
            hand_pose = hand_pose * hand_pose.new_tensor([1.0, -1.0, -1.0])
        return box_energy(hand_pose, self.hand_low, self.hand_high)
