"""The interactive viser panel: pick a clip, edit its instruction or move its particles' future
positions (what-if particles), watch every view re-render.

``PanelApp(session, dataset).serve_forever()`` serves it; :class:`PanelState` and
:func:`compute_result` hold the logic without a browser; :class:`InferenceWorker` is the one
inference thread that keeps only the latest request per client; :mod:`._whatif` decodes and scores
the moved particles.
"""

from __future__ import annotations

from acrossvam_viz.panel._app import ClientPanel as ClientPanel
from acrossvam_viz.panel._app import PanelApp as PanelApp
from acrossvam_viz.panel._guard import check_port_free as check_port_free
from acrossvam_viz.panel._recorder import PanelRecorder as PanelRecorder
from acrossvam_viz.panel._recorder import open_mcap_sink as open_mcap_sink
from acrossvam_viz.panel._recorder import to_record as to_record
from acrossvam_viz.panel._state import MAX_INSTRUCTION_CHARS as MAX_INSTRUCTION_CHARS
from acrossvam_viz.panel._state import ClipCatalog as ClipCatalog
from acrossvam_viz.panel._state import Compared as Compared
from acrossvam_viz.panel._state import Filters as Filters
from acrossvam_viz.panel._state import InstructionCheck as InstructionCheck
from acrossvam_viz.panel._state import PanelResult as PanelResult
from acrossvam_viz.panel._state import PanelState as PanelState
from acrossvam_viz.panel._state import PredictionCache as PredictionCache
from acrossvam_viz.panel._state import RolloutRequest as RolloutRequest
from acrossvam_viz.panel._state import check_instruction as check_instruction
from acrossvam_viz.panel._state import compute_result as compute_result
from acrossvam_viz.panel._whatif import FollowThrough as FollowThrough
from acrossvam_viz.panel._whatif import WhatIfScore as WhatIfScore
from acrossvam_viz.panel._worker import InferenceWorker as InferenceWorker
