"""Rerun and MCAP sinks: entity paths, lossless images, per-topic message counts, the file checkers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from acrossvam_viz import names as n
from acrossvam_viz.record import build_record
from acrossvam_viz.sinks import MultiSink, Sink, SinkEvent
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.rerun_sink import RerunSink, parts_dir, read_rrd, rerun_cli, verify_rrd
from acrossvam_viz.sinks.synthetic import synthetic_record

PER_ROLLOUT = (n.DELIVERED, n.RAW, n.FIXED_ALPHA, n.PROPOSAL, n.ALPHA, n.MASK, n.ERROR, n.BOXES, n.POINTS,
               n.TRAJECTORIES)


def mcap_counts(path: Path) -> dict[str, int]:
    """Messages per topic from the file's summary statistics."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    return {summary.channels[c].topic: k for c, k in summary.statistics.channel_message_counts.items()}


def buffer_frames(chunks: list, shape: tuple[int, ...], dtype: str = "u1") -> tuple[np.ndarray, np.ndarray]:
    """(frame indices, stacked arrays) from an image entity's temporal chunks."""
    batch = next(c for c in chunks if not c.is_static).to_record_batch()
    raw = batch.column(next(k for k in batch.schema.names if k.endswith(":buffer"))).flatten().flatten()
    frames = batch.column(n.FRAME).to_numpy()
    return frames, raw.to_numpy().view(dtype).reshape(len(frames), *shape)


@pytest.fixture(scope="module")
def records() -> list:
    return [synthetic_record(0), synthetic_record(1, probes={"probe_1": "lift the arm"}),
            synthetic_record(2, masks=False)]


