"""``acrossvam demo``: the main job on the embedded default.

Today it makes (or reuses) the small SimVRS benchmark, validates it and draws contact sheets; later
stages (evaluation of the committed checkpoint, a recorded session, the panel) hook in here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_DATA = Path("data/simvrs-small")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    demo = sub.add_parser("demo", help="run the main job on the embedded default")
    demo.add_argument(
        "--data", type=Path, default=DEFAULT_DATA, help=f"dataset folder (default {DEFAULT_DATA})"
    )
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--workers", type=int, default=2)
    demo.add_argument("--no-panel", action="store_true", help="do not serve the panel (scripts, tests)")
    demo.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from acrossvam_core.data.dataset import open_dataset
    from acrossvam_core.data.sheet import save_contact_sheet
    from acrossvam_core.data.simvrs import generate
    from acrossvam_core.data.validate import validate_dataset
    from acrossvam_viz.commands.data import print_generate_report

    print(f"demo: SimVRS preset 'small' (seed {args.seed}) in {args.data}")
    print_generate_report(generate(args.data, preset="small", seed=args.seed, workers=args.workers))
    for line in validate_dataset(args.data, progress=False).lines():
        print(line)
    ds = open_dataset(args.data)
    sheets = args.data / "sheets"
    picks = {c.robot: c for c in ds.split("test")}
    for clip in list(picks.values())[:4]:
        print(f"  contact sheet: {save_contact_sheet(clip, sheets / f'{clip.clip_id}.png')}")
    print(
        f"demo: look at a clip with: acrossvam data show {args.data} --clip {ds[0].clip_id} --out sheet.png"
    )
    return 0
