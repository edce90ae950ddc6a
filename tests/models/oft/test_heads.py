"""The L1 regression head and the proprio projector against a direct re-implementation from the published
shapes and key names (SPEC section 13)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from ttf_vla.models.oft import L1RegressionActionHead, ProprioProjector

torch.set_num_threads(1)

LLM, ACTION, CHUNK = 16, 7, 8


def randomised(module: torch.nn.Module, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random values in every tensor (LayerNorms too, so their weights count), returned by key."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3 + (1.0 if p.ndim == 1 and p.shape[0] > 0 else 0.0))
    return module.state_dict()


def test_head_keys_and_shapes_are_the_references() -> None:
    shapes = {k: tuple(v.shape) for k, v in L1RegressionActionHead(LLM, ACTION).state_dict().items()}
    assert shapes == {
        "model.layer_norm1.weight": (ACTION * LLM,), "model.layer_norm1.bias": (ACTION * LLM,),
        "model.fc1.weight": (LLM, ACTION * LLM), "model.fc1.bias": (LLM,),
        **{f"model.mlp_resnet_blocks.{i}.ffn.{j}.{p}": ((LLM, LLM) if j == 1 and p == "weight" else (LLM,))
           for i in range(2) for j in (0, 1) for p in ("weight", "bias")},
        "model.layer_norm2.weight": (LLM,), "model.layer_norm2.bias": (LLM,),
        "model.fc2.weight": (ACTION, LLM), "model.fc2.bias": (ACTION,),
    }
    assert {k: tuple(v.shape) for k, v in ProprioProjector(LLM, 8).state_dict().items()} == {
        "fc1.weight": (LLM, 8), "fc1.bias": (LLM,), "fc2.weight": (LLM, LLM), "fc2.bias": (LLM,)}


@torch.no_grad()
def test_head_equals_the_published_computation() -> None:
    head = L1RegressionActionHead(LLM, ACTION)
    w = randomised(head)
    hidden = torch.randn(3, CHUNK * ACTION, LLM, generator=torch.Generator().manual_seed(1))
    x = hidden.reshape(3, CHUNK, ACTION * LLM)  # timestep-major
    x = F.layer_norm(x, (ACTION * LLM,), w["model.layer_norm1.weight"], w["model.layer_norm1.bias"])
    x = F.relu(F.linear(x, w["model.fc1.weight"], w["model.fc1.bias"]))
    for i in range(2):
        b = f"model.mlp_resnet_blocks.{i}.ffn"
        x = x + F.relu(F.linear(F.layer_norm(x, (LLM,), w[f"{b}.0.weight"], w[f"{b}.0.bias"]),
                                w[f"{b}.1.weight"], w[f"{b}.1.bias"]))
    x = F.linear(F.layer_norm(x, (LLM,), w["model.layer_norm2.weight"], w["model.layer_norm2.bias"]),
                 w["model.fc2.weight"], w["model.fc2.bias"])
    out = head(hidden)
    assert out.shape == (3, CHUNK, ACTION)
    torch.testing.assert_close(out, x, atol=1e-5, rtol=0)


@torch.no_grad()
def test_each_timestep_reads_its_own_seven_rows() -> None:
    head = L1RegressionActionHead(LLM, ACTION)
    randomised(head)
    hidden = torch.randn(1, CHUNK * ACTION, LLM, generator=torch.Generator().manual_seed(2))
    moved = hidden.clone()
    moved[:, ACTION * 3 + 4] += 1.0  # a row of timestep 3
    changed = (head(moved) - head(hidden)).abs().amax(-1)[0]
    assert changed[3] > 1e-3 and torch.all(changed[torch.arange(CHUNK) != 3] == 0)


def test_head_refuses_a_row_count_that_is_not_whole_actions() -> None:
    with pytest.raises(ValueError, match="multiple of 7 action positions, got 55"):
        L1RegressionActionHead(LLM, ACTION)(torch.zeros(1, 55, LLM))


@torch.no_grad()
def test_proprio_projector_equals_the_published_computation() -> None:
    projector = ProprioProjector(LLM, 8)
    w = randomised(projector)
    p = torch.rand(4, 8, generator=torch.Generator().manual_seed(3)) * 2 - 1
    ref = F.linear(F.gelu(F.linear(p, w["fc1.weight"], w["fc1.bias"])), w["fc2.weight"], w["fc2.bias"])
    torch.testing.assert_close(projector(p), ref, atol=1e-6, rtol=0)