@pytest.fixture(scope="module")
def rrd(records: list, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "s.rrd"
    with RerunSink(path, provenance={"config_hash": "abc"}, session_id="t") as s:
        for r in records:
            s.write(r)
    return path


def test_rerun_file_verifies_and_has_one_recording_per_clip(rrd: Path) -> None:
    ok, line = verify_rrd(rrd)
    assert ok, line
    assert not parts_dir(rrd).exists()  # merged and cleaned up
    assert sorted(read_rrd(rrd)) == ["t-00000", "t-00001", "t-00002"]


def test_rerun_entity_paths(rrd: Path, records: list) -> None:
    content = read_rrd(rrd)
    base = {n.CONTEXT, n.GT_IMAGE, n.PERSISTENCE_IMAGE, n.PERSISTENCE_ERROR, n.INSTRUCTIONS, "/"}
    particles = {n.overlay(n.GROUND_TRUTH, leaf) for leaf in (n.BOXES, n.POINTS, n.TRAJECTORIES)}
    for rid, rec in zip(sorted(content), records, strict=True):
        paths = set(content[rid])
        assert base <= paths
        for label in rec.rollouts:
            assert {n.prediction(label, leaf) for leaf in PER_ROLLOUT} <= paths
            assert {n.metric(m, label) for m in ("psnr", "ssim", "motion_psnr", "trajectory_error")} <= paths
        assert (particles <= paths) == rec.has_particles
        assert not any(p.startswith(n.PREDICTION) for p in paths) or rec.has_particles
    assert n.prediction("probe_1", n.DELIVERED) in content["t-00001"]


def test_rerun_images_are_lossless(rrd: Path, records: list) -> None:
    content = read_rrd(rrd)["t-00000"]
    rec = records[0]
    p = rec.rollouts["correct"].prediction
    frames, delivered = buffer_frames(content[n.prediction("correct", n.DELIVERED)], (128, 128, 3))
    assert frames.tolist() == [4, 5, 6, 7, 8]
    np.testing.assert_array_equal(delivered, p.delivered)
    _, mask = buffer_frames(content[n.prediction("correct", n.MASK)], (128, 128), "<f4")
    np.testing.assert_array_equal(mask, p.mask)
    frames, ctx = buffer_frames(content[n.CONTEXT], (128, 128, 3))
    assert frames.tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(ctx, rec.context)


def test_mask_free_clip_says_it_has_no_particles(rrd: Path) -> None:
    content = read_rrd(rrd)["t-00002"]
    doc = content[n.INSTRUCTIONS][0].to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    assert "No particles" in doc
    logs = [row[0] for c in content[n.LOG] for row in c.to_record_batch().column("TextLog:text").to_pylist()]
    assert any("no particles" in line for line in logs)


def test_mcap_counts_doctor_and_rerun_check(records: list, tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with McapSink(path, provenance={"config_hash": "abc"}, start_ns=0) as sink:
        for r in records:
            sink.write(r)
        sink.write_event(SinkEvent("instruction_edit", "typed a new text", clip_id="synth-0-0000"))
    counts = mcap_counts(path)
    assert counts == sink.counts
    clips, masked = len(records), sum(r.has_particles for r in records)
    assert counts[n.CLIP] == counts[n.INSTRUCTIONS] == clips
    assert counts[n.CONTEXT] == 4 * clips and counts[n.GT_IMAGE] == counts[n.PERSISTENCE_IMAGE] == 5 * clips
    assert counts[n.METRICS] == 5 * clips
    gt_particles = n.overlay(n.GROUND_TRUTH, n.PARTICLES)
    assert counts[gt_particles] == counts[n.overlay(n.GROUND_TRUTH, n.GEOMETRY)] == 9 * masked
    assert counts[n.prediction("correct", n.DELIVERED)] == 5 * masked
    assert counts[n.prediction("probe_1", n.MASK)] == 5 and counts[n.prediction("probe_1", n.PARTICLES)] == 9
    assert counts[n.LOG] == 2  # the mask-free clip: "no particles" and its note
    assert counts[n.EVENTS] == 1
    doctor = subprocess.run([str(Path(sys.executable).parent / "pymcap-cli"), "doctor", str(path), "--format",
                             "jsonl"], capture_output=True, text=True, check=False)
    summary = json.loads(doctor.stdout.strip().splitlines()[-1])
    assert doctor.returncode == 0 and summary["type"] == "summary", doctor.stdout[-2000:]
    assert summary["errors"] == summary["warnings"] == 0 and summary["complete"], summary
    check = subprocess.run([str(rerun_cli()), "mcap", "check", str(path)], capture_output=True, text=True,
                           check=False)
    assert check.returncode == 0, check.stdout[-2000:] + check.stderr[-2000:]


def test_sinks_share_the_protocol_and_close_once(records: list, tmp_path: Path) -> None:
    rerun, mcap = RerunSink(tmp_path / "a.rrd", session_id="p"), McapSink(tmp_path / "a.mcap")
    assert isinstance(rerun, Sink) and isinstance(mcap, Sink)
    with MultiSink(rerun, mcap) as sink:
        sink.write(records[0])
        sink.write_event(SinkEvent("note", "hello"))
    sink.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        mcap.write(records[0])
    content = read_rrd(tmp_path / "a.rrd")
    assert sorted(content) == ["p-00000", "p-events"]
    assert n.EVENTS in content["p-events"]


def test_real_mask_free_droid_clip(droid_dataset: Path, tmp_path: Path) -> None:
    from acrossvam_core.data.dataset import open_dataset

    clip = open_dataset(droid_dataset)[0]
    rec = build_record(None, clip, shuffled_instruction=None)  # type: ignore[arg-type]  # no masks: no model use
    with RerunSink(tmp_path / "d.rrd", session_id="d") as r, McapSink(tmp_path / "d.mcap") as m:
        r.write(rec)
        m.write(rec)
    content = read_rrd(tmp_path / "d.rrd")["d-00000"]
    assert {n.CONTEXT, n.GT_IMAGE, n.PERSISTENCE_IMAGE, n.INSTRUCTIONS, n.LOG} <= set(content)
    assert not any(p.startswith((n.PREDICTION, n.GROUND_TRUTH + "/b")) for p in content)
    assert mcap_counts(tmp_path / "d.mcap")[n.LOG] == 1 + len(rec.notes)


def test_serve_binds_loopback_only(records: list) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with RerunSink(serve_port=port, session_id="srv") as sink:
        sink.write(records[0])
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
        tcp = Path("/proc/net/tcp")
        if tcp.is_file():
            rows = [line.split() for line in tcp.read_text().splitlines()[1:]]
            listening = [r[1] for r in rows if r[3] == "0A"]  # state 0A = LISTEN
            assert f"0100007F:{port:04X}" in listening and f"00000000:{port:04X}" not in listening
