"""A recorded session's report: ``report.md`` and ``metrics.json`` in the session folder.

When ``acrossvam_core.eval.protocol.run_evaluation`` is available (and the spec does not say
``evaluate = false``), it writes the evaluation proper (every row, control, oracle and seed over the
whole split) into the session folder, and the logged clips are added to its report as one more
section, with their per-clip numbers in ``clips.json``. Otherwise the report summarises the logged
records themselves and its first line says why.
"""

from __future__ import annotations

import importlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from acrossvam_viz.names import PERSISTENCE_SERIES
from acrossvam_viz.record import METRIC_NAMES, DiagnosticRecord


class SessionSpec(Protocol):
    """What a report reads of a session spec (:class:`acrossvam_viz.sessions.SessionSpec`); a
    protocol, so this module needs nothing from ``sessions`` (which imports it)."""

    @property
    def data(self) -> Path: ...
    @property
    def checkpoint(self) -> Path: ...
    @property
    def split(self) -> str: ...
    @property
    def particles(self) -> str: ...
    @property
    def evaluate(self) -> bool: ...
    @property
    def decode(self) -> str: ...


PROTOCOL = "acrossvam_core.eval.protocol.run_evaluation"
SUMMARY_NOTE = (
    "this report summarises the logged records (mean over clips of each clip's mean over its future steps)"
)


@dataclass(frozen=True)
class ClipSummary:
    """What the report keeps of a record: ids, where its particles came from, per-clip mean of each
    metric by series, and identity switches on the mask-free path (None: not measured)."""

    clip_id: str
    robot: str
    protocol: str
    has_particles: bool
    means: dict[str, dict[str, float]] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    has_masks: bool = True
    particle_source: str | None = None
    identity_switches: int | None = None

    @staticmethod
    def of(rec: DiagnosticRecord) -> ClipSummary:
        means = {s: {m: _mean(v) for m, v in vals.items()} for s, vals in rec.metric_series().items()}
        return ClipSummary(
            rec.clip_id,
            rec.robot,
            rec.protocol,
            rec.has_particles,
            means,
            tuple(rec.notes),
            rec.has_masks,
            rec.particle_source,
            rec.identity_switches,
        )


def _mean(v: np.ndarray) -> float:
    v = np.asarray(v, np.float64)
    return float(np.nanmean(v)) if np.isfinite(v).any() else math.nan


def _json_num(x: float) -> float | None:
    return round(x, 6) if math.isfinite(x) else None


def protocol() -> Any:
    """``run_evaluation`` if the core package has it, else None."""
    try:
        mod = importlib.import_module(PROTOCOL.rsplit(".", 1)[0])
    except ImportError:
        return None
    return getattr(mod, "run_evaluation", None)


def summarise(clips: list[ClipSummary], spec: SessionSpec, info: dict[str, Any]) -> dict[str, Any]:
    """Mean over clips per series and metric (NaN clips left out and counted), plus per-clip rows."""
    series = sorted({s for c in clips for s in c.means}, key=lambda s: (s != "correct", s != "shuffled", s))
    table: dict[str, dict[str, Any]] = {}
    for s in series:
        table[s] = {}
        for m in METRIC_NAMES:
            vals = [c.means[s][m] for c in clips if s in c.means and m in c.means[s]]
            ok = [v for v in vals if math.isfinite(v)]
            table[s][m] = {
                "mean": _json_num(float(np.mean(ok))) if ok else None,
                "clips": len(ok),
                "clips_not_applicable": len(vals) - len(ok),
            }
    return {
        "source": "records",
        "note": SUMMARY_NOTE,
        "split": spec.split,
        "clips": len(clips),
        "clips_without_masks": sum(not c.has_masks for c in clips),
        "clips_from_proposals": sum(c.particle_source == "proposals" for c in clips),
        "lpips": info.get("lpips"),
        "series": table,
        "per_clip": [
            {
                "clip_id": c.clip_id,
                "robot": c.robot,
                "protocol": c.protocol,
                "has_particles": c.has_particles,
                "particles": c.particle_source,
                "identity_switches": c.identity_switches,
                "means": {s: {m: _json_num(v) for m, v in d.items()} for s, d in c.means.items()},
            }
            for c in clips
        ],
    }


