"""Pure panel state: clip catalogue and filters, per-client texts, rollout requests and results.

Nothing here knows viser: a :class:`PanelState` is driven by plain method calls, and
:func:`compute_result` turns a :class:`RolloutRequest` into a :class:`PanelResult` through the
:class:`~acrossvam_core.inference.InferenceSession`, so the panel's logic is testable without a browser.
Clips are encoded through ``session.encode(clip, particles)``: a clip without masks is rolled out from
mask-free proposals (``auto`` or ``proposals``) with a note saying so, since it has no ground truth.
"""

from __future__ import annotations

import threading
import time
import unicodedata
import zlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from acrossvam_core.common.windows import per_step_error, persistence
from acrossvam_core.data.dataset import Clip, Dataset
from acrossvam_core.data.simvrs.instructions import intent_key, parse_instruction
from acrossvam_core.errors import AcrossVAMError
from acrossvam_core.eval.objects import object_errors
from acrossvam_core.inference import InferenceSession, Prediction, context_objects
from acrossvam_core.model.geometry import mask_geometry
from acrossvam_core.sources import PARTICLE_SOURCES
from acrossvam_viz.panel import _whatif as whatif
from acrossvam_viz.panel._whatif import Moves, WhatIfScore
from acrossvam_viz.record import SceneObjects

MAX_INSTRUCTION_CHARS = 1000
LABELS = ("correct", "edited", "shuffled")
NO_PARTICLES = "This clip has no masks: mask-based particles do not exist for it, so nothing is rolled out."
NO_PROPOSAL_ENCODER = "The checkpoint has no proposal encoder, so the mask-free path is not available."
FROM_PROPOSALS = "Particles from mask-free proposals (RGB only)."
NO_TRUTH = "No masks: no ground-truth particles, so no trajectory errors."


def particle_source(clip: Clip, particles: str, has_proposal_encoder: bool) -> tuple[str | None, str]:
    """Where the panel takes a clip's particles from (``masks``, ``proposals``, or None: nothing to
    roll out) and the note shown with it; ``particles`` is one of ``auto``, ``masks``, ``proposals``."""
    if particles not in PARTICLE_SOURCES:
        raise ValueError(f"particles must be one of {', '.join(PARTICLE_SOURCES)}, got {particles!r}")
    if particles == "auto":
        particles = "masks" if clip.has_masks else "proposals"
    if particles == "masks":
        return ("masks", "") if clip.has_masks else (None, NO_PARTICLES)
    if not has_proposal_encoder:
        return None, (NO_PROPOSAL_ENCODER if clip.has_masks else f"{NO_PARTICLES} {NO_PROPOSAL_ENCODER}")
    return "proposals", FROM_PROPOSALS if clip.has_masks else f"{FROM_PROPOSALS} {NO_TRUTH}"


@dataclass(frozen=True)
class InstructionCheck:
    """A checked instruction: ``text`` to roll out (None: nothing to roll out) and a user ``message``."""

    text: str | None
    message: str = ""


def check_instruction(raw: object) -> InstructionCheck:
    """Normalise typed text: whitespace runs become one space, control characters and lone surrogates
    go, over :data:`MAX_INSTRUCTION_CHARS` characters are cut. Non-Latin text and emoji pass through."""
    if not isinstance(raw, str):
        return InstructionCheck(None, f"Instruction must be text, not {type(raw).__name__}.")
    cleaned = "".join(" " if unicodedata.category(ch) in ("Cc", "Cs") else ch for ch in raw)
    text = " ".join(cleaned.split())
    if not text:
        return InstructionCheck(
            None, "Type an instruction: an empty or whitespace-only text is not rolled out."
        )
    if len(text) > MAX_INSTRUCTION_CHARS:
        return InstructionCheck(
            text[:MAX_INSTRUCTION_CHARS],
            f"Instruction cut to its first {MAX_INSTRUCTION_CHARS:,} of {len(text):,} characters.",
        )
    return InstructionCheck(text)


@dataclass(frozen=True)
class Filters:
    """Clip filters; None means any."""

    split: str | None = "test"
    robot: str | None = None
    protocol: str | None = None


