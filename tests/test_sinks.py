"""Rerun and MCAP sinks: entity paths, lossless images, per-topic message counts, the file checkers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
from synthetic_records import synthetic_record

from acrossvam_viz import names as n
from acrossvam_viz.record import build_record
from acrossvam_viz.sinks import MultiSink, Sink, SinkEvent
from acrossvam_viz.sinks import rerun_columns as cols
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.rerun_sink import RerunSink, merge_rrd, parts_dir, read_rrd, rerun_cli, verify_rrd
from tests.conftest import mcap_counts

OVERLAY_LEAVES = (n.BOXES, n.POINTS, n.TRAJECTORIES)
PER_ROLLOUT = (
    n.DELIVERED,
    n.RAW,
    n.FIXED_ALPHA,
    n.PROPOSAL,
    n.ALPHA,
    n.MASK,
    n.WARP,
    n.ERROR,
    n.BOXES,
    n.POINTS,
    n.TRAJECTORIES,
)


def buffer_frames(chunks: list, shape: tuple[int, ...], dtype: str = "u1") -> tuple[np.ndarray, np.ndarray]:
    """(frame indices, stacked arrays) from an image entity's temporal chunks."""
    batch = next(c for c in chunks if not c.is_static).to_record_batch()
    raw = batch.column(next(k for k in batch.schema.names if k.endswith(":buffer"))).flatten().flatten()
    frames = batch.column(n.FRAME).to_numpy()
    return frames, raw.to_numpy().view(dtype).reshape(len(frames), *shape)


@pytest.fixture(scope="module")
def records() -> list:
    return [
        synthetic_record(0),
        synthetic_record(1, probes={"probe_1": "lift the arm"}),
        synthetic_record(2, masks=False),
    ]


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
        assert (particles <= paths) == rec.has_masks
        for name in rec.baselines:  # the trajectory baselines beside the model: particles and error
            assert (
                n.overlay(n.baseline(name), n.BOXES) in paths and n.metric("trajectory_error", name) in paths
            )
        assert not any(p.startswith(n.PREDICTION) for p in paths) or rec.has_particles
        assert not any(p.startswith((n.PROPOSALS_RAW, n.PROPOSALS_ALIGNED, n.TRACKS)) for p in paths)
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
    clips, masked = len(records), sum(r.has_masks for r in records)
    assert counts[n.CLIP] == counts[n.INSTRUCTIONS] == clips
    assert counts[n.CONTEXT] == 4 * clips and counts[n.GT_IMAGE] == counts[n.PERSISTENCE_IMAGE] == 5 * clips
    assert counts[n.METRICS] == 5 * clips
    gt_particles = n.overlay(n.GROUND_TRUTH, n.PARTICLES)
    assert counts[gt_particles] == counts[n.overlay(n.GROUND_TRUTH, n.GEOMETRY)] == 9 * masked
    assert counts[n.prediction("correct", n.DELIVERED)] == 5 * masked
    assert counts[n.prediction("probe_1", n.MASK)] == 5 and counts[n.prediction("probe_1", n.PARTICLES)] == 9
    assert counts[n.LOG] == 2  # the mask-free clip: "no particles" and its note
    assert counts[n.EVENTS] == 1
    doctor = subprocess.run(
        [str(Path(sys.executable).parent / "pymcap-cli"), "doctor", str(path), "--format", "jsonl"],
        capture_output=True,
        text=True,
        check=False,
    )
    summary = json.loads(doctor.stdout.strip().splitlines()[-1])
    assert doctor.returncode == 0 and summary["type"] == "summary", doctor.stdout[-2000:]
    assert summary["errors"] == summary["warnings"] == 0 and summary["complete"], summary
    check = subprocess.run(
        [str(rerun_cli()), "mcap", "check", str(path)], capture_output=True, text=True, check=False
    )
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


def test_real_mask_free_droid_clip_with_masks_only(droid_dataset: Path, tmp_path: Path) -> None:
    from acrossvam_core.data.dataset import open_dataset

    clip = open_dataset(droid_dataset)[0]
    # --particles masks on a clip without masks: frames, persistence and the instruction only (no model use)
    rec = build_record(None, clip, shuffled_instruction=None, particles="masks")  # type: ignore[arg-type]
    assert rec.particle_source is None and not rec.has_particles and not rec.has_proposals
    assert any("--particles masks" in note for note in rec.notes)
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


