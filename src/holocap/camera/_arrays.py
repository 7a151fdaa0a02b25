"""Conversions shared by the functions that accept numpy arrays or torch tensors.

The rule, stated once for the whole camera layer: results come back as the kind of the
reference argument (usually the first one). Torch results keep its dtype and device so
that gradients flow; numpy (or list) inputs give float64 numpy results.
"""

from __future__ import annotations

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor


def to_tensor(value, name: str) -> torch.Tensor:
    """``value`` as a floating-point tensor: tensors pass through, anything else becomes float64."""
    if isinstance(value, torch.Tensor):
        if not value.is_floating_point():
            raise ValueError(f"{name}: expected a floating-point tensor, got {value.dtype}")
        return value
    try:
        return torch.from_numpy(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: expected an array of numbers ({error})") from None


def to_numpy64(value, name: str) -> np.ndarray:
    """``value`` as a float64 numpy array (tensors are detached and moved to the CPU)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: expected an array of numbers ({error})") from None


def like(result: ArrayLike, reference) -> ArrayLike:
    """``result`` returned as the kind of ``reference`` (see the module docstring).

    Floating-point results take the reference's dtype (float64 for numpy); integer and
    boolean results keep theirs.
    """
    if isinstance(result, np.ndarray):
        result = torch.from_numpy(result)
    if isinstance(reference, torch.Tensor):
        dtype = reference.dtype if result.is_floating_point() else result.dtype
        return result.to(dtype=dtype, device=reference.device)
    array = result.detach().cpu().numpy()
    return array.astype(np.float64) if result.is_floating_point() else array
