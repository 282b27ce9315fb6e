"""``acrossvam demo``: the main job on the embedded default.

1. makes (or reuses) a small SimVRS test split — the first clips of the ``default`` preset's test split,
   the distribution the committed checkpoint was trained for;
2. loads the checkpoint committed in the repository (``checkpoints/simvrs-default``);
3. records a diagnostic session under ``sessions/demo/``: the evaluation report, a Rerun recording
   and an MCAP archive;
4. prints how to open each, then serves the panel on 127.0.0.1 until Ctrl-C (``--no-panel`` skips it).

``--data`` naming an imported folder (real clips: ``import-droid``, ``import-lerobot``,
``import-video``) skips step 1 and opens those clips as they are, e.g. ``acrossvam demo --data
data/droid-adapt --checkpoint checkpoints/droid-adapted``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

log = logging.getLogger("acrossvam")

DEFAULT_DATA = Path("data/simvrs-demo-v2")
SIMVRS_MAKER = "acrossvam data generate"
DEFAULT_CHECKPOINT = Path("checkpoints/simvrs-default")
DEFAULT_SESSION = Path("sessions/demo")
PROBES = ("move the gripper to the left", "move the gripper up", "open the gripper")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    demo = sub.add_parser(
        "demo", help="run the main job on the embedded default (data, eval, session, panel)"
    )
    demo.add_argument(
        "--data",
        type=Path,
        default=DEFAULT_DATA,
        help="dataset folder (made once; an imported folder of your own clips is opened as it is)",
    )
    demo.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="checkpoint folder")
    demo.add_argument("--out", type=Path, default=DEFAULT_SESSION, help="session folder")
    demo.add_argument("--clips", type=int, default=24, help="test clips to generate")
    demo.add_argument("--log-clips", type=int, default=6, help="clips to record to Rerun/MCAP")
    demo.add_argument("--workers", type=int, default=2, help="rendering processes")
    demo.add_argument("--host", default="127.0.0.1", help="panel bind address")
    demo.add_argument("--port", type=int, default=8080, help="panel port (refused if taken)")
    demo.add_argument("--no-panel", action="store_true", help="do not serve the panel (scripts, tests)")
    demo.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from acrossvam_core.data.simvrs import generate
    from acrossvam_core.errors import UsageError
    from acrossvam_viz.commands.data import print_generate_report
    from acrossvam_viz.sessions import SessionSpec, run_session

    t0 = time.perf_counter()
    if not (args.checkpoint / "config.json").is_file():
        raise UsageError(f"{args.checkpoint}: no checkpoint (config.json) — pass --checkpoint FOLDER")
    made_by = _made_by(args.data)
    if made_by not in (None, SIMVRS_MAKER):  # an imported folder (real clips): opened as it is
        log.info(f"demo [1/4] clips in {args.data} (made by {made_by}; nothing generated)")
    else:
        log.info(f"demo [1/4] SimVRS test clips in {args.data} (made once, then reused)")
        print_generate_report(
            generate(
                args.data, preset="default", seed=0, workers=args.workers, splits=["test"], clips=args.clips
            )
        )
    log.info(
        f"demo [2/4] checkpoint {args.checkpoint}; [3/4] evaluating and recording a session in {args.out}"
    )
    spec = SessionSpec(
        name="demo",
        data=args.data,
        checkpoint=args.checkpoint,
        split="test",
        clips=args.log_clips,
        instructions=PROBES,
        seed=0,
    )
    result = run_session(spec, out=args.out, force=True)  # the demo's own folder: each run replaces it
    out = result.out
    log.info(f"demo: session ready in {time.perf_counter() - t0:.0f} s")
    log.info(f"  report      {out / 'report.md'}")
    log.info(f"  Rerun       rerun {out / 'session.rrd'}")
    log.info(
        f"  MCAP        {out / 'session.mcap'}  (Foxglove, or: rerun mcap convert {out / 'session.mcap'} "
        f"-o {out / 'from-mcap.rrd'})"
    )
    log.info(f"  replay      acrossvam replay {out / 'session.mcap'} --rrd {out / 'replayed.rrd'}")
    if args.no_panel:
        log.info(f"  panel       acrossvam panel --data {args.data} --checkpoint {args.checkpoint}")
        return 0
    return _serve_panel(args, t0)


def _made_by(folder: Path) -> str | None:
    """``created_by`` of an existing clip folder's dataset.json (None where there is none yet)."""
    info = folder / "dataset.json"
    if not info.is_file():
        return None
    try:
        return str(json.loads(info.read_text()).get("created_by") or "an unknown tool")
    except (OSError, ValueError, AttributeError):
        return "an unreadable dataset.json"


def _serve_panel(args: argparse.Namespace, t0: float) -> int:
    from acrossvam_core.data.dataset import open_dataset
    from acrossvam_core.inference import InferenceSession
    from acrossvam_core.model.world_model import load_checkpoint
    from acrossvam_viz.panel import PanelApp

    log.info("demo [4/4] panel")
    app = PanelApp(
        InferenceSession(load_checkpoint(args.checkpoint).model),
        open_dataset(args.data),
        split="test",
        host=args.host,
        port=args.port,
        record_dir=args.out / "panel",
    )
    log.info(
        f"  panel       {app.url}  (ready {time.perf_counter() - t0:.0f} s after start; Ctrl-C to stop)",
    )
    try:
        app.serve_forever()
    except KeyboardInterrupt:
        app.close()
    return 0