class ClipCatalog:
    """The dataset as the panel sees it: filtering, counterfactual siblings, shuffle pools,
    ground-truth particles and the scene's objects (each computed from the masks once per clip)."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self._groups = dataset.groups()
        self._gt: dict[str, np.ndarray | None] = {}
        self._objects: dict[str, SceneObjects | None] = {}
        self._lock = threading.Lock()

    def ids(self, filters: Filters) -> list[str]:
        return self.dataset.filter(
            split=filters.split, robot=filters.robot, protocol=filters.protocol
        ).clip_ids

    def clip(self, clip_id: str) -> Clip:
        return self.dataset[clip_id]

    def siblings(self, clip: Clip) -> list[Clip]:
        """The other clips of the clip's counterfactual group (same context, other instruction)."""
        return [c for c in self._groups.get(clip.group or "", []) if c.clip_id != clip.clip_id]

    def shuffle_pool(self, clip: Clip) -> list[str]:
        """Distinct instructions of other clips of the same split whose intent differs from the
        clip's own (the evaluation's rule: never a paraphrase of the same motion, see
        ``instructions.intent_key``)."""
        own = _intent(clip)
        pool = {
            c.instruction
            for c in self.dataset.split(clip.split)
            if c.clip_id != clip.clip_id and _intent(c) != own
        }
        return sorted(t for t in pool if t.strip())

    def default_shuffled(self, clip: Clip) -> str | None:
        """A fixed shuffled-text draw per clip (crc32 of its id), so every client starts the same."""
        pool = self.shuffle_pool(clip)
        return pool[zlib.crc32(clip.clip_id.encode()) % len(pool)] if pool else None

    def ground_truth(self, clip: Clip) -> np.ndarray | None:
        """Particles (T, K, 6) from the clip's masks, or None without masks."""
        with self._lock:
            if clip.clip_id not in self._gt:
                self._gt[clip.clip_id] = None if clip.masks is None else mask_geometry(clip.masks, clip.depth)
            return self._gt[clip.clip_id]

    def objects(self, clip: Clip) -> SceneObjects | None:
        """The objects seen in the clip's context (names, colours, truth from every frame's label
        maps: the records' :class:`~acrossvam_viz.record.SceneObjects`), or None where it has none."""
        with self._lock:
            if clip.clip_id not in self._objects:
                seen = None
                if clip.record.has_objects and clip.object_masks is not None:
                    ctx = context_objects(clip)
                    seen = SceneObjects.of(clip, ctx["objects"], ctx["object_names"])
                self._objects[clip.clip_id] = seen if seen is not None and seen.names else None
            return self._objects[clip.clip_id]


def object_scores(objects: SceneObjects, pred: Prediction) -> dict[str, float]:
    """Mean future position error of ``pred``'s seen objects against their truth (``edited``) and of
    persistence (``persistence``: each object held at its last context position, the prediction's own
    context rows): the evaluation's :func:`~acrossvam_core.eval.objects.object_errors`; empty where
    the prediction has no object rows."""
    rows = objects.cut(pred.objects)
    if rows is None:
        return {}
    truth, valid = objects.truth[None], np.ones((1, len(objects.names)), bool)
    return {
        "edited": float(object_errors(rows[None], truth, valid)[0]),
        "persistence": float(object_errors(persistence(rows)[None], truth, valid)[0]),
    }


@dataclass(frozen=True)
class RolloutRequest:
    """One rollout to compute: the request number, the clip, the text per label, the particle source
    (``auto``, ``masks``, ``proposals``), the what-if ``moves`` of the edited text's particles (none:
    no what-if row; see :mod:`._whatif`), its creation time."""

    seq: int
    clip_id: str
    texts: dict[str, str]
    client_id: int = 0
    particles: str = "auto"
    moves: Moves = ()
    created: float = field(default_factory=time.perf_counter, compare=False)


