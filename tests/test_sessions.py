"""Session specs, the runner's output folder, atomic manifests, and the CLI end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from synthetic_records import synthetic_record

from acrossvam_viz import names as n
from acrossvam_viz.cli import main
from acrossvam_viz.session_report import PROTOCOL, ClipSummary, evaluate
from acrossvam_viz.sessions import SessionError, SessionSpec, load_spec, run_session, write_json_atomic
from acrossvam_viz.sinks.replay import Archive, read_records
from acrossvam_viz.sinks.rerun_sink import read_rrd, verify_rrd

REPO = Path(__file__).resolve().parents[1]


def write_spec(folder: Path, body: str, name: str = "s.toml") -> Path:
    path = folder / name
    path.write_text(body)
    return path


def test_example_specs_parse() -> None:
    spec = load_spec(REPO / "sessions" / "example-test.toml")
    assert spec.name == "example-test" and spec.split == "test" and spec.clips == 4
    assert (
        spec.data == REPO / "data" / "simvrs-demo-v2" and spec.out_dir == REPO / "sessions" / "example-test"
    )
    assert spec.checkpoint == REPO / "checkpoints" / "simvrs-default"
    assert (spec.checkpoint / "config.json").is_file(), "the example specs use the committed checkpoint"
    probe = load_spec(REPO / "sessions" / "probe-language.toml")
    assert isinstance(probe.clips, tuple) and len(probe.instructions) == 4
    assert probe.labels == ["correct", "shuffled", "probe_1", "probe_2", "probe_3", "probe_4"]


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('data = "d"\ncheckpoint = "c"\nsplit = "dev"\n', "split 'dev'"),
        ('data = "d"\ncheckpoint = "c"\nclips = 0\n', "positive count"),
        ('data = "d"\ncheckpoint = "c"\nclipz = 3\n', "unknown keys"),
        ('checkpoint = "c"\n', "'data' must be a path"),
        ('data = "d"\ncheckpoint = "c"\ninstructions = [""]\n', "non-empty strings"),
        ('data = "d"\ncheckpoint = \n', "not valid TOML"),
        ('data = "d"\ncheckpoint = "c"\nparticles = "rgb"\n', "particles must be one of"),
    ],
)
def test_bad_specs_fail_with_one_line(tmp_path: Path, body: str, message: str) -> None:
    with pytest.raises(SessionError, match=message) as err:
        load_spec(write_spec(tmp_path, body))
    assert "\n" not in str(err.value) and "s.toml" in str(err.value)


def test_config_hash_follows_the_spec() -> None:
    def spec(clips: int, particles: str = "auto") -> SessionSpec:
        return SessionSpec(name="a", data=Path("d"), checkpoint=Path("c"), clips=clips, particles=particles)

    assert spec(3).config_hash() == spec(3).config_hash() != spec(4).config_hash()
    assert spec(3).config_hash() != spec(3, "proposals").config_hash()


def test_particles_key_defaults_to_auto(tmp_path: Path) -> None:
    assert load_spec(write_spec(tmp_path, 'data = "d"\ncheckpoint = "c"\n')).particles == "auto"
    spec = load_spec(write_spec(tmp_path, 'data = "d"\ncheckpoint = "c"\nparticles = "proposals"\n'))
    assert spec.particles == "proposals" and spec.config()["particles"] == "proposals"


def test_manifest_writes_are_atomic(tmp_path: Path) -> None:
    path = tmp_path / "manifest.json"
    write_json_atomic(path, {"status": "running"})
    with pytest.raises(ValueError):
        write_json_atomic(path, {"status": float("nan")})  # fails mid-write: the old file stays whole
    assert json.loads(path.read_text()) == {"status": "running"}
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".tmp")) == ["manifest.json"]


def test_run_session_writes_the_folder(tmp_path: Path) -> None:
    spec = load_spec(write_spec(tmp_path, 'data = "d"\ncheckpoint = "c"\nclips = 3\n', "demo.toml"))
    recs = [synthetic_record(0), synthetic_record(1), synthetic_record(2, masks=False)]
    result = run_session(spec, records=iter(recs), progress=False)
    out = tmp_path / "demo"
    assert result.out == out
    assert sorted(p.name for p in out.iterdir()) == [
        "manifest.json",
        "metrics.json",
        "report.md",
        "session.mcap",
        "session.rbl",
        "session.rrd",
    ]
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete" and m["clips_logged"] == 3 and m["config_hash"] == spec.config_hash()
    assert m["libraries"]["rerun-sdk"].startswith("0.41") and m["start_time"] and m["end_time"]
    assert m["mcap_topics"][n.CLIP] == 3
    assert verify_rrd(out / "session.rrd")[0]
    assert len(read_rrd(out / "session.rrd")) == 3
    arc = Archive()
    assert [r.clip_id for r in read_records(out / "session.mcap", arc)] == [r.clip_id for r in recs]
    assert arc.metadata[n.SESSION_METADATA]["session_id"] == m["session_id"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["clips"] == 3 and metrics["clips_without_masks"] == 1 and len(metrics["per_clip"]) == 3
    assert metrics["series"]["correct"]["psnr"]["clips"] == 2
    report = (out / "report.md").read_text()
    assert m["session_id"] in report and "| correct |" in report and "no particles" in report
    assert "records were supplied" in report and m["evaluation"].startswith("logged records")


def test_evaluation_protocol_writes_the_report_when_available(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = []

    def fake_run_evaluation(
        data: Path, checkpoint: Path, out: Path, *, split: str, particles: str, progress: bool, decode: str
    ) -> dict:
        calls.append((data, checkpoint, out, split, particles, decode))
        (out / "metrics.json").write_text("{}")
        (out / "report.md").write_text("# AcrossVAM evaluation\n")
        return {}

    monkeypatch.setattr("acrossvam_viz.session_report.protocol", lambda: fake_run_evaluation)
    spec = SessionSpec(name="e", data=Path("d"), checkpoint=Path("c"))
    clips = [ClipSummary.of(synthetic_record(0))]
    manifest = {"session_id": "e-1", "config_hash": "0" * 64, "spec": spec.config(), "start_time": "now"}
    how = evaluate(tmp_path, clips, spec, info={}, manifest=manifest, model_run=True, progress=False)
    assert calls == [(Path("d"), Path("c"), tmp_path, "test", "auto", "bf16")] and how.startswith(PROTOCOL)
    report = (tmp_path / "report.md").read_text()
    assert report.startswith("# AcrossVAM evaluation") and "## Logged clips (session e-1)" in report
    assert json.loads((tmp_path / "clips.json").read_text())["per_clip"][0]["clip_id"] == "synth-0-0000"
    monkeypatch.setattr("acrossvam_viz.session_report.protocol", lambda: None)
    how = evaluate(tmp_path, clips, spec, info={}, manifest=manifest, model_run=True, progress=False)
    assert "is not available" in how and "is not available" in (tmp_path / "report.md").read_text()


@pytest.mark.slow
def test_cli_session_log_and_replay_on_real_data(
    simvrs_small: Path, tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    body = (
        f'data = "{simvrs_small}"\ncheckpoint = "{tiny_checkpoint}"\nclips = 2\nlpips = false\n'
        'instructions = ["move the gripper left"]\nevaluate = false\n'
    )
    spec = write_spec(tmp_path, body, "real.toml")
    assert main(["session", "run", str(spec)]) == 0
    out = tmp_path / "real"
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete" and m["clips_logged"] == 2 and len(m["checkpoint_hash"]) == 64
    assert m["mcap_topics"][n.prediction("probe_1", n.DELIVERED)] == 10
    rrd, mcap = tmp_path / "log.rrd", tmp_path / "log.mcap"
    assert (
        main(
            [
                "log",
                "--data",
                str(simvrs_small),
                "--checkpoint",
                str(tiny_checkpoint),
                "--clips",
                "1",
                "--no-lpips",
                "--rrd",
                str(rrd),
                "--mcap",
                str(mcap),
            ]
        )
        == 0
    )
    assert verify_rrd(rrd)[0]
    back = tmp_path / "back.rrd"
    assert main(["replay", str(mcap), "--rrd", str(back)]) == 0
    assert "replayed 1 clips" in capsys.readouterr().out
    assert sorted(read_rrd(back)) == sorted(read_rrd(rrd))


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["session", "run", str(tmp_path / "missing.toml")]) == 2
    assert main(["replay", str(tmp_path / "missing.mcap"), "--rrd", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("acrossvam: error:") for line in err)


@pytest.mark.parametrize("name", ["..", ".", "", "a/b", "..\\\\up"])
def test_names_that_are_not_one_folder_are_refused(tmp_path: Path, name: str) -> None:
    with pytest.raises(SessionError, match="cannot be a folder name") as err:
        load_spec(write_spec(tmp_path, f'name = "{name}"\ndata = "d"\ncheckpoint = "c"\n'))
    assert "s.toml" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(SessionError, match="cannot be a folder name"):
        SessionSpec(name=name.replace("\\\\", "\\"), data=Path("d"), checkpoint=Path("c"))


@pytest.mark.parametrize(
    ("line", "key"),
    [
        ('instructions = "lift"', "instructions"),
        ('lpips = "no"', "lpips"),
        ("evaluate = 1", "evaluate"),
        ('seed = "1"', "seed"),
        ("seed = true", "seed"),
        ('clips = "3"', "clips"),
        ("clips = [1, 2]", "clips"),
        ("instructions = [1]", "instructions"),
        ("name = 3", "name"),
        ("split = 1", "split"),
        ("particles = true", "particles"),
    ],
)
def test_wrong_toml_types_are_refused(tmp_path: Path, line: str, key: str) -> None:
    body = 'data = "d"\ncheckpoint = "c"\n' if not line.startswith(("data", "checkpoint")) else ""
    with pytest.raises(SessionError, match=f"'{key}' must be") as err:
        load_spec(write_spec(tmp_path, body + line + "\n"))
    assert "s.toml" in str(err.value) and "\n" not in str(err.value)


def test_wrong_path_type_and_non_utf8(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SessionError, match="'data' must be a string"):
        load_spec(write_spec(tmp_path, 'data = 3\ncheckpoint = "c"\n'))
    spec = tmp_path / "latin.toml"
    spec.write_bytes('name = "caf\xe9"\ndata = "d"\ncheckpoint = "c"\n'.encode("latin-1"))
    with pytest.raises(SessionError, match=r"latin\.toml: not UTF-8"):
        load_spec(spec)
    assert main(["session", "run", str(spec)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not UTF-8" in err[0]


def test_failed_session_is_marked_failed(tmp_path: Path) -> None:
    from acrossvam_core.errors import DataError

    def records():
        yield synthetic_record(0)
        raise DataError("clip 2: frames.vrs is cut short")

    spec = load_spec(write_spec(tmp_path, 'data = "d"\ncheckpoint = "c"\n', "bad.toml"))
    good = tmp_path / "bad" / "session.mcap"
    with pytest.raises(DataError):
        run_session(spec, records=records(), progress=False)
    m = json.loads((tmp_path / "bad" / "manifest.json").read_text())
    assert m["status"] == "failed" and m["error"] == "clip 2: frames.vrs is cut short" and m["end_time"]
    assert not good.exists()  # never a half archive under the final name; the clip so far is kept
    assert [r.clip_id for r in read_records(good.with_name("session.mcap.partial"))] == ["synth-0-0000"]


def test_an_existing_session_is_kept_unless_forced(tmp_path: Path) -> None:
    spec = load_spec(write_spec(tmp_path, 'data = "d"\ncheckpoint = "c"\nclips = 1\n', "twice.toml"))
    run_session(spec, records=iter([synthetic_record(0)]), progress=False)
    first = (tmp_path / "twice" / "manifest.json").read_bytes()
    with pytest.raises(SessionError, match="already holds a session"):
        run_session(spec, records=iter([synthetic_record(1)]), progress=False)
    assert (tmp_path / "twice" / "manifest.json").read_bytes() == first
    run_session(spec, records=iter([synthetic_record(1)]), progress=False, force=True)
    assert (tmp_path / "twice" / "manifest.json").read_bytes() != first
