"""``acrossvam eval --decode``: the decoder's precision changes the video rows by a rounding's worth
and nothing else (the dynamics never run in it), the default ``auto`` is fp32 on a CPU without native
bf16, the precision used (never ``auto``) is recorded in metrics.json and report.md, and a bad value
is the CLI's one error line before anything is written."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from acrossvam_viz.cli import main

# |bf16 − fp32| allowed per video row. The tiny fixture model is retrained each test session and
# not bit for bit the same each time; over four of them (9 test windows, 4 video clips, seed 0) the
# largest gaps were: PSNR of the raw generation g_t 0.028 / 0.098 / 0.103 / 0.247 dB (fp32 always
# higher), fixed alpha ≤ 0.063, pixel oracle ≤ 0.010, the delivered learned mask and particle oracle
# ≤ 0.003; motion PSNR ≤ 0.074; SSIM ≤ 8e-5; LPIPS ≤ 4.5e-4.
PSNR_TOLERANCE_DB = 0.5  # any row (the raw generation's gap varies most between trainings)
DELIVERED_PSNR_TOLERANCE_DB = 0.02  # the headline rows, delivered through a learned mask
DELIVERED = ("learned_mask", "particle_oracle")
OTHER_TOLERANCE = 1e-3  # SSIM, LPIPS
VIDEO_METRICS = ("psnr", "ssim", "lpips", "motion_psnr")


def _tolerance(row: str, metric: str) -> float:
    if "psnr" not in metric:
        return OTHER_TOLERANCE
    return DELIVERED_PSNR_TOLERANCE_DB if row in DELIVERED else PSNR_TOLERANCE_DB


def _eval(data: Path, ckpt: Path, out: Path, decode: str) -> None:
    from acrossvam_core.eval.protocol import run_evaluation

    run_evaluation(data, ckpt, out, seeds=(0,), particles="masks", progress=False, decode=decode)


def _cli_eval_default_decode(data: Path, ckpt: Path, out: Path, native: bool) -> None:
    """``acrossvam eval`` without ``--decode`` on a CPU that reports native bf16 or not."""
    from acrossvam_core import inference

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(inference, "native_bf16", lambda: native)
        argv = ["-q", "eval", "--data", str(data), "--checkpoint", str(ckpt), "--out", str(out)]
        assert main([*argv, "--seeds", "0", "--particles", "masks"]) == 0


@pytest.fixture(scope="module")
def both(
    simvrs_small: Path, tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, tuple[dict[str, Any], Path]]:
    """The tiny fixture model's test evaluation decoded in bf16 (``decode="bf16"``) and in fp32 (the
    CLI's default, ``auto``, on a CPU without native bf16): (metrics.json, output folder)."""
    root = tmp_path_factory.mktemp("precision")
    _eval(simvrs_small, tiny_checkpoint, root / "bf16", "bf16")
    _cli_eval_default_decode(simvrs_small, tiny_checkpoint, root / "fp32", native=False)
    return {d: (json.loads((root / d / "metrics.json").read_text()), root / d) for d in ("bf16", "fp32")}


def test_precision_is_recorded(both: dict[str, tuple[dict[str, Any], Path]]) -> None:
    """The precision used, never ``auto``: the default resolved to fp32 on a CPU without native bf16."""
    for d, word in (("bf16", "bfloat16"), ("fp32", "float32")):
        metrics, out = both[d]
        assert metrics["decode_precision"] == word
        header = (out / "report.md").read_text().splitlines()[2]
        assert header.startswith("Checkpoint ") and header.endswith(f"frames decoded in {word}.")


def test_only_the_video_rows_move_and_by_a_rounding(both: dict[str, tuple[dict[str, Any], Path]]) -> None:
    a, b = (dict(both[d][0]) for d in ("bf16", "fp32"))
    for m in (a, b):
        for key in ("seconds", "test_evaluation", "decode_precision"):
            m.pop(key)
    rows_a, rows_b = a.pop("rows"), b.pop("rows")
    assert a == b  # trajectories, language controls, baselines, budgets: exactly equal
    assert rows_a["persistence"] == rows_b["persistence"]  # copies x_C: never decoded
    moved = []
    for name in rows_a:
        for k in VIDEO_METRICS:
            x, y = rows_a[name][k], rows_b[name][k]
            assert (x is None) == (y is None), (name, k)
            if x is not None:
                moved.append(abs(x - y))
                assert abs(x - y) <= _tolerance(name, k), (name, k, x, y)
    assert max(moved) > 0  # the two precisions did decode differently


def test_bad_precision_is_one_line_before_anything_is_written(
    simvrs_small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    argv = [
        "eval",
        "--data",
        str(simvrs_small),
        "--checkpoint",
        "nope",
        "--out",
        str(out),
        "--decode",
        "fp16",
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["acrossvam: error: decode precision must be auto, bf16 or fp32, got 'fp16'"]
    assert not out.exists()


def test_session_spec_checks_its_precision(tmp_path: Path) -> None:
    from acrossvam_core.errors import SessionError
    from acrossvam_viz.sessions import SessionSpec, load_spec

    spec = tmp_path / "s.toml"
    spec.write_text('data = "d"\ncheckpoint = "c"\ndecode = "fp32"\n')
    loaded = load_spec(spec)
    assert loaded.decode == "fp32" and loaded.config()["decode"] == "fp32"
    plain = SessionSpec(name="s", data=Path("d"), checkpoint=Path("c"))
    assert "decode" not in plain.config()  # bf16, the default: an older spec keeps its config hash
    with pytest.raises(SessionError, match="decode must be one of auto, bf16, fp32"):
        SessionSpec(name="s", data=Path("d"), checkpoint=Path("c"), decode="half")
