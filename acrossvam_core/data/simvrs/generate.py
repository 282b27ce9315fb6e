"""The SimVRS generation job: plan the splits, simulate units in a worker pool, resume, manifest.

Workers write clips themselves through :func:`format.write_clip` (atomic); clips already on disk
are skipped, so an interrupted run resumes where it stopped. With ``ray`` (a cluster:
:mod:`acrossvam_core.cluster`) each unit is a Ray task that returns its missing clips, and this
process writes them, so the nodes need no shared disk and the bytes are those of a local run.
The command line is ``acrossvam data generate``. Presets live in :mod:`.presets`, the plan in
:mod:`.plan`, one unit's simulation in :mod:`.simulate`.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import format as fmt
from . import _gl
from . import controllers as C
from .plan import Unit, plan_split
from .presets import get_preset
from .simulate import GENERATOR, simulate_unit

Job = tuple[str, Unit, int, str]  # (out folder, unit, seed, preset): what a worker is sent
_WORLDS: dict[str, C.World] = {}  # per process: the compiled scene of the robot in use


def _world(robot: str) -> C.World:
    """The robot's world, built on first use. Only one is kept (a world holds ~100-300 MB of meshes
    and GL buffers); jobs are sorted by robot, so each worker builds each robot about once."""
    if robot not in _WORLDS:
        for other in list(_WORLDS):
            _WORLDS.pop(other).close()
        _WORLDS[robot] = C.World(robot)
    return _WORLDS[robot]


@dataclass(frozen=True)
class UnitResult:
    split: str
    robot: str
    written: int
    skipped: int
    seconds: float


def _run_unit(job: Job) -> UnitResult:
    """Worker entry: simulate a unit unless all its clips exist; write only the missing ones."""
    out, unit, seed, preset = job
    todo = [not fmt.clip_done(out, cid) for cid in unit.clip_ids()]
    if not any(todo):
        return UnitResult(unit.split, unit.robot, 0, unit.size, 0.0)
    t = time.perf_counter()
    clips = simulate_unit(_world(unit.robot), unit, seed, preset)
    for (record, arrays), need in zip(clips, todo, strict=True):
        if need:
            fmt.write_clip(out, record, arrays)
    return UnitResult(unit.split, unit.robot, sum(todo), unit.size - sum(todo), time.perf_counter() - t)


def _simulate_missing(task: tuple[Job, list[bool]]) -> tuple[UnitResult, list[tuple[fmt.ClipRecord, dict]]]:
    """Ray task: simulate a unit and return the clips flagged missing (the driver writes them)."""
    (_, unit, seed, preset), todo = task
    _gl.use_default_gl()
    t = time.perf_counter()
    clips = simulate_unit(_world(unit.robot), unit, seed, preset)
    kept = [clip for clip, need in zip(clips, todo, strict=True) if need]
    return UnitResult(unit.split, unit.robot, len(kept), unit.size - len(kept), time.perf_counter() - t), kept


def _ray_results(jobs: list[Job], target: str) -> Iterator[UnitResult]:
    """The jobs as Ray tasks on ``target``; each unit's missing clips are written here, in job order."""
    from acrossvam_core.cluster import map_ordered

    todo = [[not fmt.clip_done(job[0], cid) for cid in job[1].clip_ids()] for job in jobs]
    tasks = [(job, need) for job, need in zip(jobs, todo, strict=True) if any(need)]
    for job, need in zip(jobs, todo, strict=True):
        if not any(need):
            yield UnitResult(job[1].split, job[1].robot, 0, job[1].size, 0.0)
    results = map_ordered(_simulate_missing, tasks, target=target, pool="simvrs-egl")
    for ((out, *_), _), (result, clips) in zip(tasks, results, strict=True):
        for record, arrays in clips:
            fmt.write_clip(out, record, arrays)
        yield result


@dataclass(frozen=True)
class GenerateReport:
    """What a :func:`generate` call did. ``clips_per_s`` counts written clips per wall second;
    ``robot_seconds`` is the mean worker time per written clip, per robot (includes model builds)."""

    out: Path
    preset: str
    seed: int
    workers: int
    planned: int
    written: int
    skipped: int
    seconds: float
    clips_per_s: float
    per_split: dict[str, int]
    per_robot: dict[str, int]
    robot_seconds: dict[str, float]
    manifest_clips: int


def _check_target(out: Path, preset: str, seed: int, holdout: str | None) -> None:
    """Refuse to mix clips of another preset/seed/holdout into an existing dataset folder."""
    meta = out / fmt.DATASET_JSON
    if not meta.is_file():
        return
    try:
        info = json.loads(meta.read_text())
    except (OSError, ValueError) as e:
        raise fmt.DataError(f"{meta}: unreadable ({e})") from e
    have = (info.get("preset"), info.get("seed"), info.get("holdout_robot"), info.get("generator_version", 1))
    want = (preset, seed, holdout, get_preset(preset).version)
    if have != want:
        raise fmt.DataError(
            f"{out} holds preset/seed/holdout/generator version {have}, not {want}; use another folder"
        )


