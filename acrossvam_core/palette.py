"""The one palette: particle parts and text sources, for every view the project draws.

The panel's frames, plots and 3D scene, the Rerun recording, the MCAP annotations, contact sheets and
report plots all take their colours from here, so gripper is the same green everywhere. Okabe–Ito
colours: told apart under the common colour-vision deficiencies. Plain RGB tuples; nothing to import.
"""

from __future__ import annotations

RGB = tuple[int, int, int]

# Particle parts, in PART_NAMES order (robot, arm, gripper).
PART_COLORS: dict[str, RGB] = {"robot": (230, 159, 0), "arm": (86, 180, 233), "gripper": (0, 158, 115)}
PART_COLOR_NAMES: dict[str, str] = {"robot": "orange", "arm": "sky blue", "gripper": "green"}

# Text sources and baselines: plot lines, 3D trajectories, metric series.
SOURCE_COLORS: dict[str, RGB] = {
    "ground_truth": (20, 20, 20),
    "correct": (0, 114, 178),
    "edited": (204, 121, 167),
    "shuffled": (213, 94, 0),
    "persistence": (120, 120, 120),
    "constant_velocity": (86, 180, 233),
    "text_free": (0, 0, 0),
    # The panel's what-if particles (the edited text's rollout with the user's moves) and the future of
    # the counterfactual sibling whose instruction the edited text is.
    "what_if": (0, 158, 115),
    "sibling_ground_truth": (150, 150, 150),
}
# Further series (extra probes), picked by a stable hash of the name.
EXTRA_COLORS: tuple[RGB, ...] = (
    (0, 158, 115),
    (204, 121, 167),
    (240, 228, 66),
    (86, 180, 233),
    (230, 159, 0),
)


def hex_color(rgb: RGB) -> str:
    """(r, g, b) → ``#rrggbb``."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def series_color(name: str) -> RGB:
    """A named source's colour, or a fixed pick from :data:`EXTRA_COLORS` for any other name."""
    return SOURCE_COLORS.get(name) or EXTRA_COLORS[sum(map(ord, name)) % len(EXTRA_COLORS)]