@dataclass(frozen=True)
class PanelResult:
    """A computed request: predictions and per-step trajectory errors (F,) by label (plus
    ``persistence``, the trajectory baselines ``constant_velocity`` and ``text_free`` (when the
    checkpoint has that control; their particles in ``baselines``), and ``sibling``: the edited text
    against the future of the counterfactual sibling whose instruction it is), the ground-truth
    particles (T, K, 6), the correct–shuffled gap in percent,
    the server-side compute time, where the particles came from (``masks`` or ``proposals``) and a
    note saying so; with moves, the ``what_if`` prediction (scored with the texts) and its
    :class:`~._whatif.WhatIfScore`; ``context_geometry`` (C, K, 6), the particles the rollout starts
    from (masks' or proposals'), the sibling's ground truth (T, K, 6) when the edited text is its, and
    for particles from proposals the tracked masks they came from (C, K, H, W) bool. ``objects``: the
    scene's objects where the checkpoint has object slots and the predictions carry them (their rows
    in each ``Prediction.objects``), with ``object_errors`` (:func:`object_scores`)."""

    request: RolloutRequest
    predictions: dict[str, Prediction]
    gt_geometry: np.ndarray | None
    errors: dict[str, np.ndarray]
    gap_percent: float | None
    compute_ms: float
    sibling: str | None = None
    source: str = "masks"
    note: str = ""
    baselines: dict[str, np.ndarray] = field(default_factory=dict)
    what_if: WhatIfScore | None = None
    context_geometry: np.ndarray | None = None
    sibling_geometry: np.ndarray | None = None
    context_masks: np.ndarray | None = None
    objects: SceneObjects | None = None
    object_errors: dict[str, float] = field(default_factory=dict)

    @property
    def seq(self) -> int:
        return self.request.seq

    def mean_error(self, label: str) -> float:
        return float(np.mean(self.errors[label])) if label in self.errors else float("nan")


CacheKey = tuple[str, ...]


class PredictionCache:
    """LRU of predictions by (clip id, particle source, text[, what-if moves]): an edit recomputes only
    the edited text. A prediction holds its frames, masks and blend weights (~1.7 MB at 128²), so 48
    are ~80 MB."""

    def __init__(self, capacity: int = 48) -> None:
        self.capacity = capacity
        self._items: OrderedDict[CacheKey, Prediction] = OrderedDict()
        self._baselines: OrderedDict[tuple[str, str], dict[str, np.ndarray]] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: CacheKey) -> Prediction | None:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
            return self._items.get(key)

    def put(self, key: CacheKey, value: Prediction) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def baselines(
        self, key: tuple[str, str], compute: Callable[[], dict[str, np.ndarray]]
    ) -> dict[str, np.ndarray]:
        """The trajectory baselines of a (clip id, source): they do not depend on any text, so they are
        computed once per context (``compute``, the session's, after that context is encoded)."""
        with self._lock:
            hit = self._baselines.get(key)
        if hit is None:
            hit = compute()
            with self._lock:
                self._baselines[key] = hit
                while len(self._baselines) > self.capacity:
                    self._baselines.popitem(last=False)
        return hit


def _intent(clip: Clip) -> str:
    """What the clip's instruction asks for, whatever its phrasing (stored task, else parsed)."""
    task = clip.record.task or parse_instruction(clip.instruction)
    return intent_key(task, clip.instruction)


def gap_percent(correct: float, shuffled: float) -> float | None:
    """Relative trajectory-error increase under shuffled rather than correct text, in percent."""
    if not (np.isfinite(correct) and np.isfinite(shuffled)) or correct <= 0:
        return None
    return (shuffled - correct) / correct * 100.0


@dataclass
class Compared:
    """A second checkpoint for the panel's ``compare`` row: its session, run name and own cache."""

    session: InferenceSession
    name: str = "compare"
    cache: PredictionCache = field(default_factory=PredictionCache)

    def predict(self, clip: Clip, source: str, text: str) -> Prediction:
        """This checkpoint's rollout of ``text`` (the clip's correct text) from the particle ``source``
        (``masks`` or ``proposals``), cached like the main one."""
        hit = self.cache.get((clip.clip_id, source, text))
        if hit is not None:
            return hit
        self.session.encode(clip, source)
        (pred,) = self.session.predict([text])
        self.cache.put((clip.clip_id, source, text), pred)
        return pred


