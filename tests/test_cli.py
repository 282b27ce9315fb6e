"""The CLI's promises: one stderr line and exit 2 for every expected failure, nothing created before
the inputs check out, help text on every option, ``--version``, ``-q`` / ``-v``."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import pytest

from acrossvam_viz.cli import build_parser, main


def _fails_in_one_line(argv: list[str], capsys: pytest.CaptureFixture[str], *expect: str) -> str:
    """Run the CLI; assert exit 2 and one ``acrossvam: error:`` line on stderr (after any progress bar)."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("acrossvam: error: ")
    for word in expect:
        assert word in line, line
    return line


def _walk(parser: argparse.ArgumentParser, path: str = "acrossvam") -> list[tuple[str, argparse.Action]]:
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += _walk(sub, f"{path} {name}")
        else:
            out.append((path, action))
    return out


def test_every_option_has_help_text() -> None:
    missing = [
        f"{path} {'/'.join(a.option_strings) or a.dest}"
        for path, a in _walk(build_parser())
        if not (a.help and a.help.strip()) and not isinstance(a, argparse._HelpAction)
    ]
    assert missing == []


def test_defaults_are_shown(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["data", "generate", "--help"])
    out = " ".join(capsys.readouterr().out.split())  # help text wraps at the terminal width
    assert "(default: small)" in out and "(default: 0)" in out  # --preset, --seed


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.startswith("acrossvam ")


def test_quiet_keeps_warnings_only(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "summary", "--preset", "tiny"]) == 0
    assert "trainable" in capsys.readouterr().out
    assert main(["-q", "model", "summary", "--preset", "tiny"]) == 0
    assert capsys.readouterr().out == ""
    assert main(["-q", "model", "summary", "--preset", "tiny", "--json"]) == 0  # data, not a report
    assert json.loads(capsys.readouterr().out)["preset"] == "tiny"


def test_missing_checkpoint(simvrs_small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from acrossvam_core.data import open_dataset

    clip = next(iter(open_dataset(simvrs_small))).clip_id
    argv = ["predict", "--checkpoint", str(tmp_path / "nope"), "--data", str(simvrs_small), "--clip", clip]
    _fails_in_one_line([*argv, "--out", str(tmp_path / "out")], capsys, "nope")
    assert not (tmp_path / "out").exists()


def test_corrupt_checkpoint_and_no_output_before_inputs_check(
    simvrs_small: Path, tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "ckpt"
    shutil.copytree(tiny_checkpoint, bad)
    (bad / "config.json").write_text("{not json")
    out = tmp_path / "eval-out"
    argv = ["eval", "--data", str(simvrs_small), "--checkpoint", str(bad), "--out", str(out)]
    _fails_in_one_line(argv, capsys, "config.json")
    assert not out.exists()


def test_unknown_training_stage(
    simvrs_small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--data", str(simvrs_small), "--out", str(tmp_path / "run"), "--stages", "bogus"]
    _fails_in_one_line(argv, capsys, "bogus")
    assert not (tmp_path / "run").exists()


def test_mask_particles_on_a_mask_free_clip(
    droid_dataset: Path, tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from acrossvam_core.data import open_dataset

    clip = next(iter(open_dataset(droid_dataset))).clip_id
    argv = ["predict", "--checkpoint", str(tiny_checkpoint), "--data", str(droid_dataset), "--clip", clip]
    _fails_in_one_line([*argv, "--out", str(tmp_path / "p"), "--particles", "masks"], capsys, "no masks")


def test_unwritable_and_full_outputs(
    simvrs_small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from acrossvam_core.data import open_dataset

    clip = next(iter(open_dataset(simvrs_small))).clip_id
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a folder path through a file: cannot be created, even by root
    argv = ["data", "show", str(simvrs_small), "--clip", clip, "--out"]
    _fails_in_one_line([*argv, str(blocker / "sheet.png")], capsys)
    if Path("/dev/full").exists():  # every write fails with ENOSPC
        _fails_in_one_line([*argv, "/dev/full"], capsys, "space")


def test_non_utf8_manifest(simvrs_small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(simvrs_small, ds, ignore=shutil.ignore_patterns(".cache"))
    manifest = ds / "manifest.jsonl"
    manifest.write_bytes(manifest.read_bytes().replace(b'"robot"', b'"r\xffbot"', 1))
    _fails_in_one_line(["data", "validate", str(ds)], capsys, "UTF-8")


def test_decode_is_one_option_and_defaults_to_auto() -> None:
    """Every command that decodes frames takes the one ``--decode`` (default ``auto``, one help text)."""
    from acrossvam_viz.commands.scale_flags import DECODE_HELP

    found = {path: a for path, a in _walk(build_parser()) if "--decode" in a.option_strings}
    assert {"acrossvam eval", "acrossvam predict", "acrossvam log", "acrossvam panel"} <= set(found)
    assert {(a.default, a.help, a.metavar, a.choices) for a in found.values()} == {
        ("auto", DECODE_HELP, "{auto,bf16,fp32}", None)
    }
    for words in ("auto", "natively", "bit for bit", "fp32", "0.02 dB", "tests/test_eval_precision.py"):
        assert words in DECODE_HELP, words


@pytest.mark.parametrize(("native", "word"), [(True, "bf16"), (False, "fp32"), (None, "bf16")])
def test_log_records_the_precision_it_decodes_in(
    native: bool | None, word: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``log``'s spec (its config hash, and every Ray shard) holds ``auto`` resolved on this CPU."""
    from acrossvam_core import inference
    from acrossvam_viz.commands.log import _spec

    monkeypatch.setattr(inference, "native_bf16", lambda: native)
    args = build_parser().parse_args(["log", "--data", "d", "--checkpoint", "c", "--headless"])
    spec = _spec(args)
    assert spec.decode == word
    assert ("decode" in spec.config()) == (word != "bf16")  # bf16: a spec's default, the same hash


def test_a_bad_decode_is_one_line_before_the_panel_loads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["panel", "--data", str(tmp_path / "none"), "--checkpoint", str(tmp_path / "none"), "--decode"]
    line = _fails_in_one_line([*argv, "half"], capsys)
    assert line == "acrossvam: error: decode precision must be auto, bf16 or fp32, got 'half'"
