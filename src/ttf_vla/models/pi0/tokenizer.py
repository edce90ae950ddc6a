"""pi0's prompt as LeRobot's processor makes it (`processor_pi0.py`, `TokenizerProcessorStep`).

The task text gets a newline appended unless it ends with one (`Pi0NewLineProcessor`: PaliGemma's prompts end in
"\\n"), then PaliGemma's tokenizer (`google/paligemma-3b-pt-224`) encodes it with its special tokens: <bos> (id 2)
first, no <eos>; truncated to `tokenizer_max_length` (48) and right-padded with <pad> (id 0) to that length; the
mask is True on the real tokens. No lower-casing or stripping (openpi's own JAX tokenizer strips; LeRobot's does not).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tokenizers import Tokenizer

from ..openvla.tokenizer import require_supported_tokenizers

PAD_ID, EOS_ID, BOS_ID = 0, 1, 2
PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN = "<pad>", "<eos>", "<bos>", "<unk>"
TOKENIZER_FILE = "tokenizer.json"
REAL_TOKENIZER = "google/paligemma-3b-pt-224"


class Pi0Tokenizer:
    def __init__(self, tokenizer: Tokenizer, max_length: int = 48):
        require_supported_tokenizers()
        for name, expected in ((PAD_TOKEN, PAD_ID), (BOS_TOKEN, BOS_ID)):
            if tokenizer.token_to_id(name) != expected:
                raise ValueError(f"not a PaliGemma tokenizer: {name} has id {tokenizer.token_to_id(name)}, PaliGemma's "
                                 f"is {expected}")
        if max_length < 2:
            raise ValueError(f"max_length must leave room for <bos> and a token, got {max_length}")
        self.tokenizer = tokenizer
        self.max_length = max_length

    @classmethod
    def from_file(cls, path: str | Path, max_length: int = 48) -> "Pi0Tokenizer":
        return cls(Tokenizer.from_file(str(path)), max_length)

    @property
    def vocab_size(self) -> int:
        return self.tokenizer.get_vocab_size(with_added_tokens=True)

    def prompt(self, instruction: str) -> str:
        if not isinstance(instruction, str):
            raise TypeError(f"the instruction must be a string, got {type(instruction).__name__}")
        return instruction if instruction.endswith("\n") else instruction + "\n"

    def ids(self, instruction: str) -> list[int]:
        """The real tokens: <bos>, the prompt's, truncated to max_length."""
        encoded = self.tokenizer.encode(self.prompt(instruction), add_special_tokens=False).ids
        return ([BOS_ID] + encoded)[: self.max_length]

    def encode(self, instructions: list[str] | str) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens [B, max_length] long and mask [B, max_length] bool (a string: B = 1)."""
        if isinstance(instructions, str):
            instructions = [instructions]
        tokens = torch.full((len(instructions), self.max_length), PAD_ID, dtype=torch.long)
        mask = torch.zeros(len(instructions), self.max_length, dtype=torch.bool)
        for row, text in enumerate(instructions):
            ids = self.ids(text)
            tokens[row, : len(ids)] = torch.tensor(ids)
            mask[row, : len(ids)] = True
        return tokens, mask
