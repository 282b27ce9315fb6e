"""Image composition for the panel: particle overlays, blend-mask colour map, view strips, trajectories.

Everything here is a pure numpy function of core outputs, so one update composes one strip per row
type (5 future steps side by side) and the browser receives six small images, not thirty.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import viser
from viser import uplot

from acrossvam_core.common.windows import persistence, persistence_frames
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES, FUTURE_FRAMES, PART_NAMES
from acrossvam_core.inference import Prediction
from acrossvam_core.palette import PART_COLOR_NAMES, PART_COLORS, SOURCE_COLORS, hex_color, series_color
from acrossvam_viz.display_text import display_options, display_text, html_text
from acrossvam_viz.panel._whatif import WhatIfScore
from acrossvam_viz.record import SceneObjects

# Plot / 3D sources, in drawing order; their colours and the parts' are the shared palette's.
SOURCES = ("ground_truth", "sibling_ground_truth", "correct", "edited", "what_if", "shuffled")
ROW_LABELS: dict[str, str] = {
    "context": "Context t = 1…4: the particles the rollout starts from",
    "ground_truth": "Ground truth",
    "persistence": "Persistence",
    "correct": "Correct text",
    "edited": "Edited text",
    "warp": "Particle warp, edited text: x_C's part pixels moved along its particles (no decoder)",
    "what_if": "What-if particles: the edited text's rollout with your moves, decoded (no dynamics)",
    "shuffled": "Shuffled text",
    "mask": "Blend mask m_t, edited text (dark 0: keep x_C · yellow 1: take g_t)",
    "compare": "Correct text, second checkpoint",
}
NAMES = {
    "ground_truth": "ground truth",
    "sibling_ground_truth": "sibling's ground truth",
    "what_if": "what-if",
    "constant_velocity": "constant velocity",
    "text_free": "text-free control",
}
# Plot line styles beyond the palette's colour: truths solid (the sibling's dotted), predictions dashed.
_WIDTH = {"ground_truth": 2.0, "sibling_ground_truth": 2.0, "what_if": 2.0}
_DASH = {"ground_truth": None, "sibling_ground_truth": (2.0, 3.0), "what_if": (2.0, 2.0)}


def slot_names(k: int) -> tuple[str, ...]:
    """The names of ``k`` particle slots, in geometry order: the robot parts (``PART_NAMES``). The
    scene's objects are not slots of the parts' geometry: they come with their own names and colours
    (:class:`~acrossvam_viz.record.SceneObjects`, as in the records) and join the plots' Slot list
    through :func:`plot_slots`."""
    return tuple(PART_NAMES[:k])


def plot_slots(k: int, objects: SceneObjects | None) -> dict[str, tuple[str, int]]:
    """The plots' Slot options → (``parts`` or ``objects``, index): the ``k`` parts, then each object
    by its dataset name (shown through ``display_text``; look-alike names kept apart as in
    :func:`~acrossvam_viz.display_text.display_options`)."""
    parts = slot_names(k)
    names = [*parts, *(objects.names if objects is not None else ())]
    return {label: ("parts", i) if i < len(parts) else ("objects", i - len(parts))
            for label, i in display_options(names).items()}  # fmt: skip


def source_label(source: str) -> str:
    return NAMES.get(source, source.replace("_", " "))


GAP = 4
FOLLOW_PX = 3.0  # a what-if move counts as followed when the decoded pixels land this close
GAP_COLOR = 255
MIN_PRESENCE = 0.05

# A 5-stop approximation of viridis, interpolated to a 256-entry lookup table.
_VIRIDIS_STOPS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)
_LUT = np.stack(
    [np.interp(np.linspace(0, 4, 256), np.arange(5), _VIRIDIS_STOPS[:, c]) for c in range(3)], axis=-1
).astype(np.uint8)


def draw_particles(
    frame: np.ndarray, geometry: np.ndarray, reference: np.ndarray | None = None, *, line: int = 1
) -> np.ndarray:
    """Copy of ``frame`` (H, W, 3) uint8 with each slot of ``geometry`` (K, 6) drawn as a box of its
    extent ``(sx, sy)`` (corner brackets for the robot) around a centre dot, no box below presence
    0.05; ``reference`` (K, 6), e.g. the ground truth, adds a white cross at each of its slot centres.
    ``line`` scales the strokes (a zoomed frame)."""
    out = np.ascontiguousarray(frame).copy()
    h, w = out.shape[:2]
    if reference is not None:
        for px, py in reference[:, :2]:
            if np.isfinite([px, py]).all():
                at = (round(float(px) * w), round(float(py) * h))
                cv2.drawMarker(out, at, (255, 255, 255), cv2.MARKER_CROSS, 7 * line, line)
    for k, name in enumerate(slot_names(geometry.shape[0])):
        px, py, sx, sy, _, q = (float(v) for v in geometry[k])
        if not np.isfinite([px, py, sx, sy]).all():
            continue
        cx, cy = px * w, py * h
        x0, y0 = round(cx - sx * w / 2), round(cy - sy * h / 2)
        x1, y1 = round(cx + sx * w / 2), round(cy + sy * h / 2)
        color = PART_COLORS[name]
        if q >= MIN_PRESENCE and name == "robot":  # corner brackets: the whole robot's box holds the arm's
            arm = max(2, min(x1 - x0, y1 - y0) // 4)
            for (x, y), (dx, dy) in zip(((x0, y0), (x1, y0), (x0, y1), (x1, y1)),
                                        ((1, 1), (-1, 1), (1, -1), (-1, -1)), strict=True):  # fmt: skip
                cv2.line(out, (x, y), (x + dx * arm, y), color, 2 * line)
                cv2.line(out, (x, y), (x, y + dy * arm), color, 2 * line)
        elif q >= MIN_PRESENCE:
            cv2.rectangle(out, (x0, y0), (x1, y1), color, line, lineType=cv2.LINE_4)
        cv2.circle(out, (round(cx), round(cy)), 2 * line, color, -1, lineType=cv2.LINE_AA)
    return out


OBJECT_FONT = 0.3  # cv2 font scale of an object's name on a frame (~7 px high)
LABEL_MIN_W = 64  # a tile narrower than this gets no object names


@dataclass(frozen=True)
class ObjectBoxes:
    """Object boxes for a strip: ``geometry`` (F, N, 6) per tile, of ``objects``' N seen objects."""

    geometry: np.ndarray
    objects: SceneObjects


