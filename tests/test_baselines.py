"""Issue #14's measurements: constant velocity, intents and shuffles, the bootstrap, the text-free
control's budget, and eval with and without that control."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.common import text_sources
from acrossvam_core.common.bootstrap import Bootstrap, reduction
from acrossvam_core.common.windows import constant_velocity, per_window_error, persistence
from acrossvam_core.data.simvrs import instructions as ins


def test_constant_velocity_extrapolates_the_last_context_step_and_reads_only_the_context() -> None:
    y = np.zeros((2, 9, 3, 6), np.float32)
    t = np.arange(9, dtype=np.float32)[:, None]
    y[0, :, :, 0], y[0, :, :, 1] = 0.1 + 0.01 * t, 0.5 - 0.02 * t  # uniform motion: exact
    y[1, :4, :, :2] = 0.3
    y[1, 3, :, 0] = 0.31  # only the last context step moves
    cv = constant_velocity(y)
    assert per_window_error(cv, y)[0] == pytest.approx(0.0, abs=1e-6)
    assert per_window_error(cv, y)[0] < per_window_error(persistence(y), y)[0]
    np.testing.assert_allclose(cv[1, 4:, 0, 0], 0.31 + 0.01 * np.arange(1, 6), atol=1e-6)
    np.testing.assert_array_equal(cv[..., :4, :, :], y[..., :4, :, :])
    np.testing.assert_array_equal(cv[..., 4:, :, 2:], persistence(y)[..., 4:, :, 2:])
    other = y.copy()
    other[:, 4:] = 7.0  # the future rows are never read
    np.testing.assert_array_equal(constant_velocity(other), cv)


def test_bootstrap_recovers_the_interval_of_a_mean() -> None:
    """Mean of normal samples: the 95% interval covers the true mean at about the nominal rate and
    its width matches 2 · 1.96 · σ / √n within 10%."""
    rng = np.random.default_rng(0)
    n, sigma, mu, reps = 100, 2.0, 5.0, 200
    covered, widths = 0, []
    for r in range(reps):
        x = rng.normal(mu, sigma, n)
        lo, hi = Bootstrap.over(range(n), seed=r).ci(lambda m: m, x)  # type: ignore[misc]
        covered += lo <= mu <= hi
        widths.append(hi - lo)
    assert 0.90 <= covered / reps <= 0.99
    assert np.mean(widths) == pytest.approx(2 * 1.96 * sigma / np.sqrt(n), rel=0.10)


def test_bootstrap_resamples_a_group_as_one_unit() -> None:
    """Four identical copies per group carry one group's information: treating the copies as one unit
    gives the interval of the 30 distinct values; treating them as independent would halve it."""
    x = np.random.default_rng(1).normal(0, 1, 30)
    dup = np.repeat(x, 4)
    groups = np.repeat(np.arange(30), 4)
    width = lambda ci: ci[1] - ci[0]  # noqa: E731
    alone = width(Bootstrap.over(range(30)).ci(lambda m: m, x))
    grouped = width(Bootstrap.over(list(groups)).ci(lambda m: m, dup))
    naive = width(Bootstrap.over(range(120)).ci(lambda m: m, dup))
    assert grouped == pytest.approx(alone, rel=0.15) and naive < 0.7 * grouped
    w = Bootstrap.over(list(groups), n=50).weights
    assert (w.reshape(50, 30, 4) == w.reshape(50, 30, 4)[..., :1]).all()  # copies weigh the same
    assert np.isnan(reduction(0.5, 0.0))  # undefined where the reference error is 0


def _seed_errors(adds: dict[str, float], noise: float, n: int = 60) -> object:
    """WindowErrors with a text-free run per seed and a control that adds ``adds[seed]`` (as a share of
    each window's text-free error) plus independent per-window noise of relative size ``noise``."""
    from acrossvam_core.eval.trajectory import WindowErrors

    rng = np.random.default_rng(3)
    free = {s: rng.uniform(0.01, 0.03, n) for s in adds}
    ctl = {s: free[s] * (1 - adds[s] / 100) * (1 + noise * rng.standard_normal(n)) for s in adds}
    pe = free["seed0"] * 2
    base: dict[str, np.ndarray | None] = {"persistence": pe, "constant_velocity": pe}
    base["text_free"] = free["seed0"]
    controls = {"correct": (free["seed0"] / 2, pe)}
    controls.update({k: (ctl["seed0"], pe) for k in ("pseudo_text", "random_label")})
    seeds = {s: free[s] / 2 for s in adds if s != "seed0"}
    extra = {s: {k: free[s] if k == "text_free" else ctl[s] for k in text_sources.CONTROLS} for s in seeds}
    return WindowErrors(np.arange(n), base, controls, {"seed0": free["seed0"] / 2, **seeds}, {}, 0, extra)


def test_the_seed_mean_of_what_a_control_adds_has_its_own_interval() -> None:
    """Without per-window noise every resample gives each seed's exact share, so the interval of the
    mean collapses on the mean; with independent noise per seed it is narrower than one seed's."""
    from acrossvam_core.eval.trajectory import by_seed_entry

    adds = {"seed0": -4.0, "seed1": 1.0, "seed2": 6.0}
    exact = by_seed_entry(_seed_errors(adds, 0.0))["pseudo_text"]  # type: ignore[arg-type]
    assert exact["mean_adds_pct"] == pytest.approx(1.0)
    np.testing.assert_allclose(exact["mean_adds_ci95"], [1.0, 1.0], atol=1e-9)
    noisy = by_seed_entry(_seed_errors(adds, 0.3))["pseudo_text"]  # type: ignore[arg-type]
    lo, hi = noisy["mean_adds_ci95"]
    assert lo < noisy["mean_adds_pct"] < hi
    single = [c[1] - c[0] for c in noisy["adds_ci95"].values()]
    assert hi - lo < 0.8 * float(np.mean(single))


def _every_task() -> list[dict]:
    from acrossvam_core.data.simvrs.scene import COLOURS, SHAPES

    objects = [f"{c} {s}" for c in COLOURS for s in SHAPES]
    dirs = list(ins._DIR_WORDS)
    tasks: list[dict] = [{"skill": "move", "direction": d} for d in dirs]
    tasks += [{"skill": "gripper", "action": a} for a in ins.GRIPPER_TEMPLATES]
    tasks += [{"skill": "reach", "object": o} for o in objects]
    tasks += [{"skill": "push", "object": o, "direction": d} for o in objects for d in dirs]
    return tasks


def test_parse_instruction_inverts_every_template() -> None:
    n = 0
    for task in _every_task():
        for bimanual in (False, True):
            for text in ins.paraphrases(task, bimanual):
                assert ins.parse_instruction(text) == task, text
                n += 1
    assert n > 1000
    assert ins.parse_instruction("  Push the red cube to the left.") == {
        "skill": "push",
        "object": "red cube",
        "direction": "left",
    }
    assert ins.parse_instruction("pick up the cup") is None
    assert (
        ins.intent_key({"skill": "push", "object": "red cube", "direction": "left"}) == "push:red cube:left"
    )
    assert ins.intent_key(None, "Pick  up the cup") == "text:pick up the cup"
    assert ins.instruction_type({"skill": "reach", "object": "red cube"}) == "reach"
    assert ins.instruction_type(None) == "other"


def test_other_intent_never_draws_the_same_intent_and_siblings() -> None:
    tasks = _every_task()[:40]
    rng = np.random.default_rng(0)
    texts = [ins.sample_instruction(rng, t) for t in tasks] * 2  # paraphrases of one intent recur
    intents = [ins.intent_key(ins.parse_instruction(t)) for t in texts]
    for seed in range(5):
        drawn = text_sources.other_intent(texts, intents, seed)
        assert drawn is not None
        assert all(ins.intent_key(ins.parse_instruction(d)) != k for d, k in zip(drawn, intents, strict=True))
    assert text_sources.other_intent(["go left", "move the gripper left"], ["move:left"] * 2, 0) is None
    assert text_sources.siblings(["g", None, "g", "g"]) == [[2, 3], [], [0, 3], [0, 2]]


def test_stored_tasks_match_their_instructions(simvrs_small: Path) -> None:
    records = [json.loads(line) for line in (simvrs_small / "manifest.jsonl").read_text().splitlines()]
    assert records and all(r["task"] for r in records)
    assert all(ins.parse_instruction(r["instruction"]) == ins.canonical_task(r["task"]) for r in records)


def test_every_dynamics_variant_runs_the_main_budget(tiny_checkpoint: Path) -> None:
    from acrossvam_core.model.world_model import load_checkpoint
    from acrossvam_core.train.config import get_train_preset

    loaded = load_checkpoint(tiny_checkpoint)
    tcfg = get_train_preset("tiny")
    dyn = tcfg.dynamics
    runs = loaded.extra["provenance"]["dynamics_runs"]
    controls = {"pseudo_text", "random_label", "text_free"}
    # Every control at every seed of the main model: at seed 0 and beside each extra seed.
    assert set(runs) == {"main", "seed1", "seed2"} | controls | {
        f"{c}_seed{s}" for c in controls for s in (1, 2)
    }
    assert set(runs) == {"main", *loaded.model.variants}
    assert "text_free" in loaded.model.variants and runs["text_free"]["text"] == "empty string"
    for name, run in runs.items():
        assert (run["steps"], run["batch"]) == (dyn.steps, dyn.batch), name
        seed = 1 if name.endswith("seed1") else 2 if name.endswith("seed2") else 0
        assert run["seed"] == seed, name
        base = name.removesuffix(f"_seed{seed}")
        if base in controls:  # a control's text at each seed
            assert run["text"] == runs[base]["text"], name
        # The same text recipe for every run: dropout everywhere, paraphrases where there is an instruction.
        assert run["text_dropout"] == tcfg.text_dropout > 0, name
        assert run["paraphrase"] == (name in ("main", "seed1", "seed2")), name
        assert (run["film_decay"], run["ema"]) == (tcfg.film_decay, tcfg.dynamics_ema) != (0.0, 0.0), name


@pytest.fixture(scope="module")
def evals(simvrs_small: Path, tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """metrics.json and report.md of the tiny checkpoint, with and without its text-free variant."""
    from acrossvam_core.eval.protocol import run_evaluation
    from acrossvam_core.model.world_model import load_checkpoint, save_model

    root = tmp_path_factory.mktemp("honest")
    loaded = load_checkpoint(tiny_checkpoint)
    del loaded.model.variants["text_free"]
    loaded.extra["provenance"].pop("dynamics_runs")
    save_model(loaded.model, root / "no-text-free", loaded.extra)
    out = {}
    for name, ckpt in (("with", tiny_checkpoint), ("without", root / "no-text-free")):
        run_evaluation(simvrs_small, ckpt, root / name, seeds=(0,), particles="masks", progress=False)
        out[name] = (
            json.loads((root / name / "metrics.json").read_text()),
            (root / name / "report.md").read_text(),
        )
    return out


def test_eval_reports_the_baselines_controls_and_intervals(evals: dict) -> None:
    m, report = evals["with"]
    for proto, t in m["trajectory"].items():
        assert t["reduction_pct"] is not None and t["ci95"][0] <= t["ci95"][1], (
            proto
        )  # percentile CI of a ratio
        for name in ("constant_velocity", "text_free"):
            b = t["baselines"][name]
            assert b["available"] and b["error"] > 0 and len(b["ci95"]) == 2, (proto, name)
        lang = m["language"][proto]
        assert lang["text_adds_pct"] is not None and len(lang["text_adds_ci95"]) == 2
        assert lang["pseudo_text"]["adds_pct"] is not None and lang["random_label"]["adds_pct"] is not None
        rows = lang["text_rows"]
        assert rows["other_intent"]["draws"] == 5 and len(rows["other_intent"]["gap_pct_draws"]) == 5
        assert rows["shuffled"]["gap_min"] <= rows["shuffled"]["gap_pct"] <= rows["shuffled"]["gap_max"]
        by_seed = lang["by_seed"]  # each control against the text-free run of its own seed
        assert by_seed["seeds"] == ["seed0", "seed1", "seed2"]
        for source in ("text", "pseudo_text", "random_label"):
            adds = by_seed[source]["adds_pct"]
            assert set(adds) == {"seed0", "seed1", "seed2"}, (proto, source)
            assert by_seed[source]["mean_adds_pct"] == pytest.approx(np.mean(list(adds.values())))
            lo, hi = by_seed[source]["mean_adds_ci95"]
            assert lo <= hi, (proto, source)
        assert adds["seed0"] == pytest.approx(lang["random_label"]["adds_pct"])
        assert by_seed["text"]["adds_pct"]["seed0"] == pytest.approx(lang["text_adds_pct"])
        pair = by_seed["text_free_pair"]
        assert pair["seeds"] == ["seed1", "seed2"] and np.isfinite(pair["reduction_pct"])
        assert pair["ci95"][0] <= pair["ci95"][1]  # a percentile interval of a ratio
        types = m["by_instruction_type"][proto]
        assert sum(r["windows"] for r in types.values()) == t["windows"]
        for r in types.values():
            assert {"persistence", "constant_velocity", "text_free", "model"} <= set(r)
            assert r["text_free"]["error"] is not None
    assert m["language"]["counterfactual"]["text_rows"]["sibling"]["windows"] > 0
    assert m["language"]["standard"]["text_rows"]["sibling"]["windows"] == 0
    assert m["dynamics_budgets"]["text_free"]["steps"] == m["dynamics_budgets"]["main"]["steps"]
    assert len(m["rows"]["learned_mask"]["psnr_vs_persistence_ci95"]) == 2
    raw = m["rows"]["raw_generation"]  # the motion-region gain, over the clips that have a region
    lo, hi = raw["motion_psnr_vs_persistence_ci95"]
    assert lo <= raw["motion_psnr_vs_persistence"] <= hi
    assert (
        raw["motion_psnr_vs_persistence"]
        == pytest.approx(raw["motion_psnr"] - m["rows"]["persistence"]["motion_psnr"], abs=1e-9)
        or raw["motion_psnr_clips"] < raw["n_clips"]
    )
    assert "Text adds over the text-free control" in report and "### Where the model loses" in report
    assert "### Per instruction type" in report
    worse = {r: v["px_worse_than_persistence"] for r, v in m["rows"].items()}
    assert worse["persistence"] == 0.0  # by definition
    assert worse["pixel_oracle"] == 0.0  # it takes persistence's pixel wherever raw is worse
    assert 0.0 < worse["raw_generation"] <= 1.0  # a tiny decoder loses to the last frame somewhere
    assert 0.0 <= worse["learned_mask"] <= 1.0
    assert "pixels worse than persistence" in report
    # the context frame's pixels moved along the true future particles land nearer the future
    warp, pers = m["rows"]["particle_warp_oracle"], m["rows"]["persistence"]
    assert warp["motion_psnr"] > pers["motion_psnr"], (warp["motion_psnr"], pers["motion_psnr"])
    assert "Particle-guided warp" in report and m["rows"]["particle_warp"]["n_frames"] == pers["n_frames"]


def test_eval_without_the_text_free_control_says_so(evals: dict) -> None:
    m, report = evals["without"]
    for proto, t in m["trajectory"].items():
        b = t["baselines"]["text_free"]
        assert not b["available"] and b["error"] is None and b["ci95"] is None and "retrain" in b["reason"]
        assert m["language"][proto]["text_adds_pct"] is None
        assert t["baselines"]["constant_velocity"]["available"]
    assert not m["dynamics_budgets"]["main"]["recorded"]
    assert m["dynamics_budgets"]["pseudo_text"]["steps"] < m["dynamics_budgets"]["main"]["steps"]
    assert "The text-free control is missing from this checkpoint" in report and "retrain" in report
    assert "not like-for-like" in report
    with_m = evals["with"][0]
    for proto in m["trajectory"]:  # the same data: every baseline that exists in both agrees
        a, b = m["trajectory"][proto], with_m["trajectory"][proto]
        assert a["persistence_error"] == b["persistence_error"]
        assert a["baselines"]["constant_velocity"] == b["baselines"]["constant_velocity"]


def test_the_motion_region_gain_leaves_out_clips_without_a_region() -> None:
    from acrossvam_core.eval.protocol import FrameScores, _psnr_gains

    def scores(motion: list[list[float]]) -> FrameScores:
        ones = [np.ones(2) for _ in motion]
        return FrameScores(ones, ones, ones, [np.array(m) for m in motion])

    nan = float("nan")
    rows = {
        "persistence": scores([[10, 10], [nan, nan], [12, 12]]),
        "raw_generation": scores([[11, 11], [nan, nan], [12, 14]]),
    }
    summary: dict = {"raw_generation": {}, "learned_mask": {}}
    _psnr_gains(summary, rows, {"seed0": rows["raw_generation"]}, ["a", "b", "c"])
    assert summary["raw_generation"]["motion_psnr_vs_persistence"] == pytest.approx(1.0)  # (1 + 1) / 2 clips
    assert summary["learned_mask"]["motion_psnr_vs_persistence"] == pytest.approx(1.0)
    assert summary["raw_generation"]["psnr_vs_persistence"] == 0.0


def test_a_types_loss_is_given_in_pixels_beside_the_percentages() -> None:
    """A loss of hundreds of percent to persistence on a near-still type is a fraction of a pixel:
    the report says both; a type that loses to nothing gets no pixel line."""
    from acrossvam_core.eval.report import losses_section

    def row(model: float, ref_red: float) -> dict:
        vs = {
            n: {"reduction_pct": ref_red, "ci95": [ref_red - 5, ref_red + 5]}
            for n in ("constant_velocity", "text_free")
        }
        return {
            "windows": 9,
            "persistence": {"error": 0.0008},
            "constant_velocity": {"error": 0.002},
            "text_free": {"error": 0.004},
            "model": {
                "error": model,
                "reduction_pct": 100 * (1 - model / 0.0008),
                "ci95": [-900.0, -100.0],
                "vs": vs,
            },
        }

    good = row(0.0004, 50.0)
    good["model"]["ci95"] = [40.0, 60.0]
    m = {
        "trajectory": {"standard": {"reduction_pct": 10.0, "ci95": [5.0, 15.0], "baselines": {}}},
        "by_instruction_type": {"standard": {"gripper": row(0.0044, -20.0), "move": good}},
    }
    lines = losses_section(m)
    gripper = next(ln for ln in lines if "gripper" in ln)
    assert "**loses to persistence**" in gripper
    assert (
        "px: the model 0.56, persistence 0.10, constant velocity 0.26, the text-free control 0.51" in gripper
    )
    assert "px" not in next(ln for ln in lines if "direction move" in ln)


def test_the_report_leads_held_out_wording_with_the_same_clips_figure() -> None:
    """The share kept on the same clips in both wordings comes first, with its interval; the split's
    own wording (different clips each way) follows, said to be different clips."""
    from acrossvam_core.eval.report import phrasing_table

    arm = {
        "windows": 5,
        "model_error": 0.01,
        "text_free_error": 0.02,
        "text_adds_pct": 50.0,
        "text_adds_ci95": [40.0, 60.0],
    }
    paired = {"windows": 10, "template_adds_pct": 50.0, "heldout_adds_pct": 30.0, "retention_pct": 60.0}
    paired["retention_ci95"] = [45.0, 75.0]
    m = {
        "by_phrasing": {
            "redirect": {"template": arm, "heldout": arm, "retention_pct": 100.0, "paired": paired}
        }
    }
    text = "\n".join(phrasing_table(m))
    assert "| redirect | 10 | +50.0% | +30.0% | +60.0% [+45.0, +75.0] |" in text
    assert text.index("same clips in both wordings") < text.index("different clips in each set")
    assert "(the two sets are different clips): redirect: +100.0%" in text
