"""Training schedules per stage, with named presets matching the model presets."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from typing import Any

STAGES = ("codec", "cache", "dynamics", "decoder", "mask", "proposals")
ADAPT = "adapt"  # fine-tuning a trained checkpoint on real clips; never part of "all"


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
    """Schedules for stages (i) codec, (iii) dynamics, (iv) decoder, (v) mask and the mask-free
    proposal encoder (not a stage of the paper: the path for clips without masks); (ii) has none.

    ``variant_steps`` is the schedule length of the leave-one-robot-out dynamics; the language and
    text-free controls always run the main ``dynamics`` schedule (the same budget and seed as the
    main model); the extra seeds 1–2 — the main model and each control at that seed — run it too
    unless ``seed_steps`` sets a shorter one (then the seed pairs are like-for-like with each other,
    not with seed 0).
    ``text_dropout`` is the chance a dynamics training example sees the empty instruction instead
    of its own (every dynamics run, controls included); ``paraphrase`` trains the instruction-fed
    dynamics on a random in-template phrasing of each clip's task per step; ``film_decay`` is AdamW's
    weight decay on the FiLM maps' weights in every dynamics run (so text that carries nothing
    leaves them near zero instead of holding the noise of its gradients); ``dynamics_ema`` is the
    decay of the weights' moving average that every dynamics run validates and keeps (0: the raw
    weights); ``object_weight`` is how much more often a dynamics batch draws a clip whose task names
    an object (reach, push) than one that names none (1: uniform; every run alike, controls included);
    ``candidate_noise`` is the std (image units) of Gaussian position noise, times the future step,
    added to the rolled-out particles of the *training* candidates of stages iv and v (the dynamics
    fits its training clips closely, so unperturbed candidates teach the decoder and the masks to trust
    particles more than they deserve on new clips; validation candidates are never perturbed; 0: off);
    ``code_weight`` weighs the prior's own loss against the true frame's residual code (L1 for the
    DensePrior, the flow-matching loss for the DiffPrior) beside the appearance loss in stage iv.
    """

    codec: StageSchedule
    dynamics: StageSchedule
    decoder: StageSchedule
    mask: StageSchedule
    proposals: StageSchedule
    variant_steps: int
    seed_steps: int | None = None
    codec_frames_per_clip: int = 3
    mask_seeds: int = 3
    mask_train_clips: int = 400
    decoder_val_clips: int = 48
    proposal_frames_per_clip: int = 3
    bf16: bool = True
    text_dropout: float = 0.15
    paraphrase: bool = True
    film_decay: float = 0.0
    dynamics_ema: float = 0.0
    object_weight: float = 1.0
    candidate_noise: float = 0.0
    code_weight: float = 0.1
    name: str = "custom"
    notes: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0.0 <= self.text_dropout < 1.0:
            raise ValueError(f"text_dropout must be in [0, 1), got {self.text_dropout}")
        if self.film_decay < 0.0 or not 0.0 <= self.dynamics_ema < 1.0:
            raise ValueError(f"film_decay must be >= 0 and dynamics_ema in [0, 1), got {self}")
        if self.object_weight <= 0.0:
            raise ValueError(f"object_weight must be > 0, got {self.object_weight}")
        if self.candidate_noise < 0.0:
            raise ValueError(f"candidate_noise must be >= 0, got {self.candidate_noise}")
        if self.code_weight < 0.0:
            raise ValueError(f"code_weight must be >= 0, got {self.code_weight}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


TRAIN_PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(
        codec=StageSchedule(steps=16, batch=8, lr=3e-3, eval_every=8, warmup=2),
        dynamics=StageSchedule(steps=80, batch=16, lr=3e-3, eval_every=40, warmup=5),
        decoder=StageSchedule(steps=8, batch=4, lr=2e-3, eval_every=4, warmup=2),
        mask=StageSchedule(steps=10, batch=8, lr=3e-3, eval_every=5, warmup=2),
        proposals=StageSchedule(steps=12, batch=8, lr=3e-3, eval_every=6, warmup=2),
        variant_steps=30,
        codec_frames_per_clip=2,
        mask_seeds=3,
        mask_train_clips=6,
        decoder_val_clips=3,
        film_decay=3.0,
        dynamics_ema=0.9,
        name="tiny",
    ),
    "default": TrainConfig(
        codec=StageSchedule(steps=600, batch=32, lr=2e-3, eval_every=150),
        dynamics=StageSchedule(steps=3000, batch=128, lr=1e-3, eval_every=250, warmup=100),
        decoder=StageSchedule(steps=1000, batch=16, lr=1e-3, eval_every=200, warmup=50),
        mask=StageSchedule(steps=400, batch=16, lr=2e-3, eval_every=100, warmup=20),
        proposals=StageSchedule(steps=2000, batch=32, lr=1e-3, eval_every=250, warmup=100),
        variant_steps=1000,
        # The extra seeds 1–2 (the main model and each control) run the full 3,000 steps too: every
        # control has exactly the main model's budget at every seed (they ran 1,000 until 2026-12-25).
        # Text dropout 0.3 and a moving average of the dynamics weights, for every run: in 1,000-step
        # validation pilots (2026-12-24, docs/model.md) the language controls came nearest the
        # text-free run with them (pseudo-text / random label within −2.8 … +1.4%, against −6.7 …
        # +2.7% with dropout 0.15 and no average) and the main model lost nothing on standard and
        # counterfactual; 0.15 had also left the empty instruction 35% worse than text-free on
        # standard (the fourth object model). On the test split the retrained checkpoint's standard
        # figure came out lower than the previous recipe's (model card): the pilots' 37 standard
        # windows cannot rank recipes there.
        text_dropout=0.3,
        dynamics_ema=0.998,
        name="default",
    ),
}
# ``objects``: the ``default`` schedules and text recipe (3,000 dynamics steps, 1,000 for each extra
# seed); the main model and its controls share that budget. A step with 7 slots costs ~0.3 s at
# batch 128 here.
TRAIN_PRESETS["objects"] = dataclasses.replace(TRAIN_PRESETS["default"], name="objects")


def get_train_preset(name: str) -> TrainConfig:
    try:
        return TRAIN_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown training preset {name!r}; known: {', '.join(TRAIN_PRESETS)}") from None


@dataclass(frozen=True)
class AdaptConfig:
    """Schedules of ``--stages adapt`` (fine-tuning a trained checkpoint on real, mask-free clips):
    ``dynamics`` on the stand-in tracks, ``decoder`` (prior + refiner) on real frames, the
    ``fold_decoder`` runs that render out-of-fold candidates over ``folds`` groups of train episodes,
    and ``mask_seeds`` blend masks on those candidates (``mask``)."""

    dynamics: StageSchedule
    decoder: StageSchedule
    fold_decoder: StageSchedule
    mask: StageSchedule
    folds: int = 2
    mask_seeds: int = 3
    bf16: bool = True
    text_dropout: float = 0.15
    name: str = "custom"

    def __post_init__(self) -> None:
        if self.folds < 2:
            raise ValueError(f"adapt folds must be at least 2 (out-of-fold candidates), got {self.folds}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


ADAPT_PRESETS: dict[str, AdaptConfig] = {
    "tiny": AdaptConfig(
        dynamics=StageSchedule(steps=20, batch=8, lr=3e-4, eval_every=10, warmup=2),
        decoder=StageSchedule(steps=6, batch=4, lr=3e-4, eval_every=3, warmup=1),
        fold_decoder=StageSchedule(steps=4, batch=4, lr=3e-4, eval_every=4, warmup=1),
        mask=StageSchedule(steps=10, batch=8, lr=3e-3, eval_every=5, warmup=2),
        mask_seeds=2,
        name="tiny",
    ),
    # Sized for a 2-core CPU: 59.6 min on 230 train windows (checkpoints/droid-adapted, fp32).
    "default": AdaptConfig(
        dynamics=StageSchedule(steps=600, batch=64, lr=3e-4, eval_every=100, warmup=30),
        decoder=StageSchedule(steps=500, batch=16, lr=3e-4, eval_every=100, warmup=25),
        fold_decoder=StageSchedule(steps=250, batch=16, lr=3e-4, eval_every=250, warmup=25),
        mask=StageSchedule(steps=400, batch=16, lr=2e-3, eval_every=100, warmup=20),
        name="default",
    ),
}
ADAPT_PRESETS["objects"] = dataclasses.replace(ADAPT_PRESETS["default"], name="objects")


def get_adapt_preset(name: str) -> AdaptConfig:
    try:
        return ADAPT_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown adaptation preset {name!r}; known: {', '.join(ADAPT_PRESETS)}") from None
