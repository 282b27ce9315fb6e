"""The panel against hostile input and other clients: escaped and bidi-neutralised dataset text,
the WebSocket origin and token guard, a taken port, bounded caches and the recorder's timed flush."""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import viser
import websockets
from mcap.exceptions import EndOfFile
from mcap.records import Message
from mcap.stream_reader import StreamReader
from websockets.exceptions import InvalidStatus
from websockets.http11 import Request

from acrossvam_core import inference
from acrossvam_core.data.dataset import Dataset
from acrossvam_core.errors import UsageError
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.text import RandomLabelTower, TextEmbeddingCache
from acrossvam_viz.display_text import display_options, display_text, html_text
from acrossvam_viz.panel import (
    ClipCatalog,
    PanelApp,
    PanelRecorder,
    PanelState,
    PredictionCache,
    compute_result,
    open_mcap_sink,
)
from acrossvam_viz.panel import _views as views
from acrossvam_viz.panel._guard import ConnectionGuard

PROTOCOL = websockets.Subprotocol(f"viser-v{viser.__version__}")


pytestmark = pytest.mark.usefixtures("one_thread")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# Display text ----------------------------------------------------------------------------------
@pytest.mark.parametrize("ch", ["\u202a", "\u202b", "\u202c", "\u202d", "\u202e", "\u2066", "\u2067",
                                "\u2068", "\u2069", "\u200e", "\u200f", "\u061c"])  # fmt: skip
def test_every_bidi_control_is_shown_as_its_escape(ch: str) -> None:
    shown = display_text(f"push {ch}tfel")
    assert shown == f"push \\u{ord(ch):04x}tfel" and ch not in shown
    assert ch not in html_text(f"a{ch}b") and ch not in views.paragraph(f"a{ch}b")


def test_display_text_leaves_other_text_alone_and_html_text_escapes() -> None:
    for text in ("把夹爪向左移动", "move 🤖 left 👈", "مرحبا", "plain"):  # right-to-left script is no control
        assert display_text(text) == text
    assert html_text('<img src=x onerror="y">&`x`') == "&lt;img src=x onerror=&quot;y&quot;&gt;&amp;`x`"


def test_display_options_keep_look_alike_texts_apart() -> None:
    labels = display_options(["a\u202eb", "a\\u202eb", "c", "a\u202eb"])
    assert list(labels) == ["a\\u202eb", "a\\u202eb (2)", "c", "a\\u202eb (3)"]
    assert list(labels.values()) == [0, 1, 2, 3]


def test_clip_line_and_metrics_escape_every_manifest_field(dataset: Dataset) -> None:
    import dataclasses

    from acrossvam_core.data.dataset import Clip

    clip = dataset[0]
    bad = Clip(dataclasses.replace(clip.record, clip_id="<img src=x onerror=alert(1)>",
                                   robot='<iframe srcdoc="<script>parent.x=1</script>">',
                                   group="`</code><script>alert(2)</script>\u202e"), clip.folder)  # fmt: skip
    line = views.clip_info_html(bad, "masks")
    assert "<img" not in line and "<iframe" not in line and "<script" not in line and "\u202e" not in line
    assert "&lt;iframe srcdoc=&quot;&lt;script&gt;" in line and "\\u202e" in line
    table = views.metrics_html({"correct": "<b>x</b>\u202e", "edited": "e"}, {"correct": np.ones(5)},
                               None, sibling="<i>s</i>")  # fmt: skip
    assert "<b>x</b>" not in table and "<i>s</i>" not in table and "\u202e" not in table


# WebSocket guard -------------------------------------------------------------------------------
def _request(path: str = "/tok", **headers: str) -> Request:
    return Request(path, websockets.Headers(**headers))


@pytest.mark.parametrize(
    ("host", "path", "headers", "ok"),
    [
        ("127.0.0.1", "/tok", {"Origin": "http://127.0.0.1:8080"}, True),
        ("127.0.0.1", "/tok", {"Origin": "http://localhost:8080"}, True),
        ("127.0.0.1", "/tok", {"Origin": "https://[::1]:8080"}, True),
        ("127.0.0.1", "/tok", {}, True),  # no Origin: not a browser page
        ("127.0.0.1", "/tok", {"Origin": "http://evil.example"}, False),
        ("127.0.0.1", "/tok", {"Origin": "http://127.0.0.1:8081"}, False),
        ("127.0.0.1", "/tok", {"Origin": "null"}, False),
        ("127.0.0.1", "/tok", {"Origin": "file://127.0.0.1:8080"}, False),
        ("127.0.0.1", "/", {"Origin": "http://127.0.0.1:8080"}, False),
        ("127.0.0.1", "/tokx?a", {"Origin": "http://127.0.0.1:8080"}, False),
        ("example.lan", "/tok", {"Origin": "http://example.lan:8080"}, True),
        ("0.0.0.0", "/tok", {"Origin": "http://10.1.2.3:8080", "Host": "10.1.2.3:8080"}, True),
        ("0.0.0.0", "/tok", {"Origin": "http://evil.example:8080", "Host": "10.1.2.3:8080"}, False),
    ],
)
def test_guard_refusals(host: str, path: str, headers: dict[str, str], ok: bool) -> None:
    assert (ConnectionGuard(host, 8080, "tok").refusal(_request(path, **headers)) is None) is ok


