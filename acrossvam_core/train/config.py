"""Training schedules per stage, with named presets matching the model presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

STAGES = ("codec", "cache", "dynamics", "decoder", "mask")


@dataclass(frozen=True)
class StageSchedule:
    steps: int
    batch: int
    lr: float
    eval_every: int
    warmup: int = 50

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch < 1 or self.lr <= 0 or self.eval_every < 1:
            raise ValueError(f"bad stage schedule {self}")


@dataclass(frozen=True)
class TrainConfig:
    """Schedules for stages (i) codec and (iii) dynamics; stage (ii) has no schedule."""

    codec: StageSchedule
    dynamics: StageSchedule
    codec_frames_per_clip: int = 3
    bf16: bool = True
    name: str = "custom"
    notes: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


TRAIN_PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(
        codec=StageSchedule(steps=40, batch=8, lr=2e-3, eval_every=20, warmup=5),
        dynamics=StageSchedule(steps=150, batch=16, lr=2e-3, eval_every=50, warmup=10),
        name="tiny"),
    "default": TrainConfig(
        codec=StageSchedule(steps=1200, batch=32, lr=1e-3, eval_every=200),
        dynamics=StageSchedule(steps=6000, batch=128, lr=1e-3, eval_every=250, warmup=100),
        name="default"),
}


def get_train_preset(name: str) -> TrainConfig:
    try:
        return TRAIN_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown training preset {name!r}; known: {', '.join(TRAIN_PRESETS)}") from None