def test_proposal_diagnostics_entities_and_topics(tmp_path: Path) -> None:
    """The mask-free path's record (synthetic proposals, tracked by the real tracker): raw and aligned
    proposals, named tracks, confidence per part and, with masks, identity switches in both sinks."""
    with_masks, droid_like = (
        synthetic_record(0, proposals=True),
        synthetic_record(1, masks=False, proposals=True),
    )
    assert isinstance(with_masks.identity_switches, int) and droid_like.identity_switches is None
    assert np.isnan(droid_like.rollouts["correct"].metrics["trajectory_error"]).all()
    with RerunSink(tmp_path / "p.rrd", session_id="p") as r, McapSink(tmp_path / "p.mcap") as m:
        for rec in (with_masks, droid_like):
            r.write(rec)
            m.write(rec)
    content = read_rrd(tmp_path / "p.rrd")
    for rid, rec in zip(("p-00000", "p-00001"), (with_masks, droid_like), strict=True):
        paths = set(content[rid])
        assert {n.overlay(n.PROPOSALS_RAW, leaf) for leaf in (n.BOXES, n.POINTS)} <= paths
        assert {n.overlay(n.PROPOSALS_ALIGNED, leaf) for leaf in OVERLAY_LEAVES} <= paths
        assert {n.overlay(n.TRACKS, leaf) for leaf in OVERLAY_LEAVES} <= paths
        assert {n.track_confidence(part) for part in ("robot", "arm", "gripper")} <= paths
        assert (n.IDENTITY_SWITCHES in paths) == rec.has_masks
        assert n.prediction("correct", n.DELIVERED) in paths
    chunk = next(c for c in content["p-00000"][n.overlay(n.PROPOSALS_RAW, n.BOXES)] if not c.is_static)
    colors = chunk.to_record_batch().column("Boxes2D:colors").to_pylist()
    assert len(colors) == 9 and len(colors[0]) == with_masks.proposal_geometry.shape[1]
    doc = (
        content["p-00001"][n.INSTRUCTIONS][0].to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    )
    assert "mask-free proposals" in doc and "No particles" not in doc
    counts = mcap_counts(tmp_path / "p.mcap")
    for topic in (
        n.overlay(n.PROPOSALS_RAW, n.PARTICLES),
        n.overlay(n.PROPOSALS_RAW, n.GEOMETRY),
        n.overlay(n.PROPOSALS_ALIGNED, n.PARTICLES),
        n.overlay(n.TRACKS, n.PARTICLES),
        n.overlay(n.TRACKS, n.GEOMETRY),
        n.ALIGNMENT,
    ):
        assert counts[topic] == 2 * 9, topic
    assert counts[n.IDENTITY] == 1  # only the clip with masks has identity scores
    assert counts[n.overlay(n.GROUND_TRUTH, n.GEOMETRY)] == 9


# Image modes ----------------------------------------------------------------------------------------
ENCODED = {
    "jpeg": ("EncodedImage:media_type", "EncodedImage:blob"),
    "h264": ("VideoStream:codec", "VideoStream:sample"),
}


def _column(chunks: list, name: str, static: bool) -> list:
    """The values of one component column across an entity's static or temporal chunks."""
    out: list = []
    for c in chunks:
        batch = c.to_record_batch()
        if c.is_static == static and name in batch.schema.names:
            out += [row[0] if isinstance(row, list) else row for row in batch.column(name).to_pylist()]
    return out


