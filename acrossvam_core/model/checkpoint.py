"""Checkpoints: ``model.safetensors`` (tensors of named modules) + ``config.json`` (schema version 1).

Layout of a checkpoint folder::

    FOLDER/
      model.safetensors   # every state-dict tensor as "<module>.<key>", e.g. "dynamics.head.weight"
      config.json         # {"schema_version": 1, "config": ModelConfig.to_dict(), "modules": {...},
                          #  "extra": {...}}

Any set of modules can be stored by name (``dynamics`` now; ``codec``, ``decoder`` later). Module
names must not contain ``.``. Nothing is unpickled: tensors come only from safetensors.

``config.json`` records ``weights_sha256``, the sha256 of ``model.safetensors``; loading checks it
(a checkpoint written before it was recorded loads without that check) and refuses non-finite weights.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from pathlib import Path
from typing import Any, NamedTuple

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from acrossvam_core.errors import CheckpointError, ConfigError
from acrossvam_core.model.config import ModelConfig

SCHEMA_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


class LoadedCheckpoint(NamedTuple):
    """``(config, state_dicts, extra)``; unpacks like a tuple."""

    config: ModelConfig
    state_dicts: dict[str, dict[str, torch.Tensor]]
    extra: dict[str, Any]

    def load_into(self, modules: dict[str, nn.Module], *, strict: bool = True) -> None:
        """Load the stored state dict of each named module (``strict``: every key must match)."""
        for name, module in modules.items():
            if name not in self.state_dicts:
                raise CheckpointError(f"checkpoint has no module {name!r} (has {sorted(self.state_dicts)})")
            load_state(module, self.state_dicts[name], name, "checkpoint", strict=strict)


def load_state(
    module: nn.Module, state: dict[str, torch.Tensor], name: str, source: object, *, strict: bool = True
) -> None:
    """``module.load_state_dict(state)``; a missing, unexpected or mis-shaped tensor (weights from
    another configuration) is one CheckpointError line naming the tensor."""
    own = module.state_dict()
    for key, value in state.items():
        if key in own and own[key].shape != value.shape:
            raise CheckpointError(
                f"{source}: tensor '{name}.{key}' has shape {tuple(value.shape)}, but the model built from "
                f"{CONFIG_FILE} expects {tuple(own[key].shape)} (weights and config do not match)"
            )
    try:
        module.load_state_dict(state, strict=strict)
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        raise CheckpointError(
            f"module {name!r}: weights do not match the model ({' '.join(first)[:300]})"
        ) from None


def file_sha256(path: Path) -> str:
    """sha256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _atomic_write(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_checkpoint(
    folder: str | os.PathLike[str],
    modules: dict[str, nn.Module],
    config: ModelConfig,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``modules`` (by name), ``config`` and JSON-serialisable ``extra`` to ``folder``; returns it."""
    folder = Path(folder)
    tensors: dict[str, torch.Tensor] = {}
    index: dict[str, dict[str, Any]] = {}
    for name, module in modules.items():
        if not name or "." in name:
            raise CheckpointError(f"module name {name!r} must be non-empty and contain no '.'")
        state = module.state_dict()
        for key, value in state.items():
            tensors[f"{name}.{key}"] = value.detach().to("cpu").contiguous().clone()
        index[name] = {
            "class": f"{type(module).__module__}.{type(module).__qualname__}",
            "num_tensors": len(state),
            "num_parameters": sum(p.numel() for p in module.parameters()),
        }
    try:
        extra_json = json.loads(json.dumps(extra or {}))
    except TypeError as err:
        raise CheckpointError(f"checkpoint extra must be JSON-serialisable: {err}") from None
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"schema_version": str(SCHEMA_VERSION)}  # one key: the header's map order is not fixed
    _atomic_write(folder / WEIGHTS_FILE, lambda p: save_file(tensors, str(p), metadata=meta))
    doc = {
        "schema_version": SCHEMA_VERSION,
        "config": config.to_dict(),
        "modules": index,
        "extra": extra_json,
        "weights_sha256": file_sha256(folder / WEIGHTS_FILE),
    }
    text = json.dumps(doc, indent=2, sort_keys=True) + "\n"
    _atomic_write(folder / CONFIG_FILE, lambda p: p.write_text(text, encoding="utf-8"))
    return folder


def read_config(folder: str | os.PathLike[str]) -> tuple[ModelConfig, dict[str, Any]]:
    """``(config, document)`` from ``folder/config.json``, checking the schema version."""
    path = Path(folder) / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint config (missing {CONFIG_FILE})")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"{path}: expected a JSON object")
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise CheckpointError(
            f"{path}: unsupported checkpoint schema_version {version!r} (this code reads {SCHEMA_VERSION})"
        )
    config_doc = doc.get("config")
    if not isinstance(config_doc, dict):
        raise CheckpointError(f"{path}: no 'config' object")
    try:
        config = ModelConfig.from_dict(config_doc)
    except (ConfigError, TypeError) as err:
        raise CheckpointError(f"{path}: bad model config ({err})") from None
    return config, doc


def load_checkpoint(
    folder: str | os.PathLike[str], *, device: str | torch.device = "cpu"
) -> LoadedCheckpoint:
    """Read a checkpoint written by :func:`save_checkpoint` -> ``(config, state_dicts, extra)``."""
    folder = Path(folder)
    config, doc = read_config(folder)
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise CheckpointError(f"{weights}: missing weights file")
    recorded = doc.get("weights_sha256")
    if recorded is not None and recorded != file_sha256(weights):
        raise CheckpointError(
            f"{weights}: sha256 differs from the weights_sha256 recorded in {CONFIG_FILE} "
            "(corrupt or modified weights)"
        )
    index = doc.get("modules", {})
    state_dicts: dict[str, dict[str, torch.Tensor]] = {name: {} for name in index}
    try:
        with safe_open(str(weights), framework="pt", device=str(device)) as f:
            meta = f.metadata() or {}
            if meta.get("schema_version", str(SCHEMA_VERSION)) != str(SCHEMA_VERSION):
                raise CheckpointError(f"{weights}: unsupported schema_version {meta.get('schema_version')!r}")
            for full_key in f.keys():  # noqa: SIM118 - safe_open has no __iter__
                name, _, key = full_key.partition(".")
                if name not in state_dicts:
                    raise CheckpointError(
                        f"{weights}: tensor {full_key!r} of a module not listed in {CONFIG_FILE}"
                    )
                tensor = f.get_tensor(full_key)
                if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                    raise CheckpointError(
                        f"{weights}: tensor {full_key!r} has non-finite values (NaN or inf)"
                    )
                state_dicts[name][key] = tensor
    except CheckpointError:
        raise
    except Exception as err:
        raise CheckpointError(f"{weights}: unreadable safetensors file ({err})") from None
    for name, info in index.items():
        if len(state_dicts[name]) != info.get("num_tensors", len(state_dicts[name])):
            raise CheckpointError(
                f"{weights}: module {name!r} has {len(state_dicts[name])} tensors, expected {info}"
            )
    return LoadedCheckpoint(config=config, state_dicts=state_dicts, extra=doc.get("extra", {}))


def checkpoint_hash(folder: str | os.PathLike[str]) -> str:
    """sha256 (hex) over ``model.safetensors`` then ``config.json``, each prefixed by its name and size."""
    h = hashlib.sha256()
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        path = Path(folder) / name
        if not path.is_file():
            raise CheckpointError(f"{path}: missing")
        h.update(f"{name}\0{path.stat().st_size}\0".encode())
        with path.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()
