"""OFT's BOUNDS_Q99 normalisation of proprio in and actions out, as the reference computes them."""

from __future__ import annotations

import numpy as np
import pytest

from ttf_vla.models.oft import normalize_proprio, unnormalize_chunk

STATS = {
    "action": {"q01": [-1.0, 0.0, 0.0], "q99": [1.0, 2.0, 1.0], "mask": [True, True, False]},
    "proprio": {"q01": [0.0, -2.0], "q99": [1.0, 2.0]},
}


def test_unnormalize_is_the_references_with_its_epsilon_and_the_gripper_raw() -> None:
    chunk = np.array([[-1.0, 1.0, 0.25], [0.0, 0.0, 1.0]])
    out = unnormalize_chunk(chunk, STATS)
    expected = np.array([[-1.0, 2.0 + 1e-8, 0.25], [1e-8 / 2, 1.0 + 1e-8 / 2, 1.0]])
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-15)


def test_proprio_is_scaled_into_minus_one_one_and_clipped() -> None:
    out = normalize_proprio([[0.5, 2.0], [3.0, -9.0]], STATS)
    np.testing.assert_allclose(out, [[-1e-8, 1.0 - 5e-9], [1.0, -1.0]], rtol=0, atol=1e-15)  # the epsilon shows


def test_missing_or_misshaped_statistics_are_named() -> None:
    with pytest.raises(ValueError, match="no 'proprio' entry .* 'action' and 'proprio'"):
        normalize_proprio([0.0, 0.0], {"action": STATS["action"]})
    with pytest.raises(ValueError, match="proprio has 3 values, its statistics 2"):
        normalize_proprio([0.0, 0.0, 0.0], STATS)
    with pytest.raises(ValueError, match="actions have 7 values, their statistics 3"):
        unnormalize_chunk(np.zeros((8, 7)), STATS)
