"""Panel latency: an instruction edit until every view that depends on it is shown in the browser.

Serves the panel in-process on 127.0.0.1, opens it in headless Chromium (Playwright) and makes
``--edits`` edits, each a new text put into the Instruction box the way typing does (the live
update rolls it out). Per edit it records the server-side compute (encode cache hit, text embedding,
prediction, scores, view composition; timed in the worker) and the browser round trip, timed inside
the page: from the input event until the status names the new rollout, the edited text's prediction
and blend-mask images have new decoded sources, and two frames have been painted (the plots and,
when they came in the same batch, the 3D trajectories). The correct and shuffled rows do not depend
on an edit (cached). The round trip is also split into its legs (input → server request, request →
views queued, queued → shown). Writes ``benchmarks/results/panel.json``; the target is a p50 round
trip ≤ 100 ms on this machine. ``--what-if-edits`` particle moves (the gripper's last future position,
through the "Move x (px)" input) are timed the same way, up to the what-if row's new strip; and the
server path of an edit is broken down without a browser (text embedding, rollout, decode of 5
frames, scores, strips, PNG encoding, bytes on the wire: ``server_breakdown``).

With the panel's defaults, typing redraws the 2-D views and the 3D scene catches up after a typing
pause (``PAUSE_3D_S``): the pass also measures that catch-up, from the pause's end to the scene
painted. ``--also-3d-every-keystroke`` adds a pass with "3D follows typing" on, where every edit also
redraws the 3D scene in the same frame: on this machine the headless browser renders WebGL in
software on the same two cores as the server, ~40 ms a frame, and viser renders continuously for
250 ms after each scene change. ``--also-idle-server`` adds a pass whose edits alternate between
two cached texts: the browser's share of the round trip with ~no server work.

    .venv/bin/python benchmarks/bench_panel.py [--edits 50] [--screenshot docs/images/panel.png]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import socket
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from _machine import speed_reference  # benchmarks/ is on sys.path when run as a script

from acrossvam_core.data import open_dataset
from acrossvam_core.inference import InferenceSession, decode_dtype
from acrossvam_core.model.world_model import load_checkpoint
from acrossvam_core.runtime import native_bf16
from acrossvam_viz.panel import PanelApp
from acrossvam_viz.panel._app import PAUSE_3D_S
from acrossvam_viz.panel._state import PanelState

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
INSTRUCTION = 'xpath=//label[normalize-space()="Instruction"]/following::input[1]'
# One edit, measured inside the page: set an input's value as typing does (React's input event), then
# resolve once the status names the new rollout, the image of the row labelled ``row`` (the edited
# text's prediction strip; the what-if row for a particle move) has a new, decoded source, and two
# animation frames have passed (so the numbers, the blend-mask strip and the 3D scene, same message
# batch, are painted). The blend-mask strip is not awaited on its own: viser re-sends an image only
# when its bytes change, and a saturated mask (all 1, as in the committed checkpoint) gives the same
# strip for every text. The plots sit in their own tab, which the browser draws only when shown.
EDIT_JS = """async ([xpath, text, seq, row]) => {
  const input = document.evaluate(xpath, document, null, XPathResult.FIRST_ORDERED_NODE_TYPE, null)
    .singleNodeValue;
  const imgs = () => [Array.from(document.querySelectorAll('img[src^="blob:"]'))
    .find(i => (i.parentElement?.parentElement?.innerText || '').trim().startsWith(row))];
  const before = imgs().map(i => i?.src);  // a row not shown yet has no image
  const status = () => Array.from(document.querySelectorAll('p'))
    .some(p => p.textContent.startsWith(`Rollout #${seq} ·`));
  const done = () => status() && imgs().every((im, i) => im && im.src !== before[i]);
  const t0 = performance.timeOrigin + performance.now();
  await new Promise(resolve => {
    const obs = new MutationObserver(() => { if (done()) { obs.disconnect(); resolve(); } });
    obs.observe(document.body, {subtree: true, childList: true, attributes: true, characterData: true});
    Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set.call(input, text);
    input.dispatchEvent(new Event('input', {bubbles: true}));
  });
  await Promise.all(imgs().map(i => i.decode()));
  await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));  // painted, 3D scene too
  return [t0, performance.timeOrigin + performance.now()];
}"""
VERBS = ("move", "push", "slide", "lift", "lower", "shift", "reach", "nudge")
WHERE = ("left", "right", "up", "down", "forward", "backward", "toward the cube", "away from the robot")
TARGET_P50_MS = 100.0
MOVE_X = 'xpath=//label[normalize-space()="Move x (px)"]/following::input[1]'
TIMINGS = ("round_trip", "server_compute", "input_to_request", "request_to_push", "push_to_shown")
PAINTED_JS = """() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(
  () => r(performance.timeOrigin + performance.now()))))"""


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.partition(":")[2].strip() for ln in f if ln.startswith("model name")), "unknown")
    except OSError:
        return "unknown"


def _percentiles(samples: list[float]) -> dict[str, float]:
    s = sorted(samples)
    pick = lambda q: s[min(len(s) - 1, round(q * (len(s) - 1)))]  # noqa: E731
    return {"p50_ms": pick(0.5), "p95_ms": pick(0.95), "mean_ms": statistics.fmean(s), "runs": len(s)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _edit(page: Any, app: PanelApp, cid: int, text: str) -> dict[str, float]:
    """One edit → ms of: the browser round trip, the server compute, and the round trip's legs (input
    event to the server's request, request to views queued for the browser, queued to shown)."""
    seq = app.states[cid].seq + 1
    t0, t1 = page.evaluate(EDIT_JS, [INSTRUCTION.removeprefix("xpath="), text, seq, "Edited text"])
    res, pushed = app.states[cid].result, app.panels[cid].pushed_at
    assert res is not None and res.seq == seq and res.request.texts["edited"] == text, (seq, text)
    epoch = time.time() - time.perf_counter()  # perf_counter → epoch seconds (the page's clock)
    created, pushed = (res.request.created + epoch) * 1e3, (pushed + epoch) * 1e3
    return {"round_trip": t1 - t0, "server_compute": res.compute_ms, "input_to_request": created - t0,
            "request_to_push": pushed - created, "push_to_shown": t1 - pushed}  # fmt: skip


