"""Shared fixtures: a seeded rng, the shared data folder, small models."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

SHARED_DATA = ROOT.parent / "shared" / "data"
GRID = SHARED_DATA / "grid-s1"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261214)


@pytest.fixture(scope="session")
def grid_dir() -> Path:
    """The shared GRID speaker-s1 folder; skips the test when it is missing."""
    if not (GRID / "dataset.json").is_file():
        pytest.skip(f"shared data not found at {GRID} (needs ../shared/data/grid-s1 beside the repo)")
    return GRID
