"""Entity paths, MCAP topics and timeline names, in one place.

A Rerun entity path and the MCAP topic carrying the same data share one string (``/context/image`` is
both), so a user who knows one layout knows the other, and replay maps topics to entities 1:1.
"""

from __future__ import annotations

import re
from pathlib import Path

from acrossvam_core import palette
from acrossvam_core.data.format import PART_NAMES

APPLICATION_ID = "acrossvam"

# Timelines. Each clip is its own recording (see sinks/rerun_sink.py), so these restart at 0 per clip.
FRAME = "frame"  # sequence 0..T-1: context frames then the future steps
TIME = "time"  # duration in seconds, frame index / the clip's fps
EVENT = "event"  # sequence, panel edits and other events in the events recording

# Particle classes: class id k + 1 for part k (0 is left for background), in PART_NAMES order.
PART_CLASS_IDS = tuple(range(1, len(PART_NAMES) + 1))
PART_COLORS = tuple(palette.PART_COLORS[p] for p in PART_NAMES)  # robot, arm, gripper

# Images and overlays shared by both sinks.
CONTEXT = "/context/image"
GROUND_TRUTH = "/ground_truth"
GT_IMAGE = "/ground_truth/image"
GT_SEGMENTATION = "/ground_truth/segmentation"  # class id per pixel (PART_CLASS_IDS, 0 background), T frames
CAMERA = "/camera/image"  # MCAP only: the clip's T frames on one topic, context then ground-truth future
SEGMENTATION_CLASSES = {0: "background", **dict(zip(PART_CLASS_IDS, PART_NAMES, strict=True))}
PERSISTENCE = "/persistence"
PERSISTENCE_IMAGE = "/persistence/image"
PERSISTENCE_ERROR = "/persistence/error"
PREDICTION = "/prediction"

# Per-rollout leaves under /prediction/<label>/...
DELIVERED = "image"  # delivered prediction (the model's output)
RAW = "raw"  # raw generation g_t
FIXED_ALPHA = "fixed_alpha"  # fixed particle-alpha delivery
PROPOSAL = "proposal"  # renderer proposal r_t
ALPHA = "alpha"  # renderer alpha α_t, float32
MASK = "mask"  # learned blend mask m_t, float32
WARP = "warp"  # particle-guided warp of x_C along the rollout (no decoder; absent in older archives)
ERROR = "error"  # per-pixel |delivered − ground truth| (Rerun only: derived, so not archived)
BOXES = "boxes"
POINTS = "points"
TRAJECTORIES = "trajectories"
PARTICLES = "particles"  # MCAP foxglove.ImageAnnotations
GEOMETRY = "geometry"  # MCAP JSON: exact (K, 6) geometry per frame

RGB_LEAVES = (DELIVERED, RAW, FIXED_ALPHA, PROPOSAL)
FLOAT_LEAVES = (ALPHA, MASK)

# Mask-free particles (acrossvam_core.sources: particles from RGB proposals, tracked over the clip).
# Overlays under each owner are the leaves above (BOXES, POINTS, TRAJECTORIES; MCAP: PARTICLES, GEOMETRY).
PROPOSALS_RAW = "/proposals/raw"  # each frame's P proposals before alignment, coloured by raw index
PROPOSALS_ALIGNED = "/proposals/aligned"  # the same proposals after alignment, coloured by track
TRACKS = "/tracks"  # the named robot/arm/gripper tracks over all T frames: the observed particles
TRACK_CONFIDENCE = "/tracks/confidence"  # Rerun scalars .../<part>: p(part) of each named track per frame
IDENTITY_SWITCHES = "/tracks/identity_switches"  # Rerun scalar: identity switches so far (vs the masks)
ALIGNMENT = "/tracks/alignment"  # MCAP JSON per frame: perm, parts, confidence, matched truth part
IDENTITY = "/tracks/identity"  # MCAP JSON once per clip: switches, label accuracy, mean IoU
PROPOSAL_COLORS = (  # by raw proposal index (raw view) or by track index (aligned view), cycled
    (228, 26, 28),
    (55, 126, 184),
    (77, 175, 74),
    (152, 78, 163),
    (255, 127, 0),
    (255, 255, 51),
    (166, 86, 40),
    (247, 129, 191),
)

