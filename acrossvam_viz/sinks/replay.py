"""Read an AcrossVAM MCAP archive back into :class:`DiagnosticRecord` values, and replay it to Rerun.

The reader streams records front to back without the summary section (:mod:`.mcap_reader`, which
checks every chunk's CRC and the data-section and summary CRCs), so a file cut short by a crash (no
footer, half a chunk) still gives every clip whose messages were flushed, and a damaged one every
clip before the damage; a clip that is only partly there is dropped and counted. A file that is not
an MCAP, or an MCAP not written by AcrossVAM, is a :class:`~acrossvam_core.errors.DataError`.
Replay rebuilds the Rerun recording from the decoded records (error maps are derived, so they are
recomputed), bit-exact with what the live sink logged for a ``raw`` archive. A ``jpeg`` or ``h264``
archive (``foxglove.CompressedImage`` / ``CompressedVideo``, ``mono8`` float maps) is decoded (each
topic's H.264 stream in order) and re-logged in the same mode by default; its metrics are the archived
ones, computed on the lossless frames.
A prediction's ``persistence`` is the last context frame by definition, so it is not archived twice;
the aligned proposals are the raw ones permuted, so only the permutations are read back.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.records import Channel, Message, Metadata, Schema

from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.errors import DataError
from acrossvam_core.inference import Prediction
from acrossvam_viz import names as n
from acrossvam_viz.record import DiagnosticRecord, Rollout
from acrossvam_viz.sinks.images import H264Decoder, ImageMode, decode_jpeg, dequantize
from acrossvam_viz.sinks.mcap_reader import Scan, scan_records
from acrossvam_viz.sinks.rerun_sink import RerunSink, parts_dir

LIBRARY = "acrossvam"  # the MCAP header's library field of every archive McapSink writes
_PRED_FIELDS = {
    n.DELIVERED: "delivered",
    n.RAW: "raw",
    n.FIXED_ALPHA: "fixed_alpha",
    n.PROPOSAL: "proposal",
    n.ALPHA: "alpha",
    n.MASK: "mask",
}


@dataclass
class Archive:
    """What a (possibly truncated or damaged) archive holds: metadata records by name, messages per
    topic, how many complete ``clips`` were read and partial clips dropped, the walk's
    :class:`~.mcap_reader.Scan` (where the file was cut short or damaged), how its images are stored
    (``images``, from the image messages seen) and the H.264 decoder of each video topic."""

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    clips: int = 0
    partial_clips: int = 0
    scan: Scan = field(default_factory=Scan)
    images: ImageMode = "raw"
    videos: dict[str, H264Decoder] = field(default_factory=dict, repr=False)

    @property
    def truncated(self) -> bool:
        return self.scan.truncated is not None

    @property
    def problem(self) -> str | None:
        """One line: what cut the archive short or damaged it; None for a whole, clean file."""
        if self.scan.corrupt:
            return f"damaged: {self.scan.corrupt}"
        return f"cut short: {self.scan.truncated}" if self.scan.truncated else None


def decode_image(msg: RawImage, *, classes: bool = False) -> np.ndarray:
    """``rgb8`` → uint8 (H, W, 3); ``32FC1`` → float32 (H, W); ``mono8`` → float32 (H, W) (a [0, 1]
    map in 256 levels), or uint8 (H, W) as stored where ``classes`` (the segmentation's class ids)."""
    if msg.encoding == "rgb8":
        return np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3).copy()
    if msg.encoding == "mono8":
        ids = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width).copy()
        return ids if classes else dequantize(ids)
    if msg.encoding == "32FC1":
        return np.frombuffer(msg.data, "<f4").reshape(msg.height, msg.width).astype(np.float32)
    raise ValueError(f"unexpected RawImage encoding {msg.encoding!r}")


