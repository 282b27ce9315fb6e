"""Proposals, tracking and identity scores on real SimVRS masks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from acrossvam_core.data import open_dataset
from acrossvam_core.model.geometry import mask_geometry
from acrossvam_core.model.particles import K
from acrossvam_core.model.proposals import ProposalConfig, ProposalEncoder, ProposalOutput, proposal_loss
from acrossvam_core.model.tracking import Proposals, identity_scores, proposal_geometry, track


def _oracle_proposals(masks: np.ndarray, depth: np.ndarray, rng: np.random.Generator) -> Proposals:
    """Proposals made from a clip's true masks, with noisy label scores and 3 distractor blobs."""
    t, k, h, w = masks.shape
    blobs = np.zeros((t, 3, h, w), dtype=np.float32)
    for j in range(3):  # distractors drift across the image
        y, x = rng.integers(10, h - 20), rng.integers(10, w - 20)
        for i in range(t):
            blobs[i, j, y + i : y + i + 8, x : x + 8] = 1.0
    soft = np.concatenate([masks.astype(np.float32), blobs], 1)
    labels = np.full((t, k + 3, k + 1), 0.02, dtype=np.float32)
    labels[:, np.arange(k), np.arange(k)] = 0.6 + 0.3 * rng.random((t, k))
    labels[:, k:, k] = 0.9
    labels /= labels.sum(-1, keepdims=True)
    d = np.concatenate([np.nan_to_num(mask_geometry(masks, depth)[..., 4]), np.ones((t, 3))], 1)
    return Proposals(soft, labels, d, proposal_geometry(soft, d), None)


@pytest.fixture(scope="module")
def clip(simvrs_small: Path):  # type: ignore[no-untyped-def]
    ds = open_dataset(simvrs_small)
    return next(c for c in ds if c.robot == "panda")


def test_tracking_names_oracle_proposals_and_undoes_permutations(clip) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    props = _oracle_proposals(clip.masks, clip.depth, rng)
    base = track(props)
    assert np.array_equal(base.masks, clip.masks)  # robot, arm, gripper in the mask path's order
    perms = np.stack([rng.permutation(props.masks.shape[1]) for _ in range(props.masks.shape[0])])
    shuffled = track(props.permuted(perms))
    assert np.array_equal(shuffled.masks, base.masks)
    assert np.allclose(shuffled.geometry, base.geometry)
    # The chosen proposal indices point back at the same proposals before shuffling.
    assert np.array_equal(
        perms[np.arange(len(perms))[:, None], shuffled.proposal_index()], base.proposal_index()
    )
    scores = identity_scores(shuffled.masks, clip.masks)
    assert scores.switches == 0 and scores.label_accuracy == 1.0 and scores.mean_iou == pytest.approx(1.0)


def test_identity_switches_count_a_swap(clip) -> None:  # type: ignore[no-untyped-def]
    masks = clip.masks.copy()
    t = masks.shape[0]
    swapped = masks.copy()
    swapped[t // 2 :, [1, 2]] = masks[t // 2 :, [2, 1]]  # arm and gripper tracks swap half-way
    scores = identity_scores(swapped, masks)
    assert scores.switches == 2
    assert scores.label_accuracy == pytest.approx(1 - (t - t // 2) * 2 / (3 * t), abs=1e-6)


def test_geometry_from_part_depth_and_hidden_parts() -> None:
    masks = np.zeros((3, K, 16, 16), dtype=bool)
    masks[:, 0, 4:8, 4:8] = True
    masks[0, 2, 10:12, 10:12] = True  # gripper visible only in frame 0
    g = mask_geometry(masks, part_depth=np.array([[1.0, 9.0, 2.0]] * 3))
    assert np.allclose(g[:, 0, 4], 1.0)
    assert np.allclose(g[:, 2, 4], 2.0) and g[1, 2, 5] == 0.0  # filled from frame 0, presence 0
    assert g[0, 2, 0] == pytest.approx(11 / 16)


def test_set_loss_is_invariant_to_proposal_order(clip) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    enc = ProposalEncoder(ProposalConfig(slots=5, widths=(8, 16, 16, 16), width=16, layers=1, heads=2), 8)
    frames = torch.from_numpy(clip.frames[:4]).permute(0, 3, 1, 2).float() / 255
    masks = torch.from_numpy(clip.masks[:4])
    depth = torch.from_numpy(mask_geometry(clip.masks[:4], clip.depth[:4])[..., 4])
    out = enc(frames)
    loss, _ = proposal_loss(out, masks, depth)
    perm = torch.randperm(5)
    shuffled = ProposalOutput(out.mask_logits[:, perm], out.label_logits[:, perm], out.depth[:, perm])
    loss2, _ = proposal_loss(shuffled, masks, depth)
    assert loss.item() == pytest.approx(loss2.item(), rel=1e-5)
    loss.backward()
    assert all(p.grad is not None for p in (enc.queries, enc.l1[0].weight))


def test_committed_encoder_names_parts_like_the_masks(simvrs_small: Path) -> None:
    """The committed checkpoint's proposal encoder on easy SimVRS clips (the small preset's test split,
    single-arm robots): both paths give the same robot/arm/gripper labels, with no identity switch."""
    from acrossvam_core.model.world_model import load_checkpoint
    from acrossvam_core.sources import source_particles

    model = load_checkpoint(Path(__file__).parents[1] / "checkpoints" / "simvrs-default").model
    clips = [c for c in open_dataset(simvrs_small).split("test") if c.robot != "aloha"]
    assert clips
    for clip in clips:
        sourced = source_particles(model, clip, clip.frames.shape[0], "proposals")
        assert sourced.source == "proposals" and sourced.tracks is not None
        scores = identity_scores(sourced.masks, clip.masks)
        assert scores.switches == 0, clip.clip_id
        assert scores.label_accuracy >= 0.9, (clip.clip_id, scores.label_accuracy)
        assert scores.mean_iou >= 0.4, (clip.clip_id, scores.mean_iou)
