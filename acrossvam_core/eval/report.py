"""``report.md`` and PNG plots from ``metrics.json``, laid out like the paper's tables.

The paper's figures sit in a separate column marked as another dataset (the real-robot VRS benchmark):
they are context, not a comparison on the same data.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

from acrossvam_core.common.metrics import WORSE_MARGIN
from acrossvam_core.data.format import IMAGE_SIZE
from acrossvam_core.eval import mask_free_report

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
    "particle_warp": "Particle-guided warp of x_C (no learned weights)",
    "particle_warp_oracle": "Particle-guided warp, GT future particles",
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


def _ci(ci: Any, nd: int = 1, unit: str = "") -> str:
    """``[lo, hi]`` of a 95% bootstrap interval, or ``[n/a]``."""
    if not ci or not all(_defined(v) for v in ci):
        return "[n/a]"
    return f"[{ci[0]:+.{nd}f}{unit}, {ci[1]:+.{nd}f}{unit}]"


def _pct_ci(x: Any, ci: Any) -> str:
    return f"{_pct(x)} {_ci(ci)}" if _defined(x) else "n/a"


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
        f"| Method | PSNR↑ | PSNR − persistence [95% CI] | SSIM↑ | LPIPS↓ | Motion PSNR↑ | pixels worse than "
        f"persistence↓ | frames | {PAPER}: PSNR / SSIM / LPIPS / motion |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in m["rows"].items():
        d = row.get("psnr_vs_persistence")
        delta = f"{d:+.3f} dB {_ci(row.get('psnr_vs_persistence_ci95'), 3)}" if _defined(d) else "n/a"
        delta = "—" if name == "persistence" else delta
        lines.append(
            f"| {ROW_NAMES[name]} | {_pm(row, 'psnr', 3)} | {delta} | "
            f"{_pm(row, 'ssim', 4)} | {_pm(row, 'lpips', 4)} | "
            f"{_pm(row, 'motion_psnr', 3)} | "
            f"{mask_free_report.share(row.get('px_worse_than_persistence'))} | "
            f"{row['n_frames']} | {PAPER_VIDEO.get(name, '—')} |"
        )
    return [
        *lines,
        "",
        f"*Pixels worse than persistence*: the share of future pixels whose error exceeds persistence's by "
        f"more than {WORSE_MARGIN} levels (mean over channels), averaged over clips.",
    ]


def trajectory_table(m: dict[str, Any]) -> list[str]:
    lines = [
        "### Particle trajectories (error reduction over persistence)",
        "",
        "| Protocol | windows | persistence error | model error | reduction [95% CI] | 3-seed range | "
        f"{PAPER} |",
        "|---|---|---|---|---|---|---|",
    ]
    for proto, t in m["trajectory"].items():
        s = m["seeds"][proto]
        lines.append(
            f"| {proto} | {t['windows']} | {_f(t['persistence_error'], 4)} | {_f(t['model_error'], 4)} | "
            f"{_pct_ci(t['reduction_pct'], t.get('ci95'))} | [{_pct(s['min'])}, {_pct(s['max'])}] | "
            f"{'21.0% [20.6, 21.4]' if proto == 'standard' else '—'} |"
        )
    return lines


BASELINE_NAMES = {"constant_velocity": "constant velocity (0 parameters)", "text_free": "text-free dynamics"}
VERDICT_NAMES = {"constant_velocity": "constant velocity", "text_free": "the text-free control"}


def baseline_table(m: dict[str, Any]) -> list[str]:
    """The stronger baselines beside persistence, and how far the model gets below each."""
    lines = [
        "### Stronger baselines (reduction over persistence; the model's reduction below the baseline)",
        "",
        "| Protocol | baseline | error | baseline's reduction [95% CI] | model below it [95% CI] |",
        "|---|---|---|---|---|",
    ]
    for proto, t in m["trajectory"].items():
        for name, b in t.get("baselines", {}).items():
            if not b.get("available", True):
                lines.append(f"| {proto} | {BASELINE_NAMES[name]} | not available | n/a | n/a |")
                continue
            lines.append(
                f"| {proto} | {BASELINE_NAMES[name]} | {_f(b['error'], 4)} | "
                f"{_pct_ci(b['reduction_pct'], b['ci95'])} | "
                f"{_pct_ci(b['model_reduction_pct'], b['model_ci95'])} |"
            )
    reasons = {
        b["reason"]
        for t in m["trajectory"].values()
        for b in t.get("baselines", {}).values()
        if "reason" in b
    }
    lines += ["", *(f"Not available: {r}." for r in sorted(reasons))] if reasons else []
    budgets = m.get("dynamics_budgets") or {}
    if budgets:
        cells = [
            f"{n} {b['steps']} steps × batch {b['batch']} (seed {b['seed']})" for n, b in budgets.items()
        ]
        lines += ["", "Dynamics budgets: " + "; ".join(cells) + "."]
        main = budgets.get("main", {}).get("steps")
        short = [n for n, b in budgets.items() if main and b["steps"] < main and not n.startswith("loro_")]
        if short:
            lines.append(
                f"{', '.join(short)} trained fewer steps than the main model ({main}): their figures are not "
                "like-for-like with it (a shorter budget alone can make a control look worse)."
            )
    return lines


def language_headline(m: dict[str, Any]) -> list[str]:
    """The headline language figure: what text adds over the text-free control, or why it is missing
    and what the shuffled gap does and does not show."""
    lang = m["language"]
    if all(_defined(lang[p].get("text_adds_pct")) for p in lang):
        cells = [f"{p}: **{_pct(lang[p]['text_adds_pct'])}** {_ci(lang[p]['text_adds_ci95'])}" for p in lang]
        return [
            "**Text adds over the text-free control** (the same dynamics trained on the empty string; "
            "100 · (e_text_free − e) / e_text_free): " + "; ".join(cells) + ".",
        ]
    return [
        "**The text-free control is missing from this checkpoint** (retrain the dynamics stage to get "
        "it), so there is no figure for what text adds over a text-free model of the same budget. The "
        "shuffled gap below shows that this model *uses* its text (a wrong instruction raises its error); "
        "it does not show that text helps beyond what the context motion alone gives, and it is not a "
        "comparison with a text-free model.",
    ]


def language_table(m: dict[str, Any]) -> list[str]:
    lines = [
        "### Language controls (correct-vs-shuffled gap: relative trajectory-error increase)",
        "",
        *language_headline(m),
        "",
        "| Protocol | correct text [95% CI] | kinematic pseudo-text | random label | "
        f"{PAPER}: annotation / pseudo / random |",
        "|---|---|---|---|---|",
    ]
    for proto, ctl in m["language"].items():
        cells = [
            _pct_ci(ctl[k]["gap_pct"], ctl[k].get("ci95")) if k in ctl else "n/a"
            for k in ("shuffled", "pseudo_text", "random_label")
        ]
        lines.append(f"| {proto} | {' | '.join(cells)} | {' / '.join(PAPER_LANGUAGE.values())} |")
    adds = [(p, k, c[k]) for p, c in m["language"].items() for k in ("pseudo_text", "random_label") if k in c]
    if any(_defined(r.get("adds_pct")) for _, _, r in adds):
        cells = [f"{k} ({p}) {_pct_ci(r.get('adds_pct'), r.get('adds_ci95'))}" for p, k, r in adds]
        lines += ["", "What each control's text adds over the text-free control: " + "; ".join(cells) + "."]
    return [*lines, "", *by_seed_table(m), *text_rows_table(m)]


BY_SEED_SOURCES = {"text": "instruction", "pseudo_text": "pseudo-text", "random_label": "random label"}


def by_seed_table(m: dict[str, Any]) -> list[str]:
    """What the instruction and each control add over the text-free run of the same seed and budget,
    per seed and their mean, beside two text-free runs' own difference (the noise of one run)."""
    rows = {p: c["by_seed"] for p, c in m["language"].items() if c.get("by_seed")}
    if not rows:
        return []
    seeds = next(iter(rows.values()))["seeds"]
    lines = [
        "#### Adds over the text-free run of the same seed (" + ", ".join(seeds) + "; mean)",
        "",
        "Every control is trained beside each of the main model's seeds, on that seed's budget. "
        "The mean's interval resamples the same clips for every seed. The last column is what one "
        "text-free run adds over another of the same recipe and budget (two extra seeds): a "
        "difference that size is one run's noise, not language.",
        "",
        "| Protocol | "
        + " | ".join(BY_SEED_SOURCES.values())
        + " | text-free run vs text-free run [95% CI] |",
        "|---|---|---|---|---|",
    ]
    for proto, b in rows.items():
        cells = []
        for key in BY_SEED_SOURCES:
            adds = b[key]["adds_pct"]
            per = " / ".join(_pct(adds.get(s)) for s in seeds)
            mean = _pct_ci(b[key]["mean_adds_pct"], b[key].get("mean_adds_ci95"))
            cells.append(f"{per} (mean **{mean}**)")
        pair = b.get("text_free_pair")
        null = (
            "n/a"
            if pair is None
            else f"{_pct_ci(pair['reduction_pct'], pair['ci95'])} ({' vs '.join(pair['seeds'][::-1])})"
        )
        lines.append(f"| {proto} | {' | '.join(cells)} | {null} |")
    return [*lines, ""]


