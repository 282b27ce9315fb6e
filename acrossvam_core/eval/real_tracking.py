"""Do mask-free particles follow a real robot? The gripper track against DROID's end-effector speed.

For each DROID episode (all frames of one camera view, centre-cropped and resized like the import),
the proposal encoder and the tracker give a gripper track. Its per-frame image speed
``‖p_t − p_{t−1}‖`` is compared with the end-effector speed ``‖x_t − x_{t−1}‖`` from the episode's
``states`` (cartesian position, metres) by Spearman's rank correlation, per episode and pooled over
episodes. The image speed is a projection of the 3-D speed, so ρ = 1 is not expected even for a
perfect tracker; ρ near 0 means the track does not follow the gripper.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr
from tqdm import tqdm

from acrossvam_core.data.droid import find_episodes, read_annotation, read_video
from acrossvam_core.data.importing import square_resize
from acrossvam_core.model.proposals import propose
from acrossvam_core.model.tracking import track
from acrossvam_core.model.world_model import AcrossVAM
from acrossvam_core.sources import require_proposal_encoder

GRIPPER = 2


def _rho(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def gripper_speed_correlation(
    model: AcrossVAM, src: str | Path, *, view: int = 0, progress: bool = True
) -> dict[str, Any]:
    """Per-episode and pooled Spearman ρ between gripper-track image speed and end-effector speed."""
    require_proposal_encoder(model)
    assert model.proposals is not None
    protos = model.proposals.prototypes.numpy()
    episodes: dict[str, Any] = {}
    pooled_track, pooled_ee = [], []
    for ep in tqdm(
        find_episodes(Path(src), view), desc="DROID tracking", unit="episode", disable=not progress
    ):
        ann = read_annotation(ep.annotation)
        frames, fps = read_video(ep.video)
        states = np.asarray(ann["states"], np.float64)
        n = min(len(frames), len(states))
        frames = square_resize(frames[:n])
        tracks = track(
            propose(model.proposals, model.codec, frames), protos, alignment=model.config.alignment
        )
        pos = tracks.geometry[:, GRIPPER, :2].astype(np.float64)
        seen = tracks.geometry[:, GRIPPER, 5] > 0
        v_track = np.linalg.norm(np.diff(pos, axis=0), axis=-1)
        v_ee = np.linalg.norm(np.diff(states[:n, :3], axis=0), axis=-1)
        both = seen[1:] & seen[:-1]
        rho = _rho(v_track[both], v_ee[both])
        episodes[f"{ep.split}/{ep.episode}"] = {
            "frames": int(n),
            "fps": fps,
            "spearman_rho": rho,
            "gripper_visible_frames": int(seen.sum()),
            "mean_gripper_confidence": float(tracks.confidence[:, GRIPPER].mean()),
            "track_speed": v_track.round(5).tolist(),
            "ee_speed": v_ee.round(5).tolist(),
        }
        # Pool ranks within an episode so camera and speed scales of different episodes do not mix.
        if both.sum() >= 3:
            pooled_track.append(_ranks(v_track[both]))
            pooled_ee.append(_ranks(v_ee[both]))
    raw_t = [np.asarray(e["track_speed"]) for e in episodes.values()]
    raw_e = [np.asarray(e["ee_speed"]) for e in episodes.values()]
    pooled = _rho(np.concatenate(raw_t), np.concatenate(raw_e)) if raw_t else float("nan")
    within = _rho(np.concatenate(pooled_track), np.concatenate(pooled_ee)) if pooled_track else float("nan")
    rhos = [e["spearman_rho"] for e in episodes.values()]
    return {
        "view": view,
        "episodes": episodes,
        "pooled_spearman_rho": pooled,
        "pooled_within_episode_rank_rho": within,
        "median_episode_rho": float(np.nanmedian(rhos)) if rhos else float("nan"),
        "definition": "Spearman rho of per-frame |dp| of the gripper track (image units) vs |dx| of "
        "the end effector (states[:, :3], metres); pooled: all frames of all episodes together; "
        "within-episode-rank: the same on ranks taken inside each episode",
    }


def write_tracking_report(result: dict[str, Any], out: str | Path) -> Path:
    """``droid_tracking.json`` and ``droid_tracking.png`` (both speeds per episode, max-scaled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "droid_tracking.json").write_text(json.dumps(result, indent=1))
    eps = result["episodes"]
    fig, axes = plt.subplots(len(eps), 1, figsize=(7, 1.6 * len(eps)), squeeze=False)
    for ax, (name, e) in zip(axes[:, 0], eps.items(), strict=True):
        for key, label in (("ee_speed", "end effector |dx|"), ("track_speed", "gripper track |dp|")):
            v = np.asarray(e[key])
            ax.plot(v / (v.max() or 1), label=label, lw=1)
        ax.set_title(f"{name}: Spearman rho {e['spearman_rho']:+.2f}", fontsize=8)
        ax.set_yticks([])
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("frame")
    fig.tight_layout()
    fig.savefig(out / "droid_tracking.png", dpi=110)
    plt.close(fig)
    return out / "droid_tracking.json"


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks scaled to [0, 1] within one episode."""
    r = np.argsort(np.argsort(x)).astype(np.float64)
    return r / max(len(x) - 1, 1)
