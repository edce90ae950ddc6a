"""VLA-Cache's selection rules against values computed by hand on small tensors."""

import math

import pytest
import torch

from ttf_vla.reuse import (
    attention_entropy,
    drop_counts,
    mask_to_positions,
    patch_cosine_similarity,
    patchify,
    reusable_mask,
    reuse_schedule,
    static_patch_mask,
)


def frame(patches: list[list[float]]) -> torch.Tensor:
    """A [1, 3, 2, 4] image of two 2x2 patches (patch_size 2, grid 1x2), each given as 12 values in
    (row, col, channel) order."""
    image = torch.zeros(1, 3, 2, 4)
    for p, values in enumerate(patches):
        v = torch.tensor(values).reshape(2, 2, 3)  # row, col, channel
        image[0, :, :, 2 * p : 2 * p + 2] = v.permute(2, 0, 1)
    return image


def test_patchify_flattens_each_block_row_col_channel():
    a = [float(i) for i in range(12)]
    b = [float(100 + i) for i in range(12)]
    assert patchify(frame([a, b]), 2).tolist() == [[a, b]]
    with pytest.raises(ValueError, match="whole number"):
        patchify(torch.zeros(1, 3, 5, 4), 2)


def test_cosine_similarity_matches_hand_values():
    one = [1.0] + [0.0] * 11
    diagonal = [1.0, 1.0] + [0.0] * 10
    bright = [2.0 * x for x in diagonal]
    current = frame([diagonal, bright])
    previous = frame([one, diagonal])
    sim = patch_cosine_similarity(current, previous, 2)
    # <(1,1,0..), (1,0,..)> / (sqrt2 * 1) = 1/sqrt2; a pure brightness scaling keeps cosine 1.
    torch.testing.assert_close(sim, torch.tensor([[1 / math.sqrt(2), 1.0]]), rtol=0, atol=1e-7)
    # An all-black patch that stays black is not static (0 / (0 + 1e-8)), as in VLA-Cache.
    black = frame([[0.0] * 12, diagonal])
    assert patch_cosine_similarity(black, black, 2)[0, 0] == 0


def test_static_selection_threshold_then_topk_with_ties_to_the_lower_index():
    sim = torch.tensor([[0.999, 0.9959, 1.0, 0.996, 0.999, 0.997]])
    assert static_patch_mask(sim, 0.996, 10).tolist() == [[True, False, True, True, True, True]]
    # top 3 by similarity: 1.0 (2), then the tie 0.999 at 0 and 4 -> both, 0.997 dropped
    assert static_patch_mask(sim, 0.996, 3).tolist() == [[True, False, True, False, True, False]]
    # top 2: 1.0, then the tie 0.999 goes to the lower index 0
    assert static_patch_mask(sim, 0.996, 2).tolist() == [[True, False, True, False, False, False]]
    assert static_patch_mask(sim, 0.9999999, 130)[0].nonzero().flatten().tolist() == [2]  # only the exact 1.0
    assert not static_patch_mask(sim, 0.996, 0).any()


def test_eviction_removes_the_most_important_and_positions_are_sorted_plus_one():
    static = torch.tensor([[True, True, False, True, True]])
    importance = torch.tensor([[0.1, 0.5, 0.9, 0.5, 0.0]])
    reusable = reusable_mask(static, importance, 2)  # top 2: patch 2, then the tie 0.5 -> patch 1
    assert reusable.tolist() == [[True, False, False, True, True]]
    assert mask_to_positions(reusable[0], 1).tolist() == [1, 4, 5]
    assert mask_to_positions(torch.zeros(5, dtype=torch.bool), 1).tolist() == []


def test_attention_entropy_hand_values():
    # one head: a one-hot row (entropy 0) and a uniform row over 2 keys (entropy log 2)
    probs = torch.tensor([[[[1.0, 0.0], [0.5, 0.5]]]])
    torch.testing.assert_close(attention_entropy(probs), torch.tensor([math.log(2) / 2]), rtol=0, atol=1e-6)
    # two heads are averaged first: (one-hot left + one-hot right) / 2 = uniform -> log 2
    probs = torch.tensor([[[[1.0, 0.0]], [[0.0, 1.0]]]])
    torch.testing.assert_close(attention_entropy(probs), torch.tensor([math.log(2)]), rtol=0, atol=1e-6)
    # rows are re-normalised: [2, 2] counts as [0.5, 0.5]
    torch.testing.assert_close(attention_entropy(torch.tensor([[[[2.0, 2.0]]]])), torch.tensor([math.log(2)]), rtol=0, atol=1e-6)


def test_reuse_schedule_min_max_then_damped_increases():
    entropies = torch.tensor([4.0, 2.0, 3.0, 0.0, 1.0])
    # normalised: 1, .5, .75, 0, .25 -> reuse 0, .5, .25, 1, .75
    # damping: l1: 0 + .55 * .5 = .275; l2: .25 < .275 kept; l3: .25 + .55 * .75 = .6625; l4: .75 > .6625 -> .6625 + .55 * .0875
    expected = [0.0, 0.275, 0.25, 0.6625, 0.6625 + 0.55 * 0.0875]
    torch.testing.assert_close(reuse_schedule(entropies, 0.55), torch.tensor(expected), rtol=0, atol=1e-6)
    torch.testing.assert_close(reuse_schedule(entropies, 1.0), torch.tensor([0.0, 0.5, 0.25, 1.0, 0.75]), rtol=0, atol=1e-6)
    # constant entropy: every layer normalises to 0 -> reuse 1 everywhere
    torch.testing.assert_close(reuse_schedule(torch.full((3,), 2.0), 0.55), torch.ones(3), rtol=0, atol=1e-6)


def test_drop_counts_at_least_one_monotone_and_empty():
    schedule = torch.tensor([0.9, 0.9, 0.0, 0.5, 0.3, 0.8])
    # layer 2: max(1, int(0 * 10)) = 1; layer 3: 5; layer 4: int(3) < 5 stays 5; layer 5: 8
    assert drop_counts(schedule, (2, 3, 4, 5), 10) == {2: 1, 3: 5, 4: 5, 5: 8}
    assert drop_counts(schedule, (0,), 1) == {0: 1}
    assert drop_counts(schedule, (2, 3), 0) == {}  # nothing reusable: no reuse (the fork crashes here)
    with pytest.raises(ValueError, match="outside the schedule"):
        drop_counts(schedule, (6,), 3)
