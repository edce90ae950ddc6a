"""The contract's helpers: each stream's row fused by its own state, the others passed through, each stream's own
relevance rows, and what cannot share a forward refused."""

from __future__ import annotations

import pytest
import torch

from ttf_vla.fusion import CameraFusion, preset
from ttf_vla.models.adapter import check_streams, fuse_streams, observe_streams


class RowAdapter:
    """A stand-in family: tokens {camera: {"t": [B, N, D]}}; inputs {camera: [B, 3, 224, 224] images}."""

    def __init__(self):
        self.relevance_rows = []

    def fusion_pixels(self, config, inputs, row):
        return {c: image[row : row + 1] for c, image in inputs.items()}

    def relevance(self, probs, inputs, row, config):
        self.relevance_rows.append(row)
        return {c: probs[row : row + 1] for c in inputs}


def tokens(b: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"cam": {"t": torch.randn(b, 256, 4, generator=g)}}


def state():
    return CameraFusion(preset("pixel-only").replace(tau=1e9), ["cam"])  # every patch kept after the keyframe


def test_each_row_is_fused_by_its_own_state_and_rows_without_one_pass_unchanged():
    adapter, first, second = RowAdapter(), tokens(3, 0), tokens(3, 1)
    images = {"cam": torch.rand(3, 3, 224, 224, generator=torch.Generator().manual_seed(2))}
    streams = [state(), None, state()]
    fuse_streams(adapter, images, first, streams)  # keyframes: the states keep these rows
    fused, records = fuse_streams(adapter, images, second, streams)
    assert records[1] is None and all(not r["cam"].is_keyframe for r in (records[0], records[2]))
    assert torch.equal(fused["cam"]["t"][0], first["cam"]["t"][0]) and torch.equal(fused["cam"]["t"][2], first["cam"]["t"][2])
    assert torch.equal(fused["cam"]["t"][1], second["cam"]["t"][1])  # no state: this step's own tokens
    alone, none = fuse_streams(adapter, images, second, [None] * 3)
    assert alone is second and none == [None] * 3


def test_each_stream_observes_its_own_rows_and_a_missing_capture_is_nothing_to_observe():
    adapter = RowAdapter()
    streams = [CameraFusion(preset("libero"), ["cam"]), None, CameraFusion(preset("libero"), ["cam"])]

    class Capture:
        probs = torch.rand(3, 256)

    observe_streams(adapter, {"cam": None}, Capture, streams)
    assert adapter.relevance_rows == [0, 2]
    observe_streams(adapter, {"cam": None}, None, streams)
    assert adapter.relevance_rows == [0, 2]


def test_streams_that_cannot_share_a_forward_are_refused():
    one = CameraFusion(preset("libero"), ["cam"])
    assert check_streams([one, None], 2) == one.config.attention_layer
    assert check_streams([None, None], 2) is None
    with pytest.raises(ValueError, match="appears twice"):
        check_streams([one, one], 2)
    with pytest.raises(ValueError, match="must read one attention layer, got layers"):
        check_streams([one, CameraFusion(preset("libero").replace(attention_layer=3), ["cam"])], 2)
    with pytest.raises(ValueError, match="a batch of 3 needs 3 TTF states"):
        check_streams([one], 3)
