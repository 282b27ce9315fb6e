"""A recorded session's report: ``metrics.json`` and ``report.md``.

The evaluation protocol proper lives in ``acrossvam_core.eval.protocol.run_evaluation``; while that
is not available, the report summarises the logged records themselves (per-clip means of the
per-step metrics, then the mean over clips) and says so in its first line.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from acrossvam_viz.names import PERSISTENCE_SERIES
from acrossvam_viz.record import METRIC_NAMES, DiagnosticRecord

if TYPE_CHECKING:
    from acrossvam_viz.sessions import SessionSpec

PROTOCOL_MISSING = ("acrossvam_core.eval.protocol.run_evaluation is not available: this report summarises "
                    "the logged records (mean over clips of each clip's mean over its 5 future steps)")


@dataclass(frozen=True)
class ClipSummary:
    """What the report keeps of a record: ids and per-clip mean of each metric, by series."""

    clip_id: str
    robot: str
    protocol: str
    has_particles: bool
    means: dict[str, dict[str, float]] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @staticmethod
    def of(rec: DiagnosticRecord) -> ClipSummary:
        series = {PERSISTENCE_SERIES: rec.persistence_metrics}
        series |= {k: r.metrics for k, r in rec.rollouts.items()}
        means = {s: {m: _mean(v) for m, v in vals.items()} for s, vals in series.items()}
        return ClipSummary(rec.clip_id, rec.robot, rec.protocol, rec.has_particles, means, tuple(rec.notes))


def _mean(v: np.ndarray) -> float:
    v = np.asarray(v, np.float64)
    return float(np.nanmean(v)) if np.isfinite(v).any() else math.nan


def _json_num(x: float) -> float | None:
    return round(x, 6) if math.isfinite(x) else None


def _protocol() -> Any:
    try:
        mod = importlib.import_module("acrossvam_core.eval.protocol")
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
            table[s][m] = {"mean": _json_num(float(np.mean(ok))) if ok else None, "clips": len(ok),
                           "clips_not_applicable": len(vals) - len(ok)}
    out: dict[str, Any] = {
        "source": "records", "note": PROTOCOL_MISSING, "split": spec.split, "clips": len(clips),
        "clips_without_masks": sum(not c.has_particles for c in clips), "lpips": info.get("lpips"),
        "series": table,
        "per_clip": [{"clip_id": c.clip_id, "robot": c.robot, "protocol": c.protocol,
                      "has_particles": c.has_particles,
                      "means": {s: {m: _json_num(v) for m, v in d.items()} for s, d in c.means.items()}}
                     for c in clips]}
    run_evaluation = _protocol()
    if run_evaluation is not None:
        try:
            result = run_evaluation(spec.data, spec.checkpoint, split=spec.split, seed=spec.seed)
        except TypeError as err:  # the protocol's signature changed: keep the record summary, say why
            out["note"] = f"run_evaluation could not be called ({err}); summarised the logged records instead"
        else:
            as_dict = result if isinstance(result, dict) else getattr(result, "__dict__", str(result))
            out.update(source="acrossvam_core.eval.protocol.run_evaluation", note=None, evaluation=as_dict)
    return out


def _fmt(cell: dict[str, Any]) -> str:
    mean = cell["mean"]
    return "n/a" if mean is None else f"{mean:.4f}"


def write_report(path: Path, summary: dict[str, Any], manifest: dict[str, Any]) -> None:
    """A short markdown report: provenance, the metric table, and the clip list."""
    lines = [f"# Session {manifest['session_id']}", ""]
    if summary.get("note"):
        lines += [f"> {summary['note']}", ""]
    lines += [f"- spec: `{manifest.get('spec_file')}` (config hash `{manifest['config_hash'][:16]}`)",
              f"- checkpoint hash: `{str(manifest.get('checkpoint_hash', 'none'))[:16]}`",
              f"- data: `{manifest['spec']['data']}`, split `{summary['split']}`, {summary['clips']} clips "
              f"({summary['clips_without_masks']} without masks)",
              f"- LPIPS: {summary.get('lpips')}", f"- started {manifest['start_time']}", "",
              "| series | " + " | ".join(METRIC_NAMES) + " |", "|---" * (len(METRIC_NAMES) + 1) + "|"]
    for s, row in summary["series"].items():
        lines.append(f"| {s} | " + " | ".join(_fmt(row[m]) for m in METRIC_NAMES) + " |")
    lines += ["", "Means over clips of per-clip means; n/a where no clip has the metric (LPIPS without "
              "weights, motion PSNR on a static clip, anything on a clip without masks).", "", "## Clips", ""]
    for c in summary["per_clip"]:
        psnr = c["means"].get("correct", {}).get("psnr")
        pers = c["means"].get(PERSISTENCE_SERIES, {}).get("psnr")
        tail = f"PSNR {psnr:.2f} dB vs persistence {pers:.2f} dB" if psnr is not None and pers is not None \
            else "no particles (no masks)" if not c["has_particles"] else "n/a"
        lines.append(f"- `{c['clip_id']}` {c['robot']} ({c['protocol']}): {tail}")
    evaluation = summary.get("evaluation")
    if evaluation is not None:
        lines += ["", "## Evaluation protocol", "", "```", str(evaluation)[:4000], "```"]
    path.write_text("\n".join(lines) + "\n")
