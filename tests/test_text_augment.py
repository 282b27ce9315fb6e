"""Training-time text inputs of the dynamics: paraphrase augmentation and text dropout.

Paraphrases are drawn only among the in-template phrasings of a clip's own task (never another
intent, never a held-out phrasing); dropout feeds the text tower's embedding of the empty string;
the recipe each dynamics run trained with is recorded where evaluation reads budgets.
"""

from __future__ import annotations

import numpy as np
import torch

from acrossvam_core.data.simvrs import instructions as ins
from acrossvam_core.train.stages import TextVariants, TrajectoryBank, phrasings


def _bank(n: int = 6, dim: int = 4) -> TrajectoryBank:
    table = torch.arange(10 * dim, dtype=torch.float32).view(10, dim)
    index = torch.tensor([[0, 1, 2], [3, 3, 3], [4, 5, 4], [6, 7, 8], [9, 9, 9], [1, 2, 1]])
    counts = torch.tensor([3, 1, 2, 3, 1, 2])
    return TrajectoryBank(
        [str(i) for i in range(n)],
        torch.zeros(n, 9, 3, 6),
        table[index[:, 0]],
        TextVariants(table, index, counts),
        torch.full((dim,), -1.0),
    )


def test_variants_draw_only_a_clips_own_phrasings() -> None:
    bank = _bank()
    assert bank.variants is not None
    rng = np.random.default_rng(0)
    seen: dict[int, set[int]] = {i: set() for i in range(6)}
    for _ in range(200):
        idx = torch.arange(6)
        e, _ = bank.text(idx, rng)
        for i in range(6):
            row = int((bank.variants.table == e[i]).all(dim=1).nonzero()[0])
            seen[i].add(row)
    want = {0: {0, 1, 2}, 1: {3}, 2: {4, 5}, 3: {6, 7, 8}, 4: {9}, 5: {1, 2}}
    assert seen == want  # every real phrasing drawn, padding never adds one


def test_text_dropout_feeds_the_empty_instruction() -> None:
    bank, rng = _bank(), np.random.default_rng(1)
    idx = torch.arange(6).repeat(50)
    assert bank.empty is not None
    all_dropped, _ = bank.text(idx, rng, dropout=0.999999)
    assert (all_dropped == bank.empty).all()
    none, _ = bank.text(idx, rng, dropout=0.0)
    assert not (none == bank.empty).all(dim=1).any()
    some = (bank.text(idx, rng, dropout=0.25)[0] == bank.empty).all(dim=1).float().mean()
    assert 0.15 < float(some) < 0.35


def test_phrasings_keep_the_intent_and_the_form() -> None:
    task = {"skill": "move", "direction": "left", "speed": "slow", "distance": "short"}
    single = ins.paraphrases(task)[3]
    got = phrasings(single, task)
    assert got[0] == single and set(got) == set(ins.paraphrases(task))
    assert all(ins.parse_instruction(t) == task for t in got)
    both = ins.paraphrases(task, bimanual=True)[0]
    assert set(phrasings(both, task)) == set(ins.paraphrases(task, bimanual=True))
    held = ins.paraphrases(task, heldout=True)[0]
    assert phrasings(held, task) == [held]  # a held-out text is never augmented into templates
    assert phrasings("pick up the cup", None) == ["pick up the cup"]
    assert phrasings("pick up the cup", {"skill": "teleport"}) == ["pick up the cup"]
