"""Safe display of dataset-derived text (robot, group, clip id, instructions, notes) in HTML views.

A manifest is untrusted input: its strings reach the panel's page, so every one is shown through
:func:`display_text` (bidi controls made visible, so U+202E cannot reorder a table row) and, where it
lands in HTML, :func:`html_text` (escaped as well). Markdown is never fed such text: escaping it for
every markdown dialect is not practical, so dataset text goes into HTML elements only.
"""

from __future__ import annotations

import html
from collections.abc import Iterable

# Embeddings, overrides and isolates (U+202A–202E, U+2066–2069) and the marks LRM, RLM, ALM.
BIDI_CONTROLS = frozenset(
    chr(c) for c in (*range(0x202A, 0x202F), *range(0x2066, 0x206A), 0x200E, 0x200F, 0x061C)
)
_VISIBLE = str.maketrans({ch: f"\\u{ord(ch):04x}" for ch in BIDI_CONTROLS})


def display_text(text: str) -> str:
    """``text`` with each bidi control shown as its escape (U+202E → ``\\u202e``), else unchanged."""
    return text.translate(_VISIBLE)


def html_text(text: str) -> str:
    """:func:`display_text`, HTML-escaped (quotes included, so it is safe in attributes too)."""
    return html.escape(display_text(text), quote=True)


def display_options(texts: Iterable[str]) -> dict[str, int]:
    """Dropdown labels → the index of the text each shows: a label is :func:`display_text` of its
    text, with `` (2)``, `` (3)``… added where two texts would otherwise show alike (a real U+202E and
    a typed ``\\u202e``), so a picked label maps back to exactly one text."""
    out: dict[str, int] = {}
    for i, text in enumerate(texts):
        label = shown = display_text(text)
        n = 1
        while label in out:
            n += 1
            label = f"{shown} ({n})"
        out[label] = i
    return out
