"""Shared pytest fixtures: paths to the third-party test data (read in place, never copied)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("LEVSTEREO_SHARED", REPO.parent / "shared"))
TESTBAGS = SHARED / "data" / "event_camera_codecs_testbags"


@pytest.fixture(scope="session")
def testbags_dir() -> Path:
    if not TESTBAGS.is_dir():
        pytest.skip(f"third-party test bags not found at {TESTBAGS} (set LEVSTEREO_SHARED to the shared/ folder)")
    return TESTBAGS


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)