@contextlib.contextmanager
def _unit_results(jobs: list[Job], workers: int, ray: str = "off") -> Iterator[Iterable[UnitResult]]:
    """The jobs' results as they finish: run in this process, in a spawn-context pool of ``workers``
    (terminated on exit), or as Ray tasks on the cluster ``ray`` (unless ``off``)."""
    if ray != "off":
        yield _ray_results(jobs, ray)
        return
    if workers <= 1:
        yield map(_run_unit, jobs)
        return
    with mp.get_context("spawn").Pool(workers, initializer=_gl.use_default_gl) as pool:
        yield pool.imap_unordered(_run_unit, jobs, chunksize=1)


def _execute(jobs: list[Job], workers: int, progress: bool, ray: str = "off") -> list[UnitResult]:
    """Run every job with a progress bar; results in completion order."""
    results: list[UnitResult] = []
    bar = tqdm(total=sum(j[1].size for j in jobs), desc="simvrs", unit="clip", disable=not progress)
    with bar, _unit_results(jobs, workers, ray) as done:
        for r in done:
            results.append(r)
            bar.update(r.written + r.skipped)
    return results


def generate(
    out: Path | str,
    preset: str = "small",
    seed: int = 0,
    workers: int = 1,
    splits: Sequence[str] | None = None,
    clips: int | None = None,
    holdout_robot: str | None = None,
    progress: bool = True,
    ray: str = "off",
) -> GenerateReport:
    """Generate (or resume) a SimVRS dataset in ``out`` and rebuild its manifest.

    ``splits`` picks a subset of train/val/test; ``clips`` caps EACH split at that many clips (the
    first ones of the full preset's split, identical bytes); ``holdout_robot`` keeps one robot out
    of train and val (test keeps every robot). ``workers`` > 1 runs a spawn-context process pool;
    ``ray`` (``auto`` or a cluster address; :mod:`acrossvam_core.cluster`) runs one Ray task per unit
    instead, with the same bytes.
    """
    p = get_preset(preset)
    splits = list(fmt.SPLITS if splits is None else splits)
    bad = [s for s in splits if s not in fmt.SPLITS]
    if bad or not splits:
        raise ValueError(f"bad splits {bad or splits!r} (expected a subset of {', '.join(fmt.SPLITS)})")
    if holdout_robot is not None and holdout_robot not in p.robots:
        raise ValueError(f"holdout robot {holdout_robot!r} not in preset {preset!r} ({', '.join(p.robots)})")
    if clips is not None and clips < 1:
        raise ValueError(f"clips must be >= 1, got {clips}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    _check_target(out, preset, seed, holdout_robot)
    out.mkdir(parents=True, exist_ok=True)
    units = [u for s in splits for u in plan_split(preset, seed, s, holdout_robot, clips)]
    t0 = time.perf_counter()
    jobs = sorted(units, key=lambda u: (u.robot, fmt.SPLITS.index(u.split), u.index))
    results = _execute([(str(out), u, seed, preset) for u in jobs], workers, progress, ray)
    seconds = time.perf_counter() - t0
    info = {
        "name": f"simvrs-{preset}",
        "preset": preset,
        "seed": seed,
        "created_by": "acrossvam data generate",
        "robots": list(p.robots),
        "holdout_robot": holdout_robot,
        "generator": GENERATOR,
        "generator_version": p.version,
    }
    n_manifest = fmt.write_manifest(out, info)
    return _report(out, preset, seed, workers, units, results, seconds, n_manifest)


def _report(
    out: Path,
    preset: str,
    seed: int,
    workers: int,
    units: list[Unit],
    results: list[UnitResult],
    seconds: float,
    n_manifest: int,
) -> GenerateReport:
    per_split: dict[str, int] = {}
    per_robot: dict[str, int] = {}
    for u in units:
        per_split[u.split] = per_split.get(u.split, 0) + u.size
        per_robot[u.robot] = per_robot.get(u.robot, 0) + u.size
    secs: dict[str, list[float]] = {}
    for r in results:
        if r.written:
            secs.setdefault(r.robot, []).append(r.seconds / r.written)
    written = sum(r.written for r in results)
    return GenerateReport(
        out=out,
        preset=preset,
        seed=seed,
        workers=workers,
        planned=sum(per_split.values()),
        written=written,
        skipped=sum(r.skipped for r in results),
        seconds=seconds,
        clips_per_s=written / max(seconds, 1e-9),
        per_split=per_split,
        per_robot=dict(sorted(per_robot.items())),
        robot_seconds={k: float(np.mean(v)) for k, v in sorted(secs.items())},
        manifest_clips=n_manifest,
    )
