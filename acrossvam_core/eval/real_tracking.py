"""Do mask-free particles follow a real robot? The gripper track against DROID's end-effector speed.

For each DROID episode and camera view (all frames, fitted into 128² like the import: letterbox by
default), the proposal encoder and the tracker give a gripper track. Its per-step image speed
``‖p_t − p_{t−1}‖`` is compared with the end-effector speed ``‖x_t − x_{t−1}‖`` from the episode's
``states`` (cartesian position, metres) by Spearman's rank correlation. The image speed is a
projection of the 3-D speed, so ρ = 1 is not expected even for a perfect tracker; ρ near 0 means
the track does not follow the gripper.

Beside every ρ stands a zero-parameter baseline: the whole-image mean absolute frame difference
``mean |I_t − I_{t−1}|`` of the source frames (full resolution, as decoded), which follows the end
effector wherever the arm is most of what moves. A track that does not beat it is not tracking yet.

Steps where the gripper is not seen (its track has no mask in either frame) are left out of the
track's ρ — per episode and pooled alike — and the baseline is given on the same steps
(``frame_difference_rho``) and on every step (``frame_difference_rho_all_steps``: the figure
``../shared/checks/trivial_baselines.py droid`` prints). The headline is the ρ of ranks taken
within each episode and pooled over episodes, per view: speed scales of different scenes never mix.
The wrist camera (DROID's view 2) carries the gripper with it — its image speed is camera motion —
so it is reported apart and never in the headline.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import rankdata, spearmanr
from tqdm import tqdm

from acrossvam_core.data.droid import (
    DROID_WRIST_VIEWS,
    DroidEpisode,
    DroidOptions,
    find_episodes,
    read_annotation,
    read_video,
    source_views,
)
from acrossvam_core.data.importing import WRIST, fit_frames
from acrossvam_core.model.proposals import propose
from acrossvam_core.model.tracking import track
from acrossvam_core.model.world_model import AcrossVAM
from acrossvam_core.sources import require_proposal_encoder

GRIPPER = 2
MIN_STEPS = 3  # fewer steps than this give no rho
DEFINITION = (
    "Spearman rho of per-step |dp| of the gripper track (image units) vs |dx| of the end effector "
    "(states[:, :3], metres), on the steps where the gripper is seen in both frames; "
    "frame_difference: the whole-image mean absolute difference of consecutive source frames, on "
    "the same steps (and on all steps); within_episode_rank: ranks (average ranks / count) taken "
    "inside each episode, then pooled; pooled: raw values of all episodes together"
)


def _rho(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < MIN_STEPS or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks scaled by the count, within one episode (as the trivial-baseline check)."""
    return rankdata(x) / len(x)


def frame_difference(frames: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) uint8 → (N − 1,) whole-image mean absolute difference of consecutive frames."""
    f = frames.astype(np.float32)
    return np.array([np.abs(f[t] - f[t - 1]).mean() for t in range(1, len(f))], np.float64)


def episode_tracking(model: AcrossVAM, ep: DroidEpisode, fit: str) -> dict[str, Any]:
    """One episode's view: track, end-effector and frame-difference speeds, the seen steps, ρs."""
    assert model.proposals is not None
    ann = read_annotation(ep.annotation)
    frames, fps = read_video(ep.video)
    states = np.asarray(ann["states"], np.float64)
    n = min(len(frames), len(states))
    fd = frame_difference(frames[:n])
    tracks = track(
        propose(model.proposals, model.codec, fit_frames(frames[:n], fit)),
        model.proposals.prototypes.cpu().numpy(),
        alignment=model.config.alignment,
    )
    pos = tracks.geometry[:, GRIPPER, :2].astype(np.float64)
    seen = tracks.geometry[:, GRIPPER, 5] > 0
    v_track = np.linalg.norm(np.diff(pos, axis=0), axis=-1)
    v_ee = np.linalg.norm(np.diff(states[:n, :3], axis=0), axis=-1)
    both = seen[1:] & seen[:-1]
    return {
        "frames": int(n),
        "fps": fps,
        "spearman_rho": _rho(v_track[both], v_ee[both]),
        "frame_difference_rho": _rho(fd[both], v_ee[both]),
        "frame_difference_rho_all_steps": _rho(fd, v_ee),
        "steps": int(n - 1),
        "seen_steps": int(both.sum()),
        "gripper_visible_frames": int(seen.sum()),
        "mean_gripper_confidence": float(tracks.confidence[:, GRIPPER].mean()),
        "track_speed": v_track.round(7).tolist(),
        "ee_speed": v_ee.round(9).tolist(),
        "frame_difference": fd.round(6).tolist(),
        "seen": both.astype(int).tolist(),
    }


