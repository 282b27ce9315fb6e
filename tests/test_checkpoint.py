"""Checkpoints: exact safetensors + JSON round trip, schema version, hash; configs round-trip."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from torch import nn

from acrossvam_core.model import checkpoint as ckpt_mod
from acrossvam_core.model.checkpoint import (
    CheckpointError,
    checkpoint_hash,
    load_checkpoint,
    save_checkpoint,
)
from acrossvam_core.model.config import PRESETS, ConfigError, DynamicsConfig, ModelConfig, get_preset
from acrossvam_core.model.dynamics import ParticleDynamics


def _trained_like(config: ModelConfig, seed: int = 0) -> ParticleDynamics:
    torch.manual_seed(seed)
    model = ParticleDynamics(config.dynamics)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))  # non-zero FiLM, like after training
    return model.eval()


@pytest.mark.parametrize("preset", ["default", "objects"])
def test_exact_round_trip(tmp_path: Path, preset: str) -> None:
    config = get_preset(preset)
    model = _trained_like(config)
    extra_module = nn.Linear(4, 2)  # any other module, stored by name alongside
    extra = {"step": 1234, "split": "train", "metrics": {"val_l1": 0.0123}}
    save_checkpoint(tmp_path / "ck", {"dynamics": model, "codec": extra_module}, config, extra)
    assert (tmp_path / "ck" / "model.safetensors").is_file()
    doc = json.loads((tmp_path / "ck" / "config.json").read_text())
    assert doc["schema_version"] == 1

    loaded_config, states, loaded_extra = load_checkpoint(tmp_path / "ck")
    assert loaded_config == config and loaded_extra == extra
    assert set(states) == {"dynamics", "codec"}
    for name, module in (("dynamics", model), ("codec", extra_module)):
        ref = module.state_dict()
        assert set(states[name]) == set(ref)
        for key, value in ref.items():
            assert states[name][key].dtype == value.dtype
            assert torch.equal(states[name][key], value), key

    rebuilt = ParticleDynamics(loaded_config.dynamics)
    load_checkpoint(tmp_path / "ck").load_into({"dynamics": rebuilt})
    rebuilt.eval()
    y, e = torch.rand(2, 9, 3, 6), torch.randn(2, loaded_config.dynamics.text_dim)
    torch.testing.assert_close(rebuilt.forward_teacher(y, e), model.forward_teacher(y, e), rtol=0, atol=0)
    torch.testing.assert_close(rebuilt.rollout(y[:, :4], e), model.rollout(y[:, :4], e), rtol=0, atol=0)


def test_hash_is_stable_and_sensitive(tmp_path: Path) -> None:
    config = get_preset("tiny")
    model = _trained_like(config)
    save_checkpoint(tmp_path / "a", {"dynamics": model}, config, {"x": 1})
    save_checkpoint(tmp_path / "b", {"dynamics": model}, config, {"x": 1})
    assert checkpoint_hash(tmp_path / "a") == checkpoint_hash(tmp_path / "b")
    with torch.no_grad():
        model.head.bias.add_(1e-3)
    save_checkpoint(tmp_path / "c", {"dynamics": model}, config, {"x": 1})
    assert checkpoint_hash(tmp_path / "c") != checkpoint_hash(tmp_path / "a")
    assert len(checkpoint_hash(tmp_path / "a")) == 64


def test_unknown_schema_version_is_refused(tmp_path: Path) -> None:
    config = get_preset("tiny")
    save_checkpoint(tmp_path, {"dynamics": _trained_like(config)}, config, {})
    path = tmp_path / "config.json"
    doc = json.loads(path.read_text())
    doc["schema_version"] = 2
    path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="schema_version"):
        load_checkpoint(tmp_path)


def test_errors_are_clear(tmp_path: Path) -> None:
    config = get_preset("tiny")
    with pytest.raises(CheckpointError, match="config"):
        load_checkpoint(tmp_path / "missing")
    with pytest.raises(CheckpointError, match="contain no"):
        save_checkpoint(tmp_path, {"a.b": nn.Linear(1, 1)}, config, {})
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path, {"m": nn.Linear(1, 1)}, config, {"bad": object()})
    save_checkpoint(tmp_path / "ok", {"m": nn.Linear(1, 1)}, config, {})
    (tmp_path / "ok" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="safetensors"):
        load_checkpoint(tmp_path / "ok")


def test_never_unpickles() -> None:
    source = Path(ckpt_mod.__file__).read_text()
    assert "torch.load" not in source and "import pickle" not in source


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_config_json_round_trip(name: str) -> None:
    config = get_preset(name)
    assert ModelConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        DynamicsConfig(width=65, heads=4)
    with pytest.raises(ConfigError):
        DynamicsConfig(context=9, steps=9)
    with pytest.raises(ConfigError):
        ModelConfig(text_tower="openclip-convnext_large_d_320")  # 768-d tower, 384-d dynamics
    with pytest.raises(ConfigError):
        ModelConfig.from_dict({"dynamics": {"width": 64, "bogus": 1}})
    with pytest.raises(ConfigError):
        get_preset("huge")
    cfg = get_preset("default").with_text_tower("openclip-convnext_large_d_320")
    assert cfg.dynamics.text_dim == 768
    assert dataclasses.replace(cfg, name="x").name == "x"
