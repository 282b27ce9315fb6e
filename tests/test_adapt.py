"""Adaptation to real clips: episodes put in splits by name, overlapping train windows only, and
``train --stages adapt --init`` fine-tuning a trained checkpoint whose evaluation then runs on the
real test episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from acrossvam_core.common import text_sources
from acrossvam_core.data import open_dataset
from acrossvam_core.data.droid import import_droid, parse_assign
from acrossvam_core.data.format import DataError
from acrossvam_core.errors import UsageError
from acrossvam_core.model.world_model import load_checkpoint
from acrossvam_core.train.adapt_stage import folds_of, keep_if_better
from acrossvam_core.train.loop import LoopResult
from acrossvam_core.train.pipeline import parse_stages, run_training
from acrossvam_viz.cli import main
from tests.conftest import DROID_FIXTURE

ASSIGN = (("val", "train/3"), ("test", "val/199"), ("test", "899"))


def _episodes(root: Path) -> dict[str, tuple[str, list[list[int]]]]:
    """Per source episode: its split and each window's source frames."""
    out: dict[str, tuple[str, list[list[int]]]] = {}
    for clip in open_dataset(root):
        prov = clip.record.provenance
        key = f"{prov['source_split']}/{prov['episode_id']}"
        split, frames = out.setdefault(key, (clip.split, []))
        assert split == clip.split  # one episode, one split
        frames.append(prov["source_frames"])
    return out


