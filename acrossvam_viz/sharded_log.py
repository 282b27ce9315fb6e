"""``acrossvam log --ray``: the clips logged as Ray tasks, their recordings merged into one .rrd and one
.mcap.

The clips are cut into contiguous shards (about two per CPU of the cluster, at most 8 clips). Each task
opens the spec's inputs for its clips (the dataset and checkpoints are read from the same paths on every
node), computes their records and writes them with the session's sinks in shard mode: the Rerun sink keeps
one part file per clip, numbered by the clip's place in the session, under the session id
(:class:`~acrossvam_viz.sinks.rerun_sink.RerunSink` ``parts_only``), and the MCAP sink starts at the
clip's place on the session clock (:func:`~acrossvam_viz.sinks.mcap_sink.clip_end_clock`) and index. The
task returns those files' bytes. This process hands every part, in clip order, to the session's Rerun sink
(its blueprint and the ``rerun rrd route`` join as for any run) and copies every shard archive's messages
into the session's archive (:meth:`McapSink.merge_shard`): the recordings and messages of a run without
Ray, not a concatenation of separate sessions.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from acrossvam_core.cluster import cluster_cpus, connected, contiguous_shards, map_ordered, shard_size
from acrossvam_viz.session_report import ClipSummary
from acrossvam_viz.sessions import Inputs, SessionSpec, iter_records, log_progress, log_records, open_inputs
from acrossvam_viz.sinks.base import MultiSink, Sink
from acrossvam_viz.sinks.mcap_sink import McapSink, clip_end_clock
from acrossvam_viz.sinks.rerun_sink import RerunSink, parts_dir

log = logging.getLogger("acrossvam")
SHARD_CLIPS: int | None = None  # clips per Ray task (None: by the cluster's CPUs)


@dataclass(frozen=True)
class Shard:
    """One task's clips: ids, their first index in the session, its start on the session clock."""

    clip_ids: tuple[str, ...]
    first_index: int
    start_ns: int


@dataclass(frozen=True)
class Session:
    """What every shard shares: the spec, the session id and provenance, the rollout labels, the
    image mode, and which files the session writes."""

    spec: SessionSpec
    session_id: str
    provenance: dict[str, str]
    labels: list[str]
    rrd: bool
    mcap: bool
    threads: int = 1  # torch intra-op threads: the driver's, so metrics' float sums match its own


@dataclass(frozen=True)
class ShardFiles:
    """A shard's output: each clip's .rrd part (bytes), its MCAP archive (bytes) and clip summaries."""

    parts: list[bytes]
    mcap: bytes | None
    summaries: list[ClipSummary]


def shards(inputs: Inputs, start_ns: int, size: int) -> list[Shard]:
    """The session's clips in contiguous shards of about ``size``, each with its place in the session."""
    out, clock = [], start_ns
    for piece in contiguous_shards(len(inputs.clips), -(-len(inputs.clips) // size)):
        clips = [inputs.clips[i] for i in piece]
        out.append(Shard(tuple(c.clip_id for c in clips), piece.start, clock))
        for c in clips:
            clock = clip_end_clock(clock, c.record.num_frames, c.fps)
    return out


def log_shard(session: Session, shard: Shard) -> ShardFiles:
    """A Ray task: one shard's records into a temporary part folder and archive, returned as bytes."""
    import torch

    torch.set_num_threads(session.threads)
    spec = dataclasses.replace(session.spec, clips=shard.clip_ids)
    inputs = open_inputs(spec)
    with tempfile.TemporaryDirectory(prefix="acrossvam-shard-") as tmp:
        rrd, mcap = Path(tmp) / "shard.rrd", Path(tmp) / "shard.mcap"
        sinks: list[Sink] = []
        kw: dict[str, Any] = {"provenance": session.provenance, "images": spec.images}
        if session.rrd:
            sinks.append(RerunSink(rrd, session_id=session.session_id, labels=session.labels,
                                   first_index=shard.first_index, parts_only=True, **kw))  # fmt: skip
        if session.mcap:
            sinks.append(McapSink(mcap, start_ns=shard.start_ns, first_index=shard.first_index, **kw))
        with MultiSink(*sinks) as sink:
            summaries = log_records(iter_records(inputs), sink, progress=False)
        n = len(shard.clip_ids)
        names = [f"{shard.first_index + i:05d}.rrd" for i in range(n)] if session.rrd else []
        parts = [(parts_dir(rrd) / name).read_bytes() for name in names]
        return ShardFiles(parts, mcap.read_bytes() if session.mcap else None, summaries)


def write_sharded(session: Session, inputs: Inputs, rerun: RerunSink | None, mcap: McapSink | None, *,
                  target: str) -> list[ClipSummary]:  # fmt: skip
    """Log every clip of ``inputs`` as Ray tasks on ``target`` into the session's sinks, in clip order."""
    start = mcap.clock if mcap is not None else time.time_ns()
    kept: list[ClipSummary] = []
    t0, total = time.perf_counter(), len(inputs.clips)
    with tempfile.TemporaryDirectory(prefix="acrossvam-merge-") as tmp, connected(target) as cluster:
        size = SHARD_CLIPS or shard_size(total, cluster_cpus(cluster), most=8)
        for files in map_ordered(log_shard, shards(inputs, start, size), target=target, shared=session):
            for part in files.parts:
                assert rerun is not None
                rerun.adopt_part(part)
            if files.mcap is not None:
                assert mcap is not None
                shard = Path(tmp) / "shard.mcap"
                shard.write_bytes(files.mcap)
                mcap.merge_shard(shard)
            for summary in files.summaries:
                kept.append(summary)
                log_progress(summary, len(kept), total, time.perf_counter() - t0)
    return kept
