"""Identity alignment: Hungarian matching undoes any per-frame permutation of proposals."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from acrossvam_core.model.alignment import (
    align_particles,
    align_sequence,
    alignment_cost,
    match,
    sequence_permutations,
)
from acrossvam_core.model.particles import Particles


def _tracks(rng: np.random.Generator, t: int, k: int, app_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Well-separated particles (pairwise centre distance >= 0.25, extents 0.05-0.15) moving < 0.01/step."""
    while True:
        pos0 = rng.uniform(0.1, 0.9, size=(k, 2))
        dist = np.linalg.norm(pos0[:, None] - pos0[None], axis=-1) + np.eye(k)
        if dist.min() >= 0.25:
            break
    vel = rng.uniform(-0.01, 0.01, size=(k, 2)) / np.sqrt(2)
    scale = rng.uniform(0.05, 0.15, size=(k, 2))
    geo = np.zeros((t, k, 6))
    for i in range(t):
        geo[i, :, 0:2] = pos0 + i * vel
        geo[i, :, 2:4] = scale * (1 + 0.01 * i)
        geo[i, :, 4] = 1.0 + 0.1 * np.arange(k)
        geo[i, :, 5] = 1.0
    app = np.broadcast_to(rng.standard_normal((1, k, app_dim)), (t, k, app_dim))
    app = app + 0.01 * rng.standard_normal((t, k, app_dim))
    return geo, app


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(2, 5),
    t=st.integers(2, 9),
    use_app=st.booleans(),
    data=st.data(),
)
def test_permuting_proposals_is_undone_exactly(
    seed: int, k: int, t: int, use_app: bool, data: st.DataObject
) -> None:
    rng = np.random.default_rng(seed)
    geo, app = _tracks(rng, t, k, app_dim=8)
    perms = [list(range(k))] + [data.draw(st.permutations(range(k))) for _ in range(t - 1)]
    shuffled_geo = np.stack([geo[i][perms[i]] for i in range(t)])
    shuffled_app = np.stack([app[i][perms[i]] for i in range(t)])
    out_geo, out_app, used = align_sequence(
        shuffled_geo, shuffled_app if use_app else None, lambda_p=1.0, lambda_a=0.5 if use_app else 0.0
    )
    np.testing.assert_array_equal(out_geo, geo)
    if use_app:
        np.testing.assert_array_equal(out_app, app)
    for i in range(t):  # used[i] maps track -> shuffled index, i.e. inverts perms[i]
        np.testing.assert_array_equal(np.asarray(perms[i])[used[i]], np.arange(k))


def test_appearance_disambiguates_crossing_particles() -> None:
    pos = np.array([[0.5, 0.5], [0.5, 0.5]])
    scale = np.full((2, 2), 0.1)
    prev_app = np.array([[1.0, 0.0], [0.0, 1.0]])
    cur_app = prev_app[::-1].copy()
    cost = alignment_cost(pos, scale, prev_app, pos, scale, cur_app, 1.0, 1.0)
    assert match(cost).tolist() == [1, 0]


def test_cost_matches_formula() -> None:
    prev_pos = np.array([[0.2, 0.2], [0.8, 0.8]])
    prev_scale = np.array([[0.1, 0.2], [0.2, 0.2]])
    cur_pos = np.array([[0.8, 0.7], [0.3, 0.2]])
    cur_scale = np.array([[0.2, 0.2], [0.1, 0.2]])
    prev_app = np.array([[1.0, 0.0], [0.0, 2.0]])
    cur_app = np.array([[0.0, 1.0], [3.0, 3.0]])
    cost = alignment_cost(prev_pos, prev_scale, prev_app, cur_pos, cur_scale, cur_app, 2.0, 0.5)
    # pair (0, 1): displacement (-0.1, 0) over mean scale (0.1, 0.2) -> 1.0; cos = 1/sqrt(2)
    assert cost[0, 1] == pytest.approx(2.0 * 1.0 + 0.5 * (1 - 1 / np.sqrt(2)), rel=1e-5)
    assert cost.shape == (2, 2)
    assert match(cost).tolist() == [1, 0]


def test_torch_inputs_and_no_appearance() -> None:
    rng = np.random.default_rng(3)
    geo, _ = _tracks(rng, 5, 3, app_dim=4)
    shuffled = torch.tensor(np.stack([geo[0]] + [geo[i][[2, 0, 1]] for i in range(1, 5)]))
    out, app, _ = align_sequence(shuffled, None)
    assert isinstance(out, torch.Tensor) and app is None
    assert torch.equal(out, torch.tensor(geo))


def test_fixed_ids_bypass_is_identity() -> None:
    geo = np.random.default_rng(0).uniform(size=(4, 3, 6))
    perms = sequence_permutations(geo, fixed_ids=True)
    assert (perms == np.arange(3)).all()
    out, _, _ = align_sequence(geo, None, fixed_ids=True)
    assert out is geo
    parts = Particles(geometry=torch.rand(2, 4, 3, 6))
    assert align_particles(parts, fixed_ids=True) is parts


def test_align_particles_batch() -> None:
    rng = np.random.default_rng(7)
    geos, apps = zip(*(_tracks(rng, 6, 3, app_dim=5) for _ in range(2)), strict=True)
    truth = Particles(geometry=torch.tensor(np.stack(geos)), appearance=torch.tensor(np.stack(apps)))
    order = [[0, 1, 2], [1, 2, 0], [2, 1, 0], [0, 2, 1], [1, 0, 2], [2, 0, 1]]
    idx = torch.tensor(order)
    t_idx = torch.arange(6)[:, None]
    shuffled = Particles(geometry=truth.geometry[:, t_idx, idx], appearance=truth.appearance[:, t_idx, idx])
    out = align_particles(shuffled)
    assert torch.equal(out.geometry, truth.geometry)
    assert out.appearance is not None and torch.equal(out.appearance, truth.appearance)


def test_match_rejects_bad_costs() -> None:
    with pytest.raises(ValueError):
        match(np.zeros((2, 3)))
    with pytest.raises(ValueError):
        match(np.array([[0.0, np.nan], [1.0, 0.0]]))
