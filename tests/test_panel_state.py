"""The panel without a browser: instruction checks, per-client state, the latest-only worker, results,
view composition, and the GUI wiring driven by setting handle values from Python."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data.dataset import Clip, Dataset
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.world_model import load_checkpoint
from acrossvam_core.palette import PART_COLORS
from acrossvam_viz.panel import (
    MAX_INSTRUCTION_CHARS,
    ClipCatalog,
    Compared,
    Filters,
    InferenceWorker,
    PanelApp,
    PanelRecorder,
    PanelState,
    PredictionCache,
    check_instruction,
    compute_result,
    open_mcap_sink,
    to_record,
)
from acrossvam_viz.panel import _app as panel_app
from acrossvam_viz.panel import _views as views
from acrossvam_viz.panel._state import NO_PARTICLES, gap_percent

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def catalog(dataset: Dataset) -> ClipCatalog:
    return ClipCatalog(dataset)


def _without_masks(clip: Clip) -> Clip:
    return Clip(
        dataclasses.replace(clip.record, clip_id=clip.clip_id + "-nomask", has_masks=False), clip.folder
    )


@pytest.mark.parametrize(
    ("raw", "ok", "text"),
    [
        ("", False, None),
        ("  \t\n ", False, None),
        ("move  the\ngripper\x00 left ", True, "move the gripper left"),
        ("把夹爪向左移动", True, "把夹爪向左移动"),
        ("move 🤖 left 👈", True, "move 🤖 left 👈"),
        ("bad \ud800 surrogate", True, "bad surrogate"),
    ],
)
def test_check_instruction(raw: str, ok: bool, text: str | None) -> None:
    check = check_instruction(raw)
    assert check.text == text
    assert bool(check.message) != ok


def test_check_instruction_cuts_long_text() -> None:
    check = check_instruction("a" * 10_000)
    assert check.text == "a" * MAX_INSTRUCTION_CHARS and "10,000" in check.message


def test_state_filters_browse_shuffle_reset(catalog: ClipCatalog) -> None:
    st = PanelState(catalog, filters=Filters(split="test"))
    assert st.clip_ids and all(catalog.clip(c).split == "test" for c in st.clip_ids)
    first = st.clip_id
    st.step(-1)
    assert st.clip_id == st.clip_ids[-1]
    st.step(+1)
    assert st.clip_id == first
    robot = catalog.clip(first).robot  # type: ignore[arg-type]
    st.set_filters(Filters(split=None, robot=robot, protocol="standard"))
    assert all(catalog.clip(c).robot == robot and catalog.clip(c).protocol == "standard" for c in st.clip_ids)
    st.set_filters(Filters(split="test", robot="no-such-robot"))
    assert st.clip_ids == [] and "No clip" in st.message
    st.set_filters(Filters(split="test"))
    clip = st.clip
    assert clip is not None and st.instruction == clip.instruction
    split_texts = {c.instruction for c in catalog.dataset.split("test")}
    for _ in range(3):
        drawn = st.shuffle()
        assert drawn in split_texts and drawn != clip.instruction
    st.set_instruction("something else")
    st.reset()
    assert st.instruction == clip.instruction and st.shuffled == catalog.default_shuffled(clip)


def test_shuffle_never_draws_the_same_intent(catalog: ClipCatalog) -> None:
    """The panel's Shuffle follows the evaluation's rule: a text of another intent only (never a
    paraphrase of the same motion), for every clip of the fixture."""
    from acrossvam_core.data.simvrs.instructions import intent_key

    def intent(c: Clip) -> str:
        return intent_key(c.record.task, c.instruction)

    excluded = 0
    for clip in catalog.dataset:
        pool = set(catalog.shuffle_pool(clip))
        others = [c for c in catalog.dataset.split(clip.split) if c.clip_id != clip.clip_id]
        assert pool == {c.instruction for c in others if intent(c) != intent(clip)}, clip.clip_id
        excluded += sum(intent(c) == intent(clip) for c in others)
    assert excluded > 0  # the fixture has same-intent clips in a split, so the rule is exercised
