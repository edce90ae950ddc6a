"""What pi0.5 changes in pi0 (SPEC 15, last bullet), read from LeRobot's `policies/pi05` and openpi's patched Gemma.

- **No state token**: the state reaches the model as text. LeRobot's preprocessor normalises it (QUANTILES:
  2 (x - q01) / (q99 - q01) - 1, in float32), zero-pads it to `max_state_dim`, discretises each value into 256
  bins over [-1, 1] (`np.digitize(x, linspace(-1, 1, 257)[:-1]) - 1`: -1 below the range, 255 at its top), and
  writes the prompt ``"Task: {task}, State: {b0 b1 ...};\\nAction: "`` (the task stripped, "_" and "\\n" made
  spaces), tokenized with <bos> up to 200 tokens (`processor_pi05.py`).
- **The suffix** is the 50 action tokens alone (`action_in_proj`; no time concatenated, no `action_time_mlp`),
  one block (`att_masks` [1, 0, ...]: they see the prefix and each other). The time embedding (sine-cosine of the
  expert's width) goes through `time_mlp_in`, SiLU, `time_mlp_out`, SiLU, and conditions every adaptive norm of
  the action expert (`gemma.AdaptiveRMSNorm`), the final one included.
- **The prefix** and its cache are pi0's (PaliGemma's norms stay plain).
- **Actions** come back with QUANTILES: (a + 1) (q99 - q01) / 2 + q01.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
import torch.nn.functional as F

from .gemma import PrefixCache, attention_mask_2d, joint_layers
from .timesteps import time_embedding

SUFFIX_MODULES_PI05 = ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")
BINS = 256
QUANTILE_STATS = ("q01", "q99")


def discretise_state(state: np.ndarray) -> np.ndarray:
    """[..., D] normalised state -> int bins in [-1, 255], as processor_pi05 and openpi's tokenizer bin it."""
    edges = np.linspace(-1.0, 1.0, BINS + 1)[:-1]
    return np.digitize(np.asarray(state), bins=edges) - 1


def pi05_prompt(task: str, state: np.ndarray) -> str:
    """The prompt text of one row: the task and its normalised, padded state [max_state_dim]."""
    if not isinstance(task, str):
        raise TypeError(f"the instruction must be a string, got {type(task).__name__}")
    state = np.asarray(state)
    if state.ndim != 1:
        raise ValueError(f"pi0.5's prompt takes one state vector [max_state_dim], got shape {state.shape}")
    cleaned = task.strip().replace("_", " ").replace("\n", " ")
    return f"Task: {cleaned}, State: {' '.join(map(str, discretise_state(state)))};\nAction: "


def _denominator(stats: Mapping[str, np.ndarray], eps: float) -> torch.Tensor:
    low, high = (torch.as_tensor(np.asarray(stats[k]), dtype=torch.float32) for k in QUANTILE_STATS)
    denom = high - low
    return torch.where(denom == 0, torch.tensor(eps, dtype=torch.float32), denom)  # LeRobot's: eps where q01 == q99


def quantile_normalise(x: np.ndarray, stats: Mapping[str, np.ndarray], eps: float) -> np.ndarray:
    """2 (x - q01) / (q99 - q01) - 1 in float32, LeRobot's arithmetic (its pipeline holds the state in float32; a bin
    edge of the prompt depends on the rounding)."""
    low = torch.as_tensor(np.asarray(stats["q01"]), dtype=torch.float32)
    t = torch.as_tensor(np.asarray(x), dtype=torch.float32)
    return (2.0 * (t - low) / _denominator(stats, eps) - 1.0).numpy()


def quantile_unnormalise(a: np.ndarray, stats: Mapping[str, np.ndarray], eps: float) -> np.ndarray:
    """(a + 1) (q99 - q01) / 2 + q01 in float32 (LeRobot's), returned as float64."""
    low = torch.as_tensor(np.asarray(stats["q01"]), dtype=torch.float32)
    t = torch.as_tensor(np.asarray(a), dtype=torch.float32)
    return ((t + 1.0) * _denominator(stats, eps) / 2.0 + low).double().numpy()


def embed_suffix(model, x: torch.Tensor, time: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(action tokens [B, chunk, width], the adaptive norms' condition [B, width]), in the projections' dtype."""
    dtype = model.action_in_proj.weight.dtype
    actions = model.action_in_proj(x.to(dtype))
    t = time_embedding(time, actions.shape[-1], model.config.min_period, model.config.max_period).to(dtype)
    cond = F.silu(model.time_mlp_out(F.silu(model.time_mlp_in(t))))
    return actions, cond


def velocity(model, cache: PrefixCache, prefix_pad: torch.Tensor, x: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
    """v(x, t) [B, chunk, max_action_dim] in fp32: the actions through the adaptive expert, reading the prefix."""
    actions, cond = embed_suffix(model, x, time)
    suffix = actions.to(model.expert.layers[0].self_attn.q_proj.weight.dtype)
    b, s = suffix.shape[:2]
    ar = torch.zeros(b, s, dtype=torch.long, device=suffix.device)
    ar[:, 0] = 1  # one block: the prefix never sees it, the actions see each other
    suffix_pad = torch.ones(b, s, dtype=torch.bool, device=suffix.device)
    mask = torch.cat([prefix_pad[:, None, :].expand(b, s, -1), attention_mask_2d(suffix_pad, ar)], dim=2)
    positions = prefix_pad.long().sum(dim=1, keepdim=True) + torch.arange(s, device=suffix.device)[None]
    _, out = joint_layers((model.language, model.expert), (None, suffix), positions, mask, model.config.rope_theta,
                          cache, conds=(None, cond))
    return model.action_out_proj(out.to(model.action_out_proj.weight.dtype)).float()
