"""Shared fixtures: small real data built once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from mcap.reader import make_reader

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

FIXTURES = Path(__file__).parent / "fixtures"
DROID_FIXTURE = FIXTURES / "droid_subset"


@pytest.fixture(scope="session")
def droid_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The six DROID fixture episodes imported into an AcrossVAM clip folder."""
    from acrossvam_core.data.droid import import_droid

    out = tmp_path_factory.mktemp("droid") / "ds"
    import_droid(DROID_FIXTURE, out, progress=False)
    return out


@pytest.fixture(scope="session")
def simvrs_small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """SimVRS preset ``small`` (27 clips, 4 robots, both protocols), rendered once per session."""
    from acrossvam_core.data.simvrs import generate

    out = tmp_path_factory.mktemp("simvrs") / "small"
    generate(out, preset="small", seed=0, workers=2, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_run(simvrs_small: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder with a ``tiny`` checkpoint trained through every stage on ``simvrs_small``."""
    from acrossvam_core.train.pipeline import run_training

    out = tmp_path_factory.mktemp("run") / "tiny"
    run_training(simvrs_small, out, preset="tiny", seed=0, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_run: Path) -> Path:
    return tiny_run / "checkpoint"


def mcap_counts(path: Path) -> dict[str, int]:
    """Messages per topic from an MCAP file's summary statistics."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    return {summary.channels[c].topic: k for c, k in summary.statistics.channel_message_counts.items()}
