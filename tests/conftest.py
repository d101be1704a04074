import os
from pathlib import Path

import pytest

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """../shared beside the checkout (thesis, golden trajectories); skip where absent."""
    if not SHARED.is_dir():
        pytest.skip("../shared is absent")
    return SHARED
