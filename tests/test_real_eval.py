"""Evaluation on real, mask-free clips: `import-droid` then `eval` end to end, the nothing-to-score
line, `eval-droid` beside frame differencing, and the session's context cache across views."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.stats import rankdata, spearmanr

from acrossvam_core.data import open_dataset
from acrossvam_viz.cli import main

COMMITTED = Path(__file__).resolve().parents[1] / "checkpoints" / "simvrs-default"


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("acrossvam: error: ")
    return line


@pytest.fixture(scope="module")
def imported(droid_three_views: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Both episodes, an exterior view (0) and the wrist view (2), one window each, all in the test
    split (four clips: the video rows cost seconds per clip)."""
    out = tmp_path_factory.mktemp("real") / "ds"
    argv = ["-q", "data", "import-droid", str(droid_three_views), "--out", str(out), "--split", "test"]
    assert main([*argv, "--max-windows", "1", "--views", "0,2"]) == 0
    return out


@pytest.mark.slow
def test_import_droid_then_eval_runs_end_to_end(imported: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    argv = ["-q", "eval", "--data", str(imported), "--checkpoint", str(COMMITTED), "--out", str(out)]
    assert main([*argv, "--seeds", "0"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for row in ("persistence", "learned_mask", "raw_generation", "pixel_oracle", "particle_oracle"):
        assert all(math.isfinite(m["rows"][row][k]) for k in ("psnr", "ssim")), row
    # The headline is the static view's 2 clips; the wrist view's 2 are scored apart.
    assert m["rows"]["persistence"]["n_clips"] == 2 and m["n_clips"] == 2
    assert m["cameras"]["headline"] == "static" and m["cameras"]["wrist_clips"] == 2
    assert m["wrist_camera"]["clips"] == 2 and math.isfinite(m["wrist_camera"]["rows"]["persistence"]["psnr"])
    assert {v: (r["camera"], r["in_headline"], r["clips"]) for v, r in m["by_view"].items()} == {
        "0": ("static", True, 2),
        "2": ("wrist", False, 2),
    }
    # Trajectories and language controls against the stand-in truth, labelled as such.
    assert m["truth"]["kind"] == "stand-in" and "all 9 frames" in m["truth"]["particles"]
    t = m["trajectory"]["all"]
    assert t["windows"] == 2 and math.isfinite(t["persistence_error"])
    assert math.isfinite(m["language"]["all"]["shuffled"]["gap_pct"])
    assert "proposal_path" not in m, "identity scores need true masks"
    assert m["resampling_unit"] == "episode"
    assert m["frame_step"] == {**m["frame_step"], "clips_s": [0.2], "checkpoint_s": 0.15, "matches": False}
    report = (out / "report.md").read_text()
    assert "windows without masks (stand-in truth, below)" in report and "### Mask-free clips" in report
    assert "| 2 | wrist | 2 |" in report and "0.200 s" in report
    with np.load(out / "predictions.npz") as z:
        assert len(z["clip_ids"]) == 4 and z["particles_gt"].shape == (4, 9, 3, 6)


def test_a_split_with_nothing_to_score_is_one_line(
    droid_three_views: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ds = tmp_path / "ds"
    argv = ["-q", "data", "import-droid", str(droid_three_views), "--out", str(ds), "--views", "0"]
    assert main([*argv, "--max-windows", "1"]) == 0  # DROID's own splits: train and val, no test
    ev = ["eval", "--data", str(ds), "--checkpoint", str(COMMITTED), "--out", str(tmp_path / "out")]
    assert main(ev) == 2
    line = _one_error_line(capsys)
    assert "split 'test' has 0 clips: nothing to score (clips: train 1, val 1, test 0)" in line
    assert line.endswith(
        "score another with --split val, or re-import with --split test (or --assign test=EPISODE)"
    )
    assert main([*ev, "--split", "val", "--particles", "masks"]) == 2
    line = _one_error_line(capsys)
    assert "split 'val' has 1 clips and none with masks, so --particles masks has nothing to score" in line
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_the_session_never_hands_back_another_views_context(droid_three_views: Path, tmp_path: Path) -> None:
    from acrossvam_core.data.droid import import_droid
    from acrossvam_core.inference import InferenceSession
    from acrossvam_core.model.world_model import load_checkpoint

    import_droid(droid_three_views, tmp_path / "ds", views=[0, 1], max_windows=1, progress=False)
    ds = open_dataset(tmp_path / "ds")
    session = InferenceSession(load_checkpoint(COMMITTED).model)
    contexts = {v: session.encode(ds[f"droid-val-199-v{v}-w00"]) for v in (0, 1, 0)}
    assert len(session._contexts) == 2 and contexts[0].clip_id == "droid-val-199-v0-w00"
    assert not np.array_equal(contexts[0].last_frame, contexts[1].last_frame)
    np.testing.assert_array_equal(contexts[0].last_frame, ds["droid-val-199-v0-w00"].frames[3])


def _frame_difference_check(root: Path, view: int) -> tuple[dict[str, float], float]:
    """The trivial-baseline check's computation, written apart from the project's code: per episode
    the Spearman rho of the whole-frame mean absolute difference (BGR as OpenCV decodes it) against
    the end-effector speed, and the rho of within-episode ranks pooled."""
    per, ranks = {}, []
    for a in sorted((root / "annotation").glob("*/*.json")):
        st = np.asarray(json.loads(a.read_text())["states"], float)[:, :3]
        cap, fr = cv2.VideoCapture(str(root / "videos" / a.parent.name / a.stem / f"{view}.mp4")), []
        while True:
            ok, f = cap.read()
            if not ok:
                break
            fr.append(f.astype(np.float32))
        n = min(len(fr), len(st))
        fd = np.array([np.abs(fr[t] - fr[t - 1]).mean() for t in range(1, n)])
        ee = np.linalg.norm(np.diff(st[:n], axis=0), axis=1)
        per[f"{a.parent.name}/{a.stem}"] = float(spearmanr(fd, ee).statistic)
        ranks.append((rankdata(fd) / len(fd), rankdata(ee) / len(ee)))
    pooled = spearmanr(np.concatenate([r for r, _ in ranks]), np.concatenate([e for _, e in ranks]))
    return per, float(pooled.statistic)


def test_eval_droid_puts_frame_differencing_beside_every_rho(
    droid_three_views: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["eval-droid", "--checkpoint", str(COMMITTED), "--src", str(droid_three_views)]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    log = capsys.readouterr().out
    assert "view 2 (wrist camera; reported apart" in log and "frame difference" in log
    result = json.loads((tmp_path / "droid_tracking.json").read_text())
    assert list(result["views"]) == ["0", "1", "2"] and list(result["headline"]) == ["0", "1"]
    assert (tmp_path / "droid_tracking.png").is_file()
    for view, v in result["views"].items():
        per, pooled = _frame_difference_check(droid_three_views, int(view))
        assert v["frame_difference_within_episode_rank_rho_all_steps"] == pytest.approx(pooled, abs=1e-9)
        for name, e in v["episodes"].items():
            assert e["frame_difference_rho_all_steps"] == pytest.approx(per[name], abs=1e-9)
            # The track and the baseline beside it are scored on the same (seen) steps.
            seen = np.asarray(e["seen"], bool)
            assert e["seen_steps"] == seen.sum() and len(seen) == e["steps"] == e["frames"] - 1
            ee, fd = np.asarray(e["ee_speed"]), np.asarray(e["frame_difference"])
            if seen.sum() >= 3:
                want = spearmanr(fd[seen], ee[seen]).statistic
                assert e["frame_difference_rho"] == pytest.approx(want, abs=1e-6)
            else:
                assert e["spearman_rho"] is None and e["frame_difference_rho"] is None
        assert v["episodes_compared"] <= 2 and v["camera"] == ("wrist" if view == "2" else "exterior")


def test_the_mask_particle_cache_of_mask_free_clips_is_one_line(droid_dataset: Path, tmp_path: Path) -> None:
    from acrossvam_core.common.cache import build_particle_cache
    from acrossvam_core.data import DataError
    from acrossvam_core.model.config import get_preset
    from acrossvam_core.model.world_model import build_model

    codec = build_model(get_preset("tiny")).codec
    with pytest.raises(DataError, match=r"none of the 54 clips has masks.*--particles proposals"):
        build_particle_cache(open_dataset(droid_dataset), codec, "h", tmp_path, progress=False)
