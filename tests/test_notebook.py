"""``examples/02_notebook.ipynb`` runs top to bottom in a fresh kernel and shows what it promises.

The kernel is this interpreter (a kernelspec written for ``sys.executable``, found first through
``JUPYTER_PATH``), so the notebook sees exactly the packages the tests see, whatever other ``python3``
kernels the machine has. Its parameters are overridden papermill-style, by a cell inserted after the
one tagged ``parameters``: the data and the output go to ``tmp_path``.
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path
from typing import Any

import nbformat
import pytest
from nbclient import NotebookClient

from acrossvam_viz.sinks.rerun_sink import verify_rrd

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "examples" / "02_notebook.ipynb"
KERNEL = "acrossvam-tests"
WIDGET_MIME = "application/vnd.jupyter.widget-view+json"


def _kernel_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A kernelspec for this interpreter, and Jupyter/IPython state kept out of the home folder."""
    spec = tmp_path / "jupyter" / "kernels" / KERNEL
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    kernel = {"argv": argv, "display_name": KERNEL, "language": "python"}
    (spec / "kernel.json").write_text(json.dumps(kernel))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("JUPYTER_RUNTIME_DIR", str(tmp_path / "runtime"))
    monkeypatch.setenv("JUPYTER_PLATFORM_DIRS", "1")  # jupyter_core's own deprecation notice otherwise
    monkeypatch.setenv("IPYTHONDIR", str(tmp_path / "ipython"))


def _parameters(nb: Any, **values: Path) -> None:
    """Insert ``NAME = Path(...)`` assignments after the cell tagged ``parameters``."""
    at = next(i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", []))
    source = "\n".join(f"{k} = Path({str(v)!r})" for k, v in values.items())
    cell = nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-parameters"]})
    nb.cells.insert(at + 1, cell)


def _text(cell: Any, name: str) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("name") == name)


def test_committed_notebook_has_no_outputs() -> None:
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(not c.outputs and c.execution_count is None for c in code)


@pytest.mark.slow
def test_notebook_runs_and_shows_the_viewer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _kernel_env(tmp_path, monkeypatch)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    _parameters(nb, DATA=tmp_path / "data", OUT=tmp_path / "out")
    # Run where a user would (the notebook's folder): it finds the checkpoint from there.
    where = {"metadata": {"path": str(NOTEBOOK.parent)}}
    client = NotebookClient(nb, kernel_name=KERNEL, timeout=180, startup_timeout=60, resources=where)
    client.execute()  # a failing cell raises CellExecutionError with its traceback

    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.execution_count for c in code)
    stdout = "\n".join(_text(c, "stdout") for c in code)
    stderr = "\n".join(_text(c, "stderr") for c in code)
    assert not stderr.strip(), f"the notebook wrote to stderr:\n{stderr}"
    m = re.search(r"clip (\S+): PSNR prediction ([\d.]+) dB, persistence ([\d.]+) dB", stdout)
    assert m is not None, stdout
    assert m.group(1) == "test-00000"
    assert all(10 < float(v) < 60 and math.isfinite(float(v)) for v in m.groups()[1:])
    assert "psnr_correct" in stdout and "trajectory_error_shuffled" in stdout
    shown = [c for c in code if "rr.notebook_show" in c.source]
    assert len(shown) == 1
    widgets = [o for o in shown[0].outputs if o.output_type == "display_data" and WIDGET_MIME in o.data]
    assert any("rerun_notebook.Viewer" in o.data.get("text/plain", "") for o in widgets), shown[0].outputs
    rrd = tmp_path / "out" / "clip.rrd"
    assert verify_rrd(rrd)[0]
