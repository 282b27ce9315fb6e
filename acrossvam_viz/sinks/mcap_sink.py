"""MCAP sink: a Foxglove-readable archive of the same records, which replay turns back into records.

Images follow the ``images`` mode (:mod:`.images`): ``raw`` stores ``foxglove.RawImage`` (``rgb8`` for
uint8 RGB, ``32FC1`` for α_t and m_t: lossless); ``jpeg`` stores ``foxglove.CompressedImage`` (format
``jpeg``); ``h264`` stores ``foxglove.CompressedVideo`` (format ``h264``, Annex B, one message per frame,
each topic's stream of a clip starting with a keyframe). In both encoded modes α_t and m_t are
``RawImage`` ``mono8`` (0..255 for [0, 1]).
``/camera/image`` carries each clip's T frames on one topic (context, then the ground-truth future:
one continuous camera for Foxglove's Image panel, in the same image mode, with the ground-truth particle
annotations at the same timestamps and ``frame_id``), beside the per-role topics replay reads; the
ground-truth part masks are ``/ground_truth/segmentation``, ``mono8`` class ids (0 background, 1 robot,
2 arm, 3 gripper: the ``acrossvam.segmentation_classes`` metadata record) at all T frames.
particles are ``foxglove.ImageAnnotations`` for display plus exact JSON geometry; metrics, clip headers,
instructions and events are JSON-schema channels; notes are ``foxglove.Log``. Chunks are zstd.
Topic strings equal the Rerun entity paths (see :mod:`acrossvam_viz.names`).

A clip on the mask-free path adds, per frame, the raw proposals (``/proposals/raw``: annotations by
proposal index and JSON geometry and label probabilities), the same proposals after alignment
(``/proposals/aligned/particles``, by track), the named tracks (``/tracks``: annotations and JSON
geometry) and ``/tracks/alignment`` (permutation, named tracks, confidence, matched truth part and
identity switches so far); ``/tracks/identity`` once per clip where the clip has masks.

Each clip gets its own stretch of the message clock: frame ``f`` of a clip starting at ``start_ns``
is logged at ``start_ns + round(f / fps · 1e9)``; clips follow one another with a one-second gap, from
the session's start time, and messages are written in log-time order. ``flush()`` closes the open
chunk at least once per ``flush_interval`` seconds, so a SIGKILL loses at most the unflushed tail.

The archive is built as ``PATH.partial`` and renamed onto ``PATH`` by ``close()``; ``abort()`` (an
exception in the ``with`` block) finishes the partial file and leaves it there, and a SIGKILL leaves it
cut short: either way the earlier ``PATH`` is untouched and the complete clips of the partial file can
be read back (:func:`~acrossvam_viz.sinks.replay.read_records`). Chunk, data-section and summary CRCs
are all written, so replay can tell a damaged archive from a good one.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from foxglove_schemas_protobuf.CircleAnnotation_pb2 import CircleAnnotation
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from acrossvam_core.data.format import CONTEXT_FRAMES, PART_NAMES
from acrossvam_core.inference import Prediction
from acrossvam_viz import names as n
from acrossvam_viz.record import (
    LABEL_NAMES,
    DiagnosticRecord,
    proposal_caption,
    switches_so_far,
    track_caption,
)
from acrossvam_viz.sinks.base import AtomicOutput, SinkBase, SinkEvent, partial_path
from acrossvam_viz.sinks.images import ImageMode, check_mode, encode_h264, encode_jpeg, quantize

CLIP_GAP_NS = 1_000_000_000
FRAME_ID = "camera"
_OBJ = {"type": "object"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_AT_FRAME = {"clip_id": {"type": "string"}, "frame": {"type": "integer"}}  # every per-frame message


def _rows(description: str) -> dict[str, Any]:
    """A JSON-schema array of number rows (a matrix such as (K, 6) geometry)."""
    return {
        "type": "array",
        "description": description,
        "items": {"type": "array", "items": {"type": "number"}},
    }


def _vector(description: str, item: str, *, nullable: bool = False) -> dict[str, Any]:
    """A JSON-schema array of ``item`` values (``null`` too where ``nullable``)."""
    kind: Any = ["array", "null"] if nullable else "array"
    return {"type": kind, "description": description, "items": {"type": item}}


JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "ClipInfo": {
        "properties": {
            "clip_id": {"type": "string"},
            "index": {"type": "integer"},
            "robot": {"type": "string"},
            "split": {"type": "string"},
            "protocol": {"type": "string"},
            "group": {"type": ["string", "null"]},
            "fps": {"type": "number"},
            "num_frames": {"type": "integer"},
            "start_ns": {"type": "integer"},
            "has_particles": {"type": "boolean"},
            "has_masks": {"type": "boolean"},
            "particle_source": {"type": ["string", "null"], "description": "masks, proposals or null"},
            "has_proposals": {"type": "boolean"},
            "lpips_backbone": {"type": ["string", "null"]},
            "notes": {"type": "array", "items": {"type": "string"}},
        }
    },
    "Instructions": {
        "properties": {
            "clip_id": {"type": "string"},
            "instruction": {"type": "string"},
            "shuffled_instruction": {"type": ["string", "null"]},
            "rollouts": {"type": "object", "additionalProperties": {"type": "string"}},
        }
    },
    "Particles": {
        "properties": {
            **_AT_FRAME,
            "parts": {"type": "array"},
            "geometry": _rows("(K, 6) rows [px, py, sx, sy, d, q], image fractions"),
        }
    },
    "ObjectParticles": {
        "properties": {
            **_AT_FRAME,
            "objects": {"type": "array", "items": {"type": "string"}},
            "colors": _rows("(N, 3) uint8 RGB of each object (its mean context colour)"),
            "geometry": _rows("(N, 6) rows [px, py, sx, sy, d, q] of the objects, image fractions"),
        }
    },
    "Proposals": {
        "properties": {
            **_AT_FRAME,
            "geometry": _rows("(P, 6) rows [px, py, sx, sy, d, q] of the raw (unaligned) proposals"),
            "label_names": {"type": "array", "items": {"type": "string"}},
            "labels": _rows("(P, K + 1) label probabilities, columns in label_names order"),
        }
    },
    "TrackAlignment": {
        "properties": {
            **_AT_FRAME,
            "perm": _vector("(P,) the raw proposal index of track i at this frame", "integer"),
            "parts": {"type": "array", "items": {"type": "string"}},
            "part_tracks": _vector("(K,) the track named robot, arm, gripper", "integer"),
            "confidence": _vector("(K,) each named track's probability of its part", "number"),
            "matched": _vector(
                "(K,) the true part matched to each named track, -1 none; null without masks",
                "integer",
                nullable=True,
            ),
            "identity_switches": {"type": ["integer", "null"], "description": "switches up to this frame"},
        }
    },
    "Identity": {
        "properties": {
            "clip_id": {"type": "string"},
            "switches": {"type": "integer"},
            "label_accuracy": {"type": "number"},
            "mean_iou": {"type": "number"},
        }
    },
    "Metrics": {
        "properties": {
            **_AT_FRAME,
            "step": {"type": "integer"},
            "series": {
                "type": "object",
                "description": "series -> metric -> value (null = not applicable)",
                "additionalProperties": {"type": "object", "additionalProperties": _NUM_OR_NULL},
            },
        }
    },
    "Event": {
        "properties": {
            "kind": {"type": "string"},
            "message": {"type": "string"},
            "clip_id": {"type": ["string", "null"]},
            "data": _OBJ,
        }
    },
}
JSON_TOPICS = {n.CLIP: "ClipInfo", n.INSTRUCTIONS: "Instructions", n.METRICS: "Metrics", n.EVENTS: "Event"}


def num(x: float) -> float | None:
    """JSON has no NaN: not-applicable values are written as null."""
    return float(x) if math.isfinite(x) else None


def _stamp(ns: int) -> Timestamp:
    t = Timestamp()
    t.FromNanoseconds(ns)
    return t


def _color(rgb: tuple[int, int, int], a: float = 1.0) -> Color:
    return Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=a)


def raw_image(img: np.ndarray, ns: int) -> RawImage:
    """uint8 (H, W, 3) → ``rgb8``; uint8 (H, W) → ``mono8`` (class ids); float32 (H, W) → ``32FC1``
    (little-endian); bytes as they are."""
    h, w = img.shape[:2]
    if img.dtype == np.uint8 and img.ndim == 3:
        enc, step = "rgb8", w * 3
    elif img.dtype == np.uint8 and img.ndim == 2:
        enc, step = "mono8", w
    elif img.dtype == np.float32 and img.ndim == 2:
        enc, step, img = "32FC1", w * 4, img.astype("<f4", copy=False)
    else:
        raise ValueError(f"no RawImage encoding for {img.dtype} {img.shape}")
    return RawImage(
        timestamp=_stamp(ns),
        frame_id=FRAME_ID,
        width=w,
        height=h,
        encoding=enc,
        step=step,
        data=np.ascontiguousarray(img).tobytes(),
    )


def prediction_images(p: Prediction) -> list[tuple[str, np.ndarray]]:
    """A prediction's archived image leaves and their (F, ...) arrays, in message order."""
    leaves = [
        (n.DELIVERED, p.delivered),
        (n.RAW, p.raw),
        (n.FIXED_ALPHA, p.fixed_alpha),
        (n.PROPOSAL, p.proposal),
        (n.ALPHA, p.alpha),
        (n.MASK, p.mask),
    ]
    return leaves if p.warp is None else [*leaves, (n.WARP, p.warp)]


