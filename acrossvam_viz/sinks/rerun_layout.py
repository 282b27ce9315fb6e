"""What one clip looks like in Rerun: the default blueprint and the logging of a record into a stream.

Every array goes in with ``send_columns`` (one call per entity, all frames at once, on both the
``frame`` and ``time`` timelines). Images follow the sink's ``images`` mode (:mod:`.images`): ``raw``
gives ``rr.Image`` (lossless) and float32 ``rr.DepthImage`` maps; ``jpeg`` gives ``rr.EncodedImage``
(``image/jpeg``); ``h264`` gives one ``rr.VideoStream`` per image entity (codec H264, one sample per
frame on both timelines, the first a keyframe). In both encoded modes the float maps are uint8
``rr.DepthImage``s (their range onto 0..255, ``meter`` set so the viewer shows the values) with the
same colour maps.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from acrossvam_core import palette
from acrossvam_core.data.format import CONTEXT_FRAMES, PART_NAMES
from acrossvam_viz import names as n
from acrossvam_viz.record import (
    METRIC_NAMES,
    DiagnosticRecord,
    proposal_caption,
    switches_so_far,
    track_caption,
)
from acrossvam_viz.sinks import rerun_columns as cols
from acrossvam_viz.sinks.images import ImageMode, check_mode, encode_h264, encode_jpeg, quantize

OVERLAYS = (n.BOXES, n.POINTS, n.TRAJECTORIES)
CMAP = rr.components.Colormap
ERROR_RANGE = (0.0, 0.3)  # |pred − gt| mean over RGB, in [0, 1]; 0.3 saturates the colour map
METRIC_TITLES = {
    "psnr": "PSNR (dB) ↑",
    "ssim": "SSIM ↑",
    "lpips": "LPIPS ↓",
    "motion_psnr": "motion PSNR (dB) ↑",
    "trajectory_error": "trajectory error ↓",
}
SWATCHES = tuple(f"({palette.PART_COLOR_NAMES[p]})" for p in PART_NAMES)  # for the text beside the frames
SWITCH_COLOR = (90, 90, 90)
GT_DRAW_ORDER = -9.0  # above the context image (Rerun's default for images is -10), for shared views
SEGMENTATION_DRAW_ORDER = -8.0  # the part masks over the frames, under the particle overlays
SEGMENTATION_OPACITY = 0.45


def _view(name: str, origin: str, leaves: Sequence[str]) -> rrb.Spatial2DView:
    return rrb.Spatial2DView(name=name, origin=origin, contents=[f"$origin/{leaf}" for leaf in leaves])


def _frames_view(name: str, owner: str, leaves: Sequence[str]) -> rrb.Spatial2DView:
    """Overlays of all T frames on the frame itself: the context image, then the ground truth."""
    contents = [n.CONTEXT, n.GT_IMAGE, *(n.overlay(owner, leaf) for leaf in leaves)]
    return rrb.Spatial2DView(name=name, origin="/", contents=contents)


def _gt_view() -> rrb.Spatial2DView:
    """The ground-truth frames with the part masks (segmentation) and the particles over them."""
    return _view("ground truth + particles", n.GROUND_TRUTH, ["image", "segmentation", *OVERLAYS])


def proposal_views() -> tuple[rrb.Tabs, rrb.Tabs]:
    """The mask-free path, as two tab groups: the proposals before and after alignment and the named
    tracks over the frames; the tracks' confidence and identity switches against the masks."""
    spatial = rrb.Tabs(
        _frames_view("proposals before alignment (by proposal)", n.PROPOSALS_RAW, (n.BOXES, n.POINTS)),
        _frames_view("proposals after alignment (by track)", n.PROPOSALS_ALIGNED, OVERLAYS),
        _frames_view("named tracks (observed particles)", n.TRACKS, OVERLAYS),
        name="particle proposals",
    )
    plots = rrb.Tabs(
        rrb.TimeSeriesView(name="track confidence p(part)", origin=n.TRACK_CONFIDENCE),
        rrb.TimeSeriesView(name="identity switches (vs masks)", origin=n.IDENTITY_SWITCHES),
        name="tracks",
    )
    return spatial, plots