@pytest.mark.parametrize("mode", ["jpeg", "h264"])
def test_rerun_encoded_images(mode: str, records: list, tmp_path: Path) -> None:
    from acrossvam_viz.sinks.images import decode_h264, decode_jpeg, dequantize

    path = tmp_path / "s.rrd"
    with RerunSink(path, session_id="t", images=mode) as s:
        s.write(records[0])
    assert verify_rrd(path)[0]
    content = read_rrd(path)["t-00000"]
    rec, (static_col, data_col) = records[0], ENCODED[mode]
    pred = rec.rollouts["correct"].prediction
    for entity, frames in ((n.CONTEXT, rec.context), (n.prediction("correct", n.DELIVERED), pred.delivered)):
        chunks = content[entity]
        kind = _column(chunks, static_col, static=True)
        assert kind == (["image/jpeg"] if mode == "jpeg" else [rr.VideoCodec.H264.value])  # fourcc "avc1"
        blobs = [bytes(b) for b in _column(chunks, data_col, static=False)]
        assert len(blobs) == len(frames)
        decoded = np.stack([decode_jpeg(b) for b in blobs]) if mode == "jpeg" else decode_h264(blobs)
        assert decoded.shape == frames.shape
        assert np.abs(decoded.astype(np.int16) - frames).mean() < 8
        if mode == "h264":
            assert _column(chunks, "VideoStream:is_keyframe", static=False) == [True] + [False] * (
                len(frames) - 1
            )
    frames, mask = buffer_frames(content[n.prediction("correct", n.MASK)], (128, 128), "u1")
    assert frames.tolist() == [4, 5, 6, 7, 8]
    np.testing.assert_allclose(dequantize(mask), pred.mask, atol=0.5 / 255 + 1e-6)


def _mcap_messages(path: Path, topic: str) -> list[tuple[str, bytes]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(s.name, m.data) for s, _c, m in make_reader(f).iter_messages(topics=[topic])]


@pytest.mark.parametrize("mode", ["raw", "jpeg", "h264"])
def test_mcap_image_schemas_and_decoding(mode: str, records: list, tmp_path: Path) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    from acrossvam_viz.sinks.images import decode_h264, decode_jpeg

    path = tmp_path / "s.mcap"
    with McapSink(path, start_ns=0, images=mode) as sink:
        sink.write(records[0])
    rec = records[0]
    msgs = _mcap_messages(path, n.GT_IMAGE)
    schema = {
        "raw": "foxglove.RawImage",
        "jpeg": "foxglove.CompressedImage",
        "h264": "foxglove.CompressedVideo",
    }
    assert {s for s, _ in msgs} == {schema[mode]} and len(msgs) == len(rec.future)
    if mode == "raw":
        frames = np.stack([np.frombuffer(RawImage.FromString(d).data, np.uint8) for _, d in msgs])
        np.testing.assert_array_equal(frames.reshape(rec.future.shape), rec.future)
    elif mode == "jpeg":
        imgs = [CompressedImage.FromString(d) for _, d in msgs]
        assert {m.format for m in imgs} == {"jpeg"}
        assert np.abs(decode_jpeg(imgs[0].data).astype(np.int16) - rec.future[0]).mean() < 8
    else:
        videos = [CompressedVideo.FromString(d) for _, d in msgs]
        assert {m.format for m in videos} == {"h264"}
        assert videos[0].data.startswith(b"\x00\x00\x00\x01")  # Annex B, SPS first (keyframe)
        decoded = decode_h264(v.data for v in videos)
        assert decoded.shape == rec.future.shape
        assert np.abs(decoded.astype(np.int16) - rec.future).mean() < 8
    masks = _mcap_messages(path, n.prediction("correct", n.MASK))
    encoding = {RawImage.FromString(d).encoding for _, d in masks}
    assert encoding == ({"32FC1"} if mode == "raw" else {"mono8"})


def test_image_mode_is_checked(tmp_path: Path) -> None:
    from acrossvam_viz.sessions import SessionError, SessionSpec

    assert (
        SessionSpec(name="s", data=tmp_path, checkpoint=tmp_path, images="h264").config()["images"] == "h264"
    )
    with pytest.raises(SessionError, match="images must be one of raw, jpeg, h264"):
        SessionSpec(name="s", data=tmp_path, checkpoint=tmp_path, images="png")
    with pytest.raises(ValueError, match="images must be one of"):
        McapSink(tmp_path / "x.mcap", images="png")  # type: ignore[arg-type]


def _cells(path: Path) -> dict[tuple[str, str, str, str], Any]:
    """Every cell of an .rrd: (recording id, entity path, row id, column) → that cell (a 1-row arrow
    slice), over all recordings' chunks whatever their chunking; blueprints: (blueprint, column, ...)."""
    reader = rr.chunk.RrdReader(str(path))
    out: dict[tuple[str, str, str, str], Any] = {}
    for store in reader.recordings() + reader.blueprints():
        key = store.recording_id if store.kind == "recording" else "blueprint"
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            row_ids = [str(r) for r in batch.column("rerun.controls.RowId").to_pylist()]
            for name, col in zip(batch.schema.names[1:], batch.columns[1:], strict=True):
                for i, row in enumerate(row_ids):
                    out[(key, chunk.entity_path, row, name)] = col.slice(i, 1)
    return out


