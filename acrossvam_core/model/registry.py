"""Names of the model presets and the frozen text towers, importable without torch.

The CLI builds its parser from these (``--preset``, ``--text-tower`` choices) and must not pay for
importing torch to print ``--help``; :mod:`acrossvam_core.model.config` holds the presets themselves
and checks that its registry has exactly these names.
"""

from __future__ import annotations

PRESET_NAMES = ("tiny", "default", "objects")

# Output width of each frozen text tower (see ``acrossvam_core.model.text``); ``None`` = configurable.
TEXT_TOWER_DIMS: dict[str, int | None] = {
    "minilm": 384,
    "openclip-convnext_large_d_320": 768,
    "random-label": None,
}