def _move(page: Any, app: PanelApp, cid: int, dx_px: float) -> dict[str, float]:
    """One what-if move of the gripper's last future position to ``dx_px`` → ms as :func:`_edit`."""
    seq = app.states[cid].seq + 1
    t0, t1 = page.evaluate(EDIT_JS, [MOVE_X.removeprefix("xpath="), f"{dx_px:g}", seq, "What-if particles"])
    res, pushed = app.states[cid].result, app.panels[cid].pushed_at
    assert res is not None and res.seq == seq and res.request.moves[0][2] == dx_px / 128, (seq, dx_px)
    epoch = time.time() - time.perf_counter()
    created, pushed = (res.request.created + epoch) * 1e3, (pushed + epoch) * 1e3
    return {"round_trip": t1 - t0, "server_compute": res.compute_ms, "request_to_push": pushed - created,
            "push_to_shown": t1 - pushed}  # fmt: skip


def server_breakdown(app: PanelApp, edits: int = 12) -> dict[str, Any]:
    """The server path of a typed edit, stage by stage with no browser, p50 ms of ``edits`` new texts
    (one intra-op thread and the panel's decode workers): the text embedding, the 5-step rollout, the
    decode of 5 frames, everything else of ``compute_result`` (cache, scores), the edited and mask
    strips, their encoding (PNG / JPEG, viser's encoder) and the bytes of one edit's messages."""
    from viser._image_encoding import cv2_imencode_with_fallback as encode

    from acrossvam_viz.panel import _views as views
    from acrossvam_viz.panel._state import PredictionCache, compute_result

    session, st = app.session, PanelState(app.catalog)
    session.encode(st.clip, "auto")  # type: ignore[arg-type]
    names = ("embed", "rollout", "decode_5_frames", "compute_result", "strips", "png_edited", "jpeg_mask")
    cache, stages = PredictionCache(), {k: list[float]() for k in names}
    sizes: dict[str, int] = {}
    for i in range(edits + 2):
        text = f"nudge the gripper, breakdown {i}"
        t = [time.perf_counter()]
        session.embed([text])
        t.append(time.perf_counter())
        parts = session.rollout([text + " "])  # another new text: its embedding is not cached yet
        t.append(time.perf_counter())
        session.decode([text], parts)
        t.append(time.perf_counter())
        st.set_instruction(text + " (panel)")
        res = compute_result(session, app.catalog, st.request(), cache)  # type: ignore[arg-type]
        t.append(time.perf_counter())
        strips = views.prediction_strips({"edited": res.predictions["edited"]}, res.gt_geometry)
        t.append(time.perf_counter())
        png = encode("png", strips["edited"], None, "rgb")
        t.append(time.perf_counter())
        jpeg = encode("jpeg", strips["mask"], None, "rgb")
        t.append(time.perf_counter())
        for k, a, b in zip(stages, t[:-1], t[1:], strict=True):
            stages[k].append((b - a) * 1e3)
        html = views.metrics_html(res.request.texts, res.errors, res.gap_percent)
        sizes = {
            "png_edited_strip": len(png),
            "jpeg_mask_strip": len(jpeg),
            "metrics_html": len(html.encode()),
        }
    return {k: statistics.median(v[2:]) for k, v in stages.items()} | {"bytes": sizes}


