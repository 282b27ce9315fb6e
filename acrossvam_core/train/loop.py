"""One small training loop shared by every stage: progress, bf16 autocast, validation selection, resume.

A stage supplies ``step(batch_index) -> (loss, logs)`` and ``validate() -> score`` (higher is better);
the loop owns the optimiser, the schedule, the progress bar, the best-on-validation copy of the
weights and a resumable state file. Selection uses validation data only. The loop runs on the
device of the model's weights (bf16 autocast of that device's type); under ``torchrun`` the step
runs through DistributedDataParallel and rank 0 validates, saves and shows progress
(:mod:`acrossvam_core.train.distributed`).
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from tqdm import tqdm

from acrossvam_core import runtime
from acrossvam_core.train import distributed
from acrossvam_core.train.config import StageSchedule


@dataclass(frozen=True)
class StageRun:
    """How one stage runs: its schedule (steps, batch, lr, warm-up, evaluation interval), the seed of
    its sampling, bf16 autocast, a state file to save and resume from, a progress bar, and AdamW's
    weight decay: ``weight_decay`` for every parameter but those whose name ends with a suffix in
    ``decay`` (``(suffix, weight_decay)`` pairs, the first match wins). With ``ema`` (a decay, e.g.
    0.998) validation scores, and the loop keeps, an exponential moving average of the weights
    instead of the last step's (1,000-step dynamics pilots: 0.7-2.9% lower validation error)."""

    schedule: StageSchedule
    seed: int = 0
    bf16: bool = True
    state_path: Path | None = None
    progress: bool = True
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    decay: tuple[tuple[str, float], ...] = ()
    ema: float = 0.0

    def param_groups(self, model: nn.Module) -> list[dict[str, Any]]:
        """AdamW parameter groups of ``model``'s trainable parameters, one per weight decay (a
        single group without ``decay``)."""
        groups: dict[float, list[nn.Parameter]] = {}
        for name, p in model.named_parameters():
            if p.requires_grad:
                wd = next((w for suffix, w in self.decay if name.endswith(suffix)), self.weight_decay)
                groups.setdefault(wd, []).append(p)
        return [{"params": ps, "weight_decay": wd} for wd, ps in groups.items()]


@dataclass
class LoopResult:
    best_score: float
    best_step: int
    steps: int
    seconds: float
    history: list[dict[str, float]] = field(default_factory=list)

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else float("nan")


def autocast(enabled: bool, device: torch.device | str = "cpu") -> torch.autocast:
    """bf16 autocast on ``device`` (on the CPU a codec training step at batch 32 measured ~8x faster
    here than fp32)."""
    return runtime.autocast(device, enabled)


def learning_rate(cfg: StageSchedule, i: int) -> float:
    """Linear warm-up, then cosine decay to a tenth of ``cfg.lr`` at the last step."""
    if i < cfg.warmup:
        return cfg.lr * (i + 1) / cfg.warmup
    frac = (i - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))


