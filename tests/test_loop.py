"""The shared training loop: parameter groups' weight decay, the weights' moving average, resume."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from torch import nn

from acrossvam_core.train.config import StageSchedule
from acrossvam_core.train.loop import StageRun, _Ema, fit

W_TRUE = torch.tensor([[1.0, -2.0, 0.5]])


Step = Callable[[int], tuple[torch.Tensor, dict[str, float]]]


def _step(model: nn.Linear, fail_at: int | None = None) -> Step:
    """A noisy least-squares step whose batch depends only on the step index (so a resumed run
    draws what an uninterrupted one does)."""

    def step(i: int) -> tuple[torch.Tensor, dict[str, float]]:
        if i == fail_at:
            raise KeyboardInterrupt
        g = torch.Generator().manual_seed(i)
        x = torch.randn(16, 3, generator=g)
        y = x @ W_TRUE.T + 0.5 * torch.randn(16, 1, generator=g)
        return ((model(x) - y) ** 2).mean(), {}

    return step


def _validate(model: nn.Linear) -> Callable[[], float]:
    return lambda: -float((model.weight - W_TRUE).norm())


def _run(ema: float, state: Path | None = None, fail_at: int | None = None) -> nn.Linear:
    torch.manual_seed(0)
    model = nn.Linear(3, 1)
    sched = StageSchedule(steps=60, batch=16, lr=0.3, eval_every=10, warmup=2)
    fit(model, _step(model, fail_at), _validate(model), StageRun(sched, bf16=False, progress=False,
        state_path=state, ema=ema), desc="test")  # fmt: skip
    return model


def test_ema_averages_then_gives_the_weights_back() -> None:
    model = nn.Linear(2, 1)
    ema = _Ema(model, decay=0.5)
    start = model.weight.detach().clone()
    with torch.no_grad():
        model.weight.add_(1.0)
    ema.update(model)  # t = 1: weight (1 + 1) / (10 + 1) -> min(0.5, 2/11) on the old average
    d = min(0.5, 2 / 11)
    want = d * start + (1 - d) * (start + 1.0)
    with ema.applied(model):
        assert torch.allclose(model.weight, want)
    assert torch.allclose(model.weight, start + 1.0)


def test_fit_keeps_the_average_and_resumes_it_exactly(tmp_path: Path) -> None:
    plain, averaged = _run(0.0), _run(0.9)
    assert not torch.equal(averaged.weight, plain.weight)  # the average is what the loop kept
    assert (averaged.weight - W_TRUE).norm() < 0.2  # and it learnt
    state = tmp_path / "loop.pt"
    with pytest.raises(KeyboardInterrupt):
        _run(0.9, state, fail_at=35)  # the state of step 30 is on disk
    resumed = _run(0.9, state)
    assert torch.equal(resumed.weight, averaged.weight) and torch.equal(resumed.bias, averaged.bias)
