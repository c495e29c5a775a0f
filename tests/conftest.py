"""Shared fixtures.  Real data lives in ``../shared/data`` beside the checkout; tests that need it
use the ``shared_data`` fixture and are skipped cleanly where it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("GASMAP_SHARED_DATA", REPO.parent / "shared" / "data"))


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: opt in with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data``; skips the test where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def sun3d_fragment(shared_data) -> Path:
    """Fragment 2 of the SUN3D demo (50 RGB-D frames with poses)."""
    path = shared_data / "sun3d_3dmatch_fusion_demo" / "fragment-2-rgbd-frames"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return path
