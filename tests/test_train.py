"""The training pipeline end to end on tiny data, and the checkpoint it writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from acrossvam_core.common.cache import build_particle_cache, cache_path
from acrossvam_core.data import open_dataset
from acrossvam_core.model.world_model import load_checkpoint, save_model
from acrossvam_core.train.pipeline import parse_stages


def test_tiny_pipeline_runs_every_stage_and_lowers_losses(tiny_run: Path) -> None:
    report = json.loads((tiny_run / "train_report.json").read_text())
    assert report["stages_done"] == ["codec", "cache", "dynamics", "decoder", "mask", "proposals"]
    hist = report["history"]
    for stage, key in (("codec", "loss"), ("dynamics_main", "loss")):
        first, last = hist[stage][0][key], hist[stage][-1][key]
        assert last < first, f"{stage} loss did not fall: {first} -> {last}"
    assert set(report["history"]) >= {"mask_seed0", "mask_seed1", "mask_seed2", "proposals"}
    m = report["metrics"]
    assert m["dynamics_main_val_traj_error"] > 0 and np.isfinite(m["codec_val_psnr"])


def test_checkpoint_round_trip_is_exact(tiny_checkpoint: Path, tmp_path: Path) -> None:
    a = load_checkpoint(tiny_checkpoint)
    save_model(a.model, tmp_path / "copy", a.extra)
    b = load_checkpoint(tmp_path / "copy")
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys() and len(sa) > 50
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    controls = {"pseudo_text", "random_label", "text_free"}
    at_seeds = {f"{c}_seed{s}" for c in controls for s in (1, 2)}
    assert set(a.model.variants) == {"seed1", "seed2"} | controls | at_seeds
    assert set(a.model.masks) == {"seed0", "seed1", "seed2"}
    assert a.model.proposals is not None and b.model.proposals is not None
    assert torch.equal(a.model.proposals.prototypes, b.model.proposals.prototypes)
    assert a.model.proposals.prototypes.abs().sum() > 0  # set from the training cache
    assert a.hash == b.hash


def test_particle_cache_is_keyed_by_codec(tiny_checkpoint: Path, simvrs_small: Path) -> None:
    model = load_checkpoint(tiny_checkpoint).model
    ds = open_dataset(simvrs_small)
    h = model.codec_hash()
    seen = [c.clip_id for c in ds if c.split != "test"]
    assert cache_path(simvrs_small / ".cache", h, seen).is_file(), "training cached train+val under this hash"
    test = ds.split("test")
    cache = build_particle_cache(test, model.codec, h, simvrs_small / ".cache", progress=False)
    assert cache.geometry.shape == (len(test), 9, 3, 6) and cache.codec_hash == h
    assert cache.clip_ids == test.clip_ids
    with torch.no_grad():
        next(model.codec.parameters()).add_(1.0)
    assert model.codec_hash() != h, "a changed codec must not reuse the old cache"


def test_decoder_stage_rebuilds_from_the_preset(tiny_run: Path, simvrs_small: Path, tmp_path: Path) -> None:
    """Rerunning stage iv on a checkpoint retrains a fresh decoder of the preset's config (its prior
    replaced by ``prior``; that option needs the decoder stage)."""
    import shutil

    from acrossvam_core.errors import UsageError
    from acrossvam_core.model.config import get_preset
    from acrossvam_core.train.pipeline import run_training

    shutil.copytree(tiny_run / "checkpoint", tmp_path / "checkpoint")
    before = load_checkpoint(tmp_path / "checkpoint").model
    run_training(simvrs_small, tmp_path, preset="tiny", stages=["decoder"], progress=False)
    after = load_checkpoint(tmp_path / "checkpoint").model
    assert after.config.decoder == get_preset("tiny").decoder
    for k, v in before.dynamics.state_dict().items():
        assert torch.equal(v, after.dynamics.state_dict()[k]), k
    old = before.decoder.state_dict()
    assert any(not torch.equal(v, old[k]) for k, v in after.decoder.state_dict().items())
    # --prior diff: the same stage with the flow-matching prior, its code loss logged per step.
    run_training(simvrs_small, tmp_path, preset="tiny", stages=["decoder"], progress=False, prior="diff")
    diff = load_checkpoint(tmp_path / "checkpoint")
    assert diff.model.config.decoder.prior == "diff"
    assert type(diff.model.decoder.prior).__name__ == "FlowPrior"
    assert all(h["code"] >= 0 for h in diff.extra["history"]["decoder"] if "code" in h)
    assert any("code" in h for h in diff.extra["history"]["decoder"])
    with pytest.raises(UsageError, match="--prior"):
        run_training(simvrs_small, tmp_path, preset="tiny", stages=["mask"], progress=False, prior="diff")


def test_runs_adds_a_control_as_the_full_stage_trains_it(
    tiny_run: Path, simvrs_small: Path, tmp_path: Path
) -> None:
    """``runs`` retrains one control at an extra seed bit for bit as the full dynamics stage did,
    and keeps every other run's weights and record."""
    import shutil

    from acrossvam_core.errors import UsageError
    from acrossvam_core.train.pipeline import run_training

    def dynamics(model: object) -> dict[str, dict[str, torch.Tensor]]:
        mods = model.stage_modules()  # type: ignore[attr-defined]
        return {k: v.state_dict() for k, v in mods.items() if k.startswith("dynamics")}

    shutil.copytree(tiny_run / "checkpoint", tmp_path / "checkpoint")
    start = load_checkpoint(tmp_path / "checkpoint")
    with torch.no_grad():
        for p in start.model.variants["text_free_seed1"].parameters():
            p.zero_()  # what the run must rebuild
    save_model(start.model, tmp_path / "checkpoint", start.extra)
    run_training(
        simvrs_small, tmp_path, preset="tiny", stages=["dynamics"], runs=["text_free_seed1"], progress=False
    )
    after, full = load_checkpoint(tmp_path / "checkpoint"), load_checkpoint(tiny_run / "checkpoint")
    want = dynamics(full.model)
    assert set(dynamics(after.model)) == set(want)
    for name, weights in dynamics(after.model).items():
        for k, v in weights.items():
            assert torch.equal(v, want[name][k]), (name, k)
    assert after.extra["provenance"]["dynamics_runs"] == full.extra["provenance"]["dynamics_runs"]
    with pytest.raises(UsageError, match="no dynamics run text_free_seed9"):
        run_training(
            simvrs_small,
            tmp_path,
            preset="tiny",
            stages=["dynamics"],
            runs=["text_free_seed9"],
            progress=False,
        )


