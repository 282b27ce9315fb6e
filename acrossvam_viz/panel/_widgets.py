"""Two parts of a client's GUI with their own state: the what-if particle controls and the zoom viewer.

:class:`WhatIfControls` edits :attr:`PanelState.moves <._state.PanelState.moves>` from a per-particle,
per-future-frame x/y input in pixels, or from a transform handle in the 3D (x, y, t) scene that
drags the chosen particle's position in the chosen frame (in the image plane: the handle's t stays);
:class:`ZoomViewer` shows one frame of any row four times larger, with a time slider. Neither knows
the worker: :class:`~._app.ClientPanel` binds their handles and submits the rollouts.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from acrossvam_core.common.windows import persistence
from acrossvam_core.data.format import CONTEXT_FRAMES, FUTURE_FRAMES
from acrossvam_viz.panel import _views as views
from acrossvam_viz.panel._state import PanelResult, PanelState

FRAMES = tuple(str(t) for t in range(CONTEXT_FRAMES + 1, CONTEXT_FRAMES + FUTURE_FRAMES + 1))
HANDLE_SCALE = 0.12
RENDER_ROWS = {
    "what_if_render": "What-if: particle render r_t",
    "edited_render": "Edited text: particle render r_t",
    "edited_raw": "Edited text: raw generation g_t",
}


def _put(handle: Any, value: object) -> None:
    handle.value = value


class WhatIfControls:
    """The "What-if particles" folder and the 3D drag handle of one client."""

    def __init__(self, gui: viser.GuiApi, scene: viser.SceneApi, z_scale: float, slots: int,
                 on_drag: Callable[[Any], None]) -> None:  # fmt: skip
        self.scene, self.z_scale, self.on_drag = scene, z_scale, on_drag
        names = views.slot_names(slots)
        with gui.add_folder("What-if particles"):
            gui.add_html(views.paragraph(
                "Move a particle's future position: the decoder renders the moved particles directly "
                "(no dynamics); the what-if row and its numbers appear under the edited text."
            ))  # fmt: skip
            self.slot = gui.add_dropdown("Particle", names, initial_value=names[-1])
            self.frame = gui.add_dropdown("Future frame t", FRAMES, initial_value=FRAMES[-1])
            self.dx = gui.add_number("Move x (px)", 0.0, min=-128.0, max=128.0, step=0.5)
            self.dy = gui.add_number("Move y (px)", 0.0, min=-128.0, max=128.0, step=0.5)
            self.reset = gui.add_button("Reset this particle")
            self.reset_all = gui.add_button("Reset all moves")
            self.drag3d = gui.add_checkbox(
                "Drag in 3D", True, hint="a handle at this particle's position in this frame in the 3D "
                "scene: drag it in the image plane (x, y)"
            )  # fmt: skip
            self.note = gui.add_html("")
        self.handle: viser.TransformControlsHandle | None = None
        self.base: np.ndarray | None = None  # (x, y) of the handle's point before the move, image fractions

    @property
    def key(self) -> tuple[int, int]:
        """(slot, future step index) the controls edit."""
        return views.slot_names(len(self.slot.options)).index(self.slot.value), FRAMES.index(self.frame.value)

    def offset(self, width: int, height: int) -> tuple[float, float]:
        """The x/y inputs as an offset in image fractions."""
        return float(self.dx.value) / width, float(self.dy.value) / height

    def show(self, state: PanelState, size: tuple[int, int]) -> None:
        """Write the chosen particle's move (in pixels) into the inputs and list every move."""
        dx, dy = state.moves.get(self.key, (0.0, 0.0))
        w, h = size
        _put(self.dx, round(dx * w, 2))
        _put(self.dy, round(dy * h, 2))
        names = views.slot_names(state.slots)
        moved = [f"{names[k]} t = {CONTEXT_FRAMES + 1 + i}: ({mx * w:+.1f}, {my * h:+.1f}) px"
                 for (k, i), (mx, my) in sorted(state.moves.items())]  # fmt: skip
        self.note.content = views.paragraph("Moves: " + ("; ".join(moved) if moved else "none"))

    def place(self, result: PanelResult | None, state: PanelState) -> None:
        """Put the 3D handle on the chosen particle's what-if position (hidden without a result)."""
        if result is None or "edited" not in result.predictions or not self.drag3d.value:
            if self.handle is not None:
                self.handle.visible = False
            return
        k, i = self.key
        self.base = result.predictions["edited"].geometry[CONTEXT_FRAMES + i, k, :2].astype(np.float64)
        dx, dy = state.moves.get((k, i), (0.0, 0.0))
        pos = (self.base[0] + dx, 1.0 - (self.base[1] + dy), (CONTEXT_FRAMES + i) * self.z_scale)
        if self.handle is None:
            self.handle = self.scene.add_transform_controls(
                "/what_if/handle", HANDLE_SCALE, active_axes=(True, True, False), disable_rotations=True,
                depth_test=False, position=pos,
            )  # fmt: skip
            self.handle.on_update(self.on_drag)
        else:
            self.handle.position = pos
            self.handle.visible = True

    def dragged(self) -> tuple[float, float] | None:
        """The handle's offset from its base point, image fractions (y down), or None."""
        if self.handle is None or self.base is None:
            return None
        x, y, _ = (float(v) for v in self.handle.position)
        return x - float(self.base[0]), (1.0 - y) - float(self.base[1])