def iter_messages(
    path: str | Path, archive: Archive | None = None, recover: bool = True
) -> Iterator[tuple[str, str, Any]]:
    """(topic, schema name, decoded payload) in file order, up to a cut-off end or damage.

    JSON channels decode to dicts; ``foxglove.RawImage``, ``CompressedImage`` (JPEG) and
    ``CompressedVideo`` (H.264, decoded per topic in file order) to arrays; other protobuf payloads
    stay bytes.
    Without ``recover`` a cut-off or damaged file raises :class:`DataError` where it ends.
    """
    arc = archive if archive is not None else Archive()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for rec in scan_records(path, arc.scan):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Metadata):
            arc.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                arc.scan.corrupt = f"message {rec.sequence} names channel {rec.channel_id}, never defined"
                break
            schema = schemas[ch.schema_id].name if ch.schema_id in schemas else ""
            arc.counts[ch.topic] = arc.counts.get(ch.topic, 0) + 1
            yield ch.topic, schema, _decode(path, ch, schema, rec.data, arc)
    if arc.problem and not recover:
        raise DataError(f"{path}: {arc.problem}")


def _decode(path: str | Path, ch: Channel, schema: str, data: bytes, arc: Archive) -> Any:
    """A message's payload by its channel's encoding; one-line error if it does not decode."""
    try:
        if ch.message_encoding == "json":
            return json.loads(data)
        if schema == "foxglove.RawImage":
            return decode_image(RawImage.FromString(data), classes=ch.topic == n.GT_SEGMENTATION)
        if schema == "foxglove.CompressedImage":
            arc.images = "jpeg"
            return decode_jpeg(CompressedImage.FromString(data).data)
        if schema == "foxglove.CompressedVideo":
            arc.images = "h264"
            video = CompressedVideo.FromString(data)
            if video.format != "h264":
                raise ValueError(f"video format {video.format!r}, expected 'h264'")
            return arc.videos.setdefault(ch.topic, H264Decoder()).decode(video.data)
    except (ValueError, DecodeError) as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise DataError(
            f"{path}: a {ch.topic} message does not decode as {schema or 'JSON'} ({err})"
        ) from None
    return data


def _nan(v: float | None) -> float:
    return float("nan") if v is None else float(v)


