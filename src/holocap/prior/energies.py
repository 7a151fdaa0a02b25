"""The prior energies as plain functions for the fitter, with the shipped priors loaded once.

    from holocap.prior.energies import pose_energy, shape_energy, expression_energy
    total = (landmark_term + w_pose * pose_energy(params).sum() + w_shape * shape_energy(params)
             + w_exp * expression_energy(params.expression).sum())
"""

from __future__ import annotations

from functools import lru_cache

import torch

from holocap.prior.expression import expression_energy
from holocap.prior.pose import JointLimitPrior, PosePrior, load_pose_prior
from holocap.prior.shape import ShapePrior, load_shape_prior

__all__ = ["expression_energy", "joint_limit_energy", "pose_energy", "shape_energy"]


@lru_cache(maxsize=1)
def _default_pose_prior() -> PosePrior | JointLimitPrior:
    return load_pose_prior()


@lru_cache(maxsize=1)
def _default_shape_prior() -> ShapePrior:
    return load_shape_prior()


def pose_energy(params, prior: PosePrior | JointLimitPrior | None = None, alpha_body: float = 1.0,
                alpha_hand: float = 1.0) -> torch.Tensor:
    """(F,) E_pose: the flow prior by default (the joint-limit prior if the weights are unreadable)."""
    return (prior or _default_pose_prior()).energy(params, alpha_body=alpha_body, alpha_hand=alpha_hand)


def joint_limit_energy(params, alpha_body: float = 1.0, alpha_hand: float = 1.0) -> torch.Tensor:
    """(F,) the simple prior's E_pose, with the shipped joint limits (for the ablation)."""
    prior = _default_pose_prior()
    simple = prior if isinstance(prior, JointLimitPrior) else JointLimitPrior(prior.limits)
    return simple.energy(params, alpha_body=alpha_body, alpha_hand=alpha_hand)


def shape_energy(params, prior: ShapePrior | None = None) -> torch.Tensor:
    """Scalar E_shape = E_body_shape + E_face_shape (+ hands)."""
    return (prior or _default_shape_prior()).energy(params)