def comparison_row(runs: Sequence[str], labels: Sequence[str]) -> rrb.Horizontal:
    """Compared checkpoints side by side: the ground truth, then each run's correct-text prediction,
    then each run's |error| (labels ``<run>/correct``; a run without one shows its first label)."""
    mains = [next((lab for lab in labels if lab == f"{run}/correct"),
                  next(lab for lab in labels if lab.startswith(f"{run}/"))) for run in runs]  # fmt: skip
    preds = [_view(f"{lab} (prediction)", f"{n.PREDICTION}/{lab}", [n.DELIVERED, *OVERLAYS]) for lab in mains]
    errors = [
        _view(f"|error| {lab} (0–{ERROR_RANGE[1]})", f"{n.PREDICTION}/{lab}", [n.ERROR]) for lab in mains
    ]
    return rrb.Horizontal(_gt_view(), *preds, *errors, name="checkpoints side by side")


def blueprint(labels: Sequence[str] = ("correct", "shuffled")) -> rrb.Blueprint:
    """Top: context | ground truth | prediction | persistence | mask | instructions; then, when the
    labels compare checkpoints (``<run>/<label>``), the runs side by side (:func:`comparison_row`);
    middle: the other rollouts, the decoder's intermediates and the particle proposals (mask-free
    clips); bottom: one plot per metric, the proposal tracks' confidence and identity switches, and
    the notes."""
    main = labels[0] if labels else "correct"
    pred = f"{n.PREDICTION}/{main}"
    top = rrb.Horizontal(
        _view("context", "/context", ["image"]),
        _gt_view(),
        _view(f"prediction ({main} text)", pred, [n.DELIVERED, *OVERLAYS]),
        _view("persistence", n.PERSISTENCE, ["image"]),
        _view("blend mask m_t", pred, [n.MASK]),
        rrb.TextDocumentView(name="instructions", origin=n.INSTRUCTIONS),
    )
    others: list[Any] = [
        _view(f"prediction ({lab} text)", f"{n.PREDICTION}/{lab}", [n.DELIVERED, *OVERLAYS])
        for lab in labels[1:]
    ]
    if len(others) > 1:  # shuffled and probe texts share one slot, as tabs
        others = [rrb.Tabs(*others, name="other texts")]
    proposals, tracks = proposal_views()
    middle = rrb.Horizontal(
        *others,
        proposals,
        _view("raw generation g_t", pred, [n.RAW]),
        _view("particle warp of x_C (no decoder)", pred, [n.WARP]),
        _view("proposal r_t", pred, [n.PROPOSAL]),
        _view("alpha α_t", pred, [n.ALPHA]),
        _view(f"|error| {main} (0–{ERROR_RANGE[1]})", pred, [n.ERROR]),
        _view(f"|error| persistence (0–{ERROR_RANGE[1]})", n.PERSISTENCE, [n.ERROR]),
    )
    plots = [
        rrb.TimeSeriesView(
            name=METRIC_TITLES.get(m, m),
            origin=f"{n.METRICS}/{m}",
            plot_legend=rrb.PlotLegend("LeftBottom", visible=i == 0),
        )
        for i, m in enumerate(METRIC_NAMES)
    ]  # one legend: the series colours are the same everywhere
    bottom = rrb.Horizontal(*plots, tracks, rrb.TextLogView(name="notes", origin=n.LOG))
    runs = n.label_runs(list(labels))
    rows = [top, comparison_row(runs, labels), middle, bottom] if len(runs) > 1 else [top, middle, bottom]
    return rrb.Blueprint(
        rrb.Vertical(*rows, row_shares=[3] * (len(rows) - 1) + [2]),
        rrb.TimePanel(state="collapsed", timeline=n.FRAME),
        rrb.BlueprintPanel(state="expanded"),  # its recording list is the clip browser
        rrb.SelectionPanel(state="collapsed"),
    )