class _ClipBuilder:
    """Collects one clip's messages; ``build()`` returns the record, or None if messages are missing."""

    def __init__(self, info: dict[str, Any]) -> None:
        self.info = info
        self.instr: dict[str, Any] | None = None
        self.images: dict[str, list[np.ndarray]] = {}
        self.geometry: dict[str, list[list[list[float]]]] = {}
        self.metrics: list[dict[str, Any]] = []
        self.proposals: list[dict[str, Any]] = []
        self.alignment: list[dict[str, Any]] = []
        self.identity: dict[str, Any] | None = None
        self.objects: dict[str, Any] | None = None  # names and colours of the clip's object particles

    def add(self, topic: str, payload: Any) -> None:
        if topic == n.INSTRUCTIONS:
            self.instr = payload
        elif topic == n.METRICS:
            self.metrics.append(payload)
        elif topic == n.overlay(n.PROPOSALS_RAW, n.GEOMETRY):
            self.proposals.append(payload)
        elif topic == n.ALIGNMENT:
            self.alignment.append(payload)
        elif topic == n.IDENTITY:
            self.identity = payload
        elif topic.endswith("/" + n.GEOMETRY):
            self.geometry.setdefault(topic.rsplit("/", 1)[0], []).append(payload["geometry"])
            if "objects" in payload and self.objects is None:
                self.objects = payload
        elif isinstance(payload, np.ndarray):
            self.images.setdefault(topic, []).append(payload)

    def _stack(self, topic: str, count: int) -> np.ndarray | None:
        imgs = self.images.get(topic, [])
        return np.stack(imgs) if len(imgs) == count else None

    def build(self) -> DiagnosticRecord | None:
        info, c = self.info, CONTEXT_FRAMES
        t = int(info["num_frames"])
        ctx, fut = self._stack(n.CONTEXT, c), self._stack(n.GT_IMAGE, t - c)
        pers = self._stack(n.PERSISTENCE_IMAGE, t - c)
        if self.instr is None or ctx is None or fut is None or pers is None or len(self.metrics) != t - c:
            return None
        frames = np.concatenate([ctx, fut])
        series: dict[str, dict[str, list[float]]] = {}
        for m in sorted(self.metrics, key=lambda d: d["step"]):
            for s, vals in m["series"].items():
                for name, v in vals.items():
                    series.setdefault(s, {}).setdefault(name, []).append(_nan(v))
        metrics = {s: {k: np.asarray(v, np.float64) for k, v in d.items()} for s, d in series.items()}
        gt_geom = self._geometry(n.GROUND_TRUTH, t)
        if info.get("has_masks", info["has_particles"]) and gt_geom is None:  # older archives: no has_masks
            return None
        rec = DiagnosticRecord(
            clip_id=info["clip_id"],
            robot=info["robot"],
            split=info["split"],
            protocol=info["protocol"],
            group=info["group"],
            instruction=self.instr["instruction"],
            shuffled_instruction=self.instr["shuffled_instruction"],
            fps=float(info["fps"]),
            frames=frames,
            gt_geometry=gt_geom,
            persistence=pers,
            persistence_metrics=metrics.pop(n.PERSISTENCE_SERIES, {}),
            baseline_metrics={b: metrics.pop(b) for b in n.BASELINE_SERIES if b in metrics},
            lpips_backbone=info["lpips_backbone"],
            notes=list(info["notes"]),
            particle_source=info.get("particle_source"),
            part_masks=self._stack(n.GT_SEGMENTATION, t),
        )
        if info.get("has_proposals") and not self._proposals(rec, t):
            return None
        for name in rec.baseline_metrics:
            geom = self._geometry(n.baseline(name), t)
            if geom is not None:
                rec.baselines[name] = geom
        for label, text in self.instr["rollouts"].items():
            arrays = {
                attr: self._stack(n.prediction(label, leaf), t - c) for leaf, attr in _PRED_FIELDS.items()
            }
            geom = self._geometry(f"{n.PREDICTION}/{label}", t)
            if geom is None or any(a is None for a in arrays.values()):
                return None
            warp = self._stack(n.prediction(label, n.WARP), t - c)  # None in archives made before it
            pred = Prediction(
                instruction=text,
                geometry=geom,
                persistence=frames[c - 1].copy(),
                warp=warp,
                **arrays,  # type: ignore[arg-type]
            )
            rec.rollouts[label] = Rollout(label, pred, metrics.get(label, {}))
        self._objects(rec, t)
        return rec

    def _objects(self, rec: DiagnosticRecord, t: int) -> None:
        """The object particles where the archive has them (ground truth and each rollout's)."""
        gt = self._geometry(n.GT_OBJECTS, t)
        if gt is None or self.objects is None:
            return
        rec.object_names = list(self.objects["objects"])
        rec.object_colors = np.asarray(self.objects.get("colors", []), np.uint8).reshape(-1, 3)
        rec.gt_objects = gt
        for label, ro in rec.rollouts.items():
            geom = self._geometry(n.prediction_objects(label), t)
            if geom is not None:
                ro.prediction = dataclasses.replace(ro.prediction, objects=geom)

    def _proposals(self, rec: DiagnosticRecord, t: int) -> bool:
        """Fill the proposal diagnostics of ``rec``; False if any frame of them is missing."""
        tracks = self._geometry(n.TRACKS, t)
        raw = sorted(self.proposals, key=lambda d: d["frame"])
        align = sorted(self.alignment, key=lambda d: d["frame"])
        if tracks is None or len(raw) != t or len(align) != t:
            return False
        rec.proposal_geometry = np.asarray([d["geometry"] for d in raw], np.float32)
        rec.proposal_labels = np.asarray([d["labels"] for d in raw], np.float32)
        rec.track_perms = np.asarray([d["perm"] for d in align], np.int64)
        rec.track_parts = np.asarray(align[0]["part_tracks"], np.int64)
        rec.observed_geometry = tracks
        rec.track_confidence = np.asarray([d["confidence"] for d in align], np.float32)
        if align[0]["matched"] is None:
            return True
        if self.identity is None:
            return False
        rec.identity_matched = np.asarray([d["matched"] for d in align], np.int64)
        rec.identity_switches = int(self.identity["switches"])
        rec.identity_label_accuracy = float(self.identity["label_accuracy"])
        rec.identity_mean_iou = float(self.identity["mean_iou"])
        return True

    def _geometry(self, owner: str, t: int) -> np.ndarray | None:
        rows = self.geometry.get(owner, [])
        return np.asarray(rows, np.float32) if len(rows) == t else None