TEXT_ROWS = {
    "empty": "empty string",
    "shuffled": "shuffled (any clip)",
    "other_intent": "shuffled, another intent only",
    "sibling": "same-context sibling's text",
    "template_wording": "own task, every in-template wording",
    "heldout_wording": "own task, every held-out wording",
}


def text_rows_table(m: dict[str, Any]) -> list[str]:
    """The main model under each text input: error and gap over its correct text (+ CI, draw spread)."""
    lines = [
        "#### The main model under other text inputs (gap over its correct text)",
        "",
        "| Protocol | input | windows | error | gap [95% CI] | gap over draws: min / max |",
        "|---|---|---|---|---|---|",
    ]
    for proto, ctl in m["language"].items():
        rows = ctl.get("text_rows", {})
        if "correct" in rows:
            lines.append(
                f"| {proto} | correct text | {rows['correct']['windows']} | "
                f"{_f(rows['correct']['error'], 4)} | — | — |"
            )
        for key, label in TEXT_ROWS.items():
            r = rows.get(key)
            if r is None or not r["windows"]:
                continue
            spread = (
                f"{_pct(r['gap_min'])} / {_pct(r['gap_max'])} ({r['draws']} draws)" if "draws" in r else "—"
            )
            lines.append(
                f"| {proto} | {label} | {r['windows']} | {_f(r['error'], 4)} | "
                f"{_pct_ci(r['gap_pct'], r['ci95'])} | {spread} |"
            )
    lines += [
        "",
        "*Another intent only*: each clip's text is drawn from clips whose skill + direction / object / "
        "action differs from its own, so no paraphrase of the correct instruction is drawn (the plain "
        "shuffle can draw one). *Sibling*: counterfactual clips only, the mean over the other instructions "
        "of the same context. The empty string is an input change for the same model, not the trained "
        "text-free control.",
    ]
    return lines


