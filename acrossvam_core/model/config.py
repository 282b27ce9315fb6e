"""Frozen, validated model configurations with named presets and a JSON round trip.

``ModelConfig`` is the one object stored in every checkpoint's ``config.json``. Each section is a
frozen dataclass checked in ``__post_init__``; ``to_dict``/``from_dict`` round-trip exactly through
JSON and refuse unknown keys.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from acrossvam_core.data.format import CONTEXT_FRAMES, WINDOW
from acrossvam_core.errors import ConfigError
from acrossvam_core.model.alignment import AlignmentConfig
from acrossvam_core.model.codec import CodecConfig
from acrossvam_core.model.decoder import DecoderConfig
from acrossvam_core.model.objects import MAX_OBJECTS
from acrossvam_core.model.particles import GEOM_DIM, K
from acrossvam_core.model.proposals import ProposalConfig
from acrossvam_core.model.registry import PRESET_NAMES, TEXT_TOWER_DIMS


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclass(frozen=True)
class DynamicsConfig:
    """The FiLM-conditioned particle Transformer (§3.3, App. A).

    ``steps`` is the window length T and ``context`` the number C of observed steps; ``mlp_ratio``
    sets the feed-forward width (``round(width * mlp_ratio)``). ``velocity_scale`` multiplies the
    first-order velocity features (per-step displacements are ~1e-2) and ``delta_scale`` the head's
    output, so both enter and leave the network at unit scale. Losses are mean absolute errors.
    ``velocity_prior`` adds the last step's change of position and scale to every update, so the
    network predicts a correction to constant-velocity extrapolation rather than the whole step (off
    in the paper and in checkpoints saved before the option existed).
    ``object_slots`` (0: off, as in the paper) is the number N of scene-object slots beside the K
    parts (:mod:`acrossvam_core.model.objects`); ``lambda_obj`` weighs their loss terms and
    ``lambda_ref`` the referring loss (which object the instruction names, where the data says).
    ``text_origin`` feeds the FiLM and referring maps the text's departure from the empty
    instruction's embedding (a buffer set when training starts) instead of the embedding itself: the
    empty instruction then gives exactly the unconditioned network and names no object, and weight
    decay on those maps acts only on what the text changes (off in checkpoints saved before it).
    """

    width: int = 64
    layers: int = 2
    heads: int = 4
    steps: int = 9
    context: int = 4
    slots: int = K
    text_dim: int = 384
    mlp_ratio: float = 1.0
    dropout: float = 0.0
    velocity_scale: float = 10.0
    delta_scale: float = 0.1
    head_init_std: float = 0.02
    min_scale: float = 1e-3
    lambda_tr: float = 1.0
    lambda_ro: float = 1.0
    geom_dim: int = GEOM_DIM
    velocity_prior: bool = False
    object_slots: int = 0
    lambda_obj: float = 0.5
    lambda_ref: float = 0.1
    text_origin: bool = False

    def __post_init__(self) -> None:
        for name in ("width", "layers", "heads", "steps", "context", "slots", "text_dim"):
            value = getattr(self, name)
            _check(
                isinstance(value, int) and value > 0, f"dynamics.{name} must be a positive int, got {value!r}"
            )
        _check(
            self.width % self.heads == 0, f"dynamics.width {self.width} not divisible by heads {self.heads}"
        )
        _check(self.context < self.steps, f"dynamics.context {self.context} must be < steps {self.steps}")
        _check(self.geom_dim == GEOM_DIM, f"dynamics.geom_dim must be {GEOM_DIM}, got {self.geom_dim}")
        _check(self.mlp_ratio > 0, f"dynamics.mlp_ratio must be > 0, got {self.mlp_ratio}")
        _check(0.0 <= self.dropout < 1.0, f"dynamics.dropout must be in [0, 1), got {self.dropout}")
        for name in ("velocity_scale", "delta_scale", "min_scale"):
            _check(getattr(self, name) > 0, f"dynamics.{name} must be > 0, got {getattr(self, name)}")
        _check(self.head_init_std >= 0, f"dynamics.head_init_std must be >= 0, got {self.head_init_std}")
        _check(
            isinstance(self.object_slots, int) and 0 <= self.object_slots <= MAX_OBJECTS,
            f"dynamics.object_slots must be an int in [0, {MAX_OBJECTS}], got {self.object_slots!r}",
        )
        for name in ("lambda_tr", "lambda_ro", "lambda_obj"):
            _check(getattr(self, name) >= 0, f"dynamics.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def mlp_hidden(self) -> int:
        return max(1, round(self.width * self.mlp_ratio))

    @property
    def future(self) -> int:
        """Number of predicted steps ``T - C``."""
        return self.steps - self.context


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild the model; stored in ``config.json`` of a checkpoint."""

    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    text_tower: str = "minilm"
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    codec: CodecConfig = field(default_factory=CodecConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    name: str = "custom"

    def __post_init__(self) -> None:
        _check(
            self.text_tower in TEXT_TOWER_DIMS,
            f"unknown text_tower {self.text_tower!r}; known: {', '.join(TEXT_TOWER_DIMS)}",
        )
        _check(
            (self.dynamics.context, self.dynamics.steps) == (CONTEXT_FRAMES, WINDOW),
            f"dynamics context/steps {self.dynamics.context}/{self.dynamics.steps} differ from the data "
            f"format's {CONTEXT_FRAMES} context frames in windows of {WINDOW}",
        )
        want = TEXT_TOWER_DIMS[self.text_tower]
        _check(
            want is None or want == self.dynamics.text_dim,
            f"text_tower {self.text_tower!r} gives {want}-d embeddings but dynamics.text_dim is "
            f"{self.dynamics.text_dim}",
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict (``from_dict(to_dict(c)) == c``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`ConfigError`."""
        if not isinstance(data, dict):
            raise ConfigError(f"model config must be a JSON object, got {type(data).__name__}")
        sections = {
            "dynamics": DynamicsConfig,
            "alignment": AlignmentConfig,
            "codec": CodecConfig,
            "decoder": DecoderConfig,
            "proposals": ProposalConfig,
        }
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key == "alignment" and isinstance(value, dict) and "fixed_ids" in value:
                # Written by checkpoints before the key was removed; it was never read.
                value = {k: v for k, v in value.items() if k != "fixed_ids"}
            if key in sections:
                kwargs[key] = _section(sections[key], value, key)
            elif key in ("text_tower", "name"):
                kwargs[key] = value
            else:
                raise ConfigError(f"unknown model config key {key!r}")
        return cls(**kwargs)

    def with_text_tower(self, tower: str, *, text_dim: int | None = None) -> ModelConfig:
        """Copy with another text tower; ``text_dim`` defaults to the tower's own width."""
        dim = text_dim if text_dim is not None else TEXT_TOWER_DIMS.get(tower) or self.dynamics.text_dim
        return dataclasses.replace(
            self, text_tower=tower, dynamics=dataclasses.replace(self.dynamics, text_dim=dim)
        )


def _section(cls: type, value: Any, key: str) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(f"model config {key!r} must be an object, got {type(value).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - names)
    if unknown:
        raise ConfigError(f"unknown {key} config key(s): {', '.join(unknown)}")
    # JSON has no tuples: tuple-valued fields come back as lists.
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})


PRESETS: dict[str, ModelConfig] = {
    # Paper configuration (App. A): width 64, 2 layers, 4 heads, T=9, C=4, K=3; plus the velocity
    # prior (docs/model.md, "Choices and deviations"). The committed checkpoint's preset.
    "default": ModelConfig(dynamics=DynamicsConfig(velocity_prior=True), name="default"),
    # ``default`` plus the scene's objects as extra dynamics slots (docs/model.md, "Object particles").
    "objects": ModelConfig(
        dynamics=DynamicsConfig(velocity_prior=True, object_slots=MAX_OBJECTS), name="objects"
    ),
    # For unit tests and smoke runs: a training loop of a few hundred steps takes seconds on a CPU.
    "tiny": ModelConfig(
        dynamics=DynamicsConfig(
            width=32, layers=1, heads=2, mlp_ratio=2.0, velocity_prior=True, object_slots=MAX_OBJECTS
        ),
        codec=CodecConfig(appearance_dim=8, hidden=16, glimpse_size=16),
        decoder=DecoderConfig(prior_width=16, prior_blocks=1, refiner_widths=(8, 16, 16), mask_width=8),
        proposals=ProposalConfig(slots=4, widths=(8, 16, 16, 16), width=16, layers=1, heads=2),
        name="tiny",
    ),
}
_check(set(PRESETS) == set(PRESET_NAMES), f"registry names {PRESET_NAMES} != presets {tuple(PRESETS)}")


def get_preset(name: str) -> ModelConfig:
    """A named preset (``tiny``, ``default``); unknown names raise :class:`ConfigError`."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None
