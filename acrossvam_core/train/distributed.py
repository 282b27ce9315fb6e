"""Data-parallel training under ``torchrun``: DistributedDataParallel when ``WORLD_SIZE`` > 1.

``torchrun --nproc-per-node N -m acrossvam_viz.cli train …`` runs the same command line in N
processes (gloo on the CPU, nccl on GPUs, one GPU per rank); without ``torchrun`` every function
here is the single-process identity.

The split of a step's batch: every rank draws the step's *global* batch from the same seeded
generator, exactly as one process would (same indices, same text dropout), then takes its own
contiguous slice (:func:`shard`). DDP averages the ranks' gradients; scaling each rank's loss by
``rows_here · N / rows`` (:attr:`Shard.weight`, 1 for equal slices) makes that average the gradient
of the mean over the whole global batch, so N processes take the steps one process would take with
that batch (up to the order of float sums: ``tests/test_distributed.py`` checks 1e-5). A stage that
does not shard its batch is still exact: every rank then computes the whole batch.

Rank 0 alone validates (the score is broadcast, so every rank keeps the same best weights), writes
checkpoints, state files and reports, and shows progress bars; :func:`main_first` lets rank 0 build a
shared file (the particle cache) before the other ranks read it.
"""

from __future__ import annotations

import atexit
import contextlib
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn

from acrossvam_core.errors import UsageError

StepFn = Callable[[int], tuple[Tensor, dict[str, float]]]


def world_size() -> int:
    """Processes in the job (``WORLD_SIZE``, set by ``torchrun``; 1 without it)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def rank() -> int:
    """This process's rank (``RANK``; 0 without ``torchrun``)."""
    return int(os.environ.get("RANK", "0"))


def enabled() -> bool:
    """Whether this process is one of several (``WORLD_SIZE`` > 1)."""
    return world_size() > 1


def is_main() -> bool:
    """Rank 0: the process that writes files, logs and shows progress."""
    return rank() == 0


def init(device: torch.device | None = None) -> None:
    """Join the process group once (nccl for a CUDA ``device``, else gloo); nothing without torchrun."""
    if not enabled() or dist.is_initialized():
        return
    cuda = device is not None and device.type == "cuda"
    if cuda:
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if cuda else "gloo")
    atexit.register(shutdown)


def shutdown() -> None:
    """Leave the process group (at exit; safe to call twice)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


@dataclass(frozen=True)
class Shard:
    """This rank's rows of a global batch, and the weight of its loss (see the module docstring)."""

    rows: slice
    weight: float


def shard(n: int) -> Shard:
    """This rank's contiguous slice of a global batch of ``n`` rows (all of them in one process)."""
    world = world_size()
    if world == 1:
        return Shard(slice(None), 1.0)
    if n < world:
        raise UsageError(f"a global batch of {n} rows cannot be split over {world} processes")
    lo, hi = rank() * n // world, (rank() + 1) * n // world
    return Shard(slice(lo, hi), (hi - lo) * world / n)


class _Step(nn.Module):
    """The stage's step as a module, so DDP sees one forward (which may call the model many times:
    teacher forcing and a rollout) and one backward per step; ``logs`` keeps the step's log values."""

    def __init__(self, model: nn.Module, step: StepFn) -> None:
        super().__init__()
        self.model = model
        self.step = step
        self.logs: dict[str, float] = {}

    def forward(self, i: int) -> Tensor:
        loss, self.logs = self.step(i)
        return loss


def wrap(model: nn.Module, step: StepFn) -> StepFn:
    """``step`` as the training loop calls it: under torchrun through DistributedDataParallel over
    ``model`` (its gradients averaged over the ranks in the backward pass), else ``step`` itself."""
    if not enabled():
        return step
    device = next(model.parameters()).device
    init(device)
    ids = [device.index] if device.type == "cuda" else None
    # static_graph: every step of a stage uses the same weights (some, never: a frozen or unused part),
    # which DDP then learns from the first step instead of searching the graph at every step.
    ddp = nn.parallel.DistributedDataParallel(_Step(model, step), device_ids=ids, static_graph=True)

    def run(i: int) -> tuple[Tensor, dict[str, float]]:
        loss = ddp(i)
        return loss, ddp.module.logs

    return run


def main_score(validate: Callable[[], float]) -> float:
    """``validate()`` on rank 0, broadcast to every rank (one process: just ``validate()``)."""
    if not enabled():
        return validate()
    value = [validate() if is_main() else 0.0]
    dist.broadcast_object_list(value, src=0)
    return float(value[0])


def barrier() -> None:
    """Wait for every rank (nothing in one process)."""
    if enabled():
        init()
        dist.barrier()


@contextlib.contextmanager
def main_first() -> Iterator[None]:
    """Rank 0 runs the block first (it writes a file, the particle cache), the others after it (they
    read that file back); in one process just the block."""
    if not enabled():
        yield
        return
    if not is_main():
        barrier()
    yield
    if is_main():
        barrier()
