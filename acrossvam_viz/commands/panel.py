"""``acrossvam panel``: serve the interactive viser panel over a dataset and a checkpoint until Ctrl-C."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from acrossvam_core.sources import PARTICLE_SOURCES, check_particles
from acrossvam_viz.commands.scale_flags import add_decode_arg, add_device_arg

log = logging.getLogger("acrossvam")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    panel = sub.add_parser("panel", help="serve the interactive panel (edit instructions, watch rollouts)")
    panel.add_argument("--data", type=Path, required=True, help="AcrossVAM clip folder")
    panel.add_argument(
        "--checkpoint", type=Path, required=True, help="checkpoint folder (config.json + weights)"
    )
    panel.add_argument("--host", default="127.0.0.1", help="bind address")
    panel.add_argument("--port", type=int, default=8080, help="port (refused if taken)")
    panel.add_argument("--split", default="test", help="initial split filter ('all' for every clip)")
    panel.add_argument(
        "--threads", type=int, default=1, help="torch threads for inference (1 suits 2 shared cores)"
    )
    panel.add_argument("--record-dir", type=Path, default=Path("runs/panel"), help="where Record writes MCAP")
    panel.add_argument(
        "--particles",
        default="auto",
        choices=PARTICLE_SOURCES,
        help="particle source: auto (masks where a clip has them, else proposals), masks, proposals",
    )
    panel.add_argument(
        "--compare",
        type=Path,
        default=None,
        metavar="CKPT2",
        help="a second checkpoint: its correct-text rollout is shown as a row beside the main one",
    )
    add_device_arg(panel)
    add_decode_arg(panel)
    panel.set_defaults(func=_panel)


def _panel(args: argparse.Namespace) -> int:
    from acrossvam_core.data.dataset import open_dataset
    from acrossvam_core.data.format import SPLITS
    from acrossvam_core.errors import UsageError
    from acrossvam_core.inference import InferenceSession, decode_dtype, precision_name
    from acrossvam_core.model.checkpoint import CheckpointError
    from acrossvam_core.model.world_model import load_checkpoint
    from acrossvam_core.runtime import resolve_device
    from acrossvam_viz.names import default_run_name
    from acrossvam_viz.panel import Compared, PanelApp, check_port_free

    if args.split not in (*SPLITS, "all"):
        raise UsageError(f"--split must be one of {', '.join(SPLITS)} or all, got {args.split!r}")
    if args.threads < 1:
        raise UsageError(f"--threads must be at least 1, got {args.threads}")
    if not 0 < args.port < 65536:
        raise UsageError(f"--port must be in 1..65535, got {args.port}")
    dtype = decode_dtype(args.decode)  # a bad --decode is one line before anything loads
    check_port_free(args.host, args.port)  # before loading anything (PanelApp checks again)
    dataset = open_dataset(args.data)
    if len(dataset) == 0:
        raise UsageError(f"{args.data}: the dataset has no clips")
    device = resolve_device(args.device)
    try:
        loaded = load_checkpoint(args.checkpoint, device=device)
        other = load_checkpoint(args.compare, device=device) if args.compare is not None else None
    except CheckpointError as err:
        raise UsageError(str(err)) from None
    compare = None
    if other is not None:
        compare = Compared(InferenceSession(other.model), default_run_name(args.compare, other.hash))
        log.info(f"panel: comparing with {args.compare} as {compare.name}")
    check_particles(loaded.model, args.particles)
    log.info(
        f"panel: {len(dataset)} clips from {args.data}, checkpoint {args.checkpoint} ({loaded.hash[:12]}); "
        f"decoding in {precision_name(dtype)}"
    )
    try:
        app = PanelApp(
            InferenceSession(loaded.model),
            dataset,
            split=None if args.split == "all" else args.split,
            host=args.host,
            port=args.port,
            record_dir=args.record_dir,
            provenance={
                "data": str(args.data),
                "checkpoint": str(args.checkpoint),
                "checkpoint_hash": loaded.hash,
                "run_name": default_run_name(args.checkpoint, loaded.hash),
                **({"compare": str(args.compare), "compare_hash": other.hash} if other is not None else {}),
            },
            threads=args.threads,
            particles=args.particles,
            compare=compare,
            decode=args.decode,
        )
    except OSError as err:
        raise UsageError(f"cannot serve on {args.host}:{args.port}: {err}") from None
    # The address carries this launch's token: the panel refuses WebSockets without it.
    log.info(f"panel: open {app.url} (Ctrl-C to stop)")
    app.serve_forever()
    return 0