def read_records(
    path: str | Path, archive: Archive | None = None, recover: bool = True
) -> Iterator[DiagnosticRecord]:
    """Every complete clip of an AcrossVAM archive, in order (see :class:`Archive` for what was left
    out); :class:`DataError` for a file that is not one."""
    arc = archive if archive is not None else Archive()
    current: _ClipBuilder | None = None
    for topic, _schema, payload in iter_messages(path, arc, recover=recover):
        _check_writer(path, arc)
        if topic == n.CLIP:
            if current is not None:
                yield from _finish(path, current, arc)
            current = _ClipBuilder(payload)
        elif current is not None and topic != n.EVENTS:
            current.add(topic, payload)
    _check_writer(path, arc)
    if current is not None:
        yield from _finish(path, current, arc)


def _check_writer(path: str | Path, arc: Archive) -> None:
    """A foreign MCAP (another library wrote its header) is named as such, not half-read."""
    lib = arc.scan.library
    if lib is not None and lib != LIBRARY:
        raise DataError(
            f"{path}: not an AcrossVAM archive (an MCAP file written by {lib or 'an unnamed library'!r})"
        )


def _finish(path: str | Path, builder: _ClipBuilder, arc: Archive) -> Iterator[DiagnosticRecord]:
    try:
        rec = builder.build()
    except KeyError as err:
        raise DataError(
            f"{path}: a {n.CLIP} header has no {err} field (not written by this version of AcrossVAM)"
        ) from None
    except (TypeError, ValueError, AttributeError) as err:
        raise DataError(
            f"{path}: a clip's messages are malformed (not written by AcrossVAM?): {err}"
        ) from None
    if rec is None:
        arc.partial_clips += 1
    else:
        arc.clips += 1
        yield rec


def replay(
    mcap_path: str | Path,
    rrd_path: str | Path | None,
    *,
    recover: bool = True,
    images: ImageMode | None = None,
    live: dict[str, Any] | None = None,
) -> Archive:
    """Rebuild the Rerun recording (one recording per clip, same blueprint) from an MCAP archive, its
    images stored as ``images`` says (by default as in the archive: ``raw``, ``jpeg`` or ``h264``).

    ``rrd_path`` is written only if at least one complete clip is recovered (else :class:`DataError`),
    and only whole: a failure part-way leaves it as it was. ``live`` streams it as well, or instead
    (:class:`RerunSink` keywords: ``stdout``, ``connect``, ``serve_port``, ...).
    """
    arc = Archive()
    records = read_records(mcap_path, arc, recover=recover)
    first = next(records, None)
    if first is None:
        why = arc.problem or "it holds no clips"
        raise DataError(f"{mcap_path}: no complete clip survived ({why}); nothing written")
    meta = arc.metadata.get(n.SESSION_METADATA, {})
    sink = RerunSink(
        rrd_path,
        provenance=meta | {"replayed_from": str(mcap_path)},
        session_id=meta.get("session_id"),
        labels=list(first.rollouts) or ["correct", "shuffled"],
        images=images or arc.images,
        **(live or {}),
    )
    try:
        with sink:
            sink.write(first)
            for rec in records:
                sink.write(rec)
    finally:
        if rrd_path is not None:  # a replay's parts are never leftovers
            shutil.rmtree(parts_dir(Path(rrd_path)), ignore_errors=True)
    return arc