@pytest.fixture(scope="module")
def real_splits(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The six fixture episodes: train/0-2 in train (overlapping windows, hop 3, at most 2 each),
    train/3 in val, val/199 and val/899 in test."""
    out = tmp_path_factory.mktemp("adapt") / "ds"
    import_droid(DROID_FIXTURE, out, assign=ASSIGN, train_hop=3, max_windows=2, progress=False)
    return out


def test_assign_puts_whole_episodes_in_splits_and_only_train_windows_overlap(real_splits: Path) -> None:
    eps = _episodes(real_splits)
    assert {k: s for k, (s, _) in eps.items()} == {
        "train/0": "train",
        "train/1": "train",
        "train/2": "train",
        "train/3": "val",
        "val/199": "test",
        "val/899": "test",
    }
    for _key, (split, windows) in eps.items():
        starts = [w[0] for w in windows]
        assert all(len(w) == 9 for w in windows)
        # train windows start 3 frames apart (overlap); val and test windows never overlap
        assert (
            np.diff(starts).tolist() == [3] * (len(starts) - 1)
            if split == "train"
            else [9] * (len(starts) - 1)
        )


def test_assign_mistakes_are_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not have"):
        import_droid(DROID_FIXTURE, tmp_path / "a", assign=(("test", "train/42"),), progress=False)
    with pytest.raises(DataError, match="more than once"):
        parse_assign(["val=train/3", "test=train/3"])
    with pytest.raises(DataError, match="SPLIT=EPISODE"):
        parse_assign(["train/3"])
    with pytest.raises(DataError, match="split must be one of"):
        import_droid(DROID_FIXTURE, tmp_path / "b", assign=(("holdout", "3"),), progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_adapt_stage_runs_alone_and_needs_init_to_mean_it() -> None:
    assert parse_stages("adapt") == ["adapt"]
    assert "adapt" not in parse_stages("all")
    with pytest.raises(UsageError, match="runs alone"):
        parse_stages("decoder,adapt")
    with pytest.raises(UsageError, match="--init"):
        run_training("unused", "unused", stages=["decoder"], init="somewhere")


def test_folds_keep_episodes_whole() -> None:
    eps = ["b", "a", "b", "c", "a", "d"]
    folds = folds_of(eps, 2)
    assert sorted(i for f in folds for i in f) == list(range(6))
    for f in folds:
        others = {eps[i] for g in folds if g is not f for i in g}
        assert not {eps[i] for i in f} & others
    with pytest.raises(ValueError, match="at least 3 train episodes"):
        folds_of(["a", "a", "b"], 3)


def test_keep_if_better_puts_the_starting_weights_back_when_nothing_beat_them() -> None:
    net = torch.nn.Linear(2, 2)
    start = {k: v.clone() for k, v in net.state_dict().items()}

    def worse() -> LoopResult:
        with torch.no_grad():
            net.weight.add_(1.0)
        return LoopResult(best_score=0.5, best_step=7, steps=10, seconds=0.1)

    rec = keep_if_better(net, 0.9, worse)
    assert rec["kept_checkpoint_weights"] and rec["best_step"] == 0 and rec["val_after"] == 0.9
    assert all(torch.equal(start[k], v) for k, v in net.state_dict().items())
    rec = keep_if_better(net, 0.1, worse)
    assert not rec["kept_checkpoint_weights"] and rec["best_step"] == 7
    assert torch.equal(net.weight, start["weight"] + 1.0)


@pytest.fixture(scope="module")
def adapted(real_splits: Path, tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny checkpoint adapted on the fixture's real train episodes (``train --stages adapt``)."""
    out = tmp_path_factory.mktemp("adapted") / "run"
    argv = ["-q", "train", "--data", str(real_splits), "--out", str(out), "--stages", "adapt"]
    assert main([*argv, "--init", str(tiny_checkpoint), "--preset", "tiny"]) == 0
    return out / "checkpoint"


@pytest.mark.slow
def test_adapt_fine_tunes_what_it_says_and_keeps_the_rest(adapted: Path, tiny_checkpoint: Path) -> None:
    init, new = load_checkpoint(tiny_checkpoint), load_checkpoint(adapted)
    rec, prov = new.extra["metrics"]["adapt"], new.extra["provenance"]
    assert new.extra["stages_done"][-1] == "adapt"
    assert prov["adapt"]["init"] == str(tiny_checkpoint) and prov["adapt"]["init_hash"] == init.hash
    assert prov["frame_step_s"] == pytest.approx(0.2)  # DROID's 5 fps, read by eval's step warning
    assert rec["train_episodes"] == sorted({f"episode:droid:train:{e}" for e in "012"})
    assert rec["mask_train_candidates"] == 5 * rec["train_windows"]  # every train window out of fold
    before, after = init.model.stage_modules(), new.model.stage_modules()
    for name in ("codec", "proposals"):  # not adapted: bit for bit
        assert all(torch.equal(v, after[name].state_dict()[k]) for k, v in before[name].state_dict().items())
    # Every dynamics (the controls too, at the main model's budget) and the decoder: changed, or kept
    # because no step beat the checkpoint's weights on validation.
    runs = {"decoder": rec["decoder"], **{f"dynamics@{k}": v for k, v in rec["dynamics_runs"].items()}}
    runs["dynamics"] = runs.pop("dynamics@main")
    assert set(runs) == {k for k in before if k.startswith(("dynamics", "decoder"))}
    for name, r in runs.items():
        same = all(torch.equal(v, after[name].state_dict()[k]) for k, v in before[name].state_dict().items())
        assert same == r["kept_checkpoint_weights"], name
        assert r["val_after"] >= r["val_before"], name
    # Each run keeps its seed offset (seed2 and every control at seed 2: 2).
    assert {r["seed"] - text_sources.seed_offset(k) for k, r in rec["dynamics_runs"].items()} == {0}
    assert sorted(new.model.masks) == ["seed0", "seed1"]


@pytest.mark.slow
def test_eval_and_demo_open_the_real_test_episodes_with_the_adapted_checkpoint(
    adapted: Path, real_splits: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    res = tmp_path / "eval"
    assert main(["-q", "eval", "--data", str(real_splits), "--checkpoint", str(adapted), "--out", str(res),
                 "--split", "test", "--seeds", "0", "--decode", "fp32"]) == 0  # fmt: skip
    metrics = json.loads((res / "metrics.json").read_text())
    for row in ("persistence", "learned_mask"):
        assert {"psnr", "ssim"} <= set(metrics["rows"][row])
    assert "trained at" not in (res / "report.md").read_text()  # the checkpoint's 0.2 s step matches
    manifest = (real_splits / "manifest.jsonl").read_bytes()
    argv = ["demo", "--no-panel", "--data", str(real_splits), "--checkpoint", str(adapted)]
    assert main([*argv, "--out", str(tmp_path / "session"), "--log-clips", "1"]) == 0
    assert "nothing generated" in capsys.readouterr().out
    assert (real_splits / "manifest.jsonl").read_bytes() == manifest  # the user's folder is untouched
    assert json.loads((tmp_path / "session" / "manifest.json").read_text())["status"] == "complete"
