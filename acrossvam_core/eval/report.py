"""``report.md`` and PNG plots from ``metrics.json``, laid out like the paper's tables.

The paper's figures sit in a separate column marked as another dataset (the real-robot VRS benchmark):
they are context, not a comparison on the same data.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

PAPER = "paper (VRS, real robots — another dataset)"
PAPER_VIDEO = {  # Table 1: PSNR, SSIM, LPIPS, motion PSNR
    "persistence": "19.97 / 0.796 / 0.122 / 11.89",
    "raw_generation": "19.93 / 0.763 / 0.138 / 13.23",
    "fixed_alpha": "20.17 / 0.785 / 0.134 / 12.93",
    "learned_mask": "20.573±0.009 / 0.8004±0.0002 / 0.1304±0.0004 / 12.870±0.032",
    "particle_oracle": "—",
    "pixel_oracle": "22.12 / 0.833 / 0.114 / 14.09",
}
ROW_NAMES = {
    "persistence": "Persistence",
    "raw_generation": "Particle-conditioned generation (raw)",
    "fixed_alpha": "+ fixed particle-alpha delivery",
    "learned_mask": "AcrossVAM learned mask (seeds)",
    "particle_oracle": "Particle oracle (GT future particles)",
    "pixel_oracle": "Per-pixel selection oracle",
}
PAPER_LANGUAGE = {"shuffled": "2.8% [1.5, 4.9]", "pseudo_text": "0.3%", "random_label": "0.2%"}
PAPER_ROBOTS = "Franka +21.1% (136), WidowX +19.0% (68), Mobile ALOHA −16.1% (60), Sawyer −12.9% (20)"


UNDEFINED_NOTE = (
    "n/a: not computed or undefined (`null` in metrics.json); a reduction or gap is undefined where its "
    "reference error is 0 (no particle moved in those windows, e.g. a static scene)."
)


def _defined(x: Any) -> bool:
    return x is not None and math.isfinite(x)


def _f(x: Any, nd: int = 3) -> str:
    return f"{x:.{nd}f}" if _defined(x) else "n/a"


def _pct(x: Any) -> str:
    return f"{x:+.1f}%" if _defined(x) else "n/a"


def _pm(row: dict[str, Any], key: str, nd: int) -> str:
    std = row.get(f"{key}_std")
    return _f(row.get(key), nd) + (f" ± {std:.{nd}f}" if _defined(std) else "")


def video_table(m: dict[str, Any]) -> list[str]:
    lp = m.get("lpips_backbone") or f"unavailable ({m.get('lpips_unavailable')})"
    lines = [
        f"### Future video ({m['split']} split, {m['video_protocol']} protocol, "
        f"{m['rows']['persistence']['n_clips']} clips / {m['rows']['persistence']['n_frames']} frames)",
        "",
        f"LPIPS backbone: {lp}.",
        "",
        f"| Method | PSNR↑ | SSIM↑ | LPIPS↓ | Motion PSNR↑ | frames | {PAPER}: "
        "PSNR / SSIM / LPIPS / motion |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in m["rows"].items():
        lines.append(
            f"| {ROW_NAMES[name]} | {_pm(row, 'psnr', 3)} | {_pm(row, 'ssim', 4)} | {_pm(row, 'lpips', 4)} | "
            f"{_pm(row, 'motion_psnr', 3)} | {row['n_frames']} | {PAPER_VIDEO[name]} |"
        )
    return lines


def trajectory_table(m: dict[str, Any]) -> list[str]:
    lines = [
        "### Particle trajectories (error reduction over persistence)",
        "",
        f"| Protocol | windows | persistence error | model error | reduction | 3-seed range | {PAPER} |",
        "|---|---|---|---|---|---|---|",
    ]
    for proto, t in m["trajectory"].items():
        s = m["seeds"][proto]
        lines.append(
            f"| {proto} | {t['windows']} | {_f(t['persistence_error'], 4)} | {_f(t['model_error'], 4)} | "
            f"{_pct(t['reduction_pct'])} | [{_pct(s['min'])}, {_pct(s['max'])}] | "
            f"{'21.0% [20.6, 21.4]' if proto == 'standard' else '—'} |"
        )
    return lines


def language_table(m: dict[str, Any]) -> list[str]:
    lines = [
        "### Language controls (correct-vs-shuffled gap: relative trajectory-error increase)",
        "",
        "| Protocol | correct text | kinematic pseudo-text | random label | "
        f"{PAPER}: annotation / pseudo / random |",
        "|---|---|---|---|---|",
    ]
    for proto, ctl in m["language"].items():
        cells = [
            _pct(ctl[k]["gap_pct"]) if k in ctl else "n/a"
            for k in ("shuffled", "pseudo_text", "random_label")
        ]
        lines.append(f"| {proto} | {' | '.join(cells)} | {' / '.join(PAPER_LANGUAGE.values())} |")
    return lines


def robot_table(m: dict[str, Any]) -> list[str]:
    lines = ["### Per robot (Table 7 layout)", "", "| Robot | windows | reduction |", "|---|---|---|"]
    for robot, r in m["per_robot"].items():
        lines.append(f"| {robot} | {r['windows']} | {_pct(r['reduction_pct'])} |")
    lines += ["", f"Paper (another dataset): {PAPER_ROBOTS}."]
    if m.get("leave_one_robot_out"):
        lines += [
            "",
            "Leave-one-robot-out (dynamics trained without the robot):",
            "",
            "| Robot | windows | held out | seen in training |",
            "|---|---|---|---|",
        ]
        for robot, r in m["leave_one_robot_out"].items():
            lines.append(
                f"| {robot} | {r['windows']} | {_pct(r['reduction_pct'])} | "
                f"{_pct(r['in_distribution_reduction_pct'])} |"
            )
    return lines


def proposal_table(m: dict[str, Any]) -> list[str]:
    pp = m.get("proposal_path")
    if not pp:
        return []
    ident = pp["identity"]
    lines = [
        "### Mask-free particles (proposal encoder + Hungarian tracking, masks withheld)",
        "",
        "| Protocol | windows | reduction, masks | reduction, proposals | context position error |",
        "|---|---|---|---|---|",
    ]
    for proto, t in pp["trajectory"].items():
        lines.append(
            f"| {proto} | {t['windows']} | {_pct(m['trajectory'][proto]['reduction_pct'])} | "
            f"{_pct(t['reduction_pct'])} | {_f(t['context_error'], 4)} |"
        )
    lines += [
        "",
        f"Identity over {ident['clips']} clips of {ident['frames_per_clip']} frames: "
        f"**{_f(ident['switches_per_clip'], 3)} identity switches per clip** (target < 0.1; "
        f"{ident['clips_with_switches']} clips with any), label accuracy {_f(ident['label_accuracy'], 3)}, "
        f"mean IoU with the true part masks {_f(ident['mean_iou'], 3)}.",
        "",
        "| Robot | windows | reduction, proposals | switches per clip | label accuracy | mean IoU |",
        "|---|---|---|---|---|---|",
    ]
    for robot, r in pp["per_robot"].items():
        lines.append(
            f"| {robot} | {r['windows']} | {_pct(r['reduction_pct'])} | {_f(r['switches_per_clip'], 3)} | "
            f"{_f(r['label_accuracy'], 3)} | {_f(r['mean_iou'], 3)} |"
        )
    return lines


def plots(m: dict[str, Any], out: Path) -> list[str]:
    names = []
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, row in m["rows"].items():
        ax.plot(
            range(1, len(row["psnr_per_step"]) + 1), row["psnr_per_step"], marker="o", label=ROW_NAMES[name]
        )
    ax.set(xlabel="future step", ylabel="PSNR (dB)", title="PSNR per future step")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "psnr_per_step.png", dpi=120)
    names.append("psnr_per_step.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3))
    robots = list(m["per_robot"])
    ax.bar(robots, [m["per_robot"][r]["reduction_pct"] for r in robots], color="tab:blue")
    ax.axhline(0, color="k", lw=0.8)
    ax.set(ylabel="reduction over persistence (%)", title="Trajectory-error reduction per robot")
    fig.tight_layout()
    fig.savefig(out / "per_robot.png", dpi=120)
    names.append("per_robot.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3))
    protos = list(m["language"])
    width = 0.25
    for k, key in enumerate(("shuffled", "pseudo_text", "random_label")):
        vals = [m["language"][p].get(key, {}).get("gap_pct", 0.0) for p in protos]
        ax.bar([i + (k - 1) * width for i in range(len(protos))], vals, width, label=key)
    ax.set_xticks(range(len(protos)), protos)
    ax.axhline(0, color="k", lw=0.8)
    ax.set(ylabel="gap (%)", title="Correct-vs-shuffled language gap")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "language_gap.png", dpi=120)
    names.append("language_gap.png")
    plt.close(fig)
    return names


def write_report(m: dict[str, Any], out: Path) -> Path:
    """Write report.md (and its plots) next to metrics.json."""
    pics = plots(m, out)
    te = m.get("test_evaluation", {})
    lines = [
        f"# AcrossVAM evaluation — {m['data']} ({m['split']})",
        "",
        f"Checkpoint `{m['checkpoint_path']}` (hash `{m['checkpoint']}`); {m['n_clips']} windows with masks; "
        f"evaluated in {m['seconds']} s.",
        "",
    ]
    if te and not te.get("first"):
        lines += [
            f"Note: this checkpoint's test split was first evaluated at {te['first_at']}; "
            "this is a re-run of the same frozen model, not a new selection.",
            "",
        ]
    for table in (video_table, trajectory_table, language_table, robot_table, proposal_table):
        lines += [*table(m), ""]
    lines += ["", "Definitions: docs/metrics.md. Oracles are upper bounds, not deployable methods.", ""]
    if any("n/a" in line for line in lines):
        lines += [UNDEFINED_NOTE, ""]
    lines += [f"![{p}]({p})" for p in pics]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