def image_annotations(
    geom: np.ndarray,
    size: tuple[int, int],
    ns: int,
    *,
    colors: Sequence[tuple[int, int, int]] | None = None,
    texts: Sequence[str] | None = None,
) -> ImageAnnotations:
    """(N, 6) geometry → box outlines, centre circles and labels in pixel coordinates; by default
    rows are the parts (part colours and names), else ``colors`` and ``texts`` give one per row."""
    w, h = size
    ann = ImageAnnotations()
    for k, row in enumerate(geom):
        cx, cy, hx, hy = row[0] * w, row[1] * h, row[2] * w / 2, row[3] * h / 2
        col = _color(colors[k] if colors is not None else n.PART_COLORS[k % len(n.PART_COLORS)])
        corners = [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)]
        ann.points.append(
            PointsAnnotation(
                timestamp=_stamp(ns),
                type=PointsAnnotation.LINE_LOOP,
                thickness=1,
                points=[Point2(x=x, y=y) for x, y in corners],
                outline_color=col,
            )
        )
        ann.circles.append(
            CircleAnnotation(
                timestamp=_stamp(ns),
                position=Point2(x=cx, y=cy),
                diameter=3,
                thickness=1,
                fill_color=col,
                outline_color=col,
            )
        )
        ann.texts.append(
            TextAnnotation(
                timestamp=_stamp(ns),
                position=Point2(x=cx - hx, y=cy - hy),
                text=texts[k] if texts is not None else PART_NAMES[k],
                font_size=9,
                text_color=col,
                background_color=_color((0, 0, 0), 0.5),
            )
        )
    return ann


