"""``acrossvam data validate``: load and check every array of every clip, then summarise."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from acrossvam_core.data.dataset import open_dataset


@dataclass
class ValidationReport:
    """What a valid dataset holds; produced only when every check passed."""

    root: str
    clips: int
    splits: dict[str, int]
    protocols: dict[str, int]
    robots: dict[str, int]
    groups: int
    clips_without_masks: int
    empty_instructions: int
    nonempty_mask_fraction: float | None
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [
            f"{self.root}: {self.clips} valid clips",
            f"  splits    {dict(sorted(self.splits.items()))}",
            f"  protocols {dict(sorted(self.protocols.items()))}  counterfactual groups: {self.groups}",
            f"  robots    {dict(sorted(self.robots.items()))}",
        ]
        if self.nonempty_mask_fraction is not None:
            out.append(f"  frames with a non-empty robot mask: {100 * self.nonempty_mask_fraction:.1f}%")
        if self.clips_without_masks:
            out.append(f"  clips flagged 'no masks': {self.clips_without_masks}")
        if self.empty_instructions:
            out.append(f"  clips with an empty instruction (flagged): {self.empty_instructions}")
        out += [f"  note: {n}" for n in self.notes]
        return out


def validate_dataset(path: str | Path, *, progress: bool = True) -> ValidationReport:
    """Raise DataError on the first problem; otherwise return a summary."""
    ds = open_dataset(path)
    nonempty = total = 0
    no_masks = empty_text = 0
    for clip in tqdm(ds, desc="validate", unit="clip", disable=not progress):
        clip.load_all()
        if clip.masks is None:
            no_masks += 1
        else:
            nonempty += int(np.count_nonzero(clip.masks[:, 0].any(axis=(1, 2))))
            total += clip.masks.shape[0]
        if not clip.instruction.strip():
            empty_text += 1
    notes = []
    if empty_text and not all("empty_instruction" in c.record.flags for c in ds if not c.instruction.strip()):
        notes.append("some empty instructions are not flagged 'empty_instruction'")
    return ValidationReport(
        root=str(path),
        clips=len(ds),
        splits=dict(Counter(c.split for c in ds)),
        protocols=dict(Counter(c.protocol for c in ds)),
        robots=dict(Counter(c.robot for c in ds)),
        groups=len(ds.groups()),
        clips_without_masks=no_masks,
        empty_instructions=empty_text,
        nonempty_mask_fraction=nonempty / total if total else None,
        notes=notes,
    )
