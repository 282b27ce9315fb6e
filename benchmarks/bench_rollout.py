"""Rollout latency and training throughput of the particle Transformer on this CPU.

Writes ``benchmarks/results/rollout.json``:

* 5-step autoregressive rollout (C=4 -> T=9) at batch 1 and batch 16, text embedding from a warm
  :class:`TextEmbeddingCache` (the lookup is inside the timed region): p50/p95 ms over ``--runs``,
  with the scene's objects (the ``objects`` preset: 4 object slots, 3 of them holding an object;
  target p50 <= 10 ms at batch 1) and without (the ``default`` preset, the paper's parts-only
  dynamics, as the committed checkpoint runs it);
* training steps/s at batch 64 (``dynamics_loss`` + backward + AdamW) in fp32 and with
  ``torch.autocast("cpu", dtype=torch.bfloat16)``.

Both text widths are measured: 384 (MiniLM, the default tower) and 768 (OpenCLIP ConvNeXt-L/320;
random unit vectors stand in for its embeddings, which only changes values, not cost).

    .venv/bin/python benchmarks/bench_rollout.py [--runs 300] [--threads 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from _machine import speed_reference

from acrossvam_core.model.config import get_preset
from acrossvam_core.model.dynamics import ParticleDynamics, count_trainable, dynamics_loss
from acrossvam_core.model.objects import APPEARANCE_DIM, ObjectInputs
from acrossvam_core.model.text import RandomLabelTower, TextEmbeddingCache, TextTower

INSTRUCTIONS = ["move the gripper left", "move the gripper right", "open the gripper", "lift the arm"] * 4


def _tower(dim: int) -> TextTower:
    if dim == 384:
        try:
            from acrossvam_core.model.text import MiniLMTower

            return MiniLMTower()
        except Exception:  # pragma: no cover - falls back to same-width random vectors
            pass
    return RandomLabelTower(dim=dim)


def _build(preset: str, text_dim: int) -> ParticleDynamics:
    """The dynamics of a model preset with another text width, in eval mode."""
    return ParticleDynamics(dataclasses.replace(get_preset(preset).dynamics, text_dim=text_dim)).eval()


def _geometry(b: int, t: int) -> torch.Tensor:
    y = torch.rand(b, t, 3, 6)
    y[..., 2:4] = 0.05 + 0.3 * y[..., 2:4]
    y[..., 4] += 1.0
    y[..., 5] = 1.0
    return y


def _objects(b: int, t: int, slots: int) -> ObjectInputs:
    """``slots`` object slots of which all but the last hold an object."""
    app = torch.rand(b, slots, APPEARANCE_DIM)
    app[..., -1] = 1.0
    app[:, -1, -1] = 0.0
    geometry = _geometry(b * slots, t).view(b, slots, t, 3, 6)[:, :, :, 0].transpose(1, 2)
    return ObjectInputs(geometry.contiguous(), app)


def _percentiles(samples: list[float]) -> dict[str, float]:
    s = sorted(samples)
    pick = lambda q: s[min(len(s) - 1, round(q * (len(s) - 1)))] * 1e3  # noqa: E731
    return {"p50_ms": pick(0.5), "p95_ms": pick(0.95), "mean_ms": statistics.fmean(s) * 1e3, "runs": len(s)}


def bench_rollout(
    model: ParticleDynamics, cache: TextEmbeddingCache, batch: int, runs: int, *, objects: bool = False
) -> dict[str, float]:
    texts = INSTRUCTIONS[:batch] if batch <= len(INSTRUCTIONS) else (INSTRUCTIONS * batch)[:batch]
    cache.encode(texts)  # warm the cache: the timed region only looks embeddings up
    y_ctx = _geometry(batch, model.config.context)
    objs = _objects(batch, model.config.context, model.config.object_slots) if objects else None
    for _ in range(20):
        model.rollout(y_ctx, cache.encode_tensor(texts), steps=5, objects=objs, return_objects=objects)
    samples = []
    for _ in range(runs):
        start = time.perf_counter()
        model.rollout(y_ctx, cache.encode_tensor(texts), steps=5, objects=objs, return_objects=objects)
        samples.append(time.perf_counter() - start)
    return _percentiles(samples)


def bench_training(model: ParticleDynamics, *, bf16: bool, batch: int, steps: int) -> dict[str, float]:
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    y, e = _geometry(batch, model.config.steps), torch.randn(batch, model.config.text_dim)

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = dynamics_loss(model, y, e)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(5):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    elapsed = time.perf_counter() - start
    model.eval()
    return {
        "steps_per_s": steps / elapsed,
        "ms_per_step": 1e3 * elapsed / steps,
        "steps": steps,
        "batch": batch,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=300)
    parser.add_argument("--train-steps", type=int, default=40)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "rollout.json")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    results: dict[str, object] = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "loadavg_start": os.getloadavg(),
        },
        "presets": {"with_objects": "objects", "parts_only": "default"},
        "speed_reference": speed_reference(),
        "target": "rollout_5_steps_with_objects.batch_1.p50_ms <= 10",
        "by_text_dim": {},
    }
    for dim in (384, 768):
        with_objects, model = _build("objects", dim), _build("default", dim)
        cache = TextEmbeddingCache(_tower(dim))
        entry: dict[str, object] = {
            "text_tower": cache.tower_id,
            "trainable_parameters": count_trainable(model),
            "trainable_parameters_with_objects": count_trainable(with_objects),
            "object_slots": with_objects.config.object_slots,
            "rollout_5_steps_with_objects": {
                f"batch_{b}": bench_rollout(with_objects, cache, b, args.runs, objects=True) for b in (1, 16)
            },
            "rollout_5_steps": {f"batch_{b}": bench_rollout(model, cache, b, args.runs) for b in (1, 16)},
            "training_batch_64": {
                "fp32": bench_training(model, bf16=False, batch=64, steps=args.train_steps),
                "bf16_autocast": bench_training(model, bf16=True, batch=64, steps=args.train_steps),
            },
        }
        train = entry["training_batch_64"]
        assert isinstance(train, dict)
        entry["faster_training_precision"] = max(train, key=lambda k: train[k]["steps_per_s"])
        results["by_text_dim"][str(dim)] = entry  # type: ignore[index]
        print(json.dumps({dim: entry}, indent=2))
    results["machine"]["loadavg_end"] = os.getloadavg()  # type: ignore[index]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