def mcap_blueprint(labels: Sequence[str] = ("correct", "shuffled")) -> rrb.Blueprint:
    """A layout for ``rerun mcap convert --application-id acrossvam`` output, whose entity paths are the
    archive's topics: images in the same places as :func:`blueprint`; particles, metrics and
    instructions are JSON there (opaque to Rerun), so ``acrossvam replay`` is the full view."""
    main = labels[0] if labels else "correct"
    pred = f"{n.PREDICTION}/{main}"
    others = [_view(f"prediction ({lab} text)", f"{n.PREDICTION}/{lab}", [n.DELIVERED]) for lab in labels[1:]]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                _view("context", "/context", ["image"]),
                _view("ground truth", n.GROUND_TRUTH, ["image"]),
                _view(f"prediction ({main} text)", pred, [n.DELIVERED]),
                _view("persistence", n.PERSISTENCE, ["image"]),
                _view("blend mask m_t", pred, [n.MASK]),
            ),
            rrb.Horizontal(
                *others[:1],
                _view("raw generation g_t", pred, [n.RAW]),
                _view("particle warp of x_C (no decoder)", pred, [n.WARP]),
                _view("proposal r_t", pred, [n.PROPOSAL]),
                _view("alpha α_t", pred, [n.ALPHA]),
                _view("fixed-alpha delivery", pred, [n.FIXED_ALPHA]),
            ),
            rrb.Horizontal(
                rrb.TextLogView(name="notes", origin=n.LOG),
                rrb.DataframeView(name="metrics (JSON messages)", origin=n.METRICS),
            ),
            row_shares=[3, 3, 2],
        ),
        rrb.TimePanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


Batches = tuple[rr.DescribedComponentBatch, ...]


def _batches(archetype: Any) -> Batches:
    """An archetype's component batches (what ``log`` turns it into): the cached statics below are
    converted once, not once per clip."""
    return tuple(archetype.as_component_batches())


@functools.cache
def annotation_context() -> Batches:
    """Class ids → part names and colours for every particle overlay (logged once per clip, at the root;
    built once)."""
    parts = zip(n.PART_CLASS_IDS, PART_NAMES, n.PART_COLORS, strict=True)
    return _batches(rr.AnnotationContext([(cid, name, color) for cid, name, color in parts]))


