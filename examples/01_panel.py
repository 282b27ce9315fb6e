"""01 · The interactive panel: pick a clip, edit its instruction, watch every view re-render.

Serves the viser panel on http://127.0.0.1:8080 (bound to this machine only) over the small SimVRS
dataset and the committed checkpoint; open the URL, type into "Instruction" and press "Roll out".
``--check`` skips the server: it runs one edit through the same panel state and prints its numbers.
Render the dataset first: ``.venv/bin/acrossvam data generate --out data/simvrs-small --preset small``.
The next example, ``02_notebook.ipynb``, takes one clip from the dataset to the Rerun viewer in a notebook.

    .venv/bin/python examples/01_panel.py [--data DIR] [--checkpoint DIR] [--port 8080] [--check]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from acrossvam_core.data import open_dataset
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.world_model import load_checkpoint
from acrossvam_viz.panel import ClipCatalog, PanelApp, PanelState, compute_result

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "simvrs-small", help="a VRS dataset folder")
    ckpt = ROOT / "checkpoints" / "simvrs-default"
    ap.add_argument(
        "--checkpoint", type=Path, default=ckpt, help="a checkpoint folder (default: the committed one)"
    )
    ap.add_argument("--port", type=int, default=8080, help="the panel's port on 127.0.0.1")
    ap.add_argument("--check", action="store_true", help="one edit without a server, then exit")
    args = ap.parse_args()

    dataset = open_dataset(args.data)
    session = InferenceSession(load_checkpoint(args.checkpoint).model)
    if args.check:
        catalog = ClipCatalog(dataset)
        state = PanelState(catalog)  # what one browser client holds
        state.set_instruction("move the gripper to the left")
        request = state.request()
        assert request is not None, state.message
        result = compute_result(session, catalog, request)
        print(f"clip {state.clip_id}: {request.texts}")
        for label in ("correct", "edited", "shuffled", "persistence"):
            print(f"  trajectory error {label:11s} {result.mean_error(label):.4f}")
        print(f"  correct–shuffled gap {result.gap_percent:+.1f} %  ({result.compute_ms:.0f} ms)")
        return
    app = PanelApp(session, dataset, port=args.port)
    print(f"panel: open {app.url} (Ctrl-C to stop)")
    app.serve_forever()


if __name__ == "__main__":
    main()
