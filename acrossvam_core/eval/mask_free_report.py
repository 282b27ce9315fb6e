"""report.md's section for a mask-free evaluation (:mod:`acrossvam_core.eval.mask_free`): what the
stand-in truth is, which cameras the headline covers, and every view's rows beside persistence."""

from __future__ import annotations

import math
from typing import Any


def report_lines(m: dict[str, Any]) -> list[str]:
    """report.md's mask-free section: the stand-in truth, the cameras, and every view's rows."""
    if m.get("truth", {}).get("kind") != "stand-in":
        return []
    cams = m["cameras"]
    lines = [
        "### Mask-free clips (stand-in truth)",
        "",
        f"{m['truth']['note'].capitalize()}. Bootstrap intervals resample whole episodes.",
        "",
        f"Headline rows: {cams['headline']}-camera clips ({cams['headline_clips']}); "
        f"{cams['wrist_clips']} wrist-camera clip(s). {cams['note']}.",
        "",
        "| view | camera | clips | persistence PSNR / SSIM | raw PSNR | delivered PSNR / SSIM "
        "| delivered − persistence PSNR [95% CI] | raw − persistence, motion region [95% CI] "
        "| delivered pixels worse than persistence | trajectory reduction (stand-in) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for view, v in m.get("by_view", {}).items():
        p, r, d = v["rows"]["persistence"], v["rows"]["raw_generation"], v["rows"]["learned_mask"]
        red = v["trajectory"]["reduction_pct"]
        lines.append(
            f"| {view} | {v['camera']} | {v['clips']} | {_f(p['psnr'], 2)} / {_f(p['ssim'], 3)} "
            f"| {_f(r['psnr'], 2)} | {_f(d['psnr'], 2)} / {_f(d['ssim'], 3)} "
            f"| {_gain(d, 'psnr')} | {_gain(r, 'motion_psnr')} "
            f"| {share(d.get('px_worse_than_persistence'))} "
            f"| {_f(red, 1, '+')}% |"
        )
    if "frame_step" in m and not m["frame_step"]["matches"]:
        lines += ["", f"Warning: {m['frame_step']['note']}"]
    return [*lines, ""]


def share(x: Any) -> str:
    """A fraction as a percentage with one decimal, ``n/a`` when undefined."""
    return f"{100 * x:.1f}%" if isinstance(x, int | float) and math.isfinite(x) else "n/a"


def _gain(row: dict[str, Any], metric: str) -> str:
    """``+x.xx [lo, hi]``: a row's ``metric`` difference over persistence with its interval."""
    ci = row.get(f"{metric}_vs_persistence_ci95")
    ci_txt = f"[{ci[0]:+.2f}, {ci[1]:+.2f}]" if ci else "n/a"
    return f"{_f(row.get(f'{metric}_vs_persistence'), 2, '+')} {ci_txt}"


def _f(x: Any, nd: int, sign: str = "") -> str:
    return f"{x:{sign}.{nd}f}" if isinstance(x, int | float) and math.isfinite(x) else "n/a"
