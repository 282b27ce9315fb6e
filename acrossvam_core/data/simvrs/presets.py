"""SimVRS presets: how many clips each split gets, which robots they are drawn from, and the generator
version. ``default`` and ``small`` are version 2; ``default-v1`` / ``small-v1`` reproduce version 1
byte for byte (their random keys use the old preset names); ``default-v3`` / ``small-v3`` are version
3 (counterfactual pushes), on the same plan of units as version 2."""

from __future__ import annotations

from dataclasses import dataclass

from .embodiments import ROBOTS

VERSIONS = (1, 2, 3)


@dataclass(frozen=True)
class Preset:
    """Clips per split (a cap: a group of clips sharing a context is never cut, so a split may end
    a few clips short of it), the robots drawn from (balanced, in shuffled rounds), the generator
    ``version`` and ``key_name``, the name the plan's random keys are derived from."""

    name: str
    counts: dict[str, int]
    robots: tuple[str, ...]
    version: int = 2
    key_name: str = ""

    def __post_init__(self) -> None:
        if self.version not in VERSIONS:
            raise ValueError(f"preset {self.name!r}: unknown generator version {self.version}")

    @property
    def key(self) -> str:
        return self.key_name or self.name


_SMALL = {"train": 12, "val": 6, "test": 9}
_SMALL_ROBOTS = ("panda", "ur5e", "jaco", "aloha")
_DEFAULT = {"train": 2100, "val": 105, "test": 210}
_DEFAULT_V1 = {"train": 2100, "val": 105, "test": 105}
PRESETS: dict[str, Preset] = {
    "small": Preset("small", _SMALL, _SMALL_ROBOTS),
    "default": Preset("default", _DEFAULT, ROBOTS),
    "small-v1": Preset("small-v1", _SMALL, _SMALL_ROBOTS, version=1, key_name="small"),
    "default-v1": Preset("default-v1", _DEFAULT_V1, ROBOTS, version=1, key_name="default"),
    "small-v3": Preset("small-v3", _SMALL, _SMALL_ROBOTS, version=3, key_name="small"),
    "default-v3": Preset("default-v3", _DEFAULT, ROBOTS, version=3, key_name="default"),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; ValueError naming the choices otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (expected one of {', '.join(PRESETS)})")
    return PRESETS[name]
