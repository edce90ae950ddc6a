"""OpenVLA-OFT's two small modules beside the VLA: the L1 regression action head and the proprio projector.

Module and parameter names are the reference's (`prismatic/models/action_heads.py`, `projectors.py`), so
the `action_head--*_checkpoint.pt` and `proprio_projector--*_checkpoint.pt` state dicts load unchanged.
"""

from __future__ import annotations

import torch
from torch import nn


class MLPResNetBlock(nn.Module):
    """x + ReLU(Linear(LayerNorm(x)))."""

    def __init__(self, dim: int):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """LayerNorm -> Linear -> ReLU -> residual blocks -> LayerNorm -> Linear."""

    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList(MLPResNetBlock(hidden_dim) for _ in range(num_blocks))
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """Hidden states of the chunk's `chunk * action_dim` action positions -> normalised actions [B, chunk, action_dim].

    The positions are timestep-major (timestep t reads positions t*action_dim .. t*action_dim + action_dim - 1),
    and one MLPResNet maps each timestep's action_dim hidden states, concatenated, to its action.
    """

    def __init__(self, llm_dim: int, action_dim: int, num_blocks: int = 2):
        super().__init__()
        self.action_dim = action_dim
        self.model = MLPResNet(num_blocks, llm_dim * action_dim, llm_dim, action_dim)

    def forward(self, action_hidden: torch.Tensor) -> torch.Tensor:
        b, n, d = action_hidden.shape
        if n % self.action_dim:
            raise ValueError(f"the action head needs a multiple of {self.action_dim} action positions, got {n}")
        return self.model(action_hidden.reshape(b, n // self.action_dim, self.action_dim * d))


class ProprioProjector(nn.Module):
    """Normalised proprio [B, proprio_dim] -> one LLM token [B, llm_dim]: Linear, GELU, Linear."""

    def __init__(self, llm_dim: int, proprio_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim)
        self.act_fn1 = nn.GELU()
        self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act_fn1(self.fc1(proprio)))
