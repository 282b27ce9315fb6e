"""End-to-end: the panel served in-process on 127.0.0.1, driven in headless Chromium with Playwright."""

from __future__ import annotations

import os
import re
import shutil
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from acrossvam_core.data import open_dataset
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.world_model import load_checkpoint
from acrossvam_viz.display_text import display_text
from acrossvam_viz.panel import PanelApp

sync_api = pytest.importorskip("playwright.sync_api")
CHROMIUM = os.environ.get("ACROSSVAM_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
INSTRUCTION = 'xpath=//label[normalize-space()="Instruction"]/following::input[1]'
# A view row's image, found by its label (the label, then the image, in one Mantine block).
ROW_IMAGE = (
    "(label) => Array.from(document.querySelectorAll('img[src^=\"blob:\"]'))"
    ".find(i => (i.parentElement?.parentElement?.innerText || '').trim().startsWith(label))"
)
# Sources of the edited text's prediction and blend-mask images.
PRED_IMAGES = (
    f"(() => {{ const row = {ROW_IMAGE}; return [row('Edited text').src, row('Blend mask').src]; }})()"
)
# viser's client sends every control's updates through one sender throttled to 50 ms that keeps only
# the latest message: an edit made within 50 ms of the previous message and followed by a click before
# the window ends is lost (the click replaces it). A person cannot type and click that fast; a test
# can, so each test action starts after the window.
THROTTLE_S = 0.1
pytestmark = pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason=f"no Chromium at {CHROMIUM}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def app(
    simvrs_small: Path, tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[PanelApp]:
    session = InferenceSession(load_checkpoint(tiny_checkpoint).model)
    app = PanelApp(session, open_dataset(simvrs_small), port=_free_port(),
                   record_dir=tmp_path_factory.mktemp("panel-records"))  # fmt: skip
    yield app
    app.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def _open(browser: Any, app: PanelApp) -> tuple[Any, int]:
    """A new page on the panel, waited until its first rollout shows; returns it and its client id."""
    known = set(app.panels)
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    try:
        page.goto(app.url, wait_until="domcontentloaded", timeout=120_000)
        page.locator(INSTRUCTION).wait_for(timeout=120_000)
        page.get_by_text(re.compile(r"Rollout #1 ·")).first.wait_for(timeout=120_000)
    except Exception:
        page.close()
        raise
    (cid,) = set(app.panels) - known
    return page, cid


@pytest.fixture(scope="module")
def client(browser: Any, app: PanelApp) -> Iterator[tuple[Any, int]]:
    """One browser client shared by the tests (a page load costs seconds on a busy CPU)."""
    page, cid = _open(browser, app)
    yield page, cid
    page.close()


def _roll(page: Any, app: PanelApp, cid: int, text: str) -> None:
    """Type ``text`` into the Instruction box, click Roll out, wait for the edited views to change."""
    before, seq0 = page.evaluate(PRED_IMAGES), app.states[cid].seq
    prev = app.states[cid].result
    time.sleep(THROTTLE_S)
    page.locator(INSTRUCTION).fill(text)  # the live edit: one request
    page.get_by_role("button", name="Roll out").click()  # and one more
    deadline = time.monotonic() + 120  # a busy CPU renders the page's events late

    def latest_shown() -> bool:  # the newest request's result, not only its number (set before submit)
        st = app.states[cid]
        return st.seq >= seq0 + 2 and st.result is not None and st.result.seq == st.seq

    while not latest_shown() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert app.states[cid].seq == seq0 + 2, (seq0, {c: st.seq for c, st in app.states.items()}, text)
    assert app.worker.wait_idle(120)
    seq = app.states[cid].result.seq  # type: ignore[union-attr]
    assert seq == seq0 + 2
    page.get_by_text(re.compile(rf"Rollout #{seq} ·")).first.wait_for(timeout=60_000)
    new = app.states[cid].result
    assert new is not None
    # The edited views must be re-sent whenever the server's edited rollout moved by more than a pixel
    # (viser sends nothing for an image whose pixels did not change, e.g. a text the model ignores).
    moved = prev is None or bool(
        np.abs(new.predictions["edited"].geometry - prev.predictions["edited"].geometry)[:, :, :2].max()
        > 1 / 128
    )
    if moved:
        page.wait_for_function(f"(b) => {{ const a = {PRED_IMAGES}; return a.length === b.length && "
                               "a.some((s, i) => s !== b[i]) }", arg=before, timeout=60_000)  # fmt: skip


def test_type_roll_out_and_check_server_state(client: tuple[Any, int], app: PanelApp) -> None:
    page, cid = client
    table = page.locator("table").first.inner_text()
    assert page.get_by_text("Correct–shuffled gap").first.is_visible()
    _roll(page, app, cid, "push the gripper to the left")
    st = app.states[cid]
    assert st.instruction == "push the gripper to the left" and st.result is not None
    assert st.result.request.texts["edited"] == "push the gripper to the left"
    assert st.result.request.texts["correct"] == st.clip.instruction  # type: ignore[union-attr]
    after = page.locator("table").first.inner_text()
    assert after != table and "push the gripper to the left" in after  # the edited text's numbers changed
    page.get_by_role("button", name="Next").click()
    page.get_by_text(st.clip_ids[1]).first.wait_for(timeout=60_000)
    assert app.worker.wait_idle(120) and app.states[cid].clip_id == st.clip_ids[1]


@pytest.mark.parametrize("text", ["", "   ", "x" * 10_000, "把夹爪向左移动", "move 🤖 left 👈"])
def test_bad_input_gives_a_message_or_a_rollout(client: tuple[Any, int], app: PanelApp, text: str) -> None:
    page, cid = client
    if text.strip():
        _roll(page, app, cid, text)
        res = app.states[cid].result
        assert res is not None and res.request.texts["edited"] == text[:1000]
        if len(text) > 1000:
            page.get_by_text("cut to its first").first.wait_for(timeout=60_000)
    else:
        time.sleep(THROTTLE_S)
        page.locator(INSTRUCTION).fill(text)
        page.get_by_role("button", name="Roll out").click()
        page.get_by_text("empty or whitespace-only").first.wait_for(timeout=60_000)
        assert app.worker.wait_idle(120) and app.states[cid].result is not None  # the last rollout stays
        _roll(page, app, cid, f"open the fingers ({len(text)})")  # still alive (a new text: new images)


def test_two_clients_keep_their_own_state(client: tuple[Any, int], browser: Any, app: PanelApp) -> None:
    (a, ca), (b, cb) = client, _open(browser, app)
    try:
        _roll(a, app, ca, "lift the arm")
        _roll(b, app, cb, "lower the arm")
        assert app.states[ca].instruction == "lift the arm" and app.states[cb].instruction == "lower the arm"
        assert a.locator(INSTRUCTION).input_value() == "lift the arm"
        assert b.locator(INSTRUCTION).input_value() == "lower the arm"
        assert app.states[ca].result.request.texts["edited"] == "lift the arm"  # type: ignore[union-attr]
        a.locator('xpath=//label[normalize-space()="Record"]/following::input[1]').check()
        _roll(a, app, ca, "lift the arm higher")
        assert app.recorder.records >= 1 and app.recorder.events >= 2
    finally:
        b.close()


# A manifest carrying script in every free-text field (clip ids cannot hold "/", so theirs has none).
HOSTILE_ROBOT = "<iframe srcdoc=\"<script>parent.document.title='pwned-robot'</script>\">"
HOSTILE_GROUP = "g` <img src=x onerror=\"document.title='pwned-group'\"> `"
HOSTILE_ID = "<img src=x onerror=document.title='pwned-id'>"
HOSTILE_TEXTS = (
    "<img src=x onerror=\"document.title='pwned-text'\"> push \u202etfel the arm",
    "<script>document.title='pwned-sibling'</script> lift the arm",
)


@pytest.fixture(scope="module")
def hostile_dataset(simvrs_small: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One counterfactual group of ``simvrs_small`` with hostile robot, group, clip id and texts."""
    import json

    lines = [json.loads(x) for x in (simvrs_small / "manifest.jsonl").read_text().splitlines() if x]
    group = next(r["group"] for r in lines if r["protocol"] == "counterfactual" and r["split"] == "test")
    recs = [r for r in lines if r["group"] == group][: len(HOSTILE_TEXTS)]
    out = tmp_path_factory.mktemp("hostile") / "ds"
    (out / "clips").mkdir(parents=True)
    shutil.copy(simvrs_small / "dataset.json", out / "dataset.json")
    for i, (rec, text) in enumerate(zip(recs, HOSTILE_TEXTS, strict=True)):
        old = rec["clip_id"]
        rec.update(group=HOSTILE_GROUP, instruction=text, clip_id=HOSTILE_ID if i == 0 else old)
        if i == 0:
            rec["robot"] = HOSTILE_ROBOT
        shutil.copytree(
            simvrs_small / "clips" / old, out / "clips" / rec["clip_id"]
        )  # a copy: links out of a dataset are refused
    (out / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return out


def test_manifest_script_does_not_run_and_shows_literally(
    browser: Any, hostile_dataset: Path, tiny_checkpoint: Path, tmp_path: Path
) -> None:
    session = InferenceSession(load_checkpoint(tiny_checkpoint).model)
    app = PanelApp(session, open_dataset(hostile_dataset), port=_free_port(), record_dir=tmp_path)
    try:
        page, _ = _open(browser, app)
        page.get_by_text("Correct–shuffled gap").first.wait_for(timeout=60_000)
        time.sleep(1.0)  # an injected onerror or srcdoc script would have run by now
        assert "pwned" not in page.title()
        assert page.evaluate("document.querySelectorAll('iframe, img[src=\"x\"]').length") == 0
        body = page.locator("body").inner_text()
        for shown in (HOSTILE_ROBOT, "<img src=x onerror=\"document.title='pwned-group'\">", HOSTILE_ID):
            assert shown in body, shown  # the text itself, shown as text
        assert page.locator(INSTRUCTION).input_value() == display_text(HOSTILE_TEXTS[0])
        assert "\u202e" not in body and "push \\u202etfel" in display_text(HOSTILE_TEXTS[0])
        page.close()
    finally:
        app.close()


# What-if particles ------------------------------------------------------------------------------
COMMITTED = Path(__file__).resolve().parents[1] / "checkpoints" / "simvrs-default"
OFFSET_PX = (12.0, -6.0)  # the drag: the gripper's last future position, in pixels of the 128² frame
FETCH_PNG = f"""async (label) => {{ const row = {ROW_IMAGE}; const r = await fetch(row(label).src);
  const b = new Uint8Array(await r.arrayBuffer()); let s = ''; for (const x of b) s += String.fromCharCode(x);
  return btoa(s); }}"""


def _input(label: str) -> str:
    return f'xpath=//label[normalize-space()="{label}"]/following::input[1]'


def _pick(page: Any, label: str, option: str) -> None:
    """Choose ``option`` in the dropdown labelled ``label``, as a user does (open it, click the option)."""
    page.locator(_input(label)).click()
    page.get_by_role("option", name=option, exact=True).click()


def _wait(condition: Any, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def committed_app(simvrs_small: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[PanelApp]:
    """The panel on the committed checkpoint (whose decoder follows a ur5e gripper's particle)."""
    session = InferenceSession(load_checkpoint(COMMITTED).model)
    app = PanelApp(session, open_dataset(simvrs_small), port=_free_port(),
                   record_dir=tmp_path_factory.mktemp("panel-whatif"))  # fmt: skip
    yield app
    app.close()


def test_dragging_the_gripper_moves_the_decoded_gripper(browser: Any, committed_app: PanelApp) -> None:
    """Acceptance: through the browser, move the gripper particle's last future position by a known
    offset (the per-particle x/y inputs, what the 3D handle's drag also sets); the decoder renders the
    moved particles, and the decoded gripper in that frame (where the pixels of its box went) moves by
    that offset within 3 px; the page shows exactly that frame."""
    import base64

    import cv2

    from acrossvam_viz.panel import _views as views
    from acrossvam_viz.panel._whatif import decoded_shift

    app = committed_app
    page, cid = _open(browser, app)
    try:
        assert page.locator(".mantine-Notification-root").count() == 0  # the software-WebGL notice closed
        _pick(page, "Robot", "ur5e")
        st = app.states[cid]
        _wait(lambda: st.clip is not None and st.clip.robot == "ur5e" and st.result is not None
              and st.result.request.clip_id == st.clip_id)  # fmt: skip
        assert page.locator(_input("Particle")).input_value() == "gripper"
        assert page.locator(_input("Future frame t")).input_value() == "9"
        for label, value in zip(("Move x (px)", "Move y (px)"), OFFSET_PX, strict=True):
            page.locator(_input(label)).fill(f"{value:g}")
            page.locator(_input(label)).press("Tab")
        want = ((2, 4, OFFSET_PX[0] / 128, OFFSET_PX[1] / 128),)
        _wait(lambda: st.result is not None and st.result.request.moves == want and app.worker.wait_idle(1))
        page.get_by_text(re.compile(rf"Rollout #{st.result.seq} ·")).first.wait_for(timeout=60_000)  # type: ignore[union-attr]
        res = st.result
        assert res is not None
        edited, what_if = res.predictions["edited"], res.predictions["what_if"]
        moved = what_if.geometry[8, 2, :2] - edited.geometry[8, 2, :2]
        np.testing.assert_allclose(moved * 128, OFFSET_PX, atol=1e-4)  # the particles the decoder got
        box = edited.geometry[8, 2]
        shift = decoded_shift(edited.delivered[4], what_if.delivered[4], box, search_px=24)
        assert np.hypot(shift[0] - OFFSET_PX[0], shift[1] - OFFSET_PX[1]) <= 3.0, shift
        assert res.what_if is not None and res.what_if.follow[0].decoded == shift  # what the panel reports
        png = base64.b64decode(page.evaluate(FETCH_PNG, "What-if particles"))
        shown = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(
            shown, views.prediction_strips({"what_if": what_if}, res.gt_geometry)["what_if"]
        )
        page.get_by_text("did not follow").or_(page.get_by_text("followed")).first.wait_for(timeout=60_000)
    finally:
        page.close()