Box = tuple[int, int, int, int]  # x0, y0, x1, y1 in pixels, inclusive


def draw_objects(frame: np.ndarray, geometry: np.ndarray, objects: SceneObjects, *, line: int = 1
                 ) -> np.ndarray:  # fmt: skip
    """Copy of ``frame`` (H, W, 3) uint8 with each object of ``geometry`` (N, 6) as a box in its own
    colour (none below presence 0.05) around a centre dot, labelled with its name where there is room
    (:func:`_label`); the name is drawn as pixels, never as HTML."""
    out = np.ascontiguousarray(frame).copy()
    h, w = out.shape[:2]
    boxes: list[tuple[Box, tuple[int, int, int], str]] = []
    for (px, py, sx, sy, _, q), name, rgb in zip(geometry, objects.names, objects.colors, strict=True):
        if not np.isfinite([px, py, sx, sy]).all():
            continue
        color = (int(rgb[0]), int(rgb[1]), int(rgb[2]))
        x0, y0 = round((px - sx / 2) * w), round((py - sy / 2) * h)
        box = (x0, y0, round((px + sx / 2) * w), round((py + sy / 2) * h))
        if q >= MIN_PRESENCE:
            cv2.rectangle(out, box[:2], box[2:], color, line, lineType=cv2.LINE_4)
        cv2.circle(out, (round(px * w), round(py * h)), line, color, -1, lineType=cv2.LINE_4)
        boxes.append((box, color, display_text(name)))
    if w >= LABEL_MIN_W * line:
        taken = [b for b, _, _ in boxes]  # a name covers no object and no other name
        for box, color, text in boxes:
            _label(out, text, box, color, taken, line)
    return out