def _catch_up(page: Any, app: PanelApp, cid: int, text: str) -> float:
    """One edit, then the pause: ms from the pause's end (last views queued + ``PAUSE_3D_S``) until
    the 3D scene holds the edit's trajectories and two frames have been painted."""
    _edit(page, app, cid, text)
    panel = app.panels[cid]
    deadline = time.monotonic() + 10
    while panel.scene_at <= panel.pushed_at:
        assert time.monotonic() < deadline, "the 3D scene did not catch up"
        time.sleep(0.002)
    painted = page.evaluate(PAINTED_JS)
    epoch = time.time() - time.perf_counter()
    return float(painted - (panel.pushed_at + PAUSE_3D_S + epoch) * 1e3)


def screenshot(page: Any, app: PanelApp, cid: int, path: Path) -> None:
    """The panel after a what-if edit: the gripper's last future position moved (+12, −6) px on top of
    a realistic text edit, the left panel scrolled to the what-if numbers, the right one to its row."""
    panel = app.panels[cid]
    panel.robot.value = "ur5e"  # a clip whose decoder follows the gripper's particle
    deadline = time.monotonic() + 60
    while not app.worker.wait_idle(1) or app.states[cid].result is None:
        assert time.monotonic() < deadline
    _edit(page, app, cid, "move the gripper to the left")
    _move(page, app, cid, 12.0)
    page.locator('xpath=//label[normalize-space()="Move y (px)"]/following::input[1]').fill("-6")
    deadline = time.monotonic() + 60
    while (
        (res := app.states[cid].result) is None
        or res.request.moves[0][3] != -6 / 128
        or not app.worker.wait_idle(1)
    ):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    page.set_viewport_size({"width": 1600, "height": 1200})
    page.get_by_text("What-if particles", exact=True).first.scroll_into_view_if_needed()
    page.get_by_text(re.compile("^What-if particles: the edited")).first.scroll_into_view_if_needed()
    page.wait_for_timeout(2500)  # the 3D catch-up and a few painted frames
    path.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(path))


def _alone(app: PanelApp, edits: int = 12) -> dict[str, float]:
    """The server compute of ``edits`` new texts through the worker, no browser: this machine's
    speed at the time of the run (it drifted by ~25 % within one session here), for reading the rest."""
    st = PanelState(app.catalog)
    ms = []
    for i in range(edits + 2):
        st.set_instruction(f"lift the arm, reference edit {i}")
        req = st.request()
        assert req is not None
        ms.append(app.worker.submit("reference", lambda r=req: app.compute(r)).result().compute_ms)
    return _percentiles(ms[2:])


