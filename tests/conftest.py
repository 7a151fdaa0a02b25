"""Shared fixtures: one HumanModel per test session (building it is the expensive part)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"

# Anny's model cache lives inside the checkout unless the caller chose a place.
os.environ.setdefault("HOLOCAP_CACHE_DIR", str(REPO_ROOT / ".cache"))


@pytest.fixture(scope="session")
def model():
    from holocap.model import HumanModel

    return HumanModel()


@pytest.fixture(scope="session")
def model64():
    from holocap.model import HumanModel

    return HumanModel(dtype=torch.float64)


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(1234)


def shared_path(*parts: str) -> Path:
    """A path under ../shared, skipping the test when the shared data is not there."""
    path = SHARED_DIR.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data not available: {path.relative_to(SHARED_DIR.parent)} is missing")
    return path