def pooled(episodes: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The within-episode-rank and raw pooled ρ of the track and of frame differencing (same seen
    steps, and all steps), and how many episodes the track beats frame differencing in."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("t", "e", "f", "fa", "ea", "rt", "re", "rf")}
    cols |= {"rfa": [], "rea": []}
    for e in episodes.values():
        t, ee, fd = (np.asarray(e[k]) for k in ("track_speed", "ee_speed", "frame_difference"))
        seen = np.asarray(e["seen"], bool)
        if len(ee) >= MIN_STEPS:
            cols["fa"].append(fd)
            cols["ea"].append(ee)
            cols["rfa"].append(_ranks(fd))
            cols["rea"].append(_ranks(ee))
        if seen.sum() >= MIN_STEPS:
            for k, v in (("t", t), ("e", ee), ("f", fd)):
                cols[k].append(v[seen])
                cols[f"r{k}"].append(_ranks(v[seen]))

    def rho(a: str, b: str) -> float:
        return _rho(np.concatenate(cols[a]), np.concatenate(cols[b])) if cols[a] else float("nan")

    pairs = [(e["spearman_rho"], e["frame_difference_rho"]) for e in episodes.values()]
    scored = [(t, f) for t, f in pairs if np.isfinite(t) and np.isfinite(f)]
    return {
        "within_episode_rank_rho": rho("rt", "re"),
        "frame_difference_within_episode_rank_rho": rho("rf", "re"),
        "frame_difference_within_episode_rank_rho_all_steps": rho("rfa", "rea"),
        "pooled_rho": rho("t", "e"),
        "frame_difference_pooled_rho": rho("f", "e"),
        "episodes_scored": len(cols["t"]),
        "episodes_track_beats_frame_difference": sum(t > f for t, f in scored),
        "episodes_compared": len(scored),
        "seen_steps": int(sum(len(x) for x in cols["t"])),
        "steps": int(sum(e["steps"] for e in episodes.values())),
    }


def gripper_speed_correlation(
    model: AcrossVAM,
    src: str | Path,
    *,
    views: Sequence[int] | None = None,
    fit: str = "letterbox",
    wrist_views: Sequence[int] = DROID_WRIST_VIEWS,
    progress: bool = True,
) -> dict[str, Any]:
    """Per view: per-episode and pooled ρ of the gripper track and of frame differencing against
    the end-effector speed; the headline (within-episode ranks) over the static views."""
    require_proposal_encoder(model)
    src = Path(src)
    opts = DroidOptions(fit=fit, wrist_views=tuple(wrist_views))
    chosen = source_views(src, views)
    jobs = [ep for v in chosen for ep in find_episodes(src, v)]
    per_view: dict[str, dict[str, Any]] = {
        str(v): {"camera": opts.camera(v), "in_headline": opts.camera(v) != WRIST, "episodes": {}}
        for v in chosen
    }
    for ep in tqdm(jobs, desc="DROID tracking", unit="episode-view", disable=not progress):
        per_view[str(ep.view)]["episodes"][f"{ep.split}/{ep.episode}"] = episode_tracking(model, ep, fit)
    for v in per_view.values():
        v.update(pooled(v["episodes"]))
        rhos = [e["spearman_rho"] for e in v["episodes"].values() if np.isfinite(e["spearman_rho"])]
        v["median_episode_rho"] = float(np.median(rhos)) if rhos else float("nan")
    keys = (
        "within_episode_rank_rho",
        "frame_difference_within_episode_rank_rho",
        "frame_difference_within_episode_rank_rho_all_steps",
        "episodes_track_beats_frame_difference",
    )
    headline = {
        name: {k: v[k] for k in (*keys, "episodes_compared")}
        for name, v in per_view.items()
        if v["in_headline"]
    }
    return {
        "fit": fit,
        "views": per_view,
        "headline": headline,
        "wrist_views": [int(v) for v, r in per_view.items() if not r["in_headline"]],
        "definition": DEFINITION,
        "wrist_note": "a wrist camera carries the gripper with it: its image speed is camera motion, "
        "so wrist views are reported apart and never in the headline",
    }


def write_tracking_report(result: dict[str, Any], out: str | Path) -> Path:
    """``droid_tracking.json`` and ``droid_tracking.png`` (per episode and view: the end-effector,
    track and frame-difference speeds, each max-scaled; unseen track steps left blank)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "droid_tracking.json").write_text(json.dumps(_json_safe(result), indent=1, allow_nan=False))
    views = result["views"]
    names = sorted({n for v in views.values() for n in v["episodes"]})
    size = (4.2 * len(views), 1.5 * len(names))
    fig, axes = plt.subplots(len(names), len(views), figsize=size, squeeze=False)
    for col, (view, v) in enumerate(views.items()):
        for row, name in enumerate(names):
            ax, e = axes[row, col], v["episodes"].get(name)
            ax.set_yticks([])
            if e is None:
                ax.set_axis_off()
                continue
            track_v = np.where(np.asarray(e["seen"], bool), e["track_speed"], np.nan)
            for vals, label in (
                (e["ee_speed"], "end effector |dx|"),
                (track_v, "gripper track |dp|"),
                (e["frame_difference"], "frame difference"),
            ):
                a = np.asarray(vals, np.float64)
                ax.plot(a / (np.nanmax(a) or 1), label=label, lw=1)
            ax.set_title(
                f"{name} view {view} ({v['camera']}): track {e['spearman_rho']:+.2f}, "
                f"frame diff {e['frame_difference_rho']:+.2f}",
                fontsize=7,
            )
    axes[0, 0].legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "droid_tracking.png", dpi=100)
    plt.close(fig)
    return out / "droid_tracking.json"


def _json_safe(x: Any) -> Any:
    """``x`` with NaN (an undefined ρ) as None, so the file is strict JSON."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x