def compute_result(
    session: InferenceSession,
    catalog: ClipCatalog,
    request: RolloutRequest,
    cache: PredictionCache | None = None,
    compare: Compared | None = None,
) -> PanelResult:
    """Encode the clip through the request's particle source (cached), predict the texts not in
    ``cache`` in one batch, decode the what-if moves (if any) from the edited text's prediction, score
    each row against the masks' particles where the clip has them. With ``compare``, the second
    checkpoint's correct-text rollout is the ``compare`` prediction."""
    t0 = time.perf_counter()
    clip = catalog.clip(request.clip_id)
    if clip.masks is None and request.particles == "masks":
        raise ValueError(NO_PARTICLES)
    ctx = session.encode(clip, request.particles)  # resolves the source once, for this clip
    source = ctx.source or request.particles
    note = ""
    if source == "proposals":
        note = ctx.sourced.note if ctx.sourced is not None else FROM_PROPOSALS
        note += "" if clip.has_masks else f". {NO_TRUTH}"
    cache = cache if cache is not None else PredictionCache(capacity=8)
    by_label = _predict_texts(session, (clip.clip_id, source), request.texts, cache)
    if compare is not None:  # the same particle source as the main run, or no compare row (and a note)
        try:
            by_label["compare"] = compare.predict(clip, source, request.texts["correct"])
        except AcrossVAMError as err:
            note = f"{note} {compare.name}: {err}".strip()
    score = None
    if request.moves:
        key = (clip.clip_id, source, request.texts["edited"], whatif.moves_key(request.moves))
        pred = cache.get(key)
        if pred is None:
            pred = whatif.what_if_prediction(session, by_label["edited"], request.moves)
            cache.put(key, pred)
        by_label[whatif.LABEL] = pred
        score = whatif.score_what_if(clip, by_label["edited"], pred, request.moves)
    gt = catalog.ground_truth(clip)
    errors = {} if gt is None else {k: per_step_error(p.geometry, gt) for k, p in by_label.items()}
    baselines = cache.baselines((clip.clip_id, source), session.baselines)
    if gt is not None:
        errors["persistence"] = per_step_error(persistence(gt), gt)
        errors.update({name: per_step_error(geom, gt) for name, geom in baselines.items()})
    gap = None
    if "correct" in errors and "shuffled" in errors:
        gap = gap_percent(float(errors["correct"].mean()), float(errors["shuffled"].mean()))
    # The edited text is a counterfactual sibling's instruction: score it against that sibling's future too.
    sib = next((c for c in catalog.siblings(clip) if c.instruction == request.texts.get("edited")), None)
    sib_gt = catalog.ground_truth(sib) if sib is not None else None
    if sib is not None and sib_gt is not None:
        errors["sibling"] = per_step_error(by_label["edited"].geometry, sib_gt)
    sib_id = sib.clip_id if "sibling" in errors and sib is not None else None
    masks = ctx.sourced.masks if ctx.sourced is not None and source == "proposals" else None
    objects = catalog.objects(clip) if by_label["edited"].objects is not None else None
    obj_err = object_scores(objects, by_label["edited"]) if objects is not None else {}
    ms = (time.perf_counter() - t0) * 1e3
    return PanelResult(request, by_label, gt, errors, gap, ms, sib_id, source, note, baselines, score,
                       ctx.particles.geometry[0].numpy(), sib_gt if sib_id else None, masks, objects,
                       obj_err)  # fmt: skip


def _predict_texts(
    session: InferenceSession, where: tuple[str, str], texts: dict[str, str], cache: PredictionCache
) -> dict[str, Prediction]:
    """Each label's prediction: from ``cache`` by (clip id, source, text), the others in one batch."""
    preds: dict[str, Prediction] = {}
    for text in dict.fromkeys(texts.values()):
        hit = cache.get((*where, text))
        if hit is not None:
            preds[text] = hit
    todo = [t for t in dict.fromkeys(texts.values()) if t not in preds]
    for text, pred in zip(todo, session.predict(todo) if todo else [], strict=True):
        preds[text] = pred
        cache.put((*where, text), pred)
    return {label: preds[text] for label, text in texts.items()}


