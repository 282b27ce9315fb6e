"""Replay against damaged input: every cut, flipped bytes, non-MCAP files and foreign MCAPs.

Each case either gives complete clips, bit-exact with what was written (a prefix of them), and says
what was wrong, or fails with one line (``DataError``; exit 2 from the CLI), never a traceback.
The archives are tiny (16-pixel clips, 4 KiB chunks) so the cuts are parsed in-process quickly.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer
from synthetic_records import synthetic_record

from acrossvam_core.errors import DataError
from acrossvam_viz import names as n
from acrossvam_viz.cli import main
from acrossvam_viz.record import DiagnosticRecord
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.replay import Archive, read_records


def write_archive(path: Path, records: list[DiagnosticRecord]) -> bytes:
    with McapSink(path, provenance={"session_id": "fuzz"}, start_ns=0, chunk_size=1 << 12) as sink:
        for r in records:
            sink.write(r)
    return path.read_bytes()


@pytest.fixture(scope="module")
def originals() -> list[DiagnosticRecord]:
    return [synthetic_record(0, size=16), synthetic_record(1, size=16, masks=False)]


@pytest.fixture(scope="module")
def one_clip(originals: list[DiagnosticRecord], tmp_path_factory: pytest.TempPathFactory) -> bytes:
    return write_archive(tmp_path_factory.mktemp("fuzz") / "one.mcap", originals[:1])


@pytest.fixture(scope="module")
def two_clips(originals: list[DiagnosticRecord], tmp_path_factory: pytest.TempPathFactory) -> bytes:
    return write_archive(tmp_path_factory.mktemp("fuzz") / "two.mcap", originals)


def outcome(data: bytes, path: Path) -> tuple[list[DiagnosticRecord], Archive] | str:
    """The records and archive state read from ``data``, or the one-line DataError message."""
    path.write_bytes(data)
    arc = Archive()
    try:
        return list(read_records(path, arc)), arc
    except DataError as err:
        assert "\n" not in str(err) and str(path) in str(err)
        return str(err)


def assert_prefix(back: list[DiagnosticRecord], originals: list[DiagnosticRecord]) -> None:
    """Recovered clips are the first ones written, whole and bit-exact (spot-checked arrays)."""
    assert len(back) <= len(originals)
    for a, b in zip(originals, back, strict=False):
        assert a.clip_id == b.clip_id
        np.testing.assert_array_equal(a.frames, b.frames)
        assert list(a.rollouts) == list(b.rollouts)
        for label in a.rollouts:
            np.testing.assert_array_equal(
                a.rollouts[label].prediction.mask, b.rollouts[label].prediction.mask
            )


def test_clean_archive_reads_whole(two_clips: bytes, originals: list, tmp_path: Path) -> None:
    result = outcome(two_clips, tmp_path / "a.mcap")
    assert not isinstance(result, str)
    back, arc = result
    assert arc.problem is None and arc.clips == 2
    assert_prefix(back, originals)


def test_every_cut_in_the_last_2k(one_clip: bytes, originals: list, tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    for k in range(len(one_clip) - 2048, len(one_clip)):
        result = outcome(one_clip[:k], path)
        assert not isinstance(result, str), (k, result)
        back, arc = result
        assert arc.truncated and arc.problem, k  # the cut is always reported
        assert_prefix(back, originals[:1])


def test_random_cuts(two_clips: bytes, originals: list, tmp_path: Path) -> None:
    rng = random.Random(19)
    path, recovered = tmp_path / "cut.mcap", []
    for k in sorted(rng.randrange(len(two_clips)) for _ in range(100)):
        result = outcome(two_clips[:k], path)
        if isinstance(result, str):  # only a cut inside the magic reads as "not an MCAP file"
            assert k < 8 and "not an MCAP file" in result
            continue
        back, arc = result
        assert arc.problem and arc.problem.startswith("cut short"), k
        assert_prefix(back, originals)
        recovered.append(len(back))
    assert {0, 1, 2} <= set(recovered)  # the cuts land before, inside and after the clips


def test_flipped_bytes_are_caught_by_the_crcs(two_clips: bytes, originals: list, tmp_path: Path) -> None:
    rng = random.Random(64)
    path = tmp_path / "flip.mcap"
    for trial in range(30):
        data = bytearray(two_clips)
        positions = [rng.randrange(len(data)) for _ in range(64 if trial % 2 else 1)]
        for p in positions:
            data[p] ^= 1 << rng.randrange(8)
        result = outcome(bytes(data), path)
        if isinstance(result, str):
            continue  # the magic or the header's library was hit: refused in one line
        back, arc = result
        assert arc.problem is not None, positions  # damage is never replayed silently
        assert_prefix(back, originals)


def test_a_flipped_chunk_byte_names_the_chunk(two_clips: bytes, originals: list, tmp_path: Path) -> None:
    data = bytearray(two_clips)
    data[len(data) // 2] ^= 0x10  # inside the second clip's chunks
    result = outcome(bytes(data), tmp_path / "flip.mcap")
    assert not isinstance(result, str)
    back, arc = result
    assert arc.scan.corrupt and "chunk at byte" in arc.scan.corrupt and arc.problem.startswith("damaged")
    assert_prefix(back, originals)


@pytest.mark.parametrize(
    "data",
    [b"", b"\x89MCA", b"root:x:0:0:root:/root:/bin/bash\n" * 20, bytes(random.Random(1).randbytes(5000))],
    ids=["empty", "short", "text", "random"],
)
def test_not_an_mcap(data: bytes, tmp_path: Path) -> None:
    result = outcome(data, tmp_path / "x.mcap")
    assert isinstance(result, str) and "not an MCAP file" in result


def foreign_mcap(path: Path, library: str, clip: dict) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library=library)
        sid = w.register_schema("ClipInfo", "jsonschema", b"{}")
        cid = w.register_channel(n.CLIP, "json", sid)
        w.add_message(cid, log_time=0, publish_time=0, data=json.dumps(clip).encode())
        w.finish()
    return path


def test_foreign_mcap_is_named_foreign(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = foreign_mcap(tmp_path / "other.mcap", "rosbag2", {"clip_id": "x"})
    result = outcome(other.read_bytes(), other)
    assert isinstance(result, str) and "not an AcrossVAM archive" in result and "rosbag2" in result
    ours = foreign_mcap(tmp_path / "ours.mcap", "acrossvam", {"clip_id": "x"})
    result = outcome(ours.read_bytes(), ours)
    assert isinstance(result, str) and "'num_frames'" in result and "AcrossVAM" in result
    assert main(["replay", str(other), "--rrd", str(tmp_path / "o.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an AcrossVAM archive" in err[0]
    assert not (tmp_path / "o.rrd").exists()


def test_cli_replay_of_damaged_files(
    two_clips: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src, rrd = tmp_path / "s.mcap", tmp_path / "r.rrd"
    src.write_bytes(b"root:x:0:0:root:/root:/bin/bash\n")
    assert main(["replay", str(src), "--rrd", str(rrd)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an MCAP file" in err[0] and not rrd.exists()
    src.write_bytes(two_clips[:200])  # nothing but the header survives
    assert main(["replay", str(src), "--rrd", str(rrd)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no complete clip survived" in err[0] and not rrd.exists()
    src.write_bytes(two_clips[:-1])  # one byte short: every clip is there
    assert main(["replay", str(src), "--rrd", str(rrd)]) == 0
    out = capsys.readouterr()
    assert "replayed 2 clips" in out.out and "cut short" in out.err and rrd.is_file()
    assert main(["replay", str(src), "--rrd", str(rrd), "--strict", "--force"]) == 2
    assert "cut short" in capsys.readouterr().err
