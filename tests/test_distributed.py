"""Devices and data-parallel training: ``resolve_device``, the batch split, and a ``torchrun`` run with
two gloo processes that takes the same steps as one process with the same global batch."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from acrossvam_core.errors import UsageError
from acrossvam_core.runtime import resolve_device
from acrossvam_core.train import distributed

ROOT = Path(__file__).resolve().parents[1]
PROBE = Path(__file__).with_name("distributed_probe.py")
TOLERANCE = 1e-5  # max |Δw| after 6 AdamW steps: only the order of float sums differs


def test_resolve_device_names() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(UsageError, match="device must be one of"):
        resolve_device("tpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_without_a_gpu_is_one_clear_error() -> None:
    with pytest.raises(UsageError, match="no CUDA device"):
        resolve_device("cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_device_under_torchrun_is_the_local_rank(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LOCAL_RANK", "0")
    assert resolve_device("cuda") == torch.device("cuda", 0)


def test_shard_splits_the_global_batch_with_weights(monkeypatch: pytest.MonkeyPatch) -> None:
    assert distributed.shard(7) == distributed.Shard(slice(None), 1.0)  # one process: everything
    monkeypatch.setenv("WORLD_SIZE", "2")
    rows, weights = [], []
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        part = distributed.shard(7)
        rows += list(range(7))[part.rows]
        weights.append(part.weight)
    assert rows == list(range(7))  # contiguous, disjoint, complete
    assert weights == [3 * 2 / 7, 4 * 2 / 7]  # the weighted mean of the two slice means is the mean
    with pytest.raises(UsageError, match="cannot be split"):
        distributed.shard(1)


def _run(args: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("WORLD_SIZE", None)
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_torchrun_two_processes_match_one(tmp_path: Path) -> None:
    """The same 6 dynamics steps (global batch 7, text dropout) in one process and under torchrun with
    two gloo ranks (slices of 3 and 4 rows): the weights agree to 1e-5."""
    one, two = tmp_path / "one.pt", tmp_path / "two.pt"
    _run([sys.executable, str(PROBE), str(one)])
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    _run([*torchrun, str(PROBE), str(two)])
    a, b = torch.load(one, weights_only=True), torch.load(two, weights_only=True)
    assert (a["world"], b["world"]) == (1, 2)
    diffs = {k: (a["weights"][k] - b["weights"][k]).abs().max().item() for k in a["weights"]}
    assert max(diffs.values()) < TOLERANCE, sorted(diffs.items(), key=lambda kv: -kv[1])[:3]
    moved = max((a["weights"][k] - a["initial"][k]).abs().max().item() for k in a["weights"])
    assert moved > 1000 * TOLERANCE  # the steps did change the weights: agreeing is not trivial


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_session_on_cuda_matches_the_cpu(tiny_checkpoint: Path, simvrs_small: Path) -> None:
    """The same clip and text on both devices: the rollout agrees to 1e-3, the frames to ~1 level."""
    import numpy as np

    from acrossvam_core.data import open_dataset
    from acrossvam_core.inference import InferenceSession
    from acrossvam_core.model.world_model import load_checkpoint

    clip = open_dataset(simvrs_small).split("test")[0]
    preds = {}
    for device in ("cpu", "cuda"):
        session = InferenceSession(load_checkpoint(tiny_checkpoint, device=device).model)
        assert session.device.type == device
        session.encode(clip)
        preds[device] = session.predict(clip.instruction)[0]
    cpu, gpu = preds["cpu"], preds["cuda"]
    assert np.abs(cpu.geometry - gpu.geometry).max() < 1e-3
    assert np.abs(cpu.delivered.astype(np.int16) - gpu.delivered).mean() < 2.0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_dynamics_steps_on_cuda_match_the_cpu() -> None:
    from acrossvam_core.model.config import get_preset
    from acrossvam_core.model.dynamics import ParticleDynamics
    from acrossvam_core.train.config import StageSchedule
    from acrossvam_core.train.loop import StageRun
    from acrossvam_core.train.stages import TrajectoryBank, train_dynamics

    cfg = get_preset("tiny").dynamics
    gen = torch.Generator().manual_seed(0)
    y, e = torch.rand(8, cfg.steps, cfg.slots, 6, generator=gen), torch.randn(8, cfg.text_dim, generator=gen)
    bank = TrajectoryBank([f"c{i}" for i in range(8)], y, e, empty=torch.zeros(cfg.text_dim))
    weights = {}
    for device in ("cpu", "cuda"):
        torch.manual_seed(0)
        net = ParticleDynamics(cfg).to(device)
        run = StageRun(
            StageSchedule(steps=3, batch=8, lr=1e-3, eval_every=3, warmup=1), bf16=False, progress=False
        )
        train_dynamics(net, bank, bank, run, text_dropout=0.2)
        weights[device] = {k: v.cpu() for k, v in net.state_dict().items()}
    assert max((weights["cpu"][k] - weights["cuda"][k]).abs().max().item() for k in weights["cpu"]) < 1e-3
