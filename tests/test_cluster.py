"""Ray sharding against the single-process path on a local 2-CPU cluster: generated and imported data
byte-identical, evaluation metrics equal, and a sharded ``log`` merged into the .rrd and .mcap a single
process writes. Small on purpose (five SimVRS clips in two units, an untrained tiny checkpoint)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs the ray extra")


@pytest.fixture(scope="module")
def cluster() -> Iterator[None]:
    """A local Ray cluster of 2 CPUs for this module (``--ray auto`` finds it already running)."""
    import ray

    # "local": a cluster of its own, never a head that happens to run on the machine
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


CLIPS = 5  # the small preset's first two test units: a counterfactual group of 3 (panda), a redirect pair


@pytest.fixture(scope="module")
def five_clips(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first SimVRS test clips rendered by one process (the single-process reference). A child
    process: a MuJoCo GL context left in this one crashed a later ``import torch._dynamo`` here."""
    out = tmp_path_factory.mktemp("one-process") / "ds"
    cmd = ["data", "generate", "--out", str(out), "--splits", "test", "--clips", str(CLIPS), "--workers", "1"]
    subprocess.run([sys.executable, "-m", "acrossvam_viz.cli", *cmd], check=True, capture_output=True)
    return out


@pytest.fixture(scope="module")
def untrained_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny model as initialised (seed 0): evaluation and logging only need it to be deterministic."""
    import torch

    from acrossvam_core.model.world_model import build_model, save_model

    torch.manual_seed(0)
    return save_model(build_model("tiny"), tmp_path_factory.mktemp("ckpt") / "tiny", {})


def test_generate_on_ray_is_byte_identical(cluster: None, five_clips: Path, tmp_path: Path) -> None:
    from acrossvam_core.data.simvrs import generate

    report = generate(
        tmp_path / "ds", preset="small", seed=0, splits=["test"], clips=CLIPS, ray="auto", progress=False
    )
    assert report.written == CLIPS
    ours, reference = _files(tmp_path / "ds"), _files(five_clips)
    assert sorted(ours) == sorted(reference) and len(ours) > 10
    assert [k for k in ours if ours[k] != reference[k]] == []


def test_import_on_ray_is_byte_identical(cluster: None, droid_dataset: Path, tmp_path: Path) -> None:
    from acrossvam_core.data.droid import import_droid
    from tests.conftest import DROID_FIXTURE

    import_droid(DROID_FIXTURE, tmp_path / "ds", ray="auto", progress=False)
    ours, reference = _files(tmp_path / "ds"), _files(droid_dataset)
    assert sorted(ours) == sorted(reference)
    changed = [k for k in ours if ours[k] != reference[k]]
    assert changed == ["dataset.json"] or changed == []  # it names the output folder
    if changed:
        a, b = json.loads(ours["dataset.json"]), json.loads(reference["dataset.json"])
        assert {k: v for k, v in a.items() if k != "name"} == {k: v for k, v in b.items() if k != "name"}


def _metrics(out: Path) -> dict:
    m = json.loads((out / "metrics.json").read_text())
    for key in ("seconds", "test_evaluation"):  # wall time; the test-evaluation ledger's first/repeat flag
        m.pop(key)
    return m


def test_eval_on_ray_gives_equal_metrics(
    cluster: None,
    five_clips: Path,
    untrained_checkpoint: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from acrossvam_core.eval import protocol

    monkeypatch.setattr(protocol, "SHARD_CLIPS", 1)  # two shards, joined in clip order
    kw = {"seeds": (0,), "particles": "masks", "progress": False}
    protocol.run_evaluation(five_clips, untrained_checkpoint, tmp_path / "one", **kw)
    protocol.run_evaluation(five_clips, untrained_checkpoint, tmp_path / "ray", ray="auto", **kw)
    one, ray = _metrics(tmp_path / "one"), _metrics(tmp_path / "ray")
    assert one["rows"]["raw_generation"]["n_clips"] == CLIPS
    assert one == ray
    with (
        np.load(tmp_path / "one" / "predictions.npz") as a,
        np.load(tmp_path / "ray" / "predictions.npz") as b,
    ):
        assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)


def _messages(path: Path) -> list[tuple[str, int, int, bytes | None]]:
    """(topic, sequence, log time after the first message, payload) of every message; payloads that
    carry the session clock (clip headers, stamped protobuf messages) are left out here (the records
    read back from both archives are compared instead)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        msgs = [(c.topic, m.sequence, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    t0 = msgs[0][2]
    return [(topic, seq, ns - t0, data if data[:1] == b"{" and b"start_ns" not in data else None)
            for topic, seq, ns, data in msgs]  # fmt: skip


def _rrd_recordings(path: Path) -> list[tuple[str, list[tuple[str, int]]]]:
    from acrossvam_viz.sinks.rerun_sink import read_rrd

    out = []
    for rid, entities in read_rrd(path).items():
        rows = sorted((e, sum(c.num_rows for c in chunks)) for e, chunks in entities.items())
        out.append((rid.split("-")[-1], rows))
    return sorted(out)


def test_log_on_ray_merges_into_one_rrd_and_mcap(
    cluster: None,
    five_clips: Path,
    untrained_checkpoint: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from acrossvam_viz import sharded_log
    from acrossvam_viz.cli import main
    from acrossvam_viz.sinks.replay import read_records
    from acrossvam_viz.sinks.rerun_sink import verify_rrd

    monkeypatch.setattr(sharded_log, "SHARD_CLIPS", 1)
    base = ["log", "--data", str(five_clips), "--checkpoint", str(untrained_checkpoint), "--no-lpips"]
    base += ["--clips", "3", "--headless"]
    for name, extra in (("one", []), ("ray", ["--ray", "auto"])):
        out = tmp_path / name
        assert main([*base, "--save", str(out / "s.rrd"), "--mcap", str(out / "s.mcap"), *extra]) == 0
    one, ray = tmp_path / "one", tmp_path / "ray"
    assert _messages(one / "s.mcap") == _messages(ray / "s.mcap")
    for a, b in zip(read_records(one / "s.mcap"), read_records(ray / "s.mcap"), strict=True):
        assert a.clip_id == b.clip_id
        assert np.array_equal(a.frames, b.frames)
        for label in a.rollouts:
            pa, pb = a.rollouts[label].prediction, b.rollouts[label].prediction
            assert np.array_equal(pa.delivered, pb.delivered) and np.array_equal(pa.geometry, pb.geometry)
    assert verify_rrd(ray / "s.rrd")[0]
    assert _rrd_recordings(one / "s.rrd") == _rrd_recordings(ray / "s.rrd")
    assert not (ray / "s.rrd.parts").exists()


def test_cli_start_up_does_not_import_ray() -> None:
    """Ray is imported only on the --ray path: building the parser (every --help) never loads it."""
    probe = (
        "import sys; from acrossvam_viz.cli import build_parser; build_parser(); print('ray' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
