"""AcrossVAM1.0 assembled from its built stages, plus ``build_model`` and ``load_checkpoint``.

The model is pure: it holds weights and maps tensors to tensors. Per-clip state (encoded context,
cached text embeddings) lives in :class:`acrossvam_core.inference.InferenceSession`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from acrossvam_core.model import checkpoint as ckpt
from acrossvam_core.model.codec import ParticleCodec, module_hash
from acrossvam_core.model.config import ModelConfig, get_preset
from acrossvam_core.model.decoder import MotionAppearanceDecoder
from acrossvam_core.model.delivery import BlendMask
from acrossvam_core.model.dynamics import ParticleDynamics
from acrossvam_core.model.proposals import ProposalEncoder


class AcrossVAM(nn.Module):
    """Frozen particle codec, FiLM particle dynamics, motion–appearance decoder and blend masks.

    ``variants`` holds extra dynamics trained for the evaluation protocol under the same config:
    other seeds (``seed1``, ``seed2``) and the language controls (``pseudo_text``, ``random_label``).
    ``masks`` holds the learned blend masks by seed (``seed0`` is the one delivered by default).
    ``proposals`` is the mask-free proposal encoder for clips without masks (None until trained).
    """

    def __init__(
        self,
        *,
        config: ModelConfig,
        codec: ParticleCodec,
        dynamics: ParticleDynamics,
        decoder: MotionAppearanceDecoder,
        masks: dict[str, BlendMask] | None = None,
        variants: dict[str, ParticleDynamics] | None = None,
        proposals: ProposalEncoder | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.codec = codec
        self.dynamics = dynamics
        self.decoder = decoder
        self.masks = nn.ModuleDict(masks or {"seed0": BlendMask(config.decoder.mask_width)})
        self.variants = nn.ModuleDict(variants or {})
        self.proposals: ProposalEncoder | None = proposals

    def stage_modules(self) -> dict[str, nn.Module]:
        """The named stages as stored in a checkpoint."""
        out: dict[str, nn.Module] = {"codec": self.codec, "dynamics": self.dynamics, "decoder": self.decoder}
        out.update({f"mask@{k}": v for k, v in self.masks.items()})
        out.update({f"dynamics@{k}": v for k, v in self.variants.items()})
        if self.proposals is not None:
            out["proposals"] = self.proposals
        return out

    def mask(self, seed: str = "seed0") -> BlendMask:
        if seed not in self.masks:
            raise KeyError(f"checkpoint has no blend mask {seed!r}; it has: {', '.join(self.masks)}")
        return self.masks[seed]  # type: ignore[return-value]

    def dynamics_variant(self, name: str) -> ParticleDynamics:
        """``"main"`` or ``"seed0"`` → the main dynamics; otherwise a named variant."""
        if name in ("main", "seed0"):
            return self.dynamics
        if name not in self.variants:
            raise KeyError(f"checkpoint has no dynamics variant {name!r}; it has: {', '.join(self.variants)}")
        return self.variants[name]  # type: ignore[return-value]

    def codec_hash(self) -> str:
        return module_hash(self.codec, self.config.codec)


def build_model(cfg: ModelConfig | str) -> AcrossVAM:
    """Build an untrained model from a config or a preset name (``tiny``, ``default``)."""
    if isinstance(cfg, str):
        cfg = get_preset(cfg)
    return AcrossVAM(
        config=cfg,
        codec=ParticleCodec(cfg.codec),
        dynamics=ParticleDynamics(cfg.dynamics),
        decoder=MotionAppearanceDecoder(cfg.decoder),
    )


@dataclass
class LoadedCheckpoint:
    model: AcrossVAM
    extra: dict[str, Any] = field(default_factory=dict)
    folder: Path | None = None
    hash: str = ""


def save_model(model: AcrossVAM, folder: str | Path, extra: dict[str, Any]) -> Path:
    """Write ``model.safetensors`` + ``config.json`` (schema-versioned) into ``folder``."""
    ckpt.save_checkpoint(folder, model.stage_modules(), model.config, extra)
    return Path(folder)


def load_checkpoint(folder: str | Path, *, device: str | torch.device | None = None) -> LoadedCheckpoint:
    """Rebuild the model from a checkpoint folder, on ``device`` (default: the CPU); missing or
    mismatched weights raise one clear line."""
    folder = Path(folder)
    config, states, extra = ckpt.load_checkpoint(folder)
    model = build_model(config)
    for key in states:
        if key.startswith("dynamics@"):
            model.variants[key.split("@", 1)[1]] = ParticleDynamics(config.dynamics)
        elif key.startswith("mask@"):
            model.masks[key.split("@", 1)[1]] = BlendMask(config.decoder.mask_width)
        elif key == "proposals":
            model.proposals = ProposalEncoder(config.proposals, config.codec.appearance_dim)
    for name, module in model.stage_modules().items():
        if name not in states:
            raise ckpt.CheckpointError(f"{folder}: no weights for stage {name!r}")
        ckpt.load_state(module, states[name], name, folder / ckpt.WEIGHTS_FILE)
    model.eval()
    # Convolution weights in channels_last: with bf16 autocast the decoder runs ~1.5x faster on the CPU.
    for part in (model.decoder, model.masks):
        part.to(memory_format=torch.channels_last)
    if device is not None:
        model.to(device)
    return LoadedCheckpoint(model=model, extra=extra, folder=folder, hash=ckpt.checkpoint_hash(folder))
