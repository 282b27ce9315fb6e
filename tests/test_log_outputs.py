"""``acrossvam log`` outputs: never half-written, refused without --force, and resumable after a failure.

The model is replaced by synthetic records (``open_inputs`` / ``iter_records`` patched), so these runs
exercise the command's output handling, the sinks and the resume path, not inference.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest
from synthetic_records import synthetic_record

from acrossvam_core.errors import DataError
from acrossvam_viz.cli import main
from acrossvam_viz.sinks.base import partial_path
from acrossvam_viz.sinks.replay import read_records
from acrossvam_viz.sinks.rerun_sink import parts_dir, read_rrd, verify_rrd


@dataclass
class FakeClip:
    clip_id: str


class FakeModel:
    """Stands in for the dataset and checkpoint: four clips; ``fail_at`` raises at that clip."""

    def __init__(self) -> None:
        self.fail_at: int | None = None
        self.computed: list[str] = []
        self.base = [synthetic_record(i, size=16) for i in range(2)]

    def open_inputs(self, spec: Any, **_: Any) -> Any:
        from acrossvam_viz.sessions import Inputs

        clips = [FakeClip(f"clip-{i}") for i in range(4)]
        return Inputs(clips, None, None, {}, {}, {"lpips": "disabled", "checkpoint_hash": "h"})

    def iter_records(self, inputs: Any) -> Any:
        for clip in inputs.clips:
            i = int(clip.clip_id.split("-")[1])
            if i == self.fail_at:
                raise DataError(f"clip {clip.clip_id}: broken")
            self.computed.append(clip.clip_id)
            yield replace(self.base[i % 2], clip_id=clip.clip_id)


@pytest.fixture
def model(monkeypatch: pytest.MonkeyPatch) -> FakeModel:
    fake = FakeModel()
    monkeypatch.setattr("acrossvam_viz.sessions.open_inputs", fake.open_inputs)
    monkeypatch.setattr("acrossvam_viz.sessions.iter_records", fake.iter_records)
    return fake


def log(tmp_path: Path, *extra: str) -> int:
    rrd, mcap = tmp_path / "o.rrd", tmp_path / "o.mcap"
    return main(["log", "--data", "d", "--checkpoint", "c", "--rrd", str(rrd), "--mcap", str(mcap), *extra])


def clip_ids(mcap: Path) -> list[str]:
    return [r.clip_id for r in read_records(mcap)]


def test_failed_run_leaves_existing_outputs_intact(
    model: FakeModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert log(tmp_path) == 0
    rrd, mcap = tmp_path / "o.rrd", tmp_path / "o.mcap"
    before = rrd.read_bytes(), mcap.read_bytes()
    model.fail_at = 2
    assert log(tmp_path, "--force") == 2
    err = capsys.readouterr().err
    assert "clip clip-2: broken" in err and "--resume" in err
    assert (rrd.read_bytes(), mcap.read_bytes()) == before  # the good outputs are untouched
    assert clip_ids(partial_path(mcap)) == ["clip-0", "clip-1"]  # the failed run's clips are kept
    assert sorted(p.name for p in parts_dir(rrd).iterdir()) == ["00000.rrd", "00001.rrd", "blueprint.rrd"]


def test_existing_output_needs_force(
    model: FakeModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert log(tmp_path) == 0
    mtime = (tmp_path / "o.mcap").stat().st_mtime_ns
    capsys.readouterr()
    assert log(tmp_path) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists; give --force" in err[0]
    assert (tmp_path / "o.mcap").stat().st_mtime_ns == mtime
    assert log(tmp_path, "--force") == 0
    assert (tmp_path / "o.mcap").stat().st_mtime_ns != mtime and verify_rrd(tmp_path / "o.rrd")[0]


def test_leftovers_are_refused_then_resumed(
    model: FakeModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model.fail_at = 3
    assert log(tmp_path) == 2
    mcap, rrd = tmp_path / "o.mcap", tmp_path / "o.rrd"
    data = partial_path(mcap).read_bytes()
    partial_path(mcap).write_bytes(data[:-100])  # as if SIGKILLed: the summary never got written
    kept = clip_ids(partial_path(mcap))
    assert kept == ["clip-0", "clip-1", "clip-2"]
    capsys.readouterr()
    assert log(tmp_path) == 2  # leftovers are neither overwritten nor deleted without being told
    assert "interrupted run" in capsys.readouterr().err
    model.fail_at, model.computed = None, []
    assert log(tmp_path, "--resume") == 0
    assert f"resumed after {len(kept)} clips" in capsys.readouterr().out
    assert model.computed == [f"clip-{i}" for i in range(len(kept), 4)]  # the kept ones came from the archive
    assert clip_ids(mcap) == [f"clip-{i}" for i in range(4)]
    assert verify_rrd(rrd)[0] and len(read_rrd(rrd)) == 4
    assert not partial_path(mcap).exists() and not parts_dir(rrd).exists()
    assert not any(p.name.endswith(".resuming") for p in tmp_path.iterdir())


def test_resume_from_rrd_parts_alone(model: FakeModel, tmp_path: Path) -> None:
    model.fail_at = 2
    rrd = tmp_path / "o.rrd"
    assert main(["log", "--data", "d", "--checkpoint", "c", "--rrd", str(rrd)]) == 2
    part = parts_dir(rrd) / "00001.rrd"
    part.write_bytes(part.read_bytes()[:-500])  # the clip being written when the process died
    model.fail_at, model.computed = None, []
    assert main(["log", "--data", "d", "--checkpoint", "c", "--rrd", str(rrd), "--resume"]) == 0
    assert model.computed == ["clip-1", "clip-2", "clip-3"]
    assert verify_rrd(rrd)[0] and len(read_rrd(rrd)) == 4


def test_resume_refuses_other_options(
    model: FakeModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model.fail_at = 2
    assert log(tmp_path) == 2
    assert log(tmp_path, "--resume", "--seed", "7") == 2
    assert "other options" in capsys.readouterr().err
    assert log(tmp_path / "elsewhere", "--resume") == 2  # nothing to resume there
