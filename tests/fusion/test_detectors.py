import pytest
import torch

from ttf_vla.fusion import (
    combine_masks,
    fuse_tokens,
    grayscale,
    is_keyframe,
    patch_pixel_difference,
    pixel_change_mask,
    relevance_scores,
    topk_mask,
)


def frames(batch=1, size=56):
    base = torch.rand(batch, 3, size, size)
    return base, base.clone()


def test_changed_region_flips_exactly_its_patches():
    previous, current = frames(batch=2)
    # 56 px / 14 = 4x4 grid. Change patch (row 1, col 2) in image 0 and (3, 0) in image 1.
    current[0, :, 14:28, 28:42] += 0.5
    current[1, :, 42:56, 0:14] -= 0.5
    mask = pixel_change_mask(current, previous, tau=0.03, patch_size=14)
    assert mask.shape == (2, 16)
    assert torch.nonzero(mask[0]).flatten().tolist() == [1 * 4 + 2]
    assert torch.nonzero(mask[1]).flatten().tolist() == [3 * 4 + 0]


def test_threshold_is_strict_and_uses_luma_weights():
    previous = torch.zeros(1, 3, 14, 28)
    current = previous.clone()
    current[:, 0, :, :14] = 0.1  # red only: gray change 0.0299 in patch 0
    current[:, 1, :, 14:] = 0.1  # green only: gray change 0.0587 in patch 1
    diff = patch_pixel_difference(current, previous, 14)
    torch.testing.assert_close(diff, torch.tensor([[0.0299, 0.0587]]))
    at_red, at_green = diff[0].tolist()
    # Strict: a patch whose change equals tau is unchanged.
    assert pixel_change_mask(current, previous, tau=at_green, patch_size=14).tolist() == [[False, False]]
    assert pixel_change_mask(current, previous, tau=at_red, patch_size=14).tolist() == [[False, True]]


def test_grayscale_weights():
    image = torch.tensor([1.0, 2.0, 3.0]).reshape(1, 3, 1, 1)
    assert grayscale(image).item() == pytest.approx(0.299 + 2 * 0.587 + 3 * 0.114)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        grayscale(torch.zeros(3, 14, 14))
    with pytest.raises(ValueError, match="whole number"):
        patch_pixel_difference(torch.zeros(1, 3, 15, 14), torch.zeros(1, 3, 15, 14), 14)
    with pytest.raises(ValueError, match="differ in shape"):
        patch_pixel_difference(torch.zeros(1, 3, 14, 14), torch.zeros(1, 3, 28, 14), 14)


def test_topk_ties_go_to_lower_index():
    scores = torch.tensor([[0.1, 0.5, 0.5, 0.5, 0.9, 0.0]])
    assert torch.nonzero(topk_mask(scores, 3)[0]).flatten().tolist() == [1, 2, 4]
    assert torch.nonzero(topk_mask(torch.zeros(1, 8), 3)[0]).flatten().tolist() == [0, 1, 2]
    assert topk_mask(scores, 0).sum() == 0
    with pytest.raises(ValueError, match="k=7"):
        topk_mask(scores, 7)


def test_relevance_scores_average_heads_then_rows():
    # [B=1, heads=2, Q=2, K=4]; vision = keys 1..2
    attention = torch.tensor(
        [[[[0.1, 0.2, 0.3, 0.4], [0.0, 0.6, 0.2, 0.2]], [[0.1, 0.4, 0.1, 0.4], [0.2, 0.2, 0.4, 0.2]]]]
    )
    text = relevance_scores(attention, vision_start=1, num_patches=2, rows=slice(0, None))
    torch.testing.assert_close(text, torch.tensor([[(0.2 + 0.6 + 0.4 + 0.2) / 4, (0.3 + 0.2 + 0.1 + 0.4) / 4]]))
    last = relevance_scores(attention, vision_start=1, num_patches=2, rows=-1)
    torch.testing.assert_close(last, torch.tensor([[0.4, 0.3]]))
    capped = relevance_scores(attention, vision_start=1, num_patches=2, rows=slice(0, 1))
    torch.testing.assert_close(capped, torch.tensor([[0.3, 0.2]]))
    with pytest.raises(ValueError, match="do not fit"):
        relevance_scores(attention, vision_start=3, num_patches=2, rows=-1)


def test_combine_and_fuse():
    pixel = torch.tensor([[True, False, False]])
    attention = torch.tensor([[False, True, False]])
    assert combine_masks("hybrid", pixel, attention).tolist() == [[True, True, False]]
    assert combine_masks("pixel", pixel, attention).tolist() == [[True, False, False]]
    assert combine_masks("attention", pixel, attention).tolist() == [[False, True, False]]
    current, previous = torch.ones(1, 3, 2), torch.zeros(1, 3, 2)
    fused = fuse_tokens(current, previous, torch.tensor([[True, False, True]]))
    assert fused[0, :, 0].tolist() == [1.0, 0.0, 1.0]


@pytest.mark.parametrize("interval", [1, 3, 5])
def test_keyframes_every_k_steps(interval):
    keys = [s for s in range(16) if is_keyframe(s, interval, has_cache=True)]
    assert keys == list(range(0, 16, interval))
    assert is_keyframe(7, interval, has_cache=False)


def test_a_median_floor_ignores_sensor_noise_and_keeps_a_moving_object():
    from ttf_vla.fusion.detectors import pixel_change_mask

    g = torch.Generator().manual_seed(0)
    scene = torch.rand(1, 3, 224, 224, generator=g) * 0.5 + 0.25
    moved = scene.clone()
    moved[:, :, 0:28, 0:28] += 0.3  # patches 0, 1, 16, 17 change for real
    noisy_before = scene + 0.03 * torch.randn(scene.shape, generator=g)
    noisy_after = moved + 0.03 * torch.randn(scene.shape, generator=g)
    plain = pixel_change_mask(noisy_after, noisy_before, 0.01, 14)
    floored = pixel_change_mask(noisy_after, noisy_before, 0.01, 14, floor="median")
    assert plain.sum() == 256  # the noise alone pushes every patch over tau
    assert torch.nonzero(floored[0]).flatten().tolist() == [0, 1, 16, 17]
    # Without noise the floor is 0 in a still scene: the same mask as the paper's rule.
    assert torch.equal(pixel_change_mask(moved, scene, 0.01, 14, floor="median"), pixel_change_mask(moved, scene, 0.01, 14))
    with pytest.raises(ValueError, match="unknown pixel floor 'mean'"):
        pixel_change_mask(moved, scene, 0.01, 14, floor="mean")