TYPE_NAMES = {
    "move": "direction move",
    "reach": "reach object",
    "push": "push",
    "gripper": "gripper open/close",
    "reach_lift": "reach, then lift (two-phase)",
    "other": "other (no SimVRS template)",
}


def type_table(m: dict[str, Any]) -> list[str]:
    """Per instruction type: each baseline's and the model's error, the model's reduction [CI]."""
    by_type = m.get("by_instruction_type") or {}
    lines = [
        "### Per instruction type (trajectory error; the model's reduction over persistence)",
        "",
        "| Protocol | type | windows | persistence | constant velocity | text-free | model | "
        "model reduction [95% CI] | model below constant velocity [95% CI] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for proto, types in by_type.items():
        for kind, r in types.items():
            cv = r["model"]["vs"]["constant_velocity"]
            lines.append(
                f"| {proto} | {TYPE_NAMES.get(kind, kind)} | {r['windows']} | "
                f"{_f(r['persistence']['error'], 4)} | "
                f"{_f(r['constant_velocity']['error'], 4)} | {_f(r['text_free']['error'], 4)} | "
                f"{_f(r['model']['error'], 4)} | "
                f"{_pct_ci(r['model']['reduction_pct'], r['model']['ci95'])} | "
                f"{_pct_ci(cv['reduction_pct'], cv['ci95'])} |"
            )
    return lines


def phrasing_table(m: dict[str, Any]) -> list[str]:
    """In-template against held-out phrasing (verbs and words no training clip used): what text adds
    over the text-free control in each, and the share of the in-template gain kept — first on the same
    clips in both wordings (the figure to read), then on the clips the split worded each way."""
    by = m.get("by_phrasing") or {}
    if not by:
        return []
    lines = [
        "### Held-out phrasing (test instructions worded with verbs and modifiers never used in training)",
        "",
    ]
    paired = {p: r["paired"] for p, r in by.items() if r.get("paired")}
    if paired:
        lines += [
            "The same clips in both wordings (each clip's own task worded every in-template and every "
            "held-out way, the mean over the wordings; text adds over the text-free control):",
            "",
            "| Protocol | windows | in-template wording adds | held-out wording adds | share kept [95% CI] |",
            "|---|---|---|---|---|",
        ]
        for proto, x in paired.items():
            lines.append(
                f"| {proto} | {x['windows']} | {_pct(x['template_adds_pct'])} | "
                f"{_pct(x['heldout_adds_pct'])} | {_pct_ci(x['retention_pct'], x['retention_ci95'])} |"
            )
        lines += ["", "The clips as the split worded them (different clips in each set, so which clips were "
                  "worded which way also moves the share):", ""]  # fmt: skip
    lines += [
        "| Protocol | phrasing | windows | model | text-free | text adds [95% CI] |",
        "|---|---|---|---|---|---|",
    ]
    for proto, r in by.items():
        for kind in ("template", "heldout"):
            if kind in r:
                x = r[kind]
                lines.append(
                    f"| {proto} | {'in-template' if kind == 'template' else 'held-out'} | {x['windows']} | "
                    f"{_f(x['model_error'], 4)} | {_f(x['text_free_error'], 4)} | "
                    f"{_pct_ci(x['text_adds_pct'], x['text_adds_ci95'])} |"
                )
    kept = [f"{p}: {_pct(r['retention_pct'])}" for p, r in by.items() if _defined(r.get("retention_pct"))]
    if kept:
        lines += ["", "Share of the in-template gain kept with held-out phrasing (the two sets are different "
                  "clips): " + "; ".join(kept) + "."]  # fmt: skip
    return lines


def object_table(m: dict[str, Any]) -> list[str]:
    """The scene's objects: the model's object rollout beside persistence (objects held still)."""
    by = m.get("objects") or {}
    if not by:
        return []
    lines = [
        "### Object particles (the scene's objects, rolled out with the parts; beside holding them still)",
        "",
        "| Windows | n | persistence | model | reduction [95% CI] |",
        "|---|---|---|---|---|",
    ]
    names = {"all": "all with objects", "moved": "an object moves (pushed)"}
    for key, r in by.items():
        lines.append(
            f"| {names.get(key, key)} | {r['windows']} | {_f(r['persistence_error'], 4)} | "
            f"{_f(r['model_error'], 4)} | {_pct_ci(r['reduction_pct'], r['ci95'])} |"
        )
    moved = by.get("moved", {})
    verdict = _verdicts([("holding the objects still", moved.get("reduction_pct"), moved.get("ci95"))])
    if moved:
        lines += ["", f"Where an object moves, the model {verdict}."]
    return lines


def _verdict(name: str, red: Any, ci: Any) -> str | None:
    """How the model stands against one reference, in words (None where it is clearly better)."""
    if not _defined(red):
        return None
    lo, hi = ci if ci and all(_defined(v) for v in ci) else (None, None)
    if red < 0:
        sure = "the interval excludes 0" if hi is not None and hi < 0 else "within the interval's noise"
        return f"**loses to {name}** ({_pct(red)} {_ci(ci)}; {sure})"
    if lo is not None and lo < 0:
        return f"is not distinguishable from {name} ({_pct(red)} {_ci(ci)})"
    return None


def _verdicts(refs: list[tuple[str, Any, Any]]) -> str:
    said, beaten = [], []
    for name, red, ci in refs:
        verdict = _verdict(name, red, ci)
        if verdict:
            said.append(verdict)
        elif _defined(red):
            beaten.append(name)
    intervals = "every interval" if len(beaten) > 1 else "interval"
    parts = [*said, *([f"beats {' and '.join(beaten)} ({intervals} above 0)"] if beaten else [])]
    return "; ".join(parts) or "has no reference to compare with"


def _loss_size(r: dict[str, Any], said: str) -> str:
    """Where a type's verdict has a loss, the errors it compares in pixels of the 128² frame: a
    loss of hundreds of percent to persistence can be a fraction of a pixel."""
    if "loses to" not in said:
        return ""
    errs = {"the model": r["model"]["error"], "persistence": r["persistence"]["error"]}
    errs.update({VERDICT_NAMES[n]: r[n]["error"] for n in ("constant_velocity", "text_free")})
    cells = [f"{name} {err * IMAGE_SIZE:.2f}" for name, err in errs.items() if _defined(err)]
    return f" Mean position error in px: {', '.join(cells)}."


def losses_section(m: dict[str, Any]) -> list[str]:
    """Where the model loses (to persistence, constant velocity, the text-free control), said plainly,
    per protocol and per instruction type; the figure is the model's reduction below the reference."""
    lines = ["### Where the model loses", ""]
    for proto, t in m["trajectory"].items():
        base = t.get("baselines", {})
        refs = [("persistence", t["reduction_pct"], t.get("ci95"))]
        refs += [
            (VERDICT_NAMES[n], b["model_reduction_pct"], b["model_ci95"])
            for n, b in base.items()
            if b.get("available")
        ]
        lines.append(f"- **{proto}**: the model {_verdicts(refs)}.")
        for kind, r in (m.get("by_instruction_type") or {}).get(proto, {}).items():
            refs = [("persistence", r["model"]["reduction_pct"], r["model"]["ci95"])]
            refs += [
                (VERDICT_NAMES[n], v["reduction_pct"], v["ci95"])
                for n, v in r["model"]["vs"].items()
                if _defined(v["reduction_pct"])
            ]
            said = _verdicts(refs)
            lines.append(
                f"  - {TYPE_NAMES.get(kind, kind)} ({r['windows']} windows): {said}.{_loss_size(r, said)}"
            )
    if not any(
        t.get("baselines", {}).get("text_free", {}).get("available") for t in m["trajectory"].values()
    ):
        lines += [
            "",
            "The text-free control is not available, so no statement here says whether the model beats it.",
        ]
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


def _decoded_in(m: dict[str, Any]) -> str:
    """``, frames decoded in bfloat16`` (the committed metrics' precision) or ``… in float32``; nothing
    for metrics written before the precision was recorded."""
    precision = m.get("decode_precision")
    return f", frames decoded in {precision}" if precision else ""


def write_report(m: dict[str, Any], out: Path) -> Path:
    """Write report.md (and its plots) next to metrics.json."""
    pics = plots(m, out)
    te = m.get("test_evaluation", {})
    lines = [
        f"# AcrossVAM evaluation — {m['data']} ({m['split']})",
        "",
        f"Checkpoint `{m['checkpoint_path']}` (hash `{m['checkpoint']}`); {m['n_clips']} windows "
        f"{'without masks (stand-in truth, below)' if 'truth' in m else 'with masks'}; "
        f"evaluated in {m['seconds']} s{_decoded_in(m)}.",
        "",
        *mask_free_report.report_lines(m),
    ]
    if te and not te.get("first"):
        lines += [
            f"Note: this checkpoint's test split was first evaluated at {te['first_at']}; "
            "this is a re-run of the same frozen model, not a new selection.",
            "",
        ]
    tables = (
        video_table,
        trajectory_table,
        losses_section,
        baseline_table,
        language_table,
        type_table,
        phrasing_table,
        object_table,
    )
    for table in (*tables, robot_table, proposal_table):
        lines += [*table(m), ""]
    lines += ["", "Definitions: docs/metrics.md. Oracles are upper bounds, not deployable methods.", ""]
    if any("n/a" in line for line in lines):
        lines += [UNDEFINED_NOTE, ""]
    lines += [f"![{p}]({p})" for p in pics]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
