"""Headless screenshots of an .rrd: a real viewer paints a synthetic clip; its failures are one line.

The viewer needs a Vulkan driver (Debian ``mesa-vulkan-drivers``, which ``scripts/setup.sh``
installs); the test that paints skips only where no Vulkan driver is installed at all.
"""

from __future__ import annotations

import glob
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from synthetic_records import synthetic_record

from acrossvam_core.errors import UsageError
from acrossvam_viz import screenshot
from acrossvam_viz.screenshot import screenshot_rrd
from acrossvam_viz.sinks.rerun_sink import RerunSink

ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")
HAS_VULKAN = any(glob.glob(f"{d}/*.json") for d in ICD_DIRS)


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("shot") / "clip.rrd"
    with RerunSink(path, session_id="shot") as sink:
        sink.write(synthetic_record(0))
    return path


@pytest.mark.skipif(not HAS_VULKAN, reason="no Vulkan driver (scripts/setup.sh installs mesa-vulkan-drivers)")
def test_screenshot_paints_the_recording(rrd: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    started: list[subprocess.Popen[bytes]] = []
    popen = subprocess.Popen

    def spy(*args: object, **kwargs: object) -> subprocess.Popen[bytes]:
        started.append(popen(*args, **kwargs))  # type: ignore[call-overload]
        return started[-1]

    monkeypatch.setattr(screenshot.subprocess, "Popen", spy)
    png = tmp_path / "shots" / "clip.png"
    t0 = time.monotonic()
    assert screenshot_rrd(rrd, png, size=(1000, 640), timeout_s=60) == png
    took = time.monotonic() - t0
    image = np.asarray(Image.open(png).convert("RGB"))
    assert image.shape == (640, 1000, 3)
    assert image.std() > 20, "blank screenshot"
    colours = np.unique(image.reshape(-1, 3) // 16, axis=0)  # coarse bins: rendering noise aside
    assert len(colours) > 50, f"only {len(colours)} colours"
    # The synthetic clip's orange robot disc (230, 153, 25) is drawn in the image views.
    orange = (np.abs(image.astype(int) - (230, 153, 25)).max(-1) < 24).mean()
    assert orange > 0.002, f"robot colour covers {orange:.4f} of the image"
    assert [p.name for p in png.parent.iterdir()] == ["clip.png"]  # no temporary file left
    assert took < 30, f"{took:.1f} s"
    assert len(started) == 1 and started[0].poll() is not None  # the viewer was stopped...
    with pytest.raises(ProcessLookupError):
        os.killpg(started[0].pid, 0)  # ...with everything in its process group


def test_missing_recording_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="no such recording file") as err:
        screenshot_rrd(tmp_path / "nope.rrd", tmp_path / "x.png")
    assert "\n" not in str(err.value) and not (tmp_path / "x.png").exists()


def test_missing_viewer_is_one_line(rrd: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(screenshot, "viewer_executable", lambda: (_ for _ in ()).throw(UsageError("gone")))
    with pytest.raises(UsageError, match="gone"):
        screenshot_rrd(rrd, tmp_path / "x.png")


def test_viewer_without_vulkan_is_one_line(
    rrd: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("VK_ICD_FILENAMES", str(tmp_path / "no-driver.json"))
    with pytest.raises(UsageError, match="Vulkan") as err:
        screenshot_rrd(rrd, tmp_path / "x.png", timeout_s=30)
    assert "\n" not in str(err.value) and not (tmp_path / "x.png").exists()