async def _first_message(url: str, origin: str | None) -> bytes | str:
    hdrs = {} if origin is None else {"Origin": origin}
    async with websockets.connect(url, subprotocols=[PROTOCOL], additional_headers=hdrs,
                                  open_timeout=30) as ws:  # fmt: skip
        return await asyncio.wait_for(ws.recv(), 30)


def test_websocket_from_a_foreign_origin_is_refused(
    session: InferenceSession, dataset: Dataset, tmp_path: Path
) -> None:
    app = PanelApp(session, dataset, port=_free_port(), record_dir=tmp_path)
    try:
        port, own = app.guard.port, f"http://127.0.0.1:{app.guard.port}"
        assert app.url == f"{own}/?websocket=ws://127.0.0.1:{port}/{app.guard.token}"
        evil = [(app.ws_url, "http://evil.example"), (app.ws_url, f"http://evil.example:{port}")]
        for url, origin in [*evil, (f"ws://127.0.0.1:{port}/", own), (f"ws://127.0.0.1:{port}/x", own)]:
            with pytest.raises(InvalidStatus) as err:
                asyncio.run(_first_message(url, origin))
            assert err.value.response.status_code == 403, (url, origin)
        assert app.panels == {}  # nothing was built (or sent) for the refused ones
        assert asyncio.run(_first_message(app.ws_url, own))  # the panel's own page gets the GUI
        assert asyncio.run(_first_message(app.ws_url, None))  # a non-browser client holding the token
    finally:
        app.close()


# Port ------------------------------------------------------------------------------------------
def test_a_taken_port_is_one_clear_error(
    session: InferenceSession, dataset: Dataset, simvrs_small: Path, tiny_checkpoint: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    from acrossvam_viz.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(UsageError, match=f"127.0.0.1:{port}: the port is already in use"):
            PanelApp(session, dataset, port=port)
        args = [
            "panel",
            "--data",
            str(simvrs_small),
            "--checkpoint",
            str(tiny_checkpoint),
            "--port",
            str(port),
        ]
        assert main(args) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"acrossvam: error: cannot serve the panel on 127.0.0.1:{port}: the port is already in use"
    ]  # one line, before the checkpoint is even loaded


# Caches ----------------------------------------------------------------------------------------
def test_text_cache_bound_holds_and_stays_correct() -> None:
    tower = RandomLabelTower(dim=4)
    cache, ref = TextEmbeddingCache(tower, capacity=3), TextEmbeddingCache(tower)
    texts = [f"text {i}" for i in range(10)]
    np.testing.assert_array_equal(cache.encode(texts), ref.encode(texts))  # a batch over the bound
    assert len(cache) == 3
    cache.encode(["text 7"])  # a hit: now the most recent, so "text 8" goes first
    cache.encode(["new"])
    assert cache.hits == 1 and len(cache) == 3
    before = cache.misses
    cache.encode(["text 7", "text 9", "new"])
    assert cache.misses == before  # all three kept
    with pytest.raises(ValueError):
        TextEmbeddingCache(tower, capacity=0)


def test_panel_edits_keep_session_caches_bounded(
    session: InferenceSession, dataset: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert session.text.capacity == inference.TEXT_CACHE_TEXTS
    monkeypatch.setattr(session.text, "capacity", 4)
    monkeypatch.setattr(inference, "CONTEXT_CACHE_CLIPS", 2)
    catalog, cache = ClipCatalog(dataset), PredictionCache(capacity=3)
    st = PanelState(catalog)
    for i in range(8):  # eight edits over three clips
        if i % 3 == 0:
            st.step(1)
        st.set_instruction(f"move the gripper {i} cm left")
        req = st.request()
        assert req is not None
        compute_result(session, catalog, req, cache)
        assert len(session.text) <= 4 and len(session._contexts) <= 2 and len(cache) <= 3
    assert session.text.misses >= 8


# Recorder --------------------------------------------------------------------------------------
def _messages_on_disk(folder: Path) -> list[bytes]:
    """The messages already in the (still open) MCAP file: chunks read up to where the file ends."""
    (path,) = folder.glob("panel-*.mcap.partial")  # the archive is renamed into place on close
    out: list[bytes] = []
    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=False).records
        while True:
            try:
                rec = next(records)
            except (EndOfFile, StopIteration):
                return out
            if isinstance(rec, Message):
                out.append(rec.data)


def test_every_recorded_event_is_on_disk_within_a_second(tmp_path: Path) -> None:
    recorder = PanelRecorder(lambda: open_mcap_sink(tmp_path))
    try:
        for n in (1, 2):  # the second follows at once: the sink's own flush clock would hold it
            recorder.event("edit", "instruction edit", "clip", instruction=f"edit {n}")
            t0 = time.monotonic()
            while len(_messages_on_disk(tmp_path)) < n:
                assert time.monotonic() - t0 < 1.0, f"event {n} not on disk after 1 s"
                time.sleep(0.05)
        assert b"edit 2" in _messages_on_disk(tmp_path)[-1] and recorder.flushes >= 1
    finally:
        recorder.close()
    assert recorder.closed
