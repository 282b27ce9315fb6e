"""Language controls on a synthetic case with a known answer.

Every window holds still for the 4 context frames, then moves in the direction its instruction names,
so only the text can tell the future apart (like SimVRS's counterfactual protocol). A model trained on
the correct text must lose accuracy when the text is shuffled; models trained on kinematic pseudo-text
(here always "stays still") or on random labels cannot use the text, so their gaps stay near zero.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acrossvam_core.common import text_sources
from acrossvam_core.common.windows import WindowSet, per_window_error, rollout_all
from acrossvam_core.data.simvrs.instructions import parse_instruction, phrasing_sets
from acrossvam_core.eval.trajectory import evaluate_trajectories
from acrossvam_core.model.dynamics import ParticleDynamics
from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
from acrossvam_core.model.world_model import AcrossVAM, build_model
from acrossvam_core.train.config import StageSchedule
from acrossvam_core.train.loop import StageRun
from acrossvam_core.train.stages import TrajectoryBank, train_dynamics

DIRS = {
    "move the gripper left": (-1, 0),
    "move the gripper right": (1, 0),
    "move the gripper up": (0, -1),
    "move the gripper down": (0, 1),
}


def _windows(n: int, seed: int) -> tuple[np.ndarray, list[str]]:
    rng = np.random.default_rng(seed)
    texts = [list(DIRS)[i % 4] for i in range(n)]
    y = np.zeros((n, 9, 3, 6), np.float32)
    start = rng.uniform(0.3, 0.7, (n, 1, 3, 2))
    y[..., :2] = start
    y[..., 2:4], y[..., 4], y[..., 5] = 0.1, 1.5, 1.0
    for i, t in enumerate(texts):
        for k in range(5):
            y[i, 4 + k, :, :2] += 0.02 * (k + 1) * np.array(DIRS[t], np.float32)
    return y, texts


def _train(net: ParticleDynamics, y: np.ndarray, e: np.ndarray, yv: np.ndarray, ev: np.ndarray) -> None:
    sched = StageSchedule(steps=250, batch=32, lr=3e-3, eval_every=125, warmup=10)
    tb = TrajectoryBank([str(i) for i in range(len(y))], torch.from_numpy(y), torch.from_numpy(e).float())
    vb = TrajectoryBank([str(i) for i in range(len(yv))], torch.from_numpy(yv), torch.from_numpy(ev).float())
    train_dynamics(net, tb, vb, StageRun(sched, seed=0, bf16=False, progress=False))


@pytest.fixture(scope="module")
def trained() -> tuple[AcrossVAM, TextEmbeddingCache]:
    """The tiny model trained on the direction texts, with pseudo-text, random-label and text-free
    dynamics trained alike."""
    torch.manual_seed(0)
    model = build_model("tiny")
    text = TextEmbeddingCache(build_text_tower("minilm"))
    rand = TextEmbeddingCache(build_text_tower("random-label", dim=model.config.dynamics.text_dim))
    y, texts = _windows(96, 0)
    yv, tv = _windows(32, 1)
    _train(model.dynamics, y, text.encode(texts), yv, text.encode(tv))
    pseudo = ParticleDynamics(model.config.dynamics)
    _train(pseudo, y, text.encode(text_sources.pseudo_text(y)), yv, text.encode(text_sources.pseudo_text(yv)))
    labels = ParticleDynamics(model.config.dynamics)
    _train(
        labels,
        y,
        rand.encode(text_sources.random_labels(96, 0)),
        yv,
        rand.encode(text_sources.random_labels(32, 1)),
    )
    free = ParticleDynamics(model.config.dynamics)
    _train(free, y, text.encode(text_sources.text_free(96)), yv, text.encode(text_sources.text_free(32)))
    model.variants["pseudo_text"], model.variants["random_label"] = pseudo, labels
    model.variants["text_free"] = free
    return model, text


@pytest.fixture(scope="module")
def results(trained: tuple[AcrossVAM, TextEmbeddingCache]) -> dict:
    model, text = trained
    yt, tt = _windows(48, 2)
    ws = WindowSet([f"w{i}" for i in range(48)], ["synthetic"] * 48, ["counterfactual"] * 48, yt, tt)
    return evaluate_trajectories(model, ws, text=text)


def test_controls_come_out_in_the_expected_order(results: dict) -> None:
    lang = results["language"]["counterfactual"]
    shuffled, pseudo, labels = (lang[k]["gap_pct"] for k in ("shuffled", "pseudo_text", "random_label"))
    assert shuffled > 20.0, f"the text-conditioned model must depend on its text (gap {shuffled:.1f}%)"
    assert pseudo == pytest.approx(0.0, abs=1e-6), "constant pseudo-text carries nothing to shuffle"
    assert abs(labels) < shuffled / 4, f"random labels must stay near zero ({labels:.1f}% vs {shuffled:.1f}%)"
    traj = results["trajectory"]["counterfactual"]
    assert traj["reduction_pct"] > 30.0, "with the right text the model must beat persistence"


def test_heldout_wording_is_scored_on_the_same_windows(trained: tuple[AcrossVAM, TextEmbeddingCache]) -> None:
    """A split with held-out phrasing gets every window scored under each wording set of its own task
    (the mean over the set), and the share of the in-template gain the held-out wording keeps."""
    model, text = trained
    y, texts = _windows(24, 3)
    tasks = [parse_instruction(t) for t in texts]
    sets = [phrasing_sets(t, task) for t, task in zip(texts, tasks, strict=True)]
    assert all(s is not None and not set(s[0]) & set(s[1]) for s in sets)
    flags: list[tuple[str, ...]] = [("heldout_phrasing",) if i % 2 else () for i in range(24)]
    texts = [s[1][0] if f else t for t, s, f in zip(texts, sets, flags, strict=True)]  # type: ignore[index]
    ws = WindowSet([f"h{i}" for i in range(24)], ["synthetic"] * 24, ["counterfactual"] * 24, y, texts,
                   tasks=tasks, flags=flags)  # fmt: skip
    out = evaluate_trajectories(model, ws, text=text)
    rows = out["language"]["counterfactual"]["text_rows"]
    paired = out["by_phrasing"]["counterfactual"]["paired"]
    assert paired["windows"] == 24 and rows["heldout_wording"]["windows"] == 24
    # window 0's held-out row is the mean of its rollouts under each held-out wording
    held = sets[0][1]  # type: ignore[index]
    y0 = y[[0] * len(held)]
    e = per_window_error(rollout_all(model.dynamics, y0, text.encode(held)), y0)
    free = per_window_error(rollout_all(model.dynamics_variant("text_free"), y, text.encode([""] * 24)), y)
    assert paired["text_free_error"] == pytest.approx(float(free.mean()), rel=1e-6)
    assert paired["template_adds_pct"] > 30.0, "in-template wording of a direction must add over text-free"
    kept = 100 * paired["heldout_adds_pct"] / paired["template_adds_pct"]
    assert paired["retention_pct"] == pytest.approx(kept)
    lo, hi = paired["retention_ci95"]
    assert lo <= paired["retention_pct"] <= hi
    one = WindowSet(["h0"], ["synthetic"], ["counterfactual"], y[:1], texts[:1], tasks=tasks[:1],
                    flags=[("heldout_phrasing",)])  # fmt: skip
    alone = evaluate_trajectories(model, one, text=text)["language"]["counterfactual"]["text_rows"]
    assert alone["heldout_wording"]["error"] == pytest.approx(float(e.mean()), rel=1e-5)


def test_no_wording_rows_without_heldout_windows(results: dict) -> None:
    assert "heldout_wording" not in results["language"]["counterfactual"]["text_rows"]
    assert results["by_phrasing"] == {}
