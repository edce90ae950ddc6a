"""OFT K/V reuse: the fused patches' rows skip the bidirectional decoder, their K/V the cache's. Exact when
nothing changed since the cache was written; an approximation as soon as any other row changes."""

from __future__ import annotations

import pytest
import torch

from ttf_vla.fusion import CameraFusion, preset
from ttf_vla.models.oft import KVReuse

torch.set_num_threads(1)


def fusion():
    return CameraFusion(preset("libero"), ("primary", "wrist"))


@torch.no_grad()
def test_a_keyframe_runs_every_row_and_a_still_scene_reuses_exactly(oft, inputs) -> None:
    pixel_values, ids, proprio = inputs
    reuse, state = KVReuse(), fusion()
    first = oft.model.step(pixel_values, ids, proprio, state, reuse=reuse)
    assert torch.equal(first.actions, oft.model.predict(pixel_values, ids, proprio)) and reuse.skipped == 0
    second = oft.model.step(pixel_values, ids, proprio, state, reuse=reuse)  # nothing moved
    fused = sum(int((~step.recompute["dino"] & ~step.recompute["siglip"]).sum()) for step in second.fusion.values())
    assert reuse.skipped == fused == 2 * (256 - 70)  # all but each camera's attention top-k
    torch.testing.assert_close(second.actions, first.actions, atol=1e-5, rtol=0)


@torch.no_grad()
def test_reuse_is_an_approximation_once_another_row_changes(oft, inputs) -> None:
    pixel_values, ids, proprio = inputs
    reuse, with_reuse, without = KVReuse(), fusion(), fusion()
    for state, r in ((with_reuse, reuse), (without, None)):
        oft.model.step(pixel_values, ids, proprio, state, reuse=r)
    moved = proprio + 0.5  # the proprio token changes; the cameras stay
    approximate = oft.model.step(pixel_values, ids, moved, with_reuse, reuse=reuse).actions
    exact = oft.model.step(pixel_values, ids, moved, without).actions  # the same fused tokens, every row run
    assert reuse.skipped > 0 and (approximate - exact).abs().max() > 1e-4
    # A keyframe starts over: every row runs again.
    for _ in range(2):
        oft.model.step(pixel_values, ids, moved, with_reuse, reuse=reuse)
    assert reuse.skipped == 0


def test_bad_calls_are_refused(oft, inputs) -> None:
    pixel_values, ids, proprio = inputs
    with pytest.raises(ValueError, match="it needs the TTF state"):
        oft.model.step(pixel_values, ids, proprio, reuse=KVReuse())
    state = fusion()
    oft.model.step(pixel_values, ids, proprio, state)  # a keyframe without reuse: no cache written
    with pytest.raises(RuntimeError, match="no cache from an earlier one"):
        oft.model.step(pixel_values, ids, proprio, state, reuse=KVReuse())
    with pytest.raises(ValueError, match="batch 1"):
        oft.model.step(pixel_values.expand(2, -1, -1, -1), ids.expand(2, -1), proprio.expand(2, -1), fusion(), reuse=KVReuse())
    with pytest.raises(ValueError, match="positions= reads the other rows' K/V from a cache"):
        oft.model.decode_actions(torch.zeros(1, 600, 64), ids.shape[1], positions=torch.arange(600))