def _label(out: np.ndarray, text: str, box: Box, color: tuple[int, int, int], taken: list[Box],
           line: int) -> None:  # fmt: skip
    """``text`` on a darkened tag just above ``box``, else below, right or left of it: the first of
    those that fits inside the frame and overlaps none of the ``taken`` boxes (then taken too);
    no room, no name."""
    h, w = out.shape[:2]
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, OBJECT_FONT * line
    (tw, th), base = cv2.getTextSize(text, font, scale, line)
    x0, y0, x1, y1 = box
    mid = (y0 + y1 + th) // 2
    spots = ((x0, y0 - 2 - base), (x0, y1 + 2 + th), (x1 + 3, mid), (x0 - 3 - tw, mid))  # text origins
    for x, y in spots:
        tag = (x - 1, y - th - 1, x + tw + 1, y + base)
        inside = tag[0] >= 0 and tag[1] >= 0 and tag[2] < w and tag[3] < h
        if inside and all(tag[2] < a or c < tag[0] or tag[3] < b or d < tag[1] for a, b, c, d in taken):
            out[tag[1] : tag[3] + 1, tag[0] : tag[2] + 1] //= 3
            cv2.putText(out, text, (x, y), font, scale, color, line, cv2.LINE_AA)
            taken.append(tag)
            return


def strip(tiles: np.ndarray, geometry: np.ndarray | None = None, reference: np.ndarray | None = None,
          objects: ObjectBoxes | None = None) -> np.ndarray:  # fmt: skip
    """(F, H, W, 3) uint8 tiles (optional (F, K, 6) particles and reference, and object boxes) → one
    (H, F·W + gaps, 3)."""
    f, h, w = tiles.shape[:3]
    out = np.full((h, f * w + (f - 1) * GAP, 3), GAP_COLOR, np.uint8)
    for i in range(f):
        tile = tiles[i] if objects is None else draw_objects(tiles[i], objects.geometry[i], objects.objects)
        ref = None if reference is None else reference[i]
        tile = tile if geometry is None else draw_particles(tile, geometry[i], ref)
        out[:, i * (w + GAP) : i * (w + GAP) + w] = tile
    return out


def mask_colors(mask: np.ndarray) -> np.ndarray:
    """Blend mask (F, H, W) in [0, 1] → viridis uint8 (F, H, W, 3): dark keeps x_C, yellow takes g_t."""
    idx = np.clip(np.nan_to_num(mask) * 255 + 0.5, 0, 255).astype(np.uint8)
    return _LUT[idx]


