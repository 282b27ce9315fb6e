"""``acrossvam demo --no-panel`` end to end on tiny data: data, evaluation, a recorded session."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from acrossvam_viz.cli import main


@pytest.mark.slow
def test_demo_no_panel_end_to_end(
    tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, out = tmp_path / "demo-data", tmp_path / "session"
    rc = main(
        [
            "demo",
            "--no-panel",
            "--data",
            str(data),
            "--checkpoint",
            str(tiny_checkpoint),
            "--out",
            str(out),
            "--clips",
            "6",
            "--log-clips",
            "2",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    for needle in ("report", "rerun ", "mcap convert", "acrossvam panel"):
        assert needle in printed
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["clips_logged"] == 2
    for name in ("report.md", "metrics.json", "session.rrd", "session.mcap", "predictions.npz"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["rows"]) >= {"persistence", "raw_generation", "learned_mask"}
    # Made once, then reused: a second run writes no new clips.
    assert (
        main(
            [
                "demo",
                "--no-panel",
                "--data",
                str(data),
                "--checkpoint",
                str(tiny_checkpoint),
                "--out",
                str(tmp_path / "again"),
                "--clips",
                "6",
                "--log-clips",
                "1",
            ]
        )
        == 0
    )
    assert "0 clips written" in capsys.readouterr().out
