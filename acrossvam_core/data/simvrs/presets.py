"""SimVRS presets: how many clips each split gets and which robots they are drawn from."""

from __future__ import annotations

from dataclasses import dataclass

from .embodiments import ROBOTS


@dataclass(frozen=True)
class Preset:
    """Clips per split (a cap: a counterfactual group is never cut, so a split may end up to two
    clips short of it) and the robots drawn from (balanced, in shuffled rounds)."""

    name: str
    counts: dict[str, int]
    robots: tuple[str, ...]


PRESETS: dict[str, Preset] = {
    "small": Preset("small", {"train": 12, "val": 6, "test": 9}, ("panda", "ur5e", "jaco", "aloha")),
    "default": Preset("default", {"train": 2100, "val": 105, "test": 105}, ROBOTS),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; ValueError naming the choices otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (expected one of {', '.join(PRESETS)})")
    return PRESETS[name]
