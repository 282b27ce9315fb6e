"""Run names, compared checkpoints, Rerun's standard flags, ground-truth masks and the Foxglove layout.

The model is replaced by synthetic records (as in ``test_log_outputs``), so these runs exercise the
command line, the sinks and the files they write, not inference.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from synthetic_records import synthetic_record

from acrossvam_viz import names as n
from acrossvam_viz.cli import build_parser, main
from acrossvam_viz.commands.rerun_flags import rerun_targets
from acrossvam_viz.sessions import Inputs, SessionError, compared_record, load_spec
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.replay import decode_image, iter_messages, read_records
from acrossvam_viz.sinks.rerun_layout import blueprint
from acrossvam_viz.sinks.rerun_sink import RerunSink, read_rrd, rerun_cli, verify_rrd
from tests.conftest import mcap_counts

LAYOUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"


class FakeRuns:
    """Stands in for the dataset and the checkpoints: two clips, each rolled out by every checkpoint."""

    def __init__(self) -> None:
        self.base = [synthetic_record(i, size=16) for i in range(2)]

    def open_inputs(self, spec: Any, **_: Any) -> Inputs:
        names = [
            spec.run_name or "A",
            *(spec.compare_names or [f"run{i + 2}" for i in range(len(spec.compare))]),
        ]
        runs = [{"run_name": nm, "checkpoint": str(c), "checkpoint_hash": f"hash-{nm}"}
                for nm, c in zip(names, spec.checkpoints, strict=True)]  # fmt: skip
        info = {"lpips": "disabled", "checkpoint_hash": runs[0]["checkpoint_hash"], "runs": runs}
        clips = [rec.clip_id for rec in self.base]
        return Inputs(clips, None, None, {}, {}, info, run_name=names[0], compare=dict.fromkeys(names[1:]))

    def iter_records(self, inputs: Inputs) -> Any:
        for rec in self.base[: len(inputs.clips)]:
            runs = (inputs.run_name, *inputs.compare)
            yield compared_record({run: replace(rec, rollouts=dict(rec.rollouts), notes=[]) for run in runs})


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> FakeRuns:
    runs = FakeRuns()
    monkeypatch.setattr("acrossvam_viz.sessions.open_inputs", runs.open_inputs)
    monkeypatch.setattr("acrossvam_viz.sessions.iter_records", runs.iter_records)
    return runs


def log(*args: str) -> int:
    return main(["log", "--data", "d", "--checkpoint", "runs/tiny/checkpoint", *args])


def properties(path: Path) -> dict[str, dict[str, dict[str, Any]]]:
    """Recording id → property name → its fields, read back from an .rrd."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for rid, entities in read_rrd(path).items():
        props: dict[str, dict[str, Any]] = {}
        for path_, chunks in entities.items():
            if path_.startswith("/__properties"):
                name = path_.removeprefix("/__properties").strip("/") or "recording"
                for chunk in chunks:
                    row = chunk.to_record_batch().to_pylist()[0]
                    fields = {k: v for k, v in row.items() if ":" not in k or "name" in k}  # not the index
                    single = {
                        k: v[0] if isinstance(v, list) and len(v) == 1 else v for k, v in fields.items()
                    }
                    props.setdefault(name, {}).update(single)
        out[rid] = props
    return out


