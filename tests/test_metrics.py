"""Tests for acrossvam_core.common.metrics and acrossvam_core.common.lpips."""

from __future__ import annotations

import itertools
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.common import lpips as lp
from acrossvam_core.common.metrics import (
    PSNR_CAP_DB,
    clip_metrics,
    disk,
    frame_metrics,
    mean_over_clips,
    motion_psnr,
    motion_region,
    persistence_baseline,
    psnr,
    reduction_pct,
    ssim,
    trajectory_error,
)

skm = pytest.importorskip("skimage.metrics")


def _sk_ssim(a: np.ndarray, b: np.ndarray) -> float:
    return float(
        skm.structural_similarity(
            a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=-1
        )
    )


def _structured(h: int, w: int) -> np.ndarray:
    yy, xx = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
    return np.stack([np.sin(6 * xx), np.cos(5 * yy), np.sin(4 * (xx + yy))], axis=-1) * 0.4 + 0.5


def _pairs() -> list[tuple[str, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(0)
    out: list[tuple[str, np.ndarray, np.ndarray]] = []
    for h, w in [(11, 11), (16, 16), (13, 21), (32, 32)]:
        a = rng.random((h, w, 3))
        out.append((f"random{h}x{w}", a, rng.random((h, w, 3))))
        out.append((f"noisy{h}x{w}", a, np.clip(a + 0.05 * rng.standard_normal(a.shape), 0, 1)))
        s = _structured(h, w)
        out.append((f"structured{h}x{w}", s, np.clip(s[::-1] * 0.9 + 0.05, 0, 1)))
    checker = (np.indices((24, 24)).sum(0) % 2).astype(np.float64)[..., None].repeat(3, -1)
    out.append(("checker_vs_shift", checker, np.roll(checker, 1, axis=1)))
    flat = np.full((20, 20, 3), 0.98) + 0.002 * rng.standard_normal((20, 20, 3))
    out.append(("flat_bright", flat, flat + 0.001 * rng.standard_normal(flat.shape)))
    out.append(("constant_vs_constant", np.full((16, 16, 3), 0.2), np.full((16, 16, 3), 0.7)))
    out.append(("identical", checker, checker.copy()))
    return out


# ------------------------------------------------------------------------------------------------ SSIM
@pytest.mark.parametrize(("name", "a", "b"), _pairs(), ids=[p[0] for p in _pairs()])
def test_ssim_matches_skimage(name: str, a: np.ndarray, b: np.ndarray) -> None:
    assert abs(ssim(a, b) - _sk_ssim(a, b)) < 1e-4, name


def test_ssim_batched_uint8_matches_skimage() -> None:
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (5, 24, 30, 3), dtype=np.uint8)
    b = np.clip(a.astype(int) + rng.integers(-20, 21, a.shape), 0, 255).astype(np.uint8)
    got = ssim(a, b)
    assert isinstance(got, np.ndarray) and got.shape == (5,)
    ref = [_sk_ssim(a[i] / 255.0, b[i] / 255.0) for i in range(5)]
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert ssim(a[0], a[0]) == pytest.approx(1.0, abs=1e-6)


def test_ssim_rejects_tiny_and_mismatched() -> None:
    with pytest.raises(ValueError):
        ssim(np.zeros((10, 10, 3)), np.zeros((10, 10, 3)))
    with pytest.raises(ValueError):
        ssim(np.zeros((16, 16, 3)), np.zeros((16, 17, 3)))


# ------------------------------------------------------------------------------------------------ PSNR
@pytest.mark.parametrize(("name", "a", "b"), _pairs()[:-1], ids=[p[0] for p in _pairs()[:-1]])
def test_psnr_matches_skimage(name: str, a: np.ndarray, b: np.ndarray) -> None:
    assert abs(psnr(b, a) - skm.peak_signal_noise_ratio(a, b, data_range=1.0)) < 1e-6, name


def test_psnr_uint8_batched_and_cap() -> None:
    rng = np.random.default_rng(2)
    a = rng.integers(0, 256, (4, 16, 16, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (4, 16, 16, 3), dtype=np.uint8)
    got = psnr(b, a)
    ref = [skm.peak_signal_noise_ratio(a[i], b[i], data_range=255) for i in range(4)]
    np.testing.assert_allclose(got, ref, atol=1e-6)
    same = psnr(a, a)
    assert np.all(same == PSNR_CAP_DB) and np.isfinite(np.mean(same))


# ---------------------------------------------------------------------------------------- motion region
def test_disk_footprint() -> None:
    assert disk(0).sum() == 1
    assert disk(1).sum() == 5  # plus shape
    assert disk(4).sum() == 49  # integer points with dy^2 + dx^2 <= 16


def test_motion_region_single_pixel_grows_to_disk() -> None:
    masks = np.zeros((3, 32, 32), dtype=bool)
    masks[1, 10, 20] = True
    region = motion_region(masks, radius=4)
    assert region.sum() == 49
    yy, xx = np.nonzero(region)
    assert np.all((yy - 10) ** 2 + (xx - 20) ** 2 <= 16)
    assert region[10, 24] and region[14, 20] and not region[13, 23]  # 3^2 + 3^2 = 18 > 16
    assert motion_region(masks, radius=0).sum() == 1


def test_motion_region_union_over_frames() -> None:
    masks = np.zeros((2, 16, 16), dtype=bool)
    masks[0, 2, 2] = True
    masks[1, 12, 12] = True
    assert motion_region(masks, radius=1).sum() == 10


def test_motion_psnr_static_clip_is_none() -> None:
    rng = np.random.default_rng(3)
    pred = rng.integers(0, 256, (4, 16, 16, 3), dtype=np.uint8)
    gt = rng.integers(0, 256, (4, 16, 16, 3), dtype=np.uint8)
    region = motion_region(np.zeros((9, 16, 16), dtype=bool))
    assert not region.any()
    assert motion_psnr(pred, gt, region) is None
    assert frame_metrics(pred, gt, region)["motion_psnr"] is None
    assert clip_metrics(pred, gt, region)["motion_psnr"] is None


def test_motion_psnr_uses_region_pixels_only() -> None:
    gt = np.zeros((2, 8, 8, 3))
    pred = gt.copy()
    pred[:, :, 4:] = 1.0  # error only in the right half
    left = np.zeros((8, 8), dtype=bool)
    left[:, :4] = True
    assert np.all(motion_psnr(pred, gt, left) == PSNR_CAP_DB)
    one = np.zeros((8, 8), dtype=bool)
    one[0, 7] = True
    pred[:, 0, 7] = [0.1, 0.1, 0.1]
    np.testing.assert_allclose(motion_psnr(pred, gt, one), 20.0)  # MSE 0.01 -> 20 dB


# ------------------------------------------------------------------------------------ trajectory error
def test_trajectory_error_hand_computed() -> None:
    gt = np.zeros((2, 2, 2, 2))
    pred = np.zeros((2, 2, 2, 2))
    pred[0, 0, 0] = [3, 4]  # 5
    pred[0, 1, 1] = [0, 1]  # 1
    pred[1, :, :] = [1, 0]  # 1 everywhere
    np.testing.assert_allclose(trajectory_error(pred, gt), [6 / 4, 1.0])
    presence = np.array([[1, 0], [1, 1]], dtype=float)[:, None, :]  # window 0: slot 1 absent
    np.testing.assert_allclose(trajectory_error(pred, gt, presence), [5 / 2, 1.0])
    err = trajectory_error(pred, gt, np.zeros((2, 2, 2)))
    assert np.isnan(err).all()  # documented: no present slot -> NaN


def test_persistence_and_reduction() -> None:
    last = np.array([[[1.0, 1.0]]])  # (N=1, K=1, 2)
    base = persistence_baseline(last, 3)
    assert base.shape == (1, 3, 1, 2)
    gt = np.array([[[[1.0, 2.0]], [[1.0, 3.0]], [[1.0, 4.0]]]])  # moves 1 px per step
    e_pers = float(trajectory_error(base, gt).mean())  # (1 + 2 + 3) / 3 = 2
    assert e_pers == pytest.approx(2.0)
    assert reduction_pct(0.5, e_pers) == pytest.approx(75.0)
    assert reduction_pct(3.0, 2.0) == pytest.approx(-50.0)
    with pytest.raises(ValueError):
        reduction_pct(1.0, 0.0)


# ----------------------------------------------------------------------------------------- aggregation
def test_clip_metrics_mean_over_future_frames_and_clips() -> None:
    gt = np.zeros((2, 16, 16, 3))
    pred = gt.copy()
    pred[0] += 0.1  # frame 0: 20 dB; frame 1: identical -> cap
    region = np.ones((16, 16), dtype=bool)
    fm = frame_metrics(pred, gt, region)
    np.testing.assert_allclose(fm["psnr"], [20.0, PSNR_CAP_DB])
    cm = clip_metrics(pred, gt, region)
    assert cm["psnr"] == pytest.approx((20.0 + PSNR_CAP_DB) / 2)
    assert cm["lpips"] is None
    static = clip_metrics(pred, gt, np.zeros((16, 16), dtype=bool))
    agg = mean_over_clips([cm, static])
    assert agg["n_clips"] == 2 and agg["psnr_n"] == 2
    assert agg["motion_psnr"] == pytest.approx(cm["motion_psnr"]) and agg["motion_psnr_n"] == 1
    assert agg["lpips"] is None and agg["lpips_n"] == 0


# ---------------------------------------------------------------------------------------------- LPIPS
class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


def test_restricted_unpickler_refuses_os_system(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    payload = pickle.dumps({"Conv_0": _Evil(marker)})
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        lp.restricted_load(payload)
    assert not marker.exists()
    with pytest.raises(pickle.UnpicklingError):
        lp.restricted_load(pickle.dumps({"k": np.array([object()], dtype=object)}))
    ok = lp.restricted_load(pickle.dumps({"a": {"kernel": np.ones((2, 2), np.float32)}}))
    assert ok["a"]["kernel"].shape == (2, 2)


def test_lpips_missing_weights_is_none_with_reason(tmp_path: Path) -> None:
    assert lp.load_lpips("alex", weights_dir=tmp_path) is None
    reason = lp.lpips_unavailable_reason("alex", weights_dir=tmp_path)
    assert reason is not None and "alexnet.ckpt" in reason
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "alexnet.ckpt").write_bytes(pickle.dumps({"x": _Evil(tmp_path / "pwned2")}))
    assert lp.load_lpips("alex", weights_dir=bad) is None
    assert "refusing" in (lp.lpips_unavailable_reason("alex", weights_dir=bad) or "")
    assert not (tmp_path / "pwned2").exists()


@pytest.fixture(scope="module")
def lpips_alex() -> lp.LPIPSMetric:
    m = lp.load_lpips("alex")
    if m is None:
        pytest.skip(str(lp.lpips_unavailable_reason("alex")))
    return m


def test_lpips_identical_zero_and_monotone_in_noise(lpips_alex: lp.LPIPSMetric) -> None:
    rng = np.random.default_rng(4)
    img = _structured(64, 64)
    u8 = (img * 255).round().astype(np.uint8)
    assert np.all(lpips_alex(np.stack([u8, u8]), np.stack([u8, u8])) == 0.0)
    vals = []
    for sigma in (0.01, 0.03, 0.1, 0.3):
        noisy = np.clip(img + sigma * rng.standard_normal(img.shape), 0, 1)
        vals.append(float(lpips_alex(u8, (noisy * 255).round().astype(np.uint8))[0]))
    assert vals[0] > 0 and all(a < b for a, b in itertools.pairwise(vals)), vals
    assert "alexnet" in lpips_alex.backbone and lp.load_lpips("alex") is lpips_alex  # cached


def test_lpips_heads_equal_lpips_package(lpips_alex: lp.LPIPSMetric) -> None:
    torch = pytest.importorskip("torch")
    path = Path(pytest.importorskip("lpips").__file__).parent / "weights" / "v0.1" / "alex.pth"
    sd = torch.load(path, map_location="cpu", weights_only=True)
    for k, lin in enumerate(lpips_alex.model.lins):
        assert torch.equal(lin.model[-1].weight, sd[f"lin{k}.model.1.weight"])


def test_worse_pixel_fraction_counts_only_real_losses() -> None:
    from acrossvam_core.common.metrics import WORSE_MARGIN, worse_pixel_fraction

    gt = np.full((2, 8, 8, 3), 100, np.uint8)
    pers = gt.copy()
    pers[:, :4] = 120  # persistence is off by 20 on the top half
    pred = gt.copy()
    pred[0, 6:] = 100 + WORSE_MARGIN  # frame 0: within the margin of persistence's (exact) bottom rows
    pred[1, 6:] = 110  # frame 1: clearly worse on the bottom two rows (a quarter of the frame)
    pred[1, :4] = 115  # ...and better than persistence on the top half (not counted)
    assert worse_pixel_fraction(pred, pers, gt).tolist() == [0.0, 0.25]
    assert worse_pixel_fraction(pers, pers, gt).tolist() == [0.0, 0.0]