class ZoomViewer:
    """The "Zoom" tab: one frame of a chosen row, four times larger, with a frame slider."""

    def __init__(self, gui: viser.GuiApi, rows: dict[str, str], scale: int = 4) -> None:
        self.rows = {**{r: label for r, label in rows.items() if r != "context"}, **RENDER_ROWS}
        self.labels = {label: row for row, label in self.rows.items()}
        self.scale = scale
        self.row = gui.add_dropdown("Row", tuple(self.labels), initial_value=self.rows["edited"])
        last = CONTEXT_FRAMES + FUTURE_FRAMES
        self.frame = gui.add_slider("Frame t", min=CONTEXT_FRAMES + 1, max=last, step=1, initial_value=last)
        blank = np.full((128 * scale, 128 * scale, 3), 255, np.uint8)
        self.image = gui.add_image(blank, format="png")
        self.shown: tuple[object, ...] = ()

    def tile(self, frames: np.ndarray, gt: np.ndarray | None, result: PanelResult | None,
             ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, object] | None:  # fmt: skip
        """(frame, boxes, crosses, the object it comes from) of the chosen row and frame, or None where
        the row has nothing to show."""
        row, i = self.labels[self.row.value], int(self.frame.value) - CONTEXT_FRAMES - 1
        t = CONTEXT_FRAMES + i
        ref = None if gt is None else gt[t]
        if row == "ground_truth":
            return frames[t], ref, None, frames
        if row == "persistence":
            return frames[CONTEXT_FRAMES - 1], None if gt is None else persistence(gt)[t], ref, frames
        preds = result.predictions if result is not None else {}
        name = row.removesuffix("_render").removesuffix("_raw")
        pred = preds.get(name if row not in ("mask", "warp") else "edited")
        if pred is None:
            return None
        if row == "mask":
            return views.mask_colors(pred.mask[i : i + 1])[0], None, None, pred
        if row == "warp":
            return None if pred.warp is None else (pred.warp[i], pred.geometry[t], ref, pred)
        image = (
            pred.proposal if row.endswith("_render") else pred.raw if row.endswith("_raw") else pred.delivered
        )
        return image[i], pred.geometry[t], ref, pred

    def show(self, frames: np.ndarray, gt: np.ndarray | None, result: PanelResult | None) -> None:
        """Redraw the zoomed frame if what it shows changed."""
        got = self.tile(frames, gt, result)
        key = (self.row.value, self.frame.value, None if got is None else got[3])
        if len(self.shown) == 3 and key[:2] == self.shown[:2] and key[2] is self.shown[2]:
            return
        self.shown = key
        if got is None:
            self.image.image = views.message_strip(1, 128 * self.scale, "nothing to show here")
        else:
            self.image.image = views.zoom_image(got[0], got[1], got[2], self.scale)
