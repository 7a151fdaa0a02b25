"""Priors for the fitter: the RealNVP pose prior (body and hands), the joint-limit pose prior,
the GMM shape prior and the expression prior. See docs/PRIORS.md."""

from holocap.prior.expression import expression_energy
from holocap.prior.limits import JointLimits
from holocap.prior.pose import (JointLimitPrior, PosePrior, PriorFileError, load_joint_limits,
                                load_pose_prior)
from holocap.prior.shape import ShapePrior, load_shape_prior

__all__ = ["JointLimitPrior", "JointLimits", "PosePrior", "PriorFileError", "ShapePrior", "expression_energy",
           "load_joint_limits", "load_pose_prior", "load_shape_prior"]
