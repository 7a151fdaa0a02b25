"""E_exp: the expression prior, an L1 sparsity term plus a quartic barrier to [0, 1] (paper appendix)."""

from __future__ import annotations

import torch


def quartic_barrier(values: torch.Tensor, low: float = 0.0, high: float = 1.0) -> torch.Tensor:
    """(low - t)^4 below low, 0 inside, (t - high)^4 above high, elementwise."""
    below = torch.relu(low - values)
    above = torch.relu(values - high)
    return below**4 + above**4


def expression_energy(expression: torch.Tensor, l1_weight: float = 1.0, barrier_weight: float = 1.0) -> torch.Tensor:
    """(F,) E_exp = l1_weight |ψ|_1 + barrier_weight Σ quartic(ψ) for ψ (F, 52)."""
    return (l1_weight * expression.abs() + barrier_weight * quartic_barrier(expression)).sum(dim=-1)
