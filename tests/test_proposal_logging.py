"""The mask-free particle path in the diagnostics: real DROID clips logged through proposals, and a
SimVRS clip on both paths (identity switches on proposals, the record as before on masks)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data import open_dataset
from acrossvam_core.data.format import PART_NAMES
from acrossvam_core.inference import InferenceSession
from acrossvam_viz import names as n
from acrossvam_viz.cli import main
from acrossvam_viz.record import build_record, switches_so_far
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.replay import read_records
from acrossvam_viz.sinks.rerun_sink import RerunSink, read_rrd, verify_rrd
from tests.conftest import mcap_counts

PROPOSAL_FIELDS = (
    "proposal_geometry",
    "proposal_labels",
    "track_perms",
    "track_parts",
    "observed_geometry",
    "track_confidence",
    "identity_switches",
    "identity_matched",
    "identity_label_accuracy",
    "identity_mean_iou",
)
PROPOSAL_TOPICS = (
    n.overlay(n.PROPOSALS_RAW, n.PARTICLES),
    n.overlay(n.PROPOSALS_RAW, n.GEOMETRY),
    n.overlay(n.PROPOSALS_ALIGNED, n.PARTICLES),
    n.overlay(n.TRACKS, n.PARTICLES),
    n.overlay(n.TRACKS, n.GEOMETRY),
    n.ALIGNMENT,
)


def test_cli_log_droid_clip_through_proposals(
    droid_dataset: Path, tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rrd, mcap = tmp_path / "d.rrd", tmp_path / "d.mcap"
    args = ["log", "--data", str(droid_dataset), "--checkpoint", str(tiny_checkpoint), "--split", "train"]
    args += ["--clips", "1", "--no-lpips", "--particles", "auto", "--rrd", str(rrd), "--mcap", str(mcap)]
    assert main(args) == 0
    assert "(no masks, proposals)" in capsys.readouterr().out
    assert verify_rrd(rrd)[0]
    (content,) = read_rrd(rrd).values()
    paths = set(content)
    assert {n.prediction("correct", n.DELIVERED), n.prediction("shuffled", n.DELIVERED)} <= paths
    assert {n.overlay(n.PROPOSALS_RAW, leaf) for leaf in (n.BOXES, n.POINTS)} <= paths
    for owner in (n.PROPOSALS_ALIGNED, n.TRACKS):
        assert {n.overlay(owner, leaf) for leaf in (n.BOXES, n.POINTS, n.TRAJECTORIES)} <= paths
    assert {n.track_confidence(part) for part in PART_NAMES} <= paths
    assert n.IDENTITY_SWITCHES not in paths and n.overlay(n.GROUND_TRUTH, n.BOXES) not in paths  # no truth
    counts = mcap_counts(mcap)
    assert all(counts[topic] == 9 for topic in PROPOSAL_TOPICS), counts
    assert n.IDENTITY not in counts and counts[n.prediction("correct", n.DELIVERED)] == 5
    (rec,) = read_records(mcap)
    assert rec.particle_source == "proposals" and not rec.has_masks and rec.has_proposals
    assert set(rec.rollouts) == {"correct", "shuffled"} and rec.identity_switches is None
    assert np.isnan(rec.rollouts["correct"].metrics["trajectory_error"]).all()
    assert np.isfinite(rec.rollouts["correct"].metrics["psnr"]).all()
    assert any("n/a" in note for note in rec.notes) and any("mask-free" in note for note in rec.notes)
    t, p = rec.proposal_geometry.shape[:2]  # type: ignore[union-attr]
    assert t == 9 and p >= 3 and rec.track_confidence.shape == (9, 3)  # type: ignore[union-attr]
    assert sorted(rec.track_perms[4].tolist()) == list(range(p))  # type: ignore[index]


def test_simvrs_clip_on_both_paths(session: InferenceSession, simvrs_small: Path, tmp_path: Path) -> None:
    clip = open_dataset(simvrs_small).split("test")[0]
    kw = {"shuffled_instruction": "lift the arm"}
    masks = build_record(session, clip, particles="masks", **kw)  # type: ignore[arg-type]
    auto = build_record(session, clip, **kw)  # type: ignore[arg-type]
    for rec in (masks, auto):  # a clip with masks: as before, no proposal diagnostics
        assert rec.particle_source == "masks" and not rec.has_proposals
        assert all(getattr(rec, f) is None for f in PROPOSAL_FIELDS)
        assert not any("proposal" in note for note in rec.notes)
    np.testing.assert_array_equal(
        masks.rollouts["correct"].prediction.geometry, auto.rollouts["correct"].prediction.geometry
    )
    prop = build_record(session, clip, particles="proposals", **kw)  # type: ignore[arg-type]
    assert prop.particle_source == "proposals" and isinstance(prop.identity_switches, int)
    assert prop.identity_matched is not None and prop.identity_matched.shape == (9, 3)
    assert int(switches_so_far(prop.identity_matched)[-1]) == prop.identity_switches
    assert 0.0 <= prop.identity_label_accuracy <= 1.0  # type: ignore[operator]
    np.testing.assert_array_equal(prop.gt_geometry, masks.gt_geometry)  # scored against the same truth
    assert np.isfinite(prop.rollouts["correct"].metrics["trajectory_error"]).all()
    assert (
        prop.track_confidence is not None
        and ((prop.track_confidence >= 0) & (prop.track_confidence <= 1)).all()
    )
    assert any("identity against the masks" in note for note in prop.notes)
    with McapSink(tmp_path / "s.mcap") as m, RerunSink(tmp_path / "s.rrd", session_id="s") as r:
        for rec in (masks, prop):
            m.write(rec)
            r.write(rec)
    back_masks, back = read_records(tmp_path / "s.mcap")
    assert all(getattr(back_masks, f) is None for f in PROPOSAL_FIELDS)
    for f in PROPOSAL_FIELDS:
        x, y = getattr(prop, f), getattr(back, f)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, f
            np.testing.assert_array_equal(x, y, err_msg=f)
        else:
            assert x == y, f
    content = read_rrd(tmp_path / "s.rrd")
    assert n.IDENTITY_SWITCHES in content["s-00001"] and n.IDENTITY_SWITCHES not in content["s-00000"]
    assert mcap_counts(tmp_path / "s.mcap")[n.IDENTITY] == 1
