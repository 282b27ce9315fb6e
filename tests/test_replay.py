"""MCAP → records → Rerun: bit-exact round trip, cut-off archives, and a SIGKILL mid-session."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from synthetic_records import synthetic_record

from acrossvam_viz import names as n
from acrossvam_viz.record import DiagnosticRecord
from acrossvam_viz.sinks.base import partial_path
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.replay import Archive, read_records, replay
from acrossvam_viz.sinks.rerun_sink import RerunSink, read_rrd, recover_rrd, verify_rrd


def assert_same(a: DiagnosticRecord, b: DiagnosticRecord) -> None:
    """Every field equal; arrays bit-exact (same dtype for images and geometry, NaN where NaN)."""
    for f in dataclasses.fields(DiagnosticRecord):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "rollouts":
            assert list(x) == list(y)
            for label in x:
                pa, pb = x[label].prediction, y[label].prediction
                for g in dataclasses.fields(pa):
                    u, v = getattr(pa, g.name), getattr(pb, g.name)
                    if isinstance(u, np.ndarray):
                        assert u.dtype == v.dtype and u.shape == v.shape, g.name
                    np.testing.assert_array_equal(u, v, err_msg=f"{label}.{g.name}")
                assert_metrics(x[label].metrics, y[label].metrics)
        elif f.name == "persistence_metrics":
            assert_metrics(x, y)
        elif f.name == "baseline_metrics":
            assert sorted(x) == sorted(y), f.name
            for k in x:
                assert_metrics(x[k], y[k])
        elif f.name == "baselines":
            assert sorted(x) == sorted(y), f.name
            for k in x:
                assert x[k].dtype == y[k].dtype, k
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name


def assert_metrics(x: dict[str, np.ndarray], y: dict[str, np.ndarray]) -> None:
    assert sorted(x) == sorted(y)
    for k in x:
        np.testing.assert_array_equal(np.asarray(x[k], np.float64), y[k], err_msg=k)  # NaN == NaN here


@pytest.fixture(scope="module")
def records() -> list[DiagnosticRecord]:
    recs = [synthetic_record(i) for i in range(3)] + [synthetic_record(3, masks=False)]
    recs[0] = synthetic_record(0, objects=True)  # object particles round-trip too
    recs[1] = synthetic_record(1, probes={"probe_1": "move the gripper left"})
    recs[2].notes.append("a note with unicode: α_t → m_t")
    # The mask-free path: proposals, tracks and identity (with masks), and a DROID-like clip without.
    recs += [synthetic_record(4, proposals=True), synthetic_record(5, masks=False, proposals=True)]
    return recs


@pytest.fixture(scope="module")
def archive(records: list[DiagnosticRecord], tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("mcap") / "s.mcap"
    with McapSink(path, provenance={"session_id": "rt", "config_hash": "abc"}, start_ns=10**18) as sink:
        for r in records:
            sink.write(r)
    return path


def test_round_trip_is_bit_exact(archive: Path, records: list[DiagnosticRecord]) -> None:
    arc = Archive()
    back = list(read_records(archive, arc))
    assert not arc.truncated and arc.partial_clips == 0
    assert arc.metadata[n.SESSION_METADATA] == {"session_id": "rt", "config_hash": "abc"}
    assert arc.metadata[n.SESSION_END_METADATA]["clips"] == "6"
    assert len(back) == len(records)
    for a, b in zip(records, back, strict=True):
        assert_same(a, b)
    assert back[0].object_names == ["red cube", "blue sphere"] and back[0].gt_objects is not None
    assert back[4].has_proposals and isinstance(back[4].identity_switches, int)
    assert back[5].has_proposals and back[5].identity_switches is None and not back[5].has_masks


def test_replay_rebuilds_the_same_recording(
    archive: Path, records: list[DiagnosticRecord], tmp_path: Path
) -> None:
    live = tmp_path / "live.rrd"
    with RerunSink(live, session_id="rt", provenance={"session_id": "rt"}) as sink:
        for r in records:
            sink.write(r)
    replayed = tmp_path / "replayed.rrd"
    replay(archive, replayed)
    assert verify_rrd(replayed)[0]
    a, b = read_rrd(live), read_rrd(replayed)
    assert sorted(a) == sorted(b)  # same recording ids: the session id travels in the MCAP metadata
    for rid in a:
        assert sorted(a[rid]) == sorted(b[rid])
        for path in (
            n.CONTEXT,
            n.prediction("correct", n.DELIVERED),
            n.prediction("correct", n.MASK),
            n.overlay(n.PROPOSALS_ALIGNED, n.BOXES),
            n.track_confidence("gripper"),
            n.IDENTITY_SWITCHES,
            n.overlay(n.GT_OBJECTS, n.BOXES),
            n.overlay(n.prediction_objects("correct"), n.BOXES),
        ):
            if path in a[rid]:
                ba = [c.to_record_batch().column(-1) for c in a[rid][path]]
                bb = [c.to_record_batch().column(-1) for c in b[rid][path]]
                assert [x.to_pylist() for x in ba] == [x.to_pylist() for x in bb]


def test_cut_off_archive_reads_up_to_the_cut(
    archive: Path, records: list[DiagnosticRecord], tmp_path: Path
) -> None:
    data = archive.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    arc = Archive()
    back = list(read_records(cut, arc))
    assert arc.truncated and 1 <= len(back) < len(records)
    for a, b in zip(records, back, strict=False):
        assert_same(a, b)
    with pytest.raises(Exception):  # noqa: B017 (mcap or zstd error, whichever the cut hits)
        list(read_records(cut, recover=False))


CHILD = """
import dataclasses, sys, time
sys.path.insert(0, sys.argv[2])  # tests/, for the synthetic records
from acrossvam_viz.sinks.base import partial_path
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.rerun_sink import RerunSink
from synthetic_records import synthetic_record

