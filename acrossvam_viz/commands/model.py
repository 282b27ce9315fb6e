"""``acrossvam model …``: inspect model configurations (parameter summary)."""

from __future__ import annotations

import argparse
import json
import logging

from acrossvam_core.model.registry import PRESET_NAMES, TEXT_TOWER_DIMS

log = logging.getLogger("acrossvam")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    model = sub.add_parser("model", help="inspect model configurations")
    msub = model.add_subparsers(dest="model_command", required=True, metavar="ACTION")

    summ = msub.add_parser("summary", help="trainable and frozen parameter counts of a preset")
    summ.add_argument("--preset", default="default", choices=PRESET_NAMES, help="model preset")
    summ.add_argument(
        "--text-dim",
        type=int,
        default=None,
        help="text embedding width (384 MiniLM, 768 OpenCLIP, other: random-label)",
    )
    summ.add_argument(
        "--text-tower", default=None, choices=sorted(TEXT_TOWER_DIMS), help="override the text tower"
    )
    summ.add_argument("--json", action="store_true", help="print the summary as JSON")
    summ.set_defaults(func=_summary)


def _tower_for_dim(dim: int) -> str:
    for name, width in TEXT_TOWER_DIMS.items():
        if width == dim:
            return name
    return "random-label"


def _summary(args: argparse.Namespace) -> int:
    from acrossvam_core.errors import UsageError
    from acrossvam_core.model.config import ConfigError, get_preset
    from acrossvam_core.model.summary import model_summary

    config = get_preset(args.preset)
    if args.text_dim is not None and args.text_dim <= 0:
        raise UsageError(f"--text-dim must be positive, got {args.text_dim}")
    tower = args.text_tower or (_tower_for_dim(args.text_dim) if args.text_dim else config.text_tower)
    try:
        config = config.with_text_tower(tower, text_dim=args.text_dim)
    except ConfigError as err:
        raise UsageError(str(err)) from None
    summary = model_summary(config)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))  # data on stdout, also under -q
        return 0
    log.info(f"preset {summary['preset']}: text tower {summary['text_tower']} ({summary['text_dim']}-d)")
    for name, counts in summary["modules"].items():
        log.info(f"  {name:36s} trainable {counts['trainable']:>12,d}  frozen {counts['frozen']:>12,d}")
    total, frozen = summary["total_trainable"], summary["total_frozen"]
    log.info(f"  {'total':36s} trainable {total:>12,d}  frozen {frozen:>12,d}")
    stack, prop = summary["future_prediction_trainable"], summary["proposal_encoder_trainable"]
    log.info(f"  future-prediction stack (the paper: ~9.5M + 0.28M): {stack:,d}")
    dyn = summary["modules"]["dynamics"]["trainable"]
    slots, obj = summary["dynamics_object_slots"], summary["dynamics_object_trainable"]
    log.info(
        f"  dynamics (the paper: 0.28M with its 768-d text input): {dyn:,d}"
        + (f", of which {obj:,d} for {slots} object slots" if slots else ", parts only")
    )
    log.info(f"  mask-free proposal encoder (separate, RGB → particles): {prop:,d}")
    return 0