def test_run_names_and_unique_ids(fake: FakeRuns, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two runs started in the same second get distinct recording ids; the run name (default from the
    checkpoint folder and hash) and the checkpoint are in every recording's name and properties."""
    frozen = time.gmtime()
    monkeypatch.setattr(time, "gmtime", lambda *_: frozen)
    assert log("--save", str(tmp_path / "a.rrd")) == 0
    assert log("--rrd", str(tmp_path / "b.rrd"), "--run-name", "tiny-v2") == 0
    a, b = properties(tmp_path / "a.rrd"), properties(tmp_path / "b.rrd")
    assert len(a) == len(b) == 2 and not set(a) & set(b)
    assert all(rid.startswith("log-") and len(rid.split("-")[2]) == 8 for rid in a)  # time + uuid
    for props, name in ((a, "A"), (b, "tiny-v2")):
        for rec in props.values():
            assert rec["run"]["run_name"] == name and rec["run"]["checkpoint"] == "runs/tiny/checkpoint"
            assert rec["run"]["checkpoint_hash"] == "hash-A" or name == "tiny-v2"
            assert rec["session"]["run_name"] == name
            assert rec["recording"]["RecordingInfo:name"].endswith(f" · {name}")
    assert n.default_run_name("runs/tiny/checkpoint", "0123456789abcdef") == "tiny-01234567"
    assert n.default_run_name("ckpts/best model", None) == "best-model"


def test_two_checkpoints_side_by_side(fake: FakeRuns, tmp_path: Path) -> None:
    rrd, mcap = tmp_path / "c.rrd", tmp_path / "c.mcap"
    args = ["--checkpoint", "runs/big/checkpoint", "--run-name", "A", "--run-name", "B"]
    assert log(*args, "--save", str(rrd), "--mcap", str(mcap)) == 0
    content = read_rrd(rrd)
    for entities in content.values():
        for run in ("A", "B"):
            assert {n.prediction(f"{run}/correct", n.DELIVERED), n.prediction(f"{run}/shuffled", n.DELIVERED),
                    n.metric("psnr", f"{run}/correct")} <= set(entities)  # fmt: skip
    props = next(iter(properties(rrd).values()))
    assert props["compare"]["run_names"] == ["A", "B"] and props["session"]["run_name"] == "A vs B"
    counts = mcap_counts(mcap)
    assert (
        counts[n.prediction("A/correct", n.DELIVERED)] == counts[n.prediction("B/correct", n.DELIVERED)] == 10
    )
    back = next(read_records(mcap))
    assert set(back.rollouts) == {"A/correct", "A/shuffled", "B/correct", "B/shuffled"}
    bp = blueprint(["A/correct", "A/shuffled", "B/correct", "B/shuffled"])
    row: Any = list(bp.root_container.contents)[1]  # under the top row: the runs side by side
    assert row.name == "checkpoints side by side"
    origins = [str(v.origin) for v in row.contents]
    assert origins[:3] == [n.GROUND_TRUTH, "/prediction/A/correct", "/prediction/B/correct"]


def test_stdout_save_and_headless(
    fake: FakeRuns, tmp_path: Path, capfdbinary: pytest.CaptureFixture[bytes]
) -> None:
    assert log("--stdout", "--clips", "2") == 0
    out, err = capfdbinary.readouterr()
    assert b"log: 2 clips" in err and b"log: " not in out  # the report moved to stderr
    piped, merged = tmp_path / "piped.rrd", tmp_path / "merged.rrd"
    piped.write_bytes(out)
    subprocess.run(
        [str(rerun_cli()), "rrd", "merge", "-o", str(merged), str(piped)], check=True, capture_output=True
    )
    assert len(read_rrd(merged)) == 2
    assert log("--save", str(tmp_path / "s.rrd")) == 0 and verify_rrd(tmp_path / "s.rrd")[0]
    capfdbinary.readouterr()
    assert log("--headless") == 2 and b"nothing to write" in capfdbinary.readouterr().err
    assert log("--stdout", "--save", str(tmp_path / "t.rrd")) == 2


def test_flags_are_reruns_standard_set() -> None:
    """Every flag of ``rr.script_add_args`` is on ``log``, ``replay`` and ``session run`` with the same
    destination, action and default; with none of them a viewer is spawned unless told otherwise."""
    theirs = argparse.ArgumentParser()
    rr.script_add_args(theirs)
    root = build_parser()
    sub = next(a for a in root._actions if isinstance(a, argparse._SubParsersAction)).choices
    session = next(a for a in sub["session"]._actions if isinstance(a, argparse._SubParsersAction)).choices
    for parser in (sub["log"], sub["replay"], session["run"]):
        ours = {s: a for a in parser._actions for s in a.option_strings}
        for action in theirs._actions[1:]:
            mine = ours[action.option_strings[0]]
            assert (mine.dest, type(mine), mine.default) == (action.dest, type(action), action.default)
    args = sub["log"].parse_args(["--data", "d", "--checkpoint", "c"])
    assert rerun_targets(args) == {"headless": False, "spawn_port": 9876}
    assert rerun_targets(args, other_output=True) is None
    args = sub["log"].parse_args(
        ["--data", "d", "--checkpoint", "c", "--serve-web", "--connect", "--headless"]
    )
    live = rerun_targets(args)
    assert (
        live is not None
        and live["serve_port"] == 9876
        and live["connect"] == "rerun+http://127.0.0.1:9876/proxy"
    )


def test_segmentation_masks_and_camera_topic(tmp_path: Path) -> None:
    masked, bare = synthetic_record(0), synthetic_record(1, masks=False)
    assert masked.part_masks is not None and set(np.unique(masked.part_masks)) <= {0, 1, 2, 3}
    with RerunSink(tmp_path / "m.rrd", session_id="m") as r, McapSink(tmp_path / "m.mcap", start_ns=0) as m:
        for rec in (masked, bare):
            r.write(rec)
            m.write(rec)
    content = read_rrd(tmp_path / "m.rrd")
    assert n.GT_SEGMENTATION not in content["m-00001"]
    chunks = content["m-00000"][n.GT_SEGMENTATION]
    batch = next(c for c in chunks if not c.is_static).to_record_batch()
    raw = batch.column("SegmentationImage:buffer").flatten().flatten().to_numpy()
    np.testing.assert_array_equal(raw.reshape(masked.part_masks.shape), masked.part_masks)
    assert batch.column(n.FRAME).to_pylist() == list(range(9))
    context = content["m-00000"]["/"][0].to_record_batch().to_pylist()[0]
    assert "robot" in json.dumps(context, default=str)
    with open(tmp_path / "m.mcap", "rb") as f:
        reader = make_reader(f)
        cams = [(msg.log_time, msg.data) for _, _, msg in reader.iter_messages(topics=[n.CAMERA])]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta[n.SEGMENTATION_METADATA] == {"0": "background", "1": "robot", "2": "arm", "3": "gripper"}
    times = [t for t, _ in cams]
    assert len(cams) == 2 * 9 and times == sorted(times) and len(set(times)) == len(times)
    frames = np.stack([decode_image(RawImage.FromString(d)) for _, d in cams])
    np.testing.assert_array_equal(frames, np.concatenate([masked.frames, bare.frames]))
    back = list(read_records(tmp_path / "m.mcap"))
    np.testing.assert_array_equal(back[0].part_masks, masked.part_masks)
    assert back[1].part_masks is None


def _layout_topics(layout: dict[str, Any]) -> tuple[set[str], list[str]]:
    """(every topic the layout names, its plot message paths)."""
    topics, paths = set(), []
    for config in layout["configById"].values():
        mode = config.get("imageMode")
        if mode:
            topics |= {mode["imageTopic"], *mode.get("annotations", {})}
        for p in config.get("paths", []):
            paths.append(p["value"])
            topics.add(p["value"].split(".", 1)[0])
    return topics, paths


def test_foxglove_layout_names_topics_the_archive_has(tmp_path: Path) -> None:
    layout = json.loads(LAYOUT.read_text())
    topics, paths = _layout_topics(layout)
    assert n.CAMERA in topics and any(t.endswith("/particles") for t in topics) and paths
    with McapSink(tmp_path / "l.mcap") as sink:
        sink.write(synthetic_record(0))
    counts = mcap_counts(tmp_path / "l.mcap")
    assert topics <= set(counts), topics - set(counts)
    metrics = next(p for t, _, p in iter_messages(tmp_path / "l.mcap") if t == n.METRICS)
    for path in paths:
        value: Any = metrics
        for key in path.split(".")[1:]:
            value = value[key]
        assert value is None or isinstance(value, float)
    assert layout["configById"]["Image!camera"]["imageMode"]["annotations"][
        n.overlay(n.GROUND_TRUTH, n.PARTICLES)
    ]["visible"]


def test_spec_run_name_and_comparison(tmp_path: Path) -> None:
    spec_file = tmp_path / "s.toml"
    spec_file.write_text('data = "d"\ncheckpoint = "c"\nrun_name = "tiny-v2"\ncompare = ["other"]\n')
    spec = load_spec(spec_file)
    assert spec.run_name == "tiny-v2" and spec.compare == (tmp_path / "other",)
    plain = tmp_path / "p.toml"
    plain.write_text('data = "d"\ncheckpoint = "c"\n')
    assert "run_name" not in load_spec(plain).config()  # an older spec keeps its config hash
    bad = tmp_path / "b.toml"
    bad.write_text('data = "d"\ncheckpoint = "c"\nrun_name = "a b"\n')
    with pytest.raises(SessionError, match="run name"):
        load_spec(bad)