def test_stage_names() -> None:
    assert parse_stages("all") == ["codec", "cache", "dynamics", "decoder", "mask", "proposals"]
    assert parse_stages("dynamics,codec") == ["codec", "dynamics"]
    with pytest.raises(ValueError, match="unknown stage"):
        parse_stages("codec,warp")


def test_candidate_noise_perturbs_training_candidates_only(tiny_checkpoint: Path, simvrs_small: Path) -> None:
    """``candidate_noise`` shakes the rolled-out positions of training candidates (more at later
    future steps), never a candidate rendered without the training rng (validation)."""
    from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
    from acrossvam_core.train import decoder_stages as ds
    from acrossvam_core.train.config import TrainConfig, get_train_preset

    model = load_checkpoint(tiny_checkpoint).model
    train = open_dataset(simvrs_small).split("train")
    h = model.codec_hash()
    cache = build_particle_cache(train, model.codec, h, simvrs_small / ".cache", progress=False)
    text = TextEmbeddingCache(build_text_tower(model.config.text_tower))
    bank = ds.render_bank(model, train, cache, text, progress=False, noise=0.02)
    idx, early, late = np.arange(len(bank)), np.full(len(bank), 4), np.full(len(bank), 8)

    def alpha(t: np.ndarray, rng: np.random.Generator | None) -> torch.Tensor:
        return ds.renders(model.codec, bank, idx, t, rng=rng).inputs.a_t

    assert torch.equal(alpha(late, None), alpha(late, None))  # validation: the rollout as it is
    moved_early = (alpha(early, np.random.default_rng(0)) - alpha(early, None)).abs().mean()
    moved_late = (alpha(late, np.random.default_rng(0)) - alpha(late, None)).abs().mean()
    assert 0 < moved_early < moved_late
    with pytest.raises(ValueError, match="candidate_noise"):
        TrainConfig(**{**get_train_preset("tiny").__dict__, "candidate_noise": -1.0})


@pytest.mark.parametrize(
    ("native", "device", "want"),
    [(True, "cpu", True), (False, "cpu", False), (None, "cpu", False), (False, "cuda", True)],
)
def test_training_runs_bf16_only_where_it_is_native(
    monkeypatch: pytest.MonkeyPatch, native: bool | None, device: str, want: bool
) -> None:
    """One rule for every stage and the adaptation: bf16 autocast on CUDA or a CPU with native bf16,
    fp32 where oneDNN would emulate it (or the flags are unknown); never where the preset says fp32."""
    import torch

    from acrossvam_core import runtime
    from acrossvam_core.train import pipeline

    monkeypatch.setattr(runtime, "native_bf16", lambda: native)
    assert runtime.use_bf16(True, torch.device(device)) is want
    assert runtime.use_bf16(False, torch.device(device)) is False
    assert pipeline._train_config("default", torch.device(device)).bf16 is want
