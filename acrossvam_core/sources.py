"""Where a clip's particles come from: its part masks, or the mask-free proposal path.

``--particles {auto,masks,proposals}`` on ``predict``, ``eval``, ``log`` and ``panel`` resolves
here. ``auto`` takes the masks when the clip has them and proposals otherwise (DROID and most real
robot data); ``masks`` on a clip without masks and ``proposals`` without a trained proposal encoder
are one-line errors. Only the frames asked for are read: the inference session passes the context
frames alone, so nothing here sees the future.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from acrossvam_core.errors import UsageError

if TYPE_CHECKING:  # the CLI imports PARTICLE_SOURCES; torch loads only when particles are made
    from acrossvam_core.data.dataset import Clip
    from acrossvam_core.model.tracking import Proposals, Tracks
    from acrossvam_core.model.world_model import AcrossVAM

PARTICLE_SOURCES = ("auto", "masks", "proposals")


@dataclass(frozen=True)
class SourcedParticles:
    """A clip's first ``T`` frames as particles: ``source`` (``masks`` or ``proposals``), the part
    masks bool (T, K, H, W) the codec encodes appearance from, geometry (T, K, 6), and for proposals
    the raw proposals and their tracks."""

    source: str
    masks: np.ndarray
    geometry: np.ndarray
    proposals: Proposals | None = None
    tracks: Tracks | None = None

    @property
    def note(self) -> str:
        """One line for logs and panels: where the particles came from."""
        if self.source == "masks":
            return "particles from the clip's robot/arm/gripper masks"
        return "particles from mask-free proposals (RGB only), tracked by Hungarian alignment"


def require_proposal_encoder(model: AcrossVAM) -> None:
    """The one check that the mask-free path can run: the checkpoint has a proposal encoder."""
    if model.proposals is None:
        raise UsageError(
            "the checkpoint has no proposal encoder, so there are no mask-free particles "
            "(train one with the `proposals` training stage)"
        )


def check_particles(model: AcrossVAM, particles: str) -> str:
    """Validate a requested particle source once, before any work: a known name, and a proposal
    encoder where ``proposals`` are asked for. Returns ``particles``."""
    if particles not in PARTICLE_SOURCES:
        raise UsageError(f"particles must be one of {', '.join(PARTICLE_SOURCES)}, got {particles!r}")
    if particles == "proposals":
        require_proposal_encoder(model)
    return particles


def resolve_source(model: AcrossVAM, clip: Clip, particles: str = "auto") -> str:
    """``auto`` / ``masks`` / ``proposals`` → the source used for ``clip``; clear errors otherwise."""
    check_particles(model, particles)
    if particles == "auto":
        particles = "masks" if clip.masks is not None else "proposals"
    if particles == "masks" and clip.masks is None:
        raise UsageError(f"clip {clip.clip_id} has no masks: its particles can only come from proposals")
    if particles == "proposals":
        require_proposal_encoder(model)
    return particles


def source_particles(model: AcrossVAM, clip: Clip, frames: int, particles: str = "auto") -> SourcedParticles:
    """Particles of the clip's first ``frames`` frames from the resolved source."""
    from acrossvam_core.model.geometry import mask_geometry
    from acrossvam_core.model.proposals import propose
    from acrossvam_core.model.tracking import track

    source = resolve_source(model, clip, particles)
    if source == "masks":
        masks = np.ascontiguousarray(clip.masks[:frames])  # type: ignore[index]
        depth = clip.depth[:frames] if clip.depth is not None else None
        return SourcedParticles("masks", masks, mask_geometry(masks, depth))
    assert model.proposals is not None
    proposals = propose(model.proposals, model.codec, clip.frames[:frames])
    tracks = track(proposals, model.proposals.prototypes.cpu().numpy(), alignment=model.config.alignment)
    return SourcedParticles("proposals", tracks.masks, tracks.geometry, proposals, tracks)