def error_map(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """uint8 (F, H, W, 3) pair → float32 (F, H, W): per-pixel |pred − gt| averaged over RGB, in [0, 1]
    (the integer sum of the three differences over 765, one correctly rounded float32 division)."""
    diff = np.maximum(pred, gt) - np.minimum(pred, gt)  # |pred − gt| in uint8: no widening, no overflow
    total = diff[..., 0].astype(np.uint16) + diff[..., 1] + diff[..., 2]  # channel sum: no reduce loop
    return total.astype(np.float32) / np.float32(765.0)


def instructions_markdown(record: DiagnosticRecord) -> str:
    """The text shown beside the frames: which clip, and every instruction its rollouts were given."""
    paras = [
        f"### {record.clip_id}",
        f"{record.robot} · {record.split} · {record.protocol}",
        f"**instruction:** {record.instruction or '(empty)'}",
    ]
    if record.shuffled_instruction is not None:
        paras.append(f"**shuffled:** {record.shuffled_instruction}")
    paras += [
        f"**{label}:** {ro.prediction.instruction}"
        for label, ro in record.rollouts.items()
        if label not in ("correct", "shuffled")
    ]
    if record.has_particles:
        parts = zip(PART_NAMES, SWATCHES, strict=True)
        paras.append("particles: " + " · ".join(f"{name} {sw}" for name, sw in parts))
        if record.particle_source == "proposals":
            truth = "" if record.has_masks else "; no masks, so no ground truth (trajectory error n/a)"
            paras.append(f"**Particles from mask-free proposals** (RGB only){truth}.")
        if record.identity_switches is not None:
            paras.append(
                f"**identity switches:** {record.identity_switches} (label accuracy "
                f"{record.identity_label_accuracy:.2f}, mean IoU {record.identity_mean_iou:.2f})"
            )
    else:
        paras.append("**No particles:** this clip has no masks, so it has no particles and no predictions.")
    text = "\n\n".join(paras)
    return text + "".join(f"\n- {note}" if i else f"\n\n- {note}" for i, note in enumerate(record.notes))


@functools.cache
def series_lines(name: str, color: tuple[int, ...]) -> Batches:
    """A plot series' static style (name and colour), built once."""
    return _batches(rr.SeriesLines(names=name, colors=[color]))


@functools.cache
def _rgb_static(images: ImageMode, w: int, h: int, draw_order: float | None) -> Batches:
    """What an RGB entity logs once: its archetype's static fields (cached: the same for every clip)."""
    if images == "jpeg":
        return _batches(rr.EncodedImage.from_fields(media_type="image/jpeg", draw_order=draw_order))
    if images == "h264":
        return _batches(rr.VideoStream.from_fields(codec=rr.VideoCodec.H264, draw_order=draw_order))
    fmt = rr.components.ImageFormat(width=w, height=h, color_model="RGB", channel_datatype="U8")
    return _batches(rr.Image.from_fields(format=fmt, draw_order=draw_order))


@functools.cache
def _depth_static(
    lossless: bool, w: int, h: int, colormap: rr.components.Colormap, depth_range: tuple[float, float]
) -> Batches:
    """A float map's static fields: float32 over ``depth_range``, or uint8 levels 0..255 of that range
    with ``meter`` set so the viewer shows the values (only for ranges starting at 0)."""
    if lossless:
        fmt = rr.components.ImageFormat(width=w, height=h, channel_datatype="F32")
        return _batches(rr.DepthImage.from_fields(format=fmt, colormap=colormap, depth_range=depth_range))
    fmt = rr.components.ImageFormat(width=w, height=h, channel_datatype="U8")
    meter = 255.0 / (depth_range[1] - depth_range[0])
    return _batches(
        rr.DepthImage.from_fields(format=fmt, colormap=colormap, depth_range=(0.0, 255.0), meter=meter)
    )


@functools.cache
def _segmentation_static(w: int, h: int) -> Batches:
    """The part masks' static fields: uint8 class ids, drawn half-transparent over the frames."""
    fmt = rr.components.ImageFormat(width=w, height=h, channel_datatype="U8")
    return _batches(
        rr.SegmentationImage.from_fields(
            format=fmt, opacity=SEGMENTATION_OPACITY, draw_order=SEGMENTATION_DRAW_ORDER
        )
    )


class ClipLogger:
    """Logs one record into one ``RecordingStream`` (the clip's own recording)."""

    def __init__(
        self, stream: rr.RecordingStream, record: DiagnosticRecord, images: ImageMode = "raw"
    ) -> None:
        self.s = stream
        self.r = record
        self.images = check_mode(images)
        h, w = record.frames.shape[1:3]
        self.size = np.array([w, h], np.float32)
        self._spans: dict[tuple[int, int], list[rr.TimeColumn]] = {}

    def _times(self, frames: np.ndarray) -> list[rr.TimeColumn]:
        return [rr.TimeColumn(n.FRAME, sequence=frames), rr.TimeColumn(n.TIME, duration=frames / self.r.fps)]

    def _times_of(self, first: int, num: int) -> list[rr.TimeColumn]:
        """Frames first..first+num-1 on both timelines (built once per span: most entities share one)."""
        key = (first, num)
        if key not in self._spans:
            self._spans[key] = self._times(np.arange(first, first + num))
        return self._spans[key]

    def _send(self, path: str, times: list[rr.TimeColumn], columns: Iterable[rr.ComponentColumn]) -> None:
        self.s.send_columns(path, indexes=times, columns=columns)

    def rgb(self, path: str, images: np.ndarray, first: int, draw_order: float | None = None) -> None:
        """uint8 (N, H, W, 3) at frames first..first+N-1, stored as the ``images`` mode says."""
        num, h, w = images.shape[:3]
        self.s.log(path, _rgb_static(self.images, w, h, draw_order), static=True)
        columns: Iterable[rr.ComponentColumn]
        if self.images == "jpeg":
            columns = rr.EncodedImage.columns(blob=[encode_jpeg(im) for im in images])
        elif self.images == "h264":
            samples = encode_h264(images, self.r.fps)
            columns = rr.VideoStream.columns(sample=samples, is_keyframe=[i == 0 for i in range(num)])
        else:
            columns = cols.buffer_column(rr.Image.descriptor_buffer(), images.reshape(num, -1))
        self.s.send_columns(path, indexes=self._times_of(first, num), columns=columns)

    def scalar_image(
        self,
        path: str,
        images: np.ndarray,
        first: int,
        colormap: rr.components.Colormap,
        depth_range: tuple[float, float] = (0.0, 1.0),
    ) -> None:
        """float32 (N, H, W) shown through a colour map over ``depth_range``; uint8 levels over that
        range outside ``raw`` mode."""
        num, h, w = images.shape
        lossless = self.images == "raw"
        static = _depth_static(lossless, w, h, colormap, depth_range)
        self.s.log(path, static, static=True)
        if lossless:
            buf = np.ascontiguousarray(images, np.float32).reshape(num, -1).view(np.uint8)
        else:
            buf = quantize(images, depth_range).reshape(num, -1)
        self.s.send_columns(
            path,
            indexes=self._times_of(first, num),
            columns=cols.buffer_column(rr.DepthImage.descriptor_buffer(), buf),
        )

    def segmentation(self, path: str, classes: np.ndarray) -> None:
        """uint8 (T, H, W) class ids at frames 0..T-1, coloured and named by the annotation context."""
        num, h, w = classes.shape
        self.s.log(path, _segmentation_static(w, h), static=True)
        self.s.send_columns(
            path,
            indexes=self._times_of(0, num),
            columns=cols.buffer_column(rr.SegmentationImage.descriptor_buffer(), classes.reshape(num, -1)),
        )

    def particles(self, owner: str, geometry: np.ndarray) -> None:
        """(T, K, 6) geometry → boxes, centre points and growing trajectories at every frame."""
        t, k = geometry.shape[:2]
        labels = [f"{PART_NAMES[j]} q={geometry[i, j, 5]:.2f}" for i in range(t) for j in range(k)]
        self.overlays(owner, geometry, labels, class_ids=np.tile(np.array(n.PART_CLASS_IDS[:k]), t))

    def overlays(
        self,
        owner: str,
        geometry: np.ndarray,
        labels: list[str],
        *,
        trajectories: bool = True,
        class_ids: np.ndarray | None = None,
        colors: np.ndarray | None = None,
    ) -> None:
        """(T, N, 6) geometry → boxes, centre points and (growing) trajectories under ``owner``, one
        label per row of ``geometry`` flattened, coloured by ``class_ids`` (T · N,) or ``colors``
        (T · N, 3)."""
        t, k = geometry.shape[:2]
        xy = geometry[..., :2] * self.size
        centers = xy.reshape(t * k, 2)
        half = (geometry[..., 2:4] * self.size / 2).reshape(t * k, 2)
        times, offsets = self._times_of(0, t), cols.row_offsets(t, k)
        inst = cols.Instances.of(labels, class_ids, colors)
        self._send(n.overlay(owner, n.BOXES), times, cols.boxes_columns(centers, half, inst, offsets))
        self._send(n.overlay(owner, n.POINTS), times, cols.points_columns(centers, 1.5, inst, offsets))
        if trajectories:
            self._send(n.overlay(owner, n.TRAJECTORIES), times, cols.strips_columns(xy, inst, offsets))

    def proposals(self) -> None:
        """The mask-free path's diagnostics over all T frames: raw proposals coloured by their index
        (before alignment), the same proposals coloured by track (after), the named tracks, each
        named track's confidence and, against the masks, identity switches so far."""
        r = self.r
        geom, probs, perms, parts = r.proposal_geometry, r.proposal_labels, r.track_perms, r.track_parts
        assert geom is not None and probs is not None and perms is not None and parts is not None
        assert r.observed_geometry is not None and r.track_confidence is not None
        t, p = geom.shape[:2]
        palette = np.array(n.PROPOSAL_COLORS, np.uint8)
        colors = palette[np.tile(np.arange(p), t) % len(palette)]
        raw = [proposal_caption(probs[i, j], j) for i in range(t) for j in range(p)]
        self.overlays(n.PROPOSALS_RAW, geom, raw, trajectories=False, colors=colors)
        aligned = np.take_along_axis(geom, perms[..., None], axis=1)
        caps = [track_caption(j, int(perms[i, j]), parts) for i in range(t) for j in range(p)]
        self.overlays(n.PROPOSALS_ALIGNED, aligned, caps, colors=colors)
        self.particles(n.TRACKS, r.observed_geometry)
        times = self._times_of(0, t)
        for k, part in enumerate(PART_NAMES):
            path = n.track_confidence(part)
            self.s.log(path, series_lines(part, tuple(n.PART_COLORS[k])), static=True)
            values = np.asarray(r.track_confidence[:, k], np.float64)
            self.s.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=values))
        if r.identity_matched is not None:
            path = n.IDENTITY_SWITCHES
            self.s.log(path, series_lines("identity switches", SWITCH_COLOR), static=True)
            so_far = switches_so_far(r.identity_matched).astype(np.float64)
            self.s.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=so_far))

    def metrics(self, series: str, values: dict[str, np.ndarray]) -> None:
        """Per-future-step scalars; NaN (not applicable) steps are left out rather than plotted."""
        style = series_lines(series, tuple(palette.series_color(series)))
        for name, arr in values.items():
            path = n.metric(name, series)
            ok = np.isfinite(arr)
            self.s.log(path, style, static=True)
            if ok.all():
                times = self._times_of(CONTEXT_FRAMES, len(arr))
            elif ok.any():
                times = self._times(CONTEXT_FRAMES + np.flatnonzero(ok))
            else:
                continue
            self._send(path, times, [cols.scalars_column(np.asarray(arr, np.float64)[ok])])

    def log_all(self) -> None:
        r, c = self.r, CONTEXT_FRAMES
        self.s.log("/", annotation_context(), static=True)
        self.s.log(
            n.INSTRUCTIONS, rr.TextDocument(instructions_markdown(r), media_type="text/markdown"), static=True
        )
        self.s.set_time(n.FRAME, sequence=0)
        self.s.set_time(n.TIME, duration=0.0)
        if not r.has_particles:
            self.s.log(
                n.LOG,
                rr.TextLog(
                    f"{r.clip_id}: no particles (no masks): frames, persistence and instruction only",
                    level=rr.TextLogLevel.WARN,
                ),
            )
        for note in r.notes:
            self.s.log(n.LOG, rr.TextLog(note, level=rr.TextLogLevel.INFO))
        self.rgb(n.CONTEXT, r.context, 0)
        self.rgb(n.GT_IMAGE, r.future, c, draw_order=GT_DRAW_ORDER)
        self.rgb(n.PERSISTENCE_IMAGE, r.persistence, c)
        pers_error = error_map(r.persistence, r.future)
        self.scalar_image(n.PERSISTENCE_ERROR, pers_error, c, CMAP.Inferno, ERROR_RANGE)
        self.metrics(n.PERSISTENCE_SERIES, r.persistence_metrics)
        if r.gt_geometry is not None:
            self.particles(n.GROUND_TRUTH, r.gt_geometry)
        if r.part_masks is not None:
            self.segmentation(n.GT_SEGMENTATION, r.part_masks)
        if r.has_proposals:
            self.proposals()
        for label, ro in r.rollouts.items():
            p = ro.prediction
            for leaf in n.RGB_LEAVES:
                self.rgb(n.prediction(label, leaf), getattr(p, {n.DELIVERED: "delivered"}.get(leaf, leaf)), c)
            if p.warp is not None:
                self.rgb(n.prediction(label, n.WARP), p.warp, c)
            self.scalar_image(n.prediction(label, n.ALPHA), p.alpha, c, CMAP.Grayscale)
            self.scalar_image(n.prediction(label, n.MASK), p.mask, c, CMAP.Viridis)
            self.scalar_image(
                n.prediction(label, n.ERROR), error_map(p.delivered, r.future), c, CMAP.Inferno, ERROR_RANGE
            )
            self.particles(f"{n.PREDICTION}/{label}", p.geometry)
            self.metrics(label, ro.metrics)
        for name, geom in r.baselines.items():  # trajectory baselines: particles and their error
            self.particles(n.baseline(name), geom)
            self.metrics(name, r.baseline_metrics.get(name, {}))
        self.objects()

    def objects(self) -> None:
        """The scene's objects: ground truth and each rollout's, boxes named and in their colour."""
        r = self.r
        if r.gt_objects is None or r.object_colors is None or not r.object_names:
            return
        owners = [(n.GT_OBJECTS, r.gt_objects)]
        owners += [
            (n.prediction_objects(lab), ro.prediction.objects)
            for lab, ro in r.rollouts.items()
            if ro.prediction.objects is not None
        ]
        for owner, geom in owners:
            t = geom.shape[0]
            self.overlays(owner, geom, r.object_names * t, colors=np.tile(r.object_colors, (t, 1)))
