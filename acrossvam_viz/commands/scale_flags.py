"""The options that pick where a command runs: ``--device`` (the torch device) and ``--ray`` (a Ray
cluster to shard clips over). Neither imports torch or ray here: the parser stays light."""

from __future__ import annotations

import argparse

from acrossvam_core.runtime import DEVICES


def add_device_arg(parser: argparse.ArgumentParser) -> None:
    """``--device {auto,cpu,cuda}``: auto takes the GPU when CUDA is available (bf16 autocast there)."""
    parser.add_argument(
        "--device",
        default="auto",
        choices=DEVICES,
        help="torch device: auto (CUDA when available, else the CPU), cpu or cuda",
    )


def add_ray_arg(parser: argparse.ArgumentParser, what: str = "clips") -> None:
    """``--ray {off,auto,ADDRESS}``: shard the work over a Ray cluster (the optional ``ray`` extra)."""
    parser.add_argument(
        "--ray",
        default="off",
        metavar="{off,auto,ADDRESS}",
        help=f"shard {what} over a Ray cluster: off (this machine), auto (the cluster this machine "
        "joined with `ray start`, else a local one) or its address (HOST:PORT); results equal a run "
        "without it (needs pip install -e '.[ray]')",
    )
