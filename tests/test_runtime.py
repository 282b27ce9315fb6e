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
def test_keep_freed_memory_stops_page_faults_in_predict(tiny_checkpoint: Path, simvrs_small: Path) -> None:
    """Without the setting every predict faults fresh pages in; with it, reused memory does not."""
    plain, kept = _faults(tiny_checkpoint, simvrs_small, False), _faults(tiny_checkpoint, simvrs_small, True)
    assert kept["applied"] is True
    assert plain["faults"] > 200, plain  # the problem exists (measured ~7,950 on the default preset)
    assert kept["faults"] < plain["faults"] / 10, (plain, kept)