@dataclass
class PanelState:
    """One browser client's panel: filters, the current clip, the texts and the last shown result.

    ``particles`` (``auto``, ``masks``, ``proposals``) and ``has_proposal_encoder`` (the session's
    checkpoint has one) decide each clip's ``source`` and its ``note`` (see :func:`particle_source`).
    ``moves`` maps (slot, future step index) to the what-if offset (dx, dy) of that particle's
    position, in image fractions, on top of the edited text's rollout (:mod:`._whatif`).
    """

    catalog: ClipCatalog = field(repr=False)
    client_id: int = 0
    filters: Filters = field(default_factory=Filters)
    clip_ids: list[str] = field(default_factory=list)
    clip_id: str | None = None
    instruction: str = ""
    shuffled: str | None = None
    message: str = ""
    seq: int = 0
    result: PanelResult | None = field(default=None, repr=False)
    recording: bool = False
    rng: np.random.Generator = field(default_factory=np.random.default_rng, repr=False)
    particles: str = "auto"
    has_proposal_encoder: bool = False
    source: str | None = None
    note: str = ""
    moves: dict[tuple[int, int], tuple[float, float]] = field(default_factory=dict)
    slots: int = 3

    def __post_init__(self) -> None:
        self.set_filters(self.filters)

    @property
    def clip(self) -> Clip | None:
        return self.catalog.clip(self.clip_id) if self.clip_id is not None else None

    def set_filters(self, filters: Filters) -> None:
        """Apply filters; keep the current clip if it still matches, else take the first match."""
        self.filters = filters
        self.clip_ids = self.catalog.ids(filters)
        if not self.clip_ids:
            self.clip_id, self.result, self.message = None, None, "No clip matches these filters."
        elif self.clip_id not in self.clip_ids:
            self.select(self.clip_ids[0])

    def select(self, clip_id: str) -> Clip:
        """Show a clip: its own instruction in the text box, its default shuffled text, no result yet."""
        clip = self.catalog.clip(clip_id)
        self.clip_id, self.instruction = clip_id, clip.instruction
        self.shuffled = self.catalog.default_shuffled(clip)
        self.result = None
        self.moves = {}
        self.source, self.note = particle_source(clip, self.particles, self.has_proposal_encoder)
        self.message = self.note
        return clip

    def step(self, delta: int) -> Clip | None:
        """Previous (−1) or next (+1) clip in the filtered list, wrapping around."""
        if not self.clip_ids:
            return None
        i = self.clip_ids.index(self.clip_id) if self.clip_id in self.clip_ids else -delta
        return self.select(self.clip_ids[(i + delta) % len(self.clip_ids)])

    def set_instruction(self, raw: str) -> InstructionCheck:
        self.instruction = raw
        return check_instruction(raw)

    def shuffle(self) -> str | None:
        """Draw another clip's instruction from the same split for the shuffled-text row."""
        clip = self.clip
        pool = [t for t in self.catalog.shuffle_pool(clip) if t != self.shuffled] if clip else []
        if pool:
            self.shuffled = pool[int(self.rng.integers(len(pool)))]
        return self.shuffled

    def move(self, slot: int, step: int, dx: float, dy: float) -> bool:
        """Set the what-if offset of ``slot`` at future ``step`` (0 = the first future frame); a zero
        offset removes the move. ValueError for a slot, step or offset out of range."""
        whatif.check_move(slot, step, dx, dy, self.slots)
        if dx == 0 and dy == 0:
            return self.moves.pop((slot, step), None) is not None
        changed = self.moves.get((slot, step)) != (dx, dy)
        self.moves[(slot, step)] = (float(dx), float(dy))
        return changed

    def clear_moves(self, slot: int | None = None) -> bool:
        """Drop the what-if moves of one slot (a per-particle reset), or all; True if any went."""
        gone = [key for key in self.moves if slot is None or key[0] == slot]
        for key in gone:
            del self.moves[key]
        return bool(gone)

    def reset(self) -> bool:
        """Back to the clip's own and default shuffled texts, no moves; False without a clip."""
        if self.clip_id is not None:
            self.select(self.clip_id)
        return self.clip_id is not None

    def request(self) -> RolloutRequest | None:
        """The next rollout for the current texts, or None (with :attr:`message` saying why)."""
        clip = self.clip
        if clip is None:
            self.message = "No clip matches these filters." if not self.clip_ids else "No clip selected."
            return None
        if self.source is None:
            self.message = self.note
            return None
        check = check_instruction(self.instruction)
        self.message = " ".join(m for m in (check.message, self.note) if m)
        if check.text is None:
            return None
        texts = {"correct": clip.instruction, "edited": check.text}
        if self.shuffled is not None:
            texts["shuffled"] = self.shuffled
        self.seq += 1
        moves = tuple(sorted((k, i, dx, dy) for (k, i), (dx, dy) in self.moves.items()))
        return RolloutRequest(self.seq, clip.clip_id, texts, self.client_id, self.source, moves)

    def accept(self, result: PanelResult) -> bool:
        """Keep a result only if it is for the current clip and newer than the one shown."""
        if result.request.clip_id != self.clip_id or (
            self.result is not None and result.seq <= self.result.seq
        ):
            return False
        self.result = result
        return True
