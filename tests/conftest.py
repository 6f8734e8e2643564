"""Test configuration: float64 for inference-style numerics, a fixed default seed, and the
location of the shared data (tests that need it skip with a reason when it is absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("IGNOTA_SHARED", REPO.parent / "shared"))
POMDP_DIR = SHARED / "data" / "pomdp"
ROBOT_DIR = SHARED / "data" / "robot"
REFERENCE_DIR = SHARED / "reference"
DEFAULT_SEED = 20091213

torch.set_default_dtype(torch.float64)


@pytest.fixture(autouse=True)
def _fixed_seed():
    """Every test starts from the same global seed (library code never uses global RNGs;
    this only guards tests that create unseeded tensors)."""
    torch.manual_seed(DEFAULT_SEED)
    yield


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(DEFAULT_SEED)


def require_shared(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data not found at {path} (clone the project beside ../shared to run this)")
    return path


@pytest.fixture
def pomdp_dir() -> Path:
    return require_shared(POMDP_DIR)


@pytest.fixture
def robot_dir() -> Path:
    return require_shared(ROBOT_DIR)


@pytest.fixture
def one_thread():
    """One intra-op torch thread for tests of small tensors: on the 2 shared cores torch's thread
    pool stalls for milliseconds per op. The setting is restored afterwards. Use it with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