# Metrics: Rerun /metrics/<metric>/<series>; MCAP one JSON message per future frame.
METRICS = "/metrics"
PERSISTENCE_SERIES = "persistence"
# Trajectory baselines beside the model: series names, and the owners of their particles
# (``/baselines/<name>``: Rerun boxes and trajectories, MCAP annotations + JSON geometry).
BASELINE_SERIES = ("constant_velocity", "text_free")
BASELINES = "/baselines"
# The scene's objects (object particles, SimVRS v2): ground truth from every frame's label maps under
# ``/objects/ground_truth``, each rollout's under ``/prediction/<label>/objects``; boxes labelled with
# the object's name and drawn in its own colour (Rerun boxes; MCAP annotations + JSON geometry).
GT_OBJECTS = "/objects/ground_truth"
OBJECTS = "objects"

# Text.
INSTRUCTIONS = "/instructions"  # Rerun TextDocument; MCAP JSON (instruction, shuffled, each rollout's text)
LOG = "/log"  # Rerun TextLog; MCAP foxglove.Log: notes such as "no particles for this clip"
EVENTS = "/events"
CLIP = "/clip"  # MCAP JSON: clip header (ids, fps, frame count, notes, clock origin)

# MCAP schema names and metadata record names.
SESSION_METADATA = "acrossvam.session"
SESSION_END_METADATA = "acrossvam.session_end"
SEGMENTATION_METADATA = "acrossvam.segmentation_classes"  # class id -> part name of GT_SEGMENTATION
JSON_SCHEMA_PREFIX = "acrossvam."


def prediction(label: str, leaf: str) -> str:
    """``/prediction/<label>/<leaf>``: entity path and topic of one rollout's image or overlay."""
    return f"{PREDICTION}/{label}/{leaf}"


def overlay(owner: str, leaf: str) -> str:
    """Particle overlay path under an owner: ``/ground_truth/boxes`` or ``/prediction/correct/boxes``."""
    return f"{owner}/{leaf}"


def metric(name: str, series: str) -> str:
    """``/metrics/<metric>/<series>``: one plot per metric, one line per series."""
    return f"{METRICS}/{name}/{series}"


def prediction_objects(label: str) -> str:
    """``/prediction/<label>/objects``: owner of one rollout's object particles."""
    return f"{PREDICTION}/{label}/{OBJECTS}"


def baseline(name: str) -> str:
    """``/baselines/<name>``: owner of a trajectory baseline's particles."""
    return f"{BASELINES}/{name}"


def track_confidence(part: str) -> str:
    """``/tracks/confidence/<part>``: one line per named track in the confidence plot."""
    return f"{TRACK_CONFIDENCE}/{part}"


def _is_segment(text: str) -> bool:
    return bool(text) and all(ch.isalnum() or ch in "_-" for ch in text)


def check_label(label: str) -> str:
    """A rollout label becomes a path segment: letters, digits, ``_`` and ``-`` only; a comparison
    label is ``<run>/<text label>`` (two such segments: ``/prediction/<run>/<text label>/...``)."""
    parts = label.split("/")
    if len(parts) > 2 or not all(_is_segment(p) for p in parts):
        raise ValueError(f"rollout label {label!r} must be letters, digits, '_' or '-' (or RUN/LABEL)")
    return label


def compared_label(run: str, label: str) -> str:
    """``<run>/<label>``: a rollout of one of several compared checkpoints."""
    return check_label(f"{run}/{label}")


def label_runs(labels: list[str] | tuple[str, ...]) -> list[str]:
    """The runs of comparison labels (``A/correct``, ``B/correct`` → ``[A, B]``), in order; [] for none."""
    return list(dict.fromkeys(lab.split("/", 1)[0] for lab in labels if "/" in lab))


def check_run_name(name: str) -> str:
    """A run name is one label segment (it prefixes the compared rollouts' labels)."""
    if not _is_segment(name):
        raise ValueError(f"run name {name!r} must be letters, digits, '_' or '-'")
    return name


def default_run_name(checkpoint: str | Path, checkpoint_hash: str | None = None) -> str:
    """``<folder>-<hash[:8]>``: the checkpoint folder's name (its parent's when the folder is just
    ``checkpoint``, as in ``runs/tiny/checkpoint``) and the short checkpoint hash, as one segment."""
    path = Path(checkpoint)
    folder = path.name if path.name not in ("checkpoint", "") else (path.parent.name or path.name)
    stem = re.sub(r"[^0-9A-Za-z_-]+", "-", folder).strip("-") or "run"
    short = re.sub(r"[^0-9A-Za-z]", "", checkpoint_hash or "")[:8]
    return f"{stem}-{short}" if short else stem
