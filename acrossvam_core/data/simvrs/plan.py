"""The clip plan of a split: which units (standard clips, counterfactual groups) and robots, in order.

The plan and every unit's random draws come from ``np.random.SeedSequence`` keyed by (seed, preset,
split, clip index), so a clip's bytes never depend on which other splits were generated, on
``clips=`` caps or on the worker count.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from .. import format as fmt
from .presets import get_preset


@dataclass(frozen=True)
class Unit:
    """One piece of work: ``size`` consecutive clips of a split starting at ``index``."""

    split: str
    index: int
    size: int
    protocol: str
    group: str | None
    robot: str
    key: tuple[int, ...]  # SeedSequence entropy of the unit's random draws

    def clip_ids(self) -> list[str]:
        return [clip_id(self.split, self.index + k) for k in range(self.size)]


def clip_id(split: str, index: int) -> str:
    return f"{split}-{index:05d}"


def _key(seed: int, preset: str, split: str, *rest: int) -> list[int]:
    key = get_preset(preset).key
    return [int(seed), zlib.crc32(key.encode()), fmt.SPLITS.index(split), *rest]


def _cycle(version: int, g: int) -> list[tuple[int, str]]:
    """(size, protocol) of the units of one layout cycle with counterfactual group size ``g``.
    Version 1: the group, then 2g standard clips (1/3 counterfactual). Version 2 adds two redirect
    pairs: the group, a pair, g + 1 standard clips, a pair (about 30 % counterfactual, 33 % redirect)."""
    if version == 1:
        return [(g, "counterfactual")] + [(1, "standard")] * (2 * g)
    return [(g, "counterfactual"), (2, "redirect")] + [(1, "standard")] * (g + 1) + [(2, "redirect")]


def plan_split(
    preset: str, seed: int, split: str, holdout_robot: str | None = None, clips: int | None = None
) -> list[Unit]:
    """The split's units, in clip order. The layout repeats a cycle (:func:`_cycle`) around one
    counterfactual group of g in {3, 4} clips; robots rotate through shuffled rounds;
    ``holdout_robot`` is left out of train and val."""
    p = get_preset(preset)
    if split not in fmt.SPLITS:
        raise ValueError(f"unknown split {split!r} (expected one of {', '.join(fmt.SPLITS)})")
    cap = p.counts[split] if clips is None else min(int(clips), p.counts[split])
    robots = [r for r in p.robots if split == "test" or r != holdout_robot]
    units: list[Unit] = []
    index, cycle, n_groups = 0, 0, 0
    tags = {"counterfactual": "cf", "redirect": "rd"}
    while index < cap:
        g = 3 + int(np.random.default_rng(_key(seed, preset, split, 0, cycle)).integers(2))
        for size, protocol in _cycle(p.version, g):
            grouped = protocol != "standard"
            if index + size > cap:
                return units
            u = len(units)
            order = np.random.default_rng(_key(seed, preset, split, 1, u // len(robots))).permutation(
                len(robots)
            )
            units.append(
                Unit(
                    split=split,
                    index=index,
                    size=size,
                    protocol=protocol,
                    group=f"{split}-{tags[protocol]}-{n_groups:04d}" if grouped else None,
                    robot=robots[order[u % len(robots)]],
                    key=tuple(_key(seed, preset, split, 2, index)),
                )
            )
            n_groups += grouped
            index += size
        cycle += 1
    return units