def _object_owners(r: DiagnosticRecord) -> list[tuple[str, np.ndarray]]:
    """(owner, (T, N, 6)) of the record's object particles: ground truth, then each rollout's."""
    if r.gt_objects is None or not r.object_names:
        return []
    owners = [(n.GT_OBJECTS, r.gt_objects)]
    for lab, ro in r.rollouts.items():
        if ro.prediction.objects is not None:
            owners.append((n.prediction_objects(lab), ro.prediction.objects))
    return owners


def clip_end_clock(start_ns: int, num_frames: int, fps: float) -> int:
    """Where the next clip starts on the message clock after a clip of ``num_frames`` at ``fps``
    that started at ``start_ns`` (its last frame, then :data:`CLIP_GAP_NS`)."""
    return start_ns + round((num_frames - 1) * 1e9 / fps) + CLIP_GAP_NS


class McapSink(SinkBase):
    """Write records to one MCAP file; ``provenance`` becomes the ``acrossvam.session`` metadata record;
    ``images`` is how images are stored (``raw``, ``jpeg`` or ``h264``).

    Sharded logging (``log --ray``): a shard's sink starts at its first clip's place on the session
    clock (``start_ns``, :func:`clip_end_clock`) and index (``first_index``), and the session's sink
    copies each shard's messages in clip order with :meth:`merge_shard`, so the merged archive holds
    the messages a single process writes."""

    def __init__(
        self,
        path: str | Path,
        *,
        provenance: Mapping[str, str] | None = None,
        start_ns: int | None = None,
        flush_interval: float = 1.0,
        chunk_size: int = 1 << 20,
        images: ImageMode = "raw",
        first_index: int = 0,
    ) -> None:
        super().__init__(flush_interval=flush_interval)
        self.path = Path(path)
        self.images = check_mode(images)
        self._video: dict[str, list[bytes]] = {}
        self._out = AtomicOutput(self.path, partial_path(self.path))
        self._file: IO[bytes] = open(self._out.tmp, "wb")  # noqa: SIM115 (closed in close())
        self._w = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            use_summary_offsets=False,  # summary offsets make pymcap-cli doctor complain
            enable_data_crcs=True,
        )
        self._w.start(profile="", library="acrossvam")
        self.provenance = {k: str(v) for k, v in (provenance or {}).items()}
        self._w.add_metadata(n.SESSION_METADATA, self.provenance)
        classes = {str(k): v for k, v in n.SEGMENTATION_CLASSES.items()}
        self._w.add_metadata(n.SEGMENTATION_METADATA, classes)
        self._clock = time.time_ns() if start_ns is None else start_ns
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.count = first_index
        self._w.flush()

    # Channels ----------------------------------------------------------------------------------
    def _channel(self, topic: str, schema: str, data: bytes | None, encoding: str) -> int:
        if topic not in self._channels:
            if schema not in self._schemas:
                self._schemas[schema] = self._w.register_schema(schema, "jsonschema", data or b"")
            self._channels[topic] = self._w.register_channel(topic, encoding, self._schemas[schema])
        return self._channels[topic]

    def _pb(self, topic: str, msg: Message, ns: int) -> None:
        name = msg.DESCRIPTOR.full_name
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = register_schema(self._w, type(msg))
            self._channels[topic] = self._w.register_channel(topic, "protobuf", self._schemas[name])
        self._add(self._channels[topic], topic, msg.SerializeToString(), ns)

    def _json(self, topic: str, schema: str, obj: dict[str, Any], ns: int) -> None:
        title = n.JSON_SCHEMA_PREFIX + schema
        body = json.dumps({"title": title, "type": "object", **JSON_SCHEMAS[schema]}).encode()
        cid = self._channel(topic, title, body, "json")
        self._add(cid, topic, json.dumps(obj, allow_nan=False).encode(), ns)

    def _add(self, cid: int, topic: str, data: bytes, ns: int) -> None:
        seq = self.counts.get(topic, 0)
        self._w.add_message(cid, log_time=ns, publish_time=ns, data=data, sequence=seq)
        self.counts[topic] = seq + 1

    def _image(self, topic: str, img: np.ndarray, index: int, ns: int) -> None:
        """Frame ``index`` of an image topic's clip, stored as :attr:`images` says (float maps: mono8
        levels outside ``raw``; h264 samples come from :meth:`_encode_videos`)."""
        msg: Message
        if self.images == "raw" or img.dtype != np.uint8:
            msg = raw_image(img if self.images == "raw" else quantize(img), ns)
        elif self.images == "jpeg":
            msg = CompressedImage(
                timestamp=_stamp(ns), frame_id=FRAME_ID, data=encode_jpeg(img), format="jpeg"
            )
        else:
            sample = self._video[topic][index]
            msg = CompressedVideo(timestamp=_stamp(ns), frame_id=FRAME_ID, data=sample, format="h264")
        self._pb(topic, msg, ns)

    def _encode_videos(self, r: DiagnosticRecord) -> None:
        """h264: one stream per RGB topic of this clip, encoded up front (keyframe first)."""
        c = CONTEXT_FRAMES
        stacks = {n.CAMERA: r.frames, n.CONTEXT: r.frames[:c], n.GT_IMAGE: r.frames[c:],
                  n.PERSISTENCE_IMAGE: r.persistence}  # fmt: skip
        for lab, ro in r.rollouts.items():
            for leaf, arr in prediction_images(ro.prediction):
                if arr.dtype == np.uint8:
                    stacks[n.prediction(lab, leaf)] = arr
        self._video = {topic: encode_h264(arr, r.fps) for topic, arr in stacks.items()}

    # Records -----------------------------------------------------------------------------------
    def write(self, record: DiagnosticRecord) -> None:
        self._check_open()
        r, c = record, CONTEXT_FRAMES
        t = len(r.frames)
        start = self._clock
        times = [start + round(f * 1e9 / r.fps) for f in range(t)]
        size = (r.frames.shape[2], r.frames.shape[1])
        self._clip_header(r, start)
        owners: list[tuple[str, np.ndarray]] = []
        if r.gt_geometry is not None:
            owners.append((n.GROUND_TRUTH, r.gt_geometry))
        owners += [(f"{n.PREDICTION}/{lab}", ro.prediction.geometry) for lab, ro in r.rollouts.items()]
        owners += [(n.baseline(name), geom) for name, geom in r.baselines.items()]
        if r.observed_geometry is not None:
            owners.append((n.TRACKS, r.observed_geometry))
        objects = _object_owners(r)
        so_far = switches_so_far(r.identity_matched) if r.identity_matched is not None else None
        if self.images == "h264":
            self._encode_videos(r)
        for f in range(t):
            ns = times[f]
            self._image(n.CAMERA, r.frames[f], f, ns)
            if r.part_masks is not None:
                self._pb(n.GT_SEGMENTATION, raw_image(r.part_masks[f], ns), ns)
            if f < c:
                self._image(n.CONTEXT, r.frames[f], f, ns)
            else:
                self._future_frame(r, f, ns)
            if r.has_proposals:
                self._proposal_frame(r, f, ns, size, so_far)
            for owner, geom in owners:
                self._pb(n.overlay(owner, n.PARTICLES), image_annotations(geom[f], size, ns), ns)
                self._json(
                    n.overlay(owner, n.GEOMETRY),
                    "Particles",
                    {
                        "clip_id": r.clip_id,
                        "frame": f,
                        "parts": list(PART_NAMES[: geom.shape[1]]),
                        "geometry": geom[f].astype(np.float64).tolist(),
                    },
                    ns,
                )
            for owner, geom in objects:
                self._objects_frame(r, owner, geom, f, ns, size)
        self._clock = times[-1] + CLIP_GAP_NS
        self.count += 1
        if self.flush_due():
            self._w.flush()

    def _objects_frame(
        self, r: DiagnosticRecord, owner: str, geom: np.ndarray, f: int, ns: int, size: tuple[int, int]
    ) -> None:
        """Frame ``f`` of an object owner: labelled boxes in each object's colour, exact geometry."""
        rgb = r.object_colors if r.object_colors is not None else np.zeros((len(r.object_names), 3), np.uint8)
        colors = [(int(c[0]), int(c[1]), int(c[2])) for c in rgb]
        ann = image_annotations(geom[f], size, ns, texts=r.object_names, colors=colors)
        self._pb(n.overlay(owner, n.PARTICLES), ann, ns)
        body = {"clip_id": r.clip_id, "frame": f, "objects": r.object_names, "colors": colors,
                "geometry": geom[f].astype(np.float64).tolist()}  # fmt: skip
        self._json(n.overlay(owner, n.GEOMETRY), "ObjectParticles", body, ns)

    def _clip_header(self, r: DiagnosticRecord, start: int) -> None:
        """A clip's first messages, all at its start time: ClipInfo, its instructions, log lines for
        its notes (a warning when it has no particles) and its identity scores where present."""
        info = {"clip_id": r.clip_id, "index": self.count, "robot": r.robot, "split": r.split,
                "protocol": r.protocol, "group": r.group, "fps": r.fps, "num_frames": len(r.frames),
                "start_ns": start, "has_particles": r.has_particles, "has_masks": r.has_masks,
                "particle_source": r.particle_source, "has_proposals": r.has_proposals,
                "lpips_backbone": r.lpips_backbone, "notes": r.notes}  # fmt: skip
        self._json(n.CLIP, "ClipInfo", info, start)
        rollouts = {lab: ro.prediction.instruction for lab, ro in r.rollouts.items()}
        texts = {"clip_id": r.clip_id, "instruction": r.instruction,
                 "shuffled_instruction": r.shuffled_instruction, "rollouts": rollouts}  # fmt: skip
        self._json(n.INSTRUCTIONS, "Instructions", texts, start)
        if not r.has_particles:
            self._log(
                Log.WARNING,
                f"{r.clip_id}: no particles (no masks): frames, persistence and instruction only",
                start,
            )
        for note in r.notes:
            self._log(Log.INFO, f"{r.clip_id}: {note}", start)
        if r.identity_switches is not None:
            scores = {
                "clip_id": r.clip_id,
                "switches": r.identity_switches,
                "label_accuracy": r.identity_label_accuracy,
                "mean_iou": r.identity_mean_iou,
            }
            self._json(n.IDENTITY, "Identity", scores, start)

    def _future_frame(self, r: DiagnosticRecord, f: int, ns: int) -> None:
        i = f - CONTEXT_FRAMES
        self._image(n.GT_IMAGE, r.frames[f], i, ns)
        self._image(n.PERSISTENCE_IMAGE, r.persistence[i], i, ns)
        for lab, ro in r.rollouts.items():
            for leaf, arr in prediction_images(ro.prediction):
                self._image(n.prediction(lab, leaf), arr[i], i, ns)
        series = r.metric_series()
        self._json(
            n.METRICS,
            "Metrics",
            {
                "clip_id": r.clip_id,
                "frame": f,
                "step": i,
                "series": {s: {m: num(v[i]) for m, v in vals.items()} for s, vals in series.items()},
            },
            ns,
        )

    def _proposal_frame(
        self, r: DiagnosticRecord, f: int, ns: int, size: tuple[int, int], so_far: np.ndarray | None
    ) -> None:
        """Frame ``f`` of the mask-free path: raw proposals, aligned proposals, the tracks' alignment."""
        geom, probs, perms, parts = r.proposal_geometry, r.proposal_labels, r.track_perms, r.track_parts
        assert geom is not None and probs is not None and perms is not None and parts is not None
        assert r.track_confidence is not None
        p = geom.shape[1]
        colors = [n.PROPOSAL_COLORS[j % len(n.PROPOSAL_COLORS)] for j in range(p)]
        raw_texts = [proposal_caption(probs[f, j], j) for j in range(p)]
        ann = image_annotations(geom[f], size, ns, colors=colors, texts=raw_texts)
        self._pb(n.overlay(n.PROPOSALS_RAW, n.PARTICLES), ann, ns)
        self._json(
            n.overlay(n.PROPOSALS_RAW, n.GEOMETRY),
            "Proposals",
            {
                "clip_id": r.clip_id,
                "frame": f,
                "geometry": geom[f].astype(np.float64).tolist(),
                "label_names": list(LABEL_NAMES),
                "labels": probs[f].astype(np.float64).tolist(),
            },
            ns,
        )
        perm = perms[f]
        track_texts = [track_caption(i, int(perm[i]), parts) for i in range(p)]
        ann = image_annotations(geom[f][perm], size, ns, colors=colors, texts=track_texts)
        self._pb(n.overlay(n.PROPOSALS_ALIGNED, n.PARTICLES), ann, ns)
        self._json(
            n.ALIGNMENT,
            "TrackAlignment",
            {
                "clip_id": r.clip_id,
                "frame": f,
                "perm": perm.tolist(),
                "parts": list(PART_NAMES),
                "part_tracks": parts.tolist(),
                "confidence": r.track_confidence[f].astype(np.float64).tolist(),
                "matched": r.identity_matched[f].tolist() if r.identity_matched is not None else None,
                "identity_switches": int(so_far[f]) if so_far is not None else None,
            },
            ns,
        )

    def merge_shard(self, shard: str | Path) -> None:
        """Append a shard archive's clips (written from this sink's clock and clip count on): its
        messages in file order, byte for byte, each topic's sequence numbers going on from here."""
        self._check_open()
        with open(shard, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
                if channel.topic not in self._channels:
                    name = schema.name if schema is not None else ""
                    if name not in self._schemas:
                        encoding, data = (schema.encoding, schema.data) if schema is not None else ("", b"")
                        self._schemas[name] = self._w.register_schema(name, encoding, data)
                    cid = self._w.register_channel(
                        channel.topic, channel.message_encoding, self._schemas[name]
                    )
                    self._channels[channel.topic] = cid
                self._add(self._channels[channel.topic], channel.topic, message.data, message.log_time)
                self._clock = message.log_time + CLIP_GAP_NS  # the last frame of the last clip, then the gap
                self.count += int(channel.topic == n.CLIP)
        if self.flush_due():
            self._w.flush()

    def _log(self, level: int, message: str, ns: int) -> None:
        self._pb(n.LOG, Log(timestamp=_stamp(ns), level=level, message=message, name="acrossvam"), ns)  # type: ignore[arg-type]

    def write_event(self, event: SinkEvent) -> None:
        self._check_open()
        ns = self._clock
        self._json(
            n.EVENTS,
            "Event",
            {"kind": event.kind, "message": event.message, "clip_id": event.clip_id, "data": event.data},
            ns,
        )
        self._clock += 1_000_000  # keep log times strictly increasing
        if self.flush_due():
            self._w.flush()

    @property
    def clock(self) -> int:
        """Where the next clip starts on the message clock (ns)."""
        return self._clock

    @property
    def partial(self) -> Path:
        """Where the archive is built until ``close()`` renames it onto :attr:`path`."""
        return self._out.tmp

    def flush(self) -> None:
        """Close the open chunk and write it to the file now (the panel's recorder calls this shortly
        after a write, since :meth:`flush_due` only fires on a later write)."""
        self._check_open()
        self._w.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if self.closed:
            return
        super().close()
        self._finish(complete=True)
        self._out.commit()

    def abort(self) -> None:
        """Finish the partial archive (readable, every clip so far) but leave ``PATH`` as it was."""
        if self.closed:
            return
        super().abort()
        self._finish(complete=False)

    def _finish(self, *, complete: bool) -> None:
        self._w.add_metadata(
            n.SESSION_END_METADATA,
            {
                "clips": str(self.count),
                "complete": str(complete).lower(),
                "end_time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "topics": json.dumps(self.counts, sort_keys=True),
            },
        )
        self._w.finish()
        self._file.close()