def measure(
    args: argparse.Namespace, *, follow_typing: bool = False, cached: bool = False,
    screenshot_to: Path | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One panel, one page, ``--warmup`` + ``--edits`` edits → percentiles per timing; with the
    default 3D setting also the 3D scene's catch-up after a typing pause; ``cached`` alternates two
    texts, so every edit after the first two is a prediction-cache hit."""
    from playwright.sync_api import sync_playwright

    session = InferenceSession(load_checkpoint(args.checkpoint).model)
    app = PanelApp(
        session, open_dataset(args.data), port=_free_port(), open_sink=lambda: None, threads=args.threads,
        decode_workers=args.decode_workers, decode=args.decode,
    )  # type: ignore[arg-type, return-value]  # fmt: skip
    load0 = os.getloadavg()
    default_pass = not (follow_typing or cached)
    try:
        alone = _alone(app)
        breakdown = server_breakdown(app) if default_pass else None
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium, args=ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(app.url)
            page.locator(INSTRUCTION).wait_for(timeout=60_000)
            page.get_by_text("Rollout #1 ·").first.wait_for(timeout=120_000)
            (cid,) = app.panels
            app.panels[cid].live3d.value = follow_typing  # the "3D follows typing" toggle
            texts = [f"{VERBS[i % len(VERBS)]} the gripper {WHERE[(i // len(VERBS)) % len(WHERE)]} ({i})"
                     for i in range(args.warmup + args.edits)]  # fmt: skip
            if cached:
                texts = [texts[i % 2] for i in range(len(texts))]
            for t in texts[: args.warmup]:
                _edit(page, app, cid, t)
            runs = [_edit(page, app, cid, t) for t in texts[args.warmup :]]
            catch_up = [] if follow_typing or cached else [
                _catch_up(page, app, cid, f"reach toward the cube, pause {i}") for i in range(args.pauses)
            ]  # fmt: skip
            # What-if moves of the gripper's last future position in the input's 0.5 px steps.
            moves = [_move(page, app, cid, 4.0 + (i % 16) * 0.5)
                     for i in range(args.what_if_edits if default_pass else 0)]  # fmt: skip
            if screenshot_to is not None:
                screenshot(page, app, cid, screenshot_to)
            browser.close()
    finally:
        app.close()
    out: dict[str, Any] = {"loadavg_start": load0, "loadavg_end": os.getloadavg(),
                           "server_compute_without_browser": alone}  # fmt: skip
    out |= {k: _percentiles([r[k] for r in runs]) for k in runs[0]}
    if breakdown is not None:
        out["server_breakdown_p50_ms"] = breakdown
    if moves:
        out["what_if_move"] = {k: _percentiles([r[k] for r in moves[2:]]) for k in moves[0]}
    if catch_up:
        out["scene_catch_up_after_pause"] = {"pause_s": PAUSE_3D_S, **_percentiles(catch_up)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/simvrs-default"))
    ap.add_argument("--checkpoint", type=Path, default=Path("checkpoints/simvrs-default"))
    ap.add_argument("--edits", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/panel.json"))
    ap.add_argument("--screenshot", type=Path, default=None, help="also save a screenshot (PNG) here")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads in the panel (default 1)")
    ap.add_argument("--decode-workers", type=int, default=2, help="the panel's decode threads (default 2)")
    ap.add_argument("--decode", default="auto", choices=("auto", "bf16", "fp32"), help="decode precision")
    ap.add_argument("--pauses", type=int, default=8, help="typing pauses for the 3D catch-up timing")
    ap.add_argument("--what-if-edits", type=int, default=22, help="what-if particle moves to time")
    ap.add_argument(
        "--also-3d-every-keystroke", action="store_true", help='a pass with "3D follows typing" on'
    )
    ap.add_argument("--also-idle-server", action="store_true",
                    help="a pass of cached edits: the browser's share")  # fmt: skip
    args = ap.parse_args()
    before = speed_reference()
    full = measure(args, screenshot_to=args.screenshot)
    out: dict[str, Any] = {
        "machine": {"cpu": platform.machine(), "cpu_model": _cpu_model(), "native_bf16": native_bf16(),
                    "cpu_count": os.cpu_count(), "torch": torch.__version__,
                    "torch_threads_in_panel": args.threads, "decode_workers": args.decode_workers,
                    "decode": f"{args.decode} → {str(decode_dtype(args.decode)).removeprefix('torch.')}"},
        "setup": {"data": str(args.data), "checkpoint": str(args.checkpoint), "edits": args.edits,
                  "browser": "headless Chromium (Playwright), software WebGL, same 2 cores as the server",
                  "edit": "new text in the Instruction box"},
        **full,
        "machine_reference": {"before": before, "after": speed_reference()},
        "target_p50_round_trip_ms": TARGET_P50_MS,
        "meets_target": full["round_trip"]["p50_ms"] <= TARGET_P50_MS,
    }  # fmt: skip
    if args.also_3d_every_keystroke:
        out["3d_follows_typing"] = measure(args, follow_typing=True)
    if args.also_idle_server:
        out["cached_edits"] = measure(args, cached=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    passes = [
        ("default", full),
        ("3D typing", out.get("3d_follows_typing")),
        ("cached", out.get("cached_edits")),
    ]
    for name, res in passes:
        for k in (*TIMINGS, "scene_catch_up_after_pause", "server_compute_without_browser") if res else ():
            if k in res:
                print(f"{name:10s} {k:27s} p50 {res[k]['p50_ms']:7.1f} ms  p95 {res[k]['p95_ms']:7.1f} ms")
    for k, v in full.get("what_if_move", {}).items():
        print(f"what-if    {k:27s} p50 {v['p50_ms']:7.1f} ms  p95 {v['p95_ms']:7.1f} ms")
    for k, v in full.get("server_breakdown_p50_ms", {}).items():
        print(f"server     {k:27s} {v}" if k == "bytes" else f"server     {k:27s} p50 {v:7.1f} ms")
    print(f"target p50 round trip <= {TARGET_P50_MS:.0f} ms: {'met' if out['meets_target'] else 'NOT met'}")


if __name__ == "__main__":
    main()
