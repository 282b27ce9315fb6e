"""Image composition for the panel: particle overlays, blend-mask colour map, view strips, trajectories.

Everything here is a pure numpy function of core outputs, so one update composes one strip per row
type (5 future steps side by side) and the browser receives six small images, not thirty.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np
import viser
from viser import uplot

from acrossvam_core.common.windows import persistence, persistence_frames
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES, PART_NAMES
from acrossvam_core.inference import Prediction
from acrossvam_core.palette import PART_COLOR_NAMES, PART_COLORS, SOURCE_COLORS, hex_color, series_color
from acrossvam_viz.display_text import html_text

# Plot / 3D sources, in drawing order; their colours and the parts' are the shared palette's.
SOURCES = ("ground_truth", "correct", "edited", "shuffled")
ROW_LABELS: dict[str, str] = {
    "ground_truth": "Ground truth",
    "persistence": "Persistence",
    "correct": "Correct text",
    "edited": "Edited text",
    "shuffled": "Shuffled text",
    "mask": "Blend mask m_t, edited text (dark 0: keep x_C · yellow 1: take g_t)",
    "compare": "Correct text, second checkpoint",
}
GAP = 4
GAP_COLOR = 255
MIN_PRESENCE = 0.05

# A 5-stop approximation of viridis, interpolated to a 256-entry lookup table.
_VIRIDIS_STOPS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)
_LUT = np.stack(
    [np.interp(np.linspace(0, 4, 256), np.arange(5), _VIRIDIS_STOPS[:, c]) for c in range(3)], axis=-1
).astype(np.uint8)


def draw_particles(
    frame: np.ndarray, geometry: np.ndarray, reference: np.ndarray | None = None
) -> np.ndarray:
    """Copy of ``frame`` (H, W, 3) uint8 with each slot of ``geometry`` (K, 6) drawn as a box of its
    extent ``(sx, sy)`` (corner brackets for the robot) around a centre dot, no box below presence
    0.05; ``reference`` (K, 6), e.g. the ground truth, adds a white cross at each of its slot centres."""
    out = np.ascontiguousarray(frame).copy()
    h, w = out.shape[:2]
    if reference is not None:
        for px, py in reference[:, :2]:
            if np.isfinite([px, py]).all():
                cv2.drawMarker(
                    out, (round(float(px) * w), round(float(py) * h)), (255, 255, 255), cv2.MARKER_CROSS, 7, 1
                )
    for k, name in enumerate(PART_NAMES[: geometry.shape[0]]):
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
                cv2.line(out, (x, y), (x + dx * arm, y), color, 2)
                cv2.line(out, (x, y), (x, y + dy * arm), color, 2)
        elif q >= MIN_PRESENCE:
            cv2.rectangle(out, (x0, y0), (x1, y1), color, 1, lineType=cv2.LINE_4)
        cv2.circle(out, (round(cx), round(cy)), 2, color, -1, lineType=cv2.LINE_AA)
    return out


def strip(
    tiles: np.ndarray, geometry: np.ndarray | None = None, reference: np.ndarray | None = None
) -> np.ndarray:
    """(F, H, W, 3) uint8 tiles (optional (F, K, 6) particles and reference) → one (H, F·W + gaps, 3)."""
    f, h, w = tiles.shape[:3]
    out = np.full((h, f * w + (f - 1) * GAP, 3), GAP_COLOR, np.uint8)
    for i in range(f):
        ref = None if reference is None else reference[i]
        tile = tiles[i] if geometry is None else draw_particles(tiles[i], geometry[i], ref)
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


def clip_strips(frames: np.ndarray, gt_geometry: np.ndarray | None) -> dict[str, np.ndarray]:
    """Ground-truth future and persistence strips of a clip (T, H, W, 3), with particles where known."""
    future = frames[CONTEXT_FRAMES:]
    pers = persistence_frames(frames)
    if gt_geometry is None:
        return {"ground_truth": strip(future), "persistence": strip(pers)}
    return {
        "ground_truth": strip(future, future_geometry(gt_geometry)),
        "persistence": strip(pers, future_geometry(persistence(gt_geometry)), future_geometry(gt_geometry)),
    }


def prediction_strips(
    predictions: Mapping[str, Prediction], gt_geometry: np.ndarray | None, mask_label: str = "edited"
) -> dict[str, np.ndarray]:
    """One strip per text (delivered frames with predicted boxes and ground-truth crosses) plus the
    colour-mapped blend mask of ``mask_label``."""
    ref = None if gt_geometry is None else future_geometry(gt_geometry)
    out = {label: strip(p.delivered, future_geometry(p.geometry), ref) for label, p in predictions.items()}
    if mask_label in predictions:
        out["mask"] = strip(mask_colors(predictions[mask_label].mask))
    return out


def plot_data(
    geometries: Mapping[str, np.ndarray], slot: int, axis: int
) -> tuple[tuple[np.ndarray, ...], tuple[uplot.Series, ...]]:
    """uPlot data and series for one slot and one axis (0 = x, 1 = y) against frame index t = 1..T.

    ``geometries`` maps a source (``ground_truth``, ``correct``, ...) to (T, K, 6); returns
    ``(t, y_source_1, ...)`` and the matching series configs (the first one is the x axis).
    """
    t_len = next(iter(geometries.values())).shape[0] if geometries else CONTEXT_FRAMES + 1
    data: list[np.ndarray] = [np.arange(1, t_len + 1, dtype=np.float64)]
    series: list[uplot.Series] = [{"label": "t"}]
    for source, geom in geometries.items():
        data.append(np.asarray(geom[:, slot, axis], np.float64))
        gt = source == "ground_truth"
        line: uplot.Series = {"label": source.replace("_", " "), "stroke": hex_color(series_color(source)),
                              "width": 2.0 if gt else 1.5}  # fmt: skip
        if not gt:
            line["dash"] = (6.0, 3.0)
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
    crosses) and plot / 3D lines per text source. Constant text, no dataset field."""

    def swatch(rgb: tuple[int, int, int], label: str) -> str:
        return f'<span style="color:{hex_color(rgb)};font-weight:bold">■</span>&nbsp;{label}'

    parts = " ".join(swatch(PART_COLORS[p], f"{p} ({PART_COLOR_NAMES[p]})") for p in PART_NAMES)
    lines = " ".join(swatch(SOURCE_COLORS[s], s.replace("_", " ")) for s in SOURCES)
    return (
        f'<p style="margin:0.3em 0;{_BLOCK}">boxes: {parts} · + ground truth</p>'
        f'<p style="margin:0.3em 0;{_BLOCK}">lines: {lines}</p>'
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
                 sibling: str | None = None) -> str:  # fmt: skip
    """The numbers of one rollout as HTML: mean trajectory error over the 5 future steps per text
    (and persistence, constant velocity and the text-free control: the baselines that could explain
    the figure) with the change against the correct text, then the correct–shuffled gap.
    HTML rather than markdown: the browser sets it as is, with no markdown pipeline per edit."""
    if not errors:
        return paragraph("No ground-truth particles: trajectory errors do not exist for this clip.")
    ref = float(np.mean(errors["correct"])) if "correct" in errors else float("nan")
    left, right = _CELL.format("left"), _CELL.format("right;white-space:nowrap")
    rows = [f"<tr><th {left}>text</th><th {right}>trajectory error ↓</th><th {right}>vs correct</th></tr>"]
    names = {"constant_velocity": "constant velocity", "text_free": "text-free control"}
    for label in ("correct", "compare", "edited", "shuffled", "persistence", *names, "sibling"):
        if label not in errors:
            continue
        e = float(np.mean(errors[label]))
        rel = f"{(e - ref) / ref * 100:+.1f} %" if label != "correct" and ref > 0 else "—"
        shown = f" “{html_text(_short(texts[label]))}”" if label in texts else ""
        if label == "sibling":
            label, shown = "edited", f" vs the future of sibling <code>{html_text(sibling or '')}</code>"
        label = names.get(label, label)
        rows.append(
            f"<tr><td {left}><b>{label}</b>{shown}</td><td {right}>{e:.4f}</td><td {right}>{rel}</td></tr>"
        )
    gap_text = "n/a" if gap is None else f"{gap:+.1f} %"
    return (
        f'<div style="{_BLOCK}"><table {_TABLE}>{"".join(rows)}</table>'
        f'<p style="margin:0.5em 0"><b>Correct–shuffled gap: {gap_text}</b> (relative trajectory-error '
        "increase under the shuffled text, this clip; positive = the model uses the text)</p></div>"
    )


Lines = dict[str, tuple[np.ndarray, viser.LineSegmentsHandle]]  # source -> (geometry shown, handle)


def show_ground(scene: viser.SceneApi, frame: np.ndarray, lines: Lines) -> None:
    """The context frame as the ground image (z = 0, x right, y up = image up); clears trajectories.

    viser lays an image's first row at −y, so the frame goes in flipped: its top row lands at y = 1,
    where :func:`trajectory_segments` puts ``py = 0``."""
    image = np.ascontiguousarray(frame[::-1])
    scene.add_image("/ground", image, 1.0, 1.0, position=(0.5, 0.5, 0.0), format="jpeg", cast_shadow=False,
                    receive_shadow=False)  # fmt: skip
    for _, handle in lines.values():
        handle.remove()
    lines.clear()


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
