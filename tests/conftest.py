"""Shared fixtures: small real data built once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

FIXTURES = Path(__file__).parent / "fixtures"
DROID_FIXTURE = FIXTURES / "droid_subset"


@pytest.fixture(scope="session")
def droid_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The six DROID fixture episodes imported into a VRS dataset."""
    from acrossvam_core.data.droid import import_droid

    out = tmp_path_factory.mktemp("droid") / "ds"
    import_droid(DROID_FIXTURE, out, progress=False)
    return out
