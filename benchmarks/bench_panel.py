"""Panel latency: an instruction edit until every view has updated in the browser.

Serves the panel in-process on 127.0.0.1, opens it in headless Chromium (Playwright) and makes
``--edits`` edits, each a new text typed into the Instruction box (the live update rolls it out).
Per edit it records the server-side compute (encode cache hit, text embedding, prediction, scores
and view composition, timed in the worker) and the browser round trip (from the edit until the
status names the new rollout and the edited text's prediction and blend-mask images have new,
loaded sources; the correct and shuffled rows do not depend on the edit). Writes
``benchmarks/results/panel.json`` with p50/p95 of both; the target is a p50 round trip ≤ 150 ms.

    .venv/bin/python benchmarks/bench_panel.py [--edits 50] [--screenshot docs/images/panel.png]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from acrossvam_core.data import open_dataset
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.world_model import load_checkpoint
from acrossvam_viz.panel import PanelApp

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
INSTRUCTION = 'xpath=//label[normalize-space()="Instruction"]/following::input[1]'
# The views that depend on the edited text: its prediction strip and its blend mask (rows 4 and 6 of
# ground truth, persistence, correct, edited, shuffled, mask); the correct and shuffled rows stay.
EDIT_IMAGES = "(() => { const a = document.querySelectorAll('img[src^=\"blob:\"]'); return [a[3], a[5]]; })()"
DONE = f"""([seq, before]) => {{
  const st = Array.from(document.querySelectorAll('p')).some(p => p.textContent.startsWith(`Rollout #${{seq}} ·`));
  const imgs = {EDIT_IMAGES};
  return st && imgs.length === before.length && imgs.every((im, i) => im.src !== before[i] && im.complete);
}}"""
VERBS = ("move", "push", "slide", "lift", "lower", "shift", "reach", "nudge")
WHERE = ("left", "right", "up", "down", "forward", "backward", "toward the cube", "away from the robot")
TARGET_P50_MS = 150.0


def _percentiles(samples: list[float]) -> dict[str, float]:
    s = sorted(samples)
    pick = lambda q: s[min(len(s) - 1, round(q * (len(s) - 1)))]  # noqa: E731
    return {"p50_ms": pick(0.5), "p95_ms": pick(0.95), "mean_ms": statistics.fmean(s), "runs": len(s)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _edit(page: Any, app: PanelApp, cid: int, text: str) -> dict[str, float]:
    """One edit → ms of: round trip, server compute, and the round trip's three legs (browser input to
    the server's request, request to views queued for the browser, queued to shown in the browser)."""
    seq = app.states[cid].seq + 1
    before = page.evaluate(f"{EDIT_IMAGES}.map(i => i.src)")
    t0 = time.perf_counter()
    page.locator(INSTRUCTION).fill(text)
    page.wait_for_function(DONE, arg=[seq, before], polling="raf", timeout=60_000)
    t1 = time.perf_counter()
    res, pushed = app.states[cid].result, app.panels[cid].pushed_at
    assert res is not None and res.seq == seq and res.request.texts["edited"] == text, (seq, text)
    created = res.request.created
    return {"round_trip": (t1 - t0) * 1e3, "server_compute": res.compute_ms, "input_to_request": (created - t0) * 1e3,
            "request_to_push": (pushed - created) * 1e3, "push_to_shown": (t1 - pushed) * 1e3}  # fmt: skip


def screenshot(page: Any, app: PanelApp, cid: int, path: Path) -> None:
    """The panel after one realistic edit, with viser's software-WebGL notice dismissed."""
    _edit(page, app, cid, "move the gripper to the left")
    for close in page.locator("button.mantine-Notification-closeButton").all():
        close.click()
    page.wait_for_timeout(1500)
    path.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(path))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/simvrs-small"))
    ap.add_argument("--checkpoint", type=Path, default=Path("runs/tiny/checkpoint"))
    ap.add_argument("--edits", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/panel.json"))
    ap.add_argument("--screenshot", type=Path, default=None, help="also save a screenshot (PNG) here")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    session = InferenceSession(load_checkpoint(args.checkpoint).model)
    app = PanelApp(session, open_dataset(args.data), port=_free_port(), open_sink=lambda: None)  # type: ignore[arg-type, return-value]
    load0 = os.getloadavg()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium, args=ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(app.url)
            page.locator(INSTRUCTION).wait_for(timeout=60_000)
            page.get_by_text("Rollout #1 ·").first.wait_for(timeout=120_000)
            (cid,) = app.panels
            texts = [f"{VERBS[i % len(VERBS)]} the gripper {WHERE[(i // len(VERBS)) % len(WHERE)]} ({i})"
                     for i in range(args.warmup + args.edits)]  # fmt: skip
            for t in texts[: args.warmup]:
                _edit(page, app, cid, t)
            runs = [_edit(page, app, cid, t) for t in texts[args.warmup :]]
            if args.screenshot is not None:
                screenshot(page, app, cid, args.screenshot)
            browser.close()
    finally:
        app.close()
    out = {
        "machine": {"cpu": platform.machine(), "cpu_count": os.cpu_count(), "torch": torch.__version__,
                    "torch_threads_in_panel": 1, "loadavg_start": load0, "loadavg_end": os.getloadavg()},
        "setup": {"data": str(args.data), "checkpoint": str(args.checkpoint), "edits": args.edits,
                  "browser": "headless Chromium (Playwright)", "edit": "fill() of a new text in the Instruction box"},
        **{k: _percentiles([r[k] for r in runs]) for k in runs[0]},
        "target_p50_round_trip_ms": TARGET_P50_MS,
    }  # fmt: skip
    out["meets_target"] = out["round_trip"]["p50_ms"] <= TARGET_P50_MS
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    for k in runs[0]:
        print(f"{k:18s} p50 {out[k]['p50_ms']:7.1f} ms  p95 {out[k]['p95_ms']:7.1f} ms")
    print(f"target p50 round trip <= {TARGET_P50_MS:.0f} ms: {'met' if out['meets_target'] else 'NOT met'}")


if __name__ == "__main__":
    main()