def message_strip(steps: int, size: int, text: str) -> np.ndarray:
    """A grey strip of ``steps`` tiles with ``text`` in the first one (e.g. "no particles")."""
    tiles = np.full((steps, size, size, 3), 96, np.uint8)
    for i, line in enumerate(text.split("\n")):
        cv2.putText(
            tiles[0], line, (6, 24 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (240, 240, 240), 1, cv2.LINE_AA
        )
    return strip(tiles)


def future_geometry(geometry: np.ndarray) -> np.ndarray:
    """(T, K, 6) → the future rows (F, K, 6)."""
    return geometry[CONTEXT_FRAMES:]


def clip_strips(frames: np.ndarray, gt_geometry: np.ndarray | None, objects: SceneObjects | None = None
                ) -> dict[str, np.ndarray]:  # fmt: skip
    """Ground-truth future and persistence strips of a clip (T, H, W, 3), with particles where known
    and, given ``objects``, the objects' true boxes on the ground truth."""
    future = frames[CONTEXT_FRAMES:]
    pers = persistence_frames(frames)
    boxes = None if objects is None else ObjectBoxes(future_geometry(objects.truth), objects)
    if gt_geometry is None:
        return {"ground_truth": strip(future, objects=boxes), "persistence": strip(pers)}
    return {
        "ground_truth": strip(future, future_geometry(gt_geometry), objects=boxes),
        "persistence": strip(pers, future_geometry(persistence(gt_geometry)), future_geometry(gt_geometry)),
    }


WARP_LABELS = {
    "edited": ROW_LABELS["warp"],
    "what_if": "Particle warp, what-if particles (edited text + your moves): x_C's pixels moved along them",
}


def warp_strip(p: Prediction, gt_geometry: np.ndarray | None) -> np.ndarray:
    """A prediction's particle-guided warp frames with its boxes and the ground-truth crosses."""
    assert p.warp is not None
    ref = None if gt_geometry is None else future_geometry(gt_geometry)
    return strip(p.warp, future_geometry(p.geometry), ref)


def prediction_strips(predictions: Mapping[str, Prediction], gt_geometry: np.ndarray | None,
                      mask_label: str = "edited", objects: SceneObjects | None = None
                      ) -> dict[str, np.ndarray]:  # fmt: skip
    """One strip per text (delivered frames with predicted boxes and ground-truth crosses; given
    ``objects``, each prediction's object boxes too) plus the colour-mapped blend mask of
    ``mask_label`` and its particle-guided warp (where computed)."""
    ref = None if gt_geometry is None else future_geometry(gt_geometry)
    out = {}
    for label, p in predictions.items():
        rows = None if objects is None else objects.cut(p.objects)
        boxes = None if rows is None or objects is None else ObjectBoxes(future_geometry(rows), objects)
        out[label] = strip(p.delivered, future_geometry(p.geometry), ref, boxes)
    if mask_label in predictions:
        p = predictions[mask_label]
        out["mask"] = strip(mask_colors(p.mask))
        if p.warp is not None:
            out["warp"] = warp_strip(p, gt_geometry)
    return out


def context_strip(
    frames: np.ndarray, geometry: np.ndarray | None, masks: np.ndarray | None = None
) -> np.ndarray:
    """The context frames (C, H, W, 3) with the particles the rollout starts from (C, K, 6) and,
    given ``masks`` (C, K, H, W) bool (a mask-free clip's tracked proposals), each slot's outline."""
    tiles = np.ascontiguousarray(frames).copy()
    if masks is not None:
        for t in range(tiles.shape[0]):
            for k, name in enumerate(slot_names(masks.shape[1])):
                contours, _ = cv2.findContours(masks[t, k].astype(np.uint8), cv2.RETR_EXTERNAL,
                                               cv2.CHAIN_APPROX_SIMPLE)  # fmt: skip
                cv2.drawContours(tiles[t], contours, -1, PART_COLORS[name], 1)
    return strip(tiles, geometry)


def zoom_image(tile: np.ndarray, geometry: np.ndarray | None, reference: np.ndarray | None,
               scale: int = 4) -> np.ndarray:  # fmt: skip
    """One frame (H, W, 3) enlarged ``scale`` times (nearest: the model's pixels stay visible), its
    boxes and crosses drawn at the enlarged size."""
    big = cv2.resize(tile, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    return big if geometry is None else draw_particles(big, geometry, reference, line=max(1, scale // 2))


def plot_data(
    geometries: Mapping[str, np.ndarray], slot: int, axis: int
) -> tuple[tuple[np.ndarray, ...], tuple[uplot.Series, ...]]:
    """uPlot data and series for one slot and one axis (0 = x, 1 = y) against frame index t = 1..T.

    ``geometries`` maps a source (``ground_truth``, ``correct``, ...) to (T, K, 6); returns
    ``(t, y_source_1, ...)`` and the matching series configs (the first one is the x axis). Sources
    holding the very same array (the edited text equal to the correct one: one cached prediction) are
    one line, named after both (``correct = edited``), so neither hides under the other.
    """
    t_len = next(iter(geometries.values())).shape[0] if geometries else CONTEXT_FRAMES + 1
    data: list[np.ndarray] = [np.arange(1, t_len + 1, dtype=np.float64)]
    series: list[uplot.Series] = [{"label": "t"}]
    names: dict[int, list[str]] = {}
    for source, geom in geometries.items():
        names.setdefault(id(geom), []).append(source)
    for source, geom in geometries.items():
        same = names[id(geom)]
        if same[0] != source:
            continue
        data.append(np.asarray(geom[:, slot, axis], np.float64))
        label = " = ".join(source_label(x) for x in same)
        line: uplot.Series = {"label": label, "stroke": hex_color(series_color(source))}
        line["width"] = _WIDTH.get(source, 1.5)
        dash = _DASH.get(source, (6.0, 3.0))
        if dash is not None:
            line["dash"] = dash
        series.append(line)
    return tuple(data), tuple(series)


def trajectory_segments(geometry: np.ndarray, z_scale: float) -> np.ndarray:
    """(T, K, 6) → line segments (T−1)·K × 2 × 3 in scene coordinates ``(px, 1 − py, t · z_scale)``,
    so the ground image (the context frame, upright on the plane z = 0) lies under the trajectories."""
    t_len, k = geometry.shape[:2]
    pts = np.stack(
        [
            geometry[..., 0],
            1.0 - geometry[..., 1],
            np.broadcast_to(np.arange(t_len)[:, None] * z_scale, (t_len, k)),
        ],
        axis=-1,
    )
    seg = np.stack([pts[:-1], pts[1:]], axis=2)  # (T-1, K, 2, 3)
    return np.ascontiguousarray(seg.reshape(-1, 2, 3), dtype=np.float32)


def _short(text: str, n: int = 48) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


_BLOCK = "padding:0 0.75em;font-size:0.875em"  # the inset and type size of viser's markdown blocks
_TABLE = 'style="width:100%;border-collapse:collapse"'
_CELL = 'style="padding:2px 4px;border-bottom:1px solid #dee2e6;text-align:{}"'


def paragraph(text: str, strong: bool = False) -> str:
    """One escaped HTML paragraph (the panel's status line and notes)."""
    body = html_text(text)
    return f'<p style="margin:0.3em 0;{_BLOCK}">{f"<b>{body}</b>" if strong else body}</p>'


def legend_html() -> str:
    """What the colours mean, from the shared palette: particle boxes per part (ground truth drawn as
    crosses) and plot / 3D lines per source. Constant text, no dataset field."""

    def swatch(rgb: tuple[int, int, int], label: str, mark: str = "■") -> str:
        return f'<span style="color:{hex_color(rgb)};font-weight:bold">{mark}</span>&nbsp;{label}'

    parts = " ".join(
        swatch(PART_COLORS[p], f"{p} ({PART_COLOR_NAMES[p]})") for p in slot_names(len(PART_NAMES))
    )
    lines = " ".join(swatch(SOURCE_COLORS[s], source_label(s), "━") for s in SOURCES)
    return (
        f'<p style="margin:0.3em 0;{_BLOCK}"><b>Boxes</b> (predicted particles; robot as corner '
        f"brackets): {parts} · <b>+</b> ground-truth centre</p>"
        f'<p style="margin:0.3em 0;{_BLOCK}"><b>Lines</b> (plots and 3D): {lines}; truths solid (the '
        "sibling's dotted), predictions dashed</p>"
    )


def clip_info_html(clip: Clip, source: str | None) -> str:
    """The clip line (id, robot, split, protocol, group, particle source) as HTML, every field escaped:
    they come from the manifest, and markdown would render HTML in them (a stored XSS)."""
    fields = (clip.robot, clip.split, clip.protocol)
    parts = [f"<b>{html_text(clip.clip_id)}</b>", *(html_text(v) for v in fields)]
    if clip.group:
        parts.append(f"group <code>{html_text(clip.group)}</code>")
    parts.append(f"particles: {html_text(source)}" if source else "no particles")
    return f'<p style="margin:0.3em 0;{_BLOCK}">{" · ".join(parts)}</p>'


def metrics_html(texts: Mapping[str, str], errors: Mapping[str, np.ndarray], gap: float | None,
                 sibling: str | None = None, *, what_if: WhatIfScore | None = None,
                 objects: Mapping[str, float] | None = None) -> str:  # fmt: skip
    """The numbers of one rollout as HTML: mean trajectory error over the 5 future steps per text
    (and the what-if particles, persistence, constant velocity and the text-free control: the
    baselines that could explain the figure) with the change against the correct text, then, given
    ``objects`` (:func:`~._state.object_scores`), the edited text's object error beside persistence's,
    the correct–shuffled gap and, with what-if moves, their frames' PSNR / SSIM and follow-through.
    HTML rather than markdown: the browser sets it as is, with no markdown pipeline per edit."""
    if not errors:
        body = paragraph("No ground-truth particles: trajectory errors do not exist for this clip.")
        return body + (_follow_html(what_if) if what_if is not None else "")
    ref = float(np.mean(errors["correct"])) if "correct" in errors else float("nan")
    left, right = _CELL.format("left"), _CELL.format("right;white-space:nowrap")
    rows = [f"<tr><th {left}>text</th><th {right}>trajectory error ↓</th><th {right}>vs correct</th></tr>"]
    order = ("correct", "compare", "edited", "what_if", "shuffled", "persistence", "constant_velocity",
             "text_free", "sibling")  # fmt: skip
    for label in order:
        if label not in errors:
            continue
        e = float(np.mean(errors[label]))
        rel = f"{(e - ref) / ref * 100:+.1f} %" if label != "correct" and ref > 0 else "—"
        shown = f" “{html_text(_short(texts[label]))}”" if label in texts else ""
        name = source_label(label)
        if label == "sibling":
            name, shown = "edited", f" vs the future of sibling <code>{html_text(sibling or '')}</code>"
        elif label == "what_if":
            shown = " (edited text + your moves)"
        rows.append(
            f"<tr><td {left}><b>{name}</b>{shown}</td><td {right}>{e:.4f}</td><td {right}>{rel}</td></tr>"
        )
    gap_text = "n/a" if gap is None else f"{gap:+.1f} %"
    return (
        f'<div style="{_BLOCK}"><table {_TABLE}>{"".join(rows)}</table>{objects_line(objects or {})}'
        f'<p style="margin:0.5em 0"><b>Correct–shuffled gap: {gap_text}</b> (relative trajectory-error '
        "increase under the shuffled text, this clip; positive = the model uses the text)</p></div>"
    ) + (_follow_html(what_if) if what_if is not None else "")


def objects_line(scores: Mapping[str, float]) -> str:
    """The metrics' objects line: the edited text's object error beside persistence's (each object
    held at its last context position), with the change against persistence; empty without objects."""
    if "edited" not in scores or "persistence" not in scores:
        return ""
    e, p = scores["edited"], scores["persistence"]
    rel = f" ({(e - p) / p * 100:+.1f} % vs persistence)" if p > 0 else ""
    return (
        f'<p data-objects="1" style="margin:0.5em 0"><b>objects</b>: edited text {e:.4f} · '
        f"persistence {p:.4f}{rel} (mean future position error of the objects seen in the context)</p>"
    )


def objects_legend_html(objects: SceneObjects | None) -> str:
    """Each object's colour and name (dataset text: escaped) for the Views tab; empty without any."""
    if objects is None:
        return ""
    marks = " ".join(
        f'<span style="color:{hex_color((int(c[0]), int(c[1]), int(c[2])))};font-weight:bold">□</span>'
        f"&nbsp;{html_text(name)}"
        for name, c in zip(objects.names, objects.colors, strict=True)
    )
    return (
        f'<p style="margin:0.3em 0;{_BLOCK}"><b>Objects</b> (boxes in each object\'s mean context '
        f"colour; plots and 3D: thin lines): {marks}</p>"
    )


def _follow_html(score: WhatIfScore) -> str:
    """The what-if frames' PSNR / SSIM against the real future (beside the edited text's), then one
    line per moved point: where the particle was sent and where the render's and the delivered
    frame's pixels of its box went (template match), in pixels."""

    def xy(v: tuple[float, float]) -> str:
        return f"({v[0]:+.0f}, {v[1]:+.0f})"

    def frames(label: str) -> str:
        m = score.frame_metrics.get(label)
        return "n/a" if m is None else f"PSNR {np.mean(m['psnr']):.2f} dB, SSIM {np.mean(m['ssim']):.3f}"

    lines = [f"<b>frames</b> vs the real future: {frames('what_if')} (edited text: {frames('edited')})"]
    for f in score.follow:
        name = slot_names(f.slot + 1)[f.slot]
        verdict = "followed" if f.error_px <= FOLLOW_PX else "did not follow"
        lines.append(f"<b>{name}</b> t = {CONTEXT_FRAMES + 1 + f.step}: moved {xy(f.asked)} px · render r_t "
                     f"{xy(f.rendered)} · decoded frame {xy(f.decoded)}: {verdict}")  # fmt: skip
    return (
        f'<p style="margin:0.3em 0;{_BLOCK}"><b>What-if particles</b> (follow-through: how far the '
        "pixels in a moved particle's box went):<br>" + "<br>".join(lines) + "</p>"
    )


def stale_html(seq: int, why: str) -> str:
    """The banner over numbers (and views) that belong to an older rollout than the current input."""
    return (
        paragraph(f"Stale: the views and numbers below are rollout #{seq}'s; {why}", True)
        .replace("<p ", '<p data-stale="1" ', 1)
        .replace("margin:0.3em 0;", "margin:0.3em 0;color:#b35c00;", 1)
    )


Lines = dict[str, tuple[np.ndarray, viser.LineSegmentsHandle]]  # source -> (geometry shown, handle)


def show_ground(scene: viser.SceneApi, frame: np.ndarray, lines: Lines, z_scale: float) -> None:
    """The context frame as the ground image (z = 0, x right, y up = image up) with labelled axes and
    t ticks; clears trajectories.

    viser lays an image's first row at −y, so the frame goes in flipped: its top row lands at y = 1,
    where :func:`trajectory_segments` puts ``py = 0``."""
    image = np.ascontiguousarray(frame[::-1])
    scene.add_image("/ground", image, 1.0, 1.0, position=(0.5, 0.5, 0.0), format="jpeg", cast_shadow=False,
                    receive_shadow=False)  # fmt: skip
    show_axes(scene, CONTEXT_FRAMES + FUTURE_FRAMES, z_scale)
    for _, handle in lines.values():
        handle.remove()
    lines.clear()


def axis_segments(t_len: int, z_scale: float) -> np.ndarray:
    """The scene's axes as segments (N, 2, 3): x along the image's top edge (py = 0), y along its
    left edge, t up from the top-left corner, a tick per frame, and the outline of the last context
    frame's plane (t = C, where the prediction starts)."""
    top, tick = 1.0, 0.015
    seg = [
        [(0, top, 0), (1, top, 0)],
        [(0, 0, 0), (0, top, 0)],
        [(0, top, 0), (0, top, (t_len - 1) * z_scale)],
    ]
    seg += [[(0, top, t * z_scale), (-tick, top + tick, t * z_scale)] for t in range(t_len)]
    seg += [[(x, top, 0), (x, top + tick, 0)] for x in (0.25, 0.5, 0.75, 1.0)]
    z = (CONTEXT_FRAMES - 1) * z_scale
    corners = [(0, 0, z), (1, 0, z), (1, 1, z), (0, 1, z)]
    seg += [[corners[i], corners[(i + 1) % 4]] for i in range(4)]
    return np.asarray(seg, np.float32)


def show_axes(scene: viser.SceneApi, t_len: int, z_scale: float) -> None:
    """Axes, their labels and t ticks (constant text) in the 3D scene, in the ground-truth colour."""
    color = SOURCE_COLORS["ground_truth"]
    scene.add_line_segments("/axes/lines", axis_segments(t_len, z_scale), color, thickness=1.5,
                            thickness_units="screen")  # fmt: skip
    labels = {
        "x": ("x → (image fraction)", (1.02, 1.0, 0.0)),
        "y": ("y ↓ (image fraction)", (-0.02, 0.0, 0.0)),
        "t": ("t (frame)", (-0.03, 1.03, (t_len - 1) * z_scale + 0.02)),
    }
    for t in (1, CONTEXT_FRAMES, t_len):
        where = "last context" if t == CONTEXT_FRAMES else ""
        labels[f"t{t}"] = (f"t = {t} {where}".strip(), (-0.03, 1.03, (t - 1) * z_scale))
    for name, (text, pos) in labels.items():
        anchor: Any = "center-left" if name == "x" else "center-right"
        scene.add_label(f"/axes/{name}", text, position=pos, font_screen_scale=0.8, anchor=anchor)


def show_trajectories(scene: viser.SceneApi, geometries: Mapping[str, np.ndarray], lines: Lines,
                      z_scale: float) -> None:  # fmt: skip
    """Each source's particle trajectories as (x, y, t) line segments in its colour; a source whose
    geometry is the very array already shown (a cached prediction) is not sent again."""
    for source, geom in geometries.items():
        if source in lines and lines[source][0] is geom:
            continue
        seg = trajectory_segments(geom, z_scale)
        if source in lines:
            lines[source][1].points = seg
            lines[source] = (geom, lines[source][1])
        else:
            color = series_color(source)
            handle = scene.add_line_segments(
                f"/trajectories/{source}", seg, color, thickness=2.0, thickness_units="screen"
            )
            lines[source] = (geom, handle)


OBJECT_LINES = "objects/"  # key prefix in :data:`Lines` of a source's object trajectories


def show_object_trajectories(scene: viser.SceneApi, geometries: Mapping[str, np.ndarray],
                             objects: SceneObjects | None, lines: Lines, z_scale: float) -> None:  # fmt: skip
    """Each source's object trajectories ``geometries`` (T, N, 6) of ``objects`` as thin (x, y, t)
    lines, every object in its own colour (the ground truth slightly thicker); a source holding the
    very array of an earlier one, or already shown, is not sent again; object lines of sources not in
    ``geometries`` (or all, with ``objects`` None) are removed."""
    wanted: dict[str, np.ndarray] = {}
    if objects is not None:
        for source, geom in geometries.items():
            if all(g is not geom for g in wanted.values()):
                wanted[OBJECT_LINES + source] = geom
    for key in [k for k in lines if k.startswith(OBJECT_LINES) and k not in wanted]:
        lines.pop(key)[1].remove()
    for key, geom in wanted.items():
        if key in lines and lines[key][0] is geom:
            continue
        assert objects is not None
        seg = trajectory_segments(geom, z_scale)
        colors = np.broadcast_to(objects.colors[None, :, None, :], (geom.shape[0] - 1, geom.shape[1], 2, 3))
        colors = np.ascontiguousarray(colors.reshape(-1, 2, 3))
        if key in lines:
            handle = lines[key][1]
            handle.points, handle.colors = seg, colors
        else:
            width = 1.5 if key == OBJECT_LINES + "ground_truth" else 1.0
            handle = scene.add_line_segments(
                f"/{key}", seg, colors, thickness=width, thickness_units="screen"
            )
        lines[key] = (geom, handle)
