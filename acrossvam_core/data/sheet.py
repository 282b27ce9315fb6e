"""Contact sheets: the 9 frames of a clip with part-mask overlays and the instruction."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.palette import PART_COLORS

# Overlay colours (RGB) for arm and gripper; robot = arm ∪ gripper, so it needs no colour of its own.
ARM_COLOUR = np.array(PART_COLORS["arm"], np.float32)
GRIPPER_COLOUR = np.array(PART_COLORS["gripper"], np.float32)
CONTEXT_BORDER = (80, 80, 80)
FUTURE_BORDER = (30, 150, 60)


def overlay_masks(frame: np.ndarray, masks: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """frame (H, W, 3) uint8, masks (3, H, W) bool → frame with arm and gripper in the palette's colours."""
    out = frame.astype(np.float32)
    for part, colour in ((1, ARM_COLOUR), (2, GRIPPER_COLOUR)):
        m = masks[part]
        out[m] = (1 - alpha) * out[m] + alpha * colour
    return out.clip(0, 255).astype(np.uint8)


def contact_sheet(clip: Clip, scale: int = 2) -> Image.Image:
    """Row 1: RGB; row 2: mask overlay (or a 'no masks' note); a header with ids and instruction.

    Context frames have a grey border, future frames a green one.
    """
    frames = clip.frames
    t, h = frames.shape[:2]
    cell, pad = h * scale, 4
    header = 54
    rows = 2
    sheet = Image.new("RGB", (t * (cell + pad) + pad, header + rows * (cell + pad) + pad), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    text = clip.instruction if clip.instruction.strip() else "(empty instruction)"
    group = f"  group {clip.group}" if clip.group else ""
    draw.text(
        (pad, 2),
        f"{clip.clip_id}  robot {clip.robot}  {clip.split}/{clip.protocol}{group}",
        fill=(0, 0, 0),
        font=font,
    )
    for i, line in enumerate(textwrap.wrap(f'"{text}"', width=max(40, t * cell // 7))[:2]):
        draw.text((pad, 16 + 12 * i), line, fill=(20, 20, 120), font=font)
    draw.text(
        (pad, 40),
        "context 1-4 (grey) | future 5-9 (green) | arm blue, gripper orange",
        fill=(90, 90, 90),
        font=font,
    )
    masks = clip.masks
    for i in range(t):
        x = pad + i * (cell + pad)
        border = CONTEXT_BORDER if i < CONTEXT_FRAMES else FUTURE_BORDER
        for r in range(rows):
            y = header + r * (cell + pad)
            if r == 0:
                img = frames[i]
            elif masks is not None:
                img = overlay_masks(frames[i], masks[i])
            else:
                img = (frames[i] * 0.35).astype(np.uint8)
            draw.rectangle([x - 2, y - 2, x + cell + 1, y + cell + 1], outline=border, width=2)
            sheet.paste(Image.fromarray(img).resize((cell, cell), Image.Resampling.NEAREST), (x, y))
            if r == 1 and masks is None:
                draw.text((x + 6, y + cell // 2 - 6), "no masks", fill=(255, 255, 255), font=font)
    return sheet


def save_contact_sheet(clip: Clip, out: str | Path, scale: int = 2) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    contact_sheet(clip, scale=scale).save(out, format=None if out.suffix else "PNG")  # PNG without a suffix
    return out
