"""A few dynamics training steps on synthetic trajectories; rank 0 saves the weights to ``argv[1]``.

``tests/test_distributed.py`` runs it once as one process and once under ``torchrun --nproc-per-node
2`` (gloo on the CPU) with the same global batch, and compares the two sets of weights.
"""

from __future__ import annotations

import sys

import torch

from acrossvam_core.model.config import get_preset
from acrossvam_core.model.dynamics import ParticleDynamics
from acrossvam_core.train import distributed
from acrossvam_core.train.config import StageSchedule
from acrossvam_core.train.loop import StageRun
from acrossvam_core.train.stages import TrajectoryBank, train_dynamics

STEPS, BATCH, CLIPS = 6, 7, 12  # a batch of 7 splits 3 + 4: unequal slices, weighted losses


def main(out: str) -> None:
    torch.set_num_threads(1)
    cfg = get_preset("tiny").dynamics
    gen = torch.Generator().manual_seed(0)
    y = torch.rand(CLIPS, cfg.steps, cfg.slots, 6, generator=gen)
    e = torch.randn(CLIPS, cfg.text_dim, generator=gen)
    bank = TrajectoryBank([f"clip{i}" for i in range(CLIPS)], y, e, empty=torch.zeros(cfg.text_dim))
    torch.manual_seed(0)
    net = ParticleDynamics(cfg)
    initial = {k: v.clone() for k, v in net.state_dict().items()}
    sched = StageSchedule(steps=STEPS, batch=BATCH, lr=3e-3, eval_every=STEPS, warmup=2)
    train_dynamics(net, bank, bank, StageRun(sched, seed=0, bf16=False, progress=False), text_dropout=0.3)
    if distributed.is_main():
        torch.save({"weights": net.state_dict(), "initial": initial, "world": distributed.world_size()}, out)


if __name__ == "__main__":
    main(sys.argv[1])
