"""Shared fixtures: the real recorded samples beside the project (skipped when absent)."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Folder with the licensed real samples (``../shared/data/real``); skip the test if missing."""
    if not (REAL_DATA / "067_Speech_2_x_1_0.wav").exists():
        pytest.skip("../shared/data/real is not present")
    return REAL_DATA