class _Ema:
    """Exponential moving average of a model's floating-point parameters and buffers; the decay
    ramps as ``min(decay, (1 + t) / (10 + t))`` so the first steps do not dominate it."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        self.decay, self.t = decay, 0
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items() if v.is_floating_point()}

    def update(self, model: nn.Module) -> None:
        self.t += 1
        d = min(self.decay, (1 + self.t) / (10 + self.t))
        with torch.no_grad():
            for k, v in model.state_dict().items():
                if k in self.shadow:
                    self.shadow[k].lerp_(v, 1.0 - d)

    @contextlib.contextmanager
    def applied(self, model: nn.Module) -> Iterator[None]:
        """``model`` holds the averaged weights inside the block and its own after it."""
        own = {k: v.detach().clone() for k, v in model.state_dict().items() if k in self.shadow}
        model.load_state_dict(self.shadow, strict=False)
        try:
            yield
        finally:
            model.load_state_dict(own, strict=False)

    def state(self) -> dict[str, Any]:
        return {"t": self.t, "shadow": self.shadow}

    def load(self, state: dict[str, Any]) -> None:
        self.t = int(state["t"])
        self.shadow = {k: v.clone() for k, v in state["shadow"].items()}


@dataclass
class _Progress:
    """What a resumed loop needs: next step, best score and step, its weights, the history and the
    weights' moving average (with ``StageRun.ema``)."""

    best_state: dict[str, Tensor]
    start: int = 0
    best_score: float = -math.inf
    best_step: int = -1
    history: list[dict[str, float]] = field(default_factory=list)
    ema: dict[str, Any] | None = None

    @classmethod
    def load(cls, path: Path | None, model: nn.Module, opt: torch.optim.Optimizer) -> _Progress:
        """The saved state at ``path`` (loaded into ``model`` and ``opt``), or a fresh start."""
        if path is None or not path.is_file():
            return cls(copy.deepcopy(model.state_dict()))
        saved = torch.load(path, weights_only=True, map_location=runtime.module_device(model))
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        return cls(saved["best"], int(saved["step"]), float(saved["best_score"]), int(saved["best_step"]),
                   json.loads(saved["history"]), saved.get("ema"))  # fmt: skip

    def save(
        self, path: Path, model: nn.Module, opt: torch.optim.Optimizer, step: int, ema: _Ema | None
    ) -> None:
        """Write the state after ``step`` steps atomically (a temporary file, then a rename)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        state = {"model": model.state_dict(), "opt": opt.state_dict(), "best": self.best_state, "step": step,
                 "best_score": self.best_score, "best_step": self.best_step,
                 "history": json.dumps(self.history), **({"ema": ema.state()} if ema else {})}  # fmt: skip
        torch.save(state, tmp)
        tmp.replace(path)


def fit(
    model: nn.Module,
    step: Callable[[int], tuple[Tensor, dict[str, float]]],
    validate: Callable[[], float],
    run: StageRun,
    *,
    desc: str,
) -> LoopResult:
    """Train ``model`` for the schedule's steps; on return it holds the best-on-validation weights.

    With ``run.state_path`` the loop saves its state at every evaluation and resumes from it.
    """
    cfg, state_path = run.schedule, run.state_path if distributed.is_main() else None
    progress, device = run.progress and distributed.is_main(), runtime.module_device(model)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(run.param_groups(model), lr=cfg.lr)
    st = _Progress.load(run.state_path, model, opt)
    ema = _Ema(model, run.ema) if run.ema else None
    if ema is not None and st.ema is not None:
        ema.load(st.ema)
    train_step = distributed.wrap(model, step)
    t0, elapsed0 = time.perf_counter(), float(st.history[-1]["elapsed"]) if st.history else 0.0
    bar = tqdm(range(st.start, cfg.steps), desc=desc, unit="step", disable=not progress, initial=st.start,
               total=cfg.steps)  # fmt: skip
    running: dict[str, float] = {}
    for i in bar:
        model.train()
        for g in opt.param_groups:
            g["lr"] = learning_rate(cfg, i)
        with autocast(run.bf16, device):
            loss, logs = train_step(i)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if run.grad_clip:
            nn.utils.clip_grad_norm_(params, run.grad_clip)
        opt.step()
        if ema is not None:
            ema.update(model)
        for k, v in {"loss": loss.item(), **logs}.items():
            running[k] = 0.9 * running.get(k, v) + 0.1 * v
        bar.set_postfix({k: f"{v:.4f}" for k, v in list(running.items())[:3]}, refresh=False)
        if (i + 1) % cfg.eval_every == 0 or i + 1 == cfg.steps:
            model.eval()
            with ema.applied(model) if ema else contextlib.nullcontext():
                with torch.inference_mode():
                    score = distributed.main_score(validate)
                if score > st.best_score:
                    st.best_score, st.best_step = score, i + 1
                    st.best_state = copy.deepcopy(model.state_dict())
            st.history.append({"step": i + 1, "val": score, "elapsed": elapsed0 + time.perf_counter() - t0,
                               **running})  # fmt: skip
            bar.set_postfix(
                {"val": f"{score:.4f}", "best": f"{st.best_score:.4f}@{st.best_step}"}, refresh=False
            )
            if state_path is not None:
                st.save(state_path, model, opt, i + 1, ema)
    bar.close()
    model.load_state_dict(st.best_state)
    model.eval()
    seconds = elapsed0 + time.perf_counter() - t0
    return LoopResult(st.best_score, st.best_step, cfg.steps, seconds, st.history)
