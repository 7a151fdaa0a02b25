"""Random parameters within the model's ranges: for tests, embedding fits and smoke checks.

This is deliberately simple (independent uniform/Gaussian draws); realistic people and
motions come from ``holocap.synth`` and ``holocap.prior``.
"""

from __future__ import annotations

import torch

from holocap.model.human_model import NUM_PHENOTYPES, HumanModel
from holocap.model.params import HumanParams


def random_params(model: HumanModel, num_frames: int, generator: torch.Generator, pose_std: float = 0.25,
                  local_change_std: float = 0.3, expression_probability: float = 0.2) -> HumanParams:
    """Random shape (uniform phenotypes, Gaussian local changes clipped to [-1, 1]), sparse
    expressions, and Gaussian joint rotations of ``pose_std`` radians per axis."""
    params = model.neutral_params(num_frames)

    def normal(shape, std):
        return torch.randn(shape, generator=generator, dtype=model.dtype) * std

    body_shape = normal(params.body_shape.shape, local_change_std).clamp(-1, 1)
    body_shape[:NUM_PHENOTYPES] = torch.rand(NUM_PHENOTYPES, generator=generator, dtype=model.dtype)
    active = torch.rand(params.expression.shape, generator=generator) < expression_probability
    expression = torch.rand(params.expression.shape, generator=generator, dtype=model.dtype) * active
    return params.replace(
        body_shape=body_shape,
        face_shape=normal(params.face_shape.shape, local_change_std).clamp(-1, 1),
        hand_shape=normal(params.hand_shape.shape, local_change_std).clamp(-1, 1),
        expression=expression,
        tongue=normal(params.tongue.shape, pose_std),
        global_orient=normal(params.global_orient.shape, 1.0),
        transl=normal(params.transl.shape, 1.0),
        body_pose=normal(params.body_pose.shape, pose_std),
        left_hand_pose=normal(params.left_hand_pose.shape, pose_std),
        right_hand_pose=normal(params.right_hand_pose.shape, pose_std),
        eye_pose=normal(params.eye_pose.shape, pose_std),
    )
