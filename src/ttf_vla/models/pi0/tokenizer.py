"""pi0's prompt as LeRobot's processor makes it (`processor_pi0.py`, `TokenizerProcessorStep`).

The task text gets a newline appended unless it ends with one (`Pi0NewLineProcessor`: PaliGemma's prompts end in
"\\n"), then PaliGemma's tokenizer (`google/paligemma-3b-pt-224`) encodes it with its special tokens: <bos> (id 2)
first, no <eos>; truncated to `tokenizer_max_length` (48) and right-padded with <pad> (id 0) to that length; the
mask is True on the real tokens. No lower-casing or stripping (openpi's own JAX tokenizer strips; LeRobot's does not).

pi0.5 (`pi05=True`, `processor_pi05.py`): the prompt is `pi05.pi05_prompt(task, state)` (the task cleaned, the
normalised padded state in 256 bins, "...;\nAction: "; no newline step), then the same <bos>, truncation to
`tokenizer_max_length` (200) and padding.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tokenizers import Tokenizer

from ..openvla.tokenizer import require_supported_tokenizers
from .pi05 import pi05_prompt

PAD_ID, EOS_ID, BOS_ID = 0, 1, 2
PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN = "<pad>", "<eos>", "<bos>", "<unk>"
TOKENIZER_FILE = "tokenizer.json"
REAL_TOKENIZER = "google/paligemma-3b-pt-224"


class Pi0Tokenizer:
    def __init__(self, tokenizer: Tokenizer, max_length: int = 48, pi05: bool = False):
        require_supported_tokenizers()
        for name, expected in ((PAD_TOKEN, PAD_ID), (BOS_TOKEN, BOS_ID)):
            if tokenizer.token_to_id(name) != expected:
                raise ValueError(f"not a PaliGemma tokenizer: {name} has id {tokenizer.token_to_id(name)}, PaliGemma's "
                                 f"is {expected}")
        if max_length < 2:
            raise ValueError(f"max_length must leave room for <bos> and a token, got {max_length}")
        self.tokenizer = tokenizer
        self.max_length = max_length
        self.pi05 = pi05

    @classmethod
    def from_file(cls, path: str | Path, max_length: int = 48, pi05: bool = False) -> "Pi0Tokenizer":
        return cls(Tokenizer.from_file(str(path)), max_length, pi05)

    @property
    def vocab_size(self) -> int:
        return self.tokenizer.get_vocab_size(with_added_tokens=True)

    def prompt(self, instruction: str, state=None) -> str:
        """The text tokenized: pi0's instruction ending in a newline, or pi0.5's task-and-state prompt."""
        if self.pi05:
            if state is None:
                raise ValueError("pi0.5's prompt carries the state: pass the normalised, padded state")
            return pi05_prompt(instruction, state)
        if state is not None:
            raise ValueError("pi0's prompt is the instruction alone (its state goes to state_proj); pass no state")
        if not isinstance(instruction, str):
            raise TypeError(f"the instruction must be a string, got {type(instruction).__name__}")
        return instruction if instruction.endswith("\n") else instruction + "\n"

    def ids(self, instruction: str, state=None) -> list[int]:
        """The real tokens: <bos>, the prompt's, truncated to max_length."""
        return self._ids(instruction, state)[: self.max_length]

    def length(self, instruction: str, state=None) -> int:
        """The prompt's tokens before the cut at max_length (<bos> included): what a server checks up front."""
        return len(self._ids(instruction, state))

    def _ids(self, instruction: str, state) -> list[int]:
        return [BOS_ID] + self.tokenizer.encode(self.prompt(instruction, state), add_special_tokens=False).ids

    def encode(self, instructions: list[str] | str, states=None) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens [B, max_length] long and mask [B, max_length] bool (a string: B = 1). states (pi0.5 only): the
        normalised, padded states, [B, max_state_dim] ([max_state_dim] for a string)."""
        if isinstance(instructions, str):
            instructions = [instructions]
            states = None if states is None else [states]
        if states is not None and len(states) != len(instructions):
            raise ValueError(f"{len(instructions)} instructions but {len(states)} states: one state per prompt")
        rows = [None] * len(instructions) if states is None else list(states)
        tokens = torch.full((len(instructions), self.max_length), PAD_ID, dtype=torch.long)
        mask = torch.zeros(len(instructions), self.max_length, dtype=torch.bool)
        for row, (text, state) in enumerate(zip(instructions, rows)):
            ids = self.ids(text, state)
            tokens[row, : len(ids)] = torch.tensor(ids)
            mask[row, : len(ids)] = True
        return tokens, mask
