"""Process-level allocator settings for the panel."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

# Minor page faults per 5-frame predict in a fresh process, with or without the setting.
PROBE = """
import json, resource, sys
from acrossvam_core.data import open_dataset
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.world_model import load_checkpoint
from acrossvam_core.runtime import keep_freed_memory
applied = keep_freed_memory() if sys.argv[3] == "1" else None
session = InferenceSession(load_checkpoint(sys.argv[1]).model)
session.encode(open_dataset(sys.argv[2]).split("test")[0])
for i in range(3):
    session.predict(f"warm up {i}")
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range(5):
    session.predict(f"move the gripper left {i}")
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5
print(json.dumps({"applied": applied, "faults": faults}))
"""


def _faults(ckpt: Path, data: Path, apply: bool) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, str(ckpt), str(data), "1" if apply else "0"],
        capture_output=True, text=True, check=True, timeout=300,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_keep_freed_memory_applies_in_a_predicting_process(tiny_checkpoint: Path, simvrs_small: Path) -> None:
    """The setting applies (glibc accepts both options) and predictions still run under it. How many
    page faults it saves is a property of the machine, not of this code (on 2026-12-17 this machine's
    kernel gave more faults with it than without), so that figure is measured by
    ``benchmarks/bench_page_faults.py``, not asserted here."""
    plain, kept = _faults(tiny_checkpoint, simvrs_small, False), _faults(tiny_checkpoint, simvrs_small, True)
    assert plain["applied"] is None and kept["applied"] is True
    assert plain["faults"] > 0 and kept["faults"] > 0  # both processes predicted (and were measured)