def evaluate(
    out: Path,
    clips: list[ClipSummary],
    spec: SessionSpec,
    *,
    info: dict[str, Any],
    manifest: dict[str, Any],
    model_run: bool,
    progress: bool = True,
    device: Any = None,
) -> str:
    """Write report.md and metrics.json into ``out``; returns where the numbers came from (one line).
    ``device`` (a torch device) is where the evaluation runs (default: the CPU)."""
    summary = summarise(clips, spec, info)
    run = protocol()
    why = None
    if not spec.evaluate:
        why = "evaluate = false in the spec"
    elif not model_run:
        why = "records were supplied, no checkpoint was run"
    elif run is None:
        why = f"{PROTOCOL} is not available"
    else:
        try:
            where = {"device": device} if device is not None else {}
            run(
                spec.data,
                spec.checkpoint,
                out,
                split=spec.split,
                particles=spec.particles,
                progress=progress,
                decode=spec.decode,
                **where,
            )
        except (ValueError, OSError, TypeError) as err:  # e.g. a checkpoint without the mask seeds
            why = f"{PROTOCOL} failed ({str(err).splitlines()[0]})"
        else:
            (out / "clips.json").write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n")
            with open(out / "report.md", "a") as f:
                f.write("\n" + "\n".join(_clip_section(summary, manifest)) + "\n")
            return f"{PROTOCOL} (whole {spec.split} split) + the logged clips (clips.json)"
    summary["note"] = f"{why}: {SUMMARY_NOTE}"
    (out / "metrics.json").write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n")
    write_report(out / "report.md", summary, manifest)
    return f"logged records ({why})"


def _fmt(cell: dict[str, Any]) -> str:
    mean = cell["mean"]
    return "n/a" if mean is None else f"{mean:.4f}"


def _clip_section(summary: dict[str, Any], manifest: dict[str, Any]) -> list[str]:
    """The logged clips: the metric table over them, then one line per clip."""
    lines = [
        f"## Logged clips (session {manifest['session_id']})",
        "",
        f"{summary['clips']} clips of split `{summary['split']}` "
        f"({summary['clips_without_masks']} without masks, {summary['clips_from_proposals']} with "
        f"particles from mask-free proposals); LPIPS: {summary.get('lpips')}.",
        "",
        "| series | " + " | ".join(METRIC_NAMES) + " |",
        "|---" * (len(METRIC_NAMES) + 1) + "|",
    ]
    for s, row in summary["series"].items():
        lines.append(f"| {s} | " + " | ".join(_fmt(row[m]) for m in METRIC_NAMES) + " |")
    lines += [
        "",
        "Means over clips of per-clip means; n/a where no clip has the metric (LPIPS without "
        "weights, motion PSNR on a static clip, trajectory error on a clip without masks, every "
        "prediction metric on a clip without particles).",
        "",
    ]
    for c in summary["per_clip"]:
        psnr = c["means"].get("correct", {}).get("psnr")
        pers = c["means"].get(PERSISTENCE_SERIES, {}).get("psnr")
        if psnr is not None and pers is not None:
            tail = f"PSNR {psnr:.2f} dB vs persistence {pers:.2f} dB"
        else:
            tail = "no particles (no masks)" if not c["has_particles"] else "n/a"
        if c["particles"] == "proposals":
            tail += " · particles from proposals"
        if c["identity_switches"] is not None:
            tail += f" · {c['identity_switches']} identity switches"
        lines.append(f"- `{c['clip_id']}` {c['robot']} ({c['protocol']}): {tail}")
    return lines


def write_report(path: Path, summary: dict[str, Any], manifest: dict[str, Any]) -> None:
    """The report when the evaluation protocol did not run: provenance, then the logged clips."""
    lines = [
        f"# Session {manifest['session_id']}",
        "",
        f"> {summary['note']}",
        "",
        f"- spec: `{manifest.get('spec_file')}` (config hash `{manifest['config_hash'][:16]}`)",
        f"- checkpoint hash: `{str(manifest.get('checkpoint_hash', 'none'))[:16]}`",
        f"- data: `{manifest['spec']['data']}`; started {manifest['start_time']}",
        "",
    ]
    path.write_text("\n".join(lines + _clip_section(summary, manifest)) + "\n")
