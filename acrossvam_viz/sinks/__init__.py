"""Sinks: the same :class:`~acrossvam_viz.record.DiagnosticRecord` written to Rerun and to MCAP.

``RerunSink`` (one recording per clip, one .rrd), ``McapSink`` (Foxglove-readable archive),
``read_records`` / ``replay`` (archive → records → .rrd), all behind the small :class:`Sink` protocol.
"""

from __future__ import annotations

from acrossvam_viz.sinks.base import MultiSink as MultiSink
from acrossvam_viz.sinks.base import Sink as Sink
from acrossvam_viz.sinks.base import SinkBase as SinkBase
from acrossvam_viz.sinks.base import SinkEvent as SinkEvent
from acrossvam_viz.sinks.mcap_sink import McapSink as McapSink
from acrossvam_viz.sinks.replay import Archive as Archive
from acrossvam_viz.sinks.replay import read_records as read_records
from acrossvam_viz.sinks.replay import replay as replay
from acrossvam_viz.sinks.rerun_sink import RerunSink as RerunSink
from acrossvam_viz.sinks.rerun_sink import recover_rrd as recover_rrd
