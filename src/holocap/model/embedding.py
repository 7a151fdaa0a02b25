"""Embedding points on the mesh: the ≤4-vertex convex combination that best follows a point.

The paper maps its mesh to other skeletons (H36M joints) by fitting, across many posed and
shaped samples, the sparse vertex combination that reproduces each target point. holocap uses
the same fit for its benchmark joint set and for embedding detector landmarks.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

from holocap.model.landmarks import MAX_VERTICES_PER_LANDMARK

# Weight of the Σw = 1 row appended to the non-negative least squares: large enough that the
# weights sum to 1 within 1e-6, small enough to keep the system well conditioned.
SUM_TO_ONE_WEIGHT = 1e3


def _convex_fit(candidates: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float]:
    """Non-negative weights summing to one with Σ_k w_k candidates[:, k] ≈ target.

    Args:
        candidates: (S, K, 3) candidate vertex positions over S samples.
        target: (S, 3) target positions.
    Returns:
        weights (K,), RMS residual in metres.
    """
    samples, count, _ = candidates.shape
    system = candidates.transpose(0, 2, 1).reshape(samples * 3, count)
    rhs = target.reshape(samples * 3)
    system = np.vstack([system, np.full((1, count), SUM_TO_ONE_WEIGHT)])
    rhs = np.concatenate([rhs, [SUM_TO_ONE_WEIGHT]])
    weights, _ = nnls(system, rhs)
    weights = weights / weights.sum()
    residual = (candidates * weights[None, :, None]).sum(axis=1) - target
    return weights, float(np.sqrt((residual ** 2).sum(axis=1).mean()))


def fit_vertex_combination(vertices: np.ndarray, target: np.ndarray, candidates: np.ndarray,
                           size: int = MAX_VERTICES_PER_LANDMARK) -> tuple[np.ndarray, np.ndarray, float]:
    """Choose ``size`` of the ``candidates`` and convex weights that follow ``target`` best.

    Greedy forward selection (each step adds the candidate that lowers the residual most,
    refitting all weights), then one pass of swaps; exhaustive search over all 4-subsets of a
    few dozen candidates would cost 10⁵ fits for little gain.

    Args:
        vertices: (S, V, 3) mesh vertices over S samples.
        target: (S, 3) the point to follow.
        candidates: (K,) vertex indices to choose from.
    Returns:
        indices (size,), weights (size,), RMS residual in metres.
    """
    chosen: list[int] = []
    best_weights, best_error = np.ones(1), np.inf
    for _ in range(min(size, len(candidates))):
        trials = []
        for candidate in candidates:
            if candidate in chosen:
                continue
            weights, error = _convex_fit(vertices[:, chosen + [candidate]], target)
            trials.append((error, candidate, weights))
        best_error, candidate, best_weights = min(trials, key=lambda trial: trial[0])
        chosen.append(int(candidate))
    for slot in range(len(chosen)):
        for candidate in candidates:
            if candidate in chosen:
                continue
            trial = chosen.copy()
            trial[slot] = int(candidate)
            weights, error = _convex_fit(vertices[:, trial], target)
            if error < best_error - 1e-9:
                chosen, best_weights, best_error = trial, weights, error
    while len(chosen) < size:  # pad with a zero-weight repeat so every row has `size` slots
        chosen.append(chosen[0])
        best_weights = np.append(best_weights, 0.0)
    return np.asarray(chosen, dtype=np.int64), best_weights, best_error
