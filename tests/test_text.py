"""Text towers: real MiniLM offline, OpenCLIP text-only loading and fast failure, random labels, cache."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.model.text import (
    MiniLMTower,
    OpenCLIPTower,
    RandomLabelTower,
    TextEmbeddingCache,
    TextTower,
    TextTowerUnavailable,
    build_text_tower,
)

ODD_TEXTS = ["", "   ", "move the gripper left " * 500, "x" * 10_000, "déplacer la pince ⟶ gauche"]


class CountingTower:
    tower_id = "counting"
    dim = 4

    def __init__(self) -> None:
        self.calls: list[list[str]] = []

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        self.calls.append(list(texts))
        return RandomLabelTower(dim=4).encode(texts)


@pytest.fixture(scope="module")
def minilm() -> MiniLMTower:
    return MiniLMTower()


def test_minilm_real_embeddings(minilm: MiniLMTower) -> None:
    assert isinstance(minilm, TextTower) and minilm.tower_id == "minilm"
    e = minilm.encode(["move left", "move right", "move left"])
    assert e.shape == (3, 384) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-4)
    assert not np.allclose(e[0], e[1])
    assert 0.5 < float(e[0] @ e[1]) < 0.9999  # related but different instructions
    np.testing.assert_array_equal(e[0], e[2])
    assert minilm.encode([]).shape == (0, 384)


def test_minilm_odd_strings(minilm: MiniLMTower) -> None:
    e = minilm.encode(ODD_TEXTS)
    assert e.shape == (len(ODD_TEXTS), 384) and np.isfinite(e).all()


def test_openclip_without_weights_fails_fast(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ACROSSVAM_OPENCLIP_WEIGHTS", raising=False)
    for weights in (None, str(tmp_path / "nope.bin"), str(tmp_path)):
        start = time.perf_counter()
        with pytest.raises(TextTowerUnavailable, match="weights"):
            build_text_tower("openclip-convnext_large_d_320", weights=weights)
        assert time.perf_counter() - start < 2.0


def test_openclip_fails_fast_in_fresh_process() -> None:
    """No open_clip import, no network: the error comes before either (fresh interpreter)."""
    code = (
        "import sys, time\n"
        "from acrossvam_core.model.text import OpenCLIPTower, TextTowerUnavailable\n"
        "t = time.perf_counter()\n"
        "try:\n    OpenCLIPTower()\nexcept TextTowerUnavailable as e:\n    print(time.perf_counter() - t)\n"
        "assert 'open_clip' not in sys.modules\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "ACROSSVAM_OPENCLIP_WEIGHTS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    assert float(out.stdout.strip()) < 2.0


@pytest.mark.slow
def test_openclip_text_only_matches_full_model(tmp_path: Path) -> None:
    """The text-only path equals CLIP.encode_text of the full model (same weights, small architecture)."""
    import open_clip
    import torch
    from safetensors.torch import save_file

    torch.manual_seed(0)
    full = open_clip.create_model("ViT-S-32", pretrained=None).eval()
    save_file(
        {k: v.contiguous() for k, v in full.state_dict().items()},
        str(tmp_path / "open_clip_model.safetensors"),
    )
    tower = OpenCLIPTower(tmp_path, model_name="ViT-S-32")  # a folder holding the file works too
    assert not hasattr(tower.model, "visual") and tower.dim == 384
    texts = ["move the gripper left", "open the gripper", "", "   "]
    with torch.no_grad():
        ref = full.encode_text(open_clip.get_tokenizer("ViT-S-32")(texts), normalize=True).numpy()
    np.testing.assert_allclose(tower.encode(texts), ref, atol=1e-5)
    long = tower.encode(["x " * 5000, "y" * 10_000])
    assert long.shape == (2, 384) and np.isfinite(long).all()


def test_random_label_tower_is_deterministic() -> None:
    a = RandomLabelTower(dim=16).encode(["move left", "move right", "", "move left"])
    b = RandomLabelTower(dim=16).encode(["move left"])
    assert a.shape == (4, 16) and a.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[0], a[3])
    assert not np.allclose(a[0], a[1])
    assert build_text_tower("random-label", dim=8).dim == 8
    with pytest.raises(ValueError):
        build_text_tower("nope")


def test_cache_hits_are_identical_and_batch_only_misses(tmp_path: Path) -> None:
    tower = CountingTower()
    cache = TextEmbeddingCache(tower)
    first = cache.encode(["a", "b", "a"])
    second = cache.encode(["b", "c", "a"])
    assert tower.calls == [["a", "b"], ["c"]]
    np.testing.assert_array_equal(first[1], second[0])
    np.testing.assert_array_equal(first[0], second[2])
    second[0] = 0.0  # callers get copies
    np.testing.assert_array_equal(cache.encode(["b"])[0], first[1])
    assert cache.hits == 4 and cache.misses == 3  # a repeat inside one call is a hit
    assert cache.encode([]).shape == (0, 4)


def test_cache_on_disk(tmp_path: Path) -> None:
    texts = ["move left", "", "x" * 10_000, 'quote " and \\ back']
    cache = TextEmbeddingCache(CountingTower(), folder=tmp_path)
    ref = cache.encode(texts)
    assert cache.path is not None and cache.path.is_file()
    again_tower = CountingTower()
    again = TextEmbeddingCache(again_tower, folder=tmp_path)
    np.testing.assert_array_equal(again.encode(texts), ref)
    assert again_tower.calls == []
    other = RandomLabelTower(dim=4)
    other.tower_id = "counting"  # same id, different width -> refused
    other.dim = 5
    with pytest.raises(ValueError, match="delete"):
        TextEmbeddingCache(other, folder=tmp_path)
