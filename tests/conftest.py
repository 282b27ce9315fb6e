"""Shared fixtures: small real data built once per test session."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from mcap.reader import make_reader

if TYPE_CHECKING:
    from acrossvam_core.data.dataset import Dataset
    from acrossvam_core.inference import InferenceSession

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
def droid_three_views(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two fixture episodes (train/0: 56 frames, val/199: 33) in DROID's layout with three views:
    view 0 as recorded, view 1 mirrored, view 2 (the wrist camera in DROID's order) upside down,
    each re-encoded at the source's 5 fps."""
    import shutil

    import numpy as np

    from tests.lerobot_fixture import decode_all, encode_mp4

    src = tmp_path_factory.mktemp("droid3") / "src"
    for split, ep in (("train", "0"), ("val", "199")):
        ann = Path("annotation") / split / f"{ep}.json"
        (src / ann).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(DROID_FIXTURE / ann, src / ann)
        folder = src / "videos" / split / ep
        folder.mkdir(parents=True)
        shutil.copyfile(DROID_FIXTURE / "videos" / split / ep / "0.mp4", folder / "0.mp4")
        frames = decode_all(folder / "0.mp4")
        encode_mp4(folder / "1.mp4", np.ascontiguousarray(frames[:, :, ::-1]), 5)
        encode_mp4(folder / "2.mp4", np.ascontiguousarray(frames[:, ::-1]), 5)
    return src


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


@pytest.fixture(scope="module")
def dataset(simvrs_small: Path) -> Dataset:
    """``simvrs_small`` opened."""
    from acrossvam_core.data import open_dataset

    return open_dataset(simvrs_small)


@pytest.fixture(scope="module")
def session(tiny_checkpoint: Path) -> InferenceSession:
    """An inference session on the tiny checkpoint (one per test module: it caches contexts)."""
    from acrossvam_core.inference import InferenceSession
    from acrossvam_core.model.world_model import load_checkpoint

    return InferenceSession(load_checkpoint(tiny_checkpoint).model)


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """One intra-op thread, as the panel runs (two threads on two shared cores are several times
    slower); modules that need it say ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def mcap_counts(path: Path) -> dict[str, int]:
    """Messages per topic from an MCAP file's summary statistics."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    return {summary.channels[c].topic: k for c, k in summary.statistics.channel_message_counts.items()}