out = sys.argv[1]
base = [synthetic_record(i, size=64) for i in range(3)]
rrd = RerunSink(out + "/s.rrd", session_id="crash", flush_interval=0.2)
mcap = McapSink(out + "/s.mcap", flush_interval=0.2, start_ns=0)
i = 0
while True:
    rec = dataclasses.replace(base[i % 3], clip_id=f"clip-{i:04d}")
    rrd.write(rec)
    mcap.write(rec)
    print(i, time.monotonic(), flush=True)
    i += 1
    time.sleep(0.1)
"""


def test_sigkill_mid_session_loses_at_most_the_last_second(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path), str(Path(__file__).parent)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    written: list[float] = []
    assert proc.stdout is not None
    deadline = time.monotonic() + 120
    while (len(written) < 12 or written[-1] - written[0] < 3.0) and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        written.append(float(line.split()[1]))
    time.sleep(0.12)  # the child sleeps 0.1 s between clips: this lands inside the next clip's writes
    os.kill(proc.pid, signal.SIGKILL)
    killed = time.monotonic()
    proc.wait(10)
    proc.stdout.close()  # the pipe belongs to this test: close it, not the garbage collector
    assert len(written) >= 12, "child did not log"
    must_survive = sum(t < killed - 1.0 for t in written)  # written more than ~1 s before the kill
    assert not (tmp_path / "s.mcap").exists() and not (tmp_path / "s.rrd").exists()  # never half-written
    arc = Archive()
    back = list(read_records(partial_path(tmp_path / "s.mcap"), arc))
    assert n.SESSION_END_METADATA not in arc.metadata  # no clean close happened
    assert len(back) >= must_survive
    assert [r.clip_id for r in back] == [f"clip-{i:04d}" for i in range(len(back))]
    last = len(back) - 1
    assert_same(dataclasses.replace(synthetic_record(last % 3, size=64), clip_id=back[-1].clip_id), back[-1])
    assert recover_rrd(tmp_path / "s.rrd") >= must_survive
    assert verify_rrd(tmp_path / "s.rrd")[0]
    assert len(read_rrd(tmp_path / "s.rrd")) >= must_survive
    print(
        f"written {len(written)}, due {must_survive}, mcap {len(back)} (cut {arc.truncated}, "
        f"partial {arc.partial_clips}), rrd {len(read_rrd(tmp_path / 's.rrd'))}"
    )


@pytest.mark.parametrize("mode", ["jpeg", "h264"])
def test_replay_of_compressed_archives(mode: str, records: list[DiagnosticRecord], tmp_path: Path) -> None:
    """A jpeg / h264 archive reads back into records (frames within the codec's error, float maps
    within a level, metrics exact) and replays into a recording of the same mode."""
    path = tmp_path / f"{mode}.mcap"
    with McapSink(path, provenance={"session_id": mode}, start_ns=0, images=mode) as sink:
        for r in records:
            sink.write(r)
    arc = Archive()
    back = list(read_records(path, arc))
    assert arc.images == mode and arc.partial_clips == 0 and len(back) == len(records)
    for a, b in zip(records, back, strict=True):
        assert a.frames.dtype == b.frames.dtype and a.frames.shape == b.frames.shape
        assert np.abs(a.frames.astype(np.int16) - b.frames).mean() < 8
        assert_metrics(a.persistence_metrics, b.persistence_metrics)
        for label in a.rollouts:
            pa, pb = a.rollouts[label].prediction, b.rollouts[label].prediction
            np.testing.assert_allclose(pa.alpha, pb.alpha, atol=0.5 / 255 + 1e-6)
            assert pa.delivered.shape == pb.delivered.shape
            assert_metrics(a.rollouts[label].metrics, b.rollouts[label].metrics)
    rrd = tmp_path / f"{mode}.rrd"
    replay(path, rrd)
    assert verify_rrd(rrd)[0]
    content = read_rrd(rrd)
    assert sorted(content) == [f"{mode}-{i:05d}" for i in range(len(records))]
    names = {c for ch in content[f"{mode}-00000"][n.GT_IMAGE] for c in ch.to_record_batch().schema.names}
    assert ("EncodedImage:blob" if mode == "jpeg" else "VideoStream:sample") in names
