"""``acrossvam train``: run the training stages and write a checkpoint folder."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from acrossvam_core.model.registry import PRESET_NAMES
from acrossvam_viz.commands.scale_flags import add_device_arg

log = logging.getLogger("acrossvam")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "train", help="train the model stages (codec, cache, dynamics, decoder, mask, proposals)"
    )
    p.add_argument("--data", required=True, type=Path, help="AcrossVAM clip folder with train and val splits")
    p.add_argument(
        "--out", required=True, type=Path, help="run folder; the checkpoint goes to OUT/checkpoint"
    )
    p.add_argument(
        "--preset", default="default", choices=PRESET_NAMES, help="model and schedule preset (tiny: seconds)"
    )
    p.add_argument(
        "--stages",
        default="all",
        help="comma list of codec,cache,dynamics,decoder,mask,proposals, or 'all'; "
        "'' with --loro adds only those; 'adapt' (alone, with --init) fine-tunes a trained checkpoint "
        "on the real, mask-free clips of --data",
    )
    p.add_argument(
        "--init",
        type=Path,
        default=None,
        help="checkpoint the adapt stage starts from (e.g. checkpoints/simvrs-default)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation and batch sampling")
    p.add_argument(
        "--no-variants",
        action="store_true",
        help="skip the extra dynamics seeds and the pseudo-text / random-label controls",
    )
    p.add_argument(
        "--loro", default="", help="comma list of robots for leave-one-robot-out dynamics variants"
    )
    p.add_argument(
        "--runs",
        default=None,
        help="comma list of dynamics runs to train (main, seed1, text_free, pseudo_text_seed2, ...), "
        "keeping the checkpoint's other runs: adds a control to a trained checkpoint exactly as a "
        "full dynamics stage would train it (default: every run)",
    )
    p.add_argument(
        "--prior",
        choices=("dense", "diff"),
        default=None,
        help="the decoder's residual prior P_ψ for the decoder stage: dense (regression) or diff "
        "(flow matching, 2 Euler steps at inference); default: the preset's",
    )
    p.add_argument("--resume", action="store_true", help="continue interrupted stages from OUT/state")
    add_device_arg(p)
    p.set_defaults(func=_train)
    p.epilog = (
        "several processes: torchrun --nproc-per-node N -m acrossvam_viz.cli train ... (the same "
        "options; DistributedDataParallel, gloo on the CPU, nccl on GPUs; rank 0 writes the checkpoint)"
    )


def _train(args: argparse.Namespace) -> int:
    from acrossvam_core.runtime import resolve_device
    from acrossvam_core.train import distributed
    from acrossvam_core.train.pipeline import parse_stages, run_training

    report = run_training(
        args.data,
        args.out,
        preset=args.preset,
        stages=parse_stages(args.stages),
        seed=args.seed,
        variants=not args.no_variants,
        resume=args.resume,
        loro=[r for r in args.loro.split(",") if r],
        device=resolve_device(args.device),
        init=args.init,
        runs=None if args.runs is None else [r for r in args.runs.split(",") if r],
        prior=args.prior,
    )
    if distributed.is_main():
        for line in report.lines():
            log.info(line)
    return 0
