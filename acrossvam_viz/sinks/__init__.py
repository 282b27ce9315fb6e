"""Sinks: the same :class:`~acrossvam_viz.record.DiagnosticRecord` written to Rerun and to MCAP."""

from __future__ import annotations

from acrossvam_viz.sinks.base import MultiSink as MultiSink
from acrossvam_viz.sinks.base import Sink as Sink
from acrossvam_viz.sinks.base import SinkBase as SinkBase
from acrossvam_viz.sinks.base import SinkEvent as SinkEvent
