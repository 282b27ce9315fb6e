"""The options that pick where and how a command runs: ``--device`` (the torch device), ``--ray`` (a
Ray cluster to shard clips over) and ``--decode`` (the decoder's precision). None imports torch or ray
here: the parser stays light."""

from __future__ import annotations

import argparse

from acrossvam_core.runtime import DECODE_PRECISIONS, DEVICES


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


DECODE_HELP = (
    "decode precision: auto is bf16 where the CPU computes bf16 natively (the committed "
    "metrics were decoded in bf16, and bf16 gives their frames bit for bit), else fp32 (within 0.02 dB "
    "of bf16 on the delivered rows, tests/test_eval_precision.py, and ~7x faster where oneDNN emulates "
    "bf16, e.g. AVX2-only CPUs); bf16 or fp32 force one. The precision used is recorded "
    "(decode_precision)"
)


def add_decode_arg(parser: argparse.ArgumentParser) -> None:
    """``--decode {auto,bf16,fp32}`` (default auto): the decoder's precision, for every command that
    decodes frames. Not argparse ``choices``: a bad value is the CLI's one error line
    (:func:`~acrossvam_core.inference.decode_dtype`), checked before any work."""
    parser.add_argument(
        "--decode",
        default="auto",
        metavar="{" + ",".join(DECODE_PRECISIONS) + "}",
        help=DECODE_HELP,
    )