@pytest.mark.parametrize("mode", ["raw", "h264"])
def test_joined_rrd_equals_the_full_merge(mode: str, records: list, tmp_path: Path) -> None:
    """``rerun rrd route`` (the sink's join) gives the same cells as ``rerun rrd merge`` of the same parts:
    every recording, entity, row id (hence timeline stamps, the row's frame/time columns) and component
    value, the blueprint included; with proposals, without particles and with probes."""
    rec = [*records, synthetic_record(3, proposals=True)]
    sink = RerunSink(tmp_path / "a.rrd", session_id="j", images=mode, keep_parts=True)  # type: ignore[arg-type]
    for r in rec:
        sink.write(r)
    sink.close()
    merge_rrd(sorted(parts_dir(tmp_path / "a.rrd").glob("*.rrd")), tmp_path / "m.rrd")
    joined, merged = _cells(tmp_path / "a.rrd"), _cells(tmp_path / "m.rrd")
    assert sorted({k[0] for k in joined}) == ["blueprint", "j-00000", "j-00001", "j-00002", "j-00003"]
    assert joined.keys() == merged.keys()
    assert all(joined[k].equals(merged[k]) for k in joined)


def _by_descriptor(columns: Any) -> dict[str, Any]:
    """Component columns as sent: descriptor → the partitioned arrow array (one list per row)."""
    return {str(c.component_descriptor()): c.as_arrow_array() for c in columns}


@pytest.mark.parametrize("colour", ["class_ids", "colors"])
def test_fast_columns_equal_the_archetype_columns(colour: str) -> None:
    """:mod:`rerun_columns` sends what the archetypes' own ``columns()`` give: the same descriptors,
    arrow types, values and rows, for the overlays (boxes, points, growing trajectories, coloured by
    class or by colour), scalars and image buffers."""
    rng = np.random.default_rng(0)
    t, k = 4, 3
    xy = rng.uniform(0, 128, (t, k, 2)).astype(np.float32)
    centers, half = xy.reshape(t * k, 2), rng.uniform(1, 9, (t * k, 2)).astype(np.float32)
    labels = [f"part {i} q={i / 7:.2f}" for i in range(t * k)]
    paint = {"class_ids": np.tile(np.arange(1, k + 1), t)} if colour == "class_ids" else {}
    paint |= {"colors": rng.integers(0, 256, (t * k, 3), dtype=np.uint8)} if colour == "colors" else {}
    inst, offsets, hidden = cols.Instances.of(labels, **paint), cols.row_offsets(t, k), [False] * (t * k)
    strips = [xy[: i + 1, j] for i in range(t) for j in range(k)]
    pairs = [
        (
            cols.boxes_columns(centers, half, inst, offsets),
            rr.Boxes2D.columns(centers=centers, half_sizes=half, labels=labels, show_labels=hidden, **paint),
        ),
        (
            cols.points_columns(centers, 1.5, inst, offsets),
            rr.Points2D.columns(
                positions=centers,
                labels=labels,
                radii=np.full(t * k, 1.5, np.float32),
                show_labels=hidden,
                **paint,
            ),
        ),
        (cols.strips_columns(xy, inst, offsets), rr.LineStrips2D.columns(strips=strips, **paint)),
    ]
    for fast, ref in pairs:
        fast_cols, ref_cols = _by_descriptor(fast), _by_descriptor(ref.partition([k] * t))
        assert fast_cols.keys() == ref_cols.keys()
        assert all(fast_cols[d].equals(ref_cols[d]) for d in ref_cols), [
            d for d in ref_cols if not fast_cols[d].equals(ref_cols[d])
        ]
    values = np.array([1.5, np.pi, -2.0])
    assert _by_descriptor([cols.scalars_column(values)]) == _by_descriptor(rr.Scalars.columns(scalars=values))
    frames = rng.integers(0, 256, (3, 8 * 8 * 3), dtype=np.uint8)
    fast_buf = _by_descriptor(cols.buffer_column(rr.Image.descriptor_buffer(), frames))
    assert fast_buf.keys() == (ref_buf := _by_descriptor(rr.Image.columns(buffer=frames))).keys()
    assert all(fast_buf[d].equals(ref_buf[d]) for d in ref_buf)
