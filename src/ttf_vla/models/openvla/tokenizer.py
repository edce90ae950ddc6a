"""OpenVLA prompt tokenization: the Llama-2 id layout and :class:`PromptTokenizer`.

OpenVLA's real checkpoints ship the Llama-2 ``tokenizer.json`` (a byte-fallback BPE over
``▁``-prefixed pieces) plus one added ``<PAD>`` token. Everything downstream of the
tokenizer only depends on a few facts about it: where the specials live, that id 29871 is
the bare ``▁`` piece OpenVLA appends to every prompt, that the last 256 base ids
(31744..31999) double as action tokens, and that the vocabulary has 32000 + 1 entries.
:class:`PromptTokenizer` turns a task instruction into the same prompt ids OpenVLA's Hugging Face
code computes; `tiny_tokenizer.py` builds an offline tokenizer of that shape for small models.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import tokenizers
from tokenizers import Tokenizer

__all__ = [
    "BASE_VOCAB_SIZE",
    "BOS_ID",
    "BOS_TOKEN",
    "EMPTY_PIECE_ID",
    "EOS_ID",
    "EOS_TOKEN",
    "PAD_ID",
    "PAD_TOKEN",
    "PROMPT_TEMPLATE",
    "SPACE_PIECE",
    "UNK_ID",
    "UNK_TOKEN",
    "PromptTokenizer",
    "require_supported_tokenizers",
]

PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"
"""OpenVLA's single-turn prompt (``PurePromptBuilder`` for the ``openvla-7b`` checkpoints)."""

SPACE_PIECE = "\u2581"
"""SentencePiece's word-boundary marker ``▁`` (U+2581)."""

UNK_TOKEN, BOS_TOKEN, EOS_TOKEN = "<unk>", "<s>", "</s>"
UNK_ID, BOS_ID, EOS_ID = 0, 1, 2
PAD_TOKEN = "<PAD>"
BASE_VOCAB_SIZE = 32000
"""Size of the Llama-2 base vocabulary (without the added ``<PAD>``)."""
PAD_ID = BASE_VOCAB_SIZE
EMPTY_PIECE_ID = 29871
"""Id of the bare ``▁`` piece; OpenVLA appends it to a prompt that does not end with it."""
_MODEL_MAX_LENGTH = 2048  # tokenizer_config.json's, as Llama-2's

def require_supported_tokenizers() -> None:
    """Refuse tokenizers 1.x by name: its reworked binding has no ``Tokenizer.encode`` (encoding goes through
    ``compile()``) and no trainers, and transformers, the reference we test against, caps it below 1 too."""
    version = str(getattr(tokenizers, "__version__", "0"))
    if int(version.split(".")[0]) >= 1:
        raise RuntimeError(
            f"tokenizers {version} is installed, and ttf-vla supports tokenizers >= 0.19, < 1 (1.0 reworked its "
            "binding: no Tokenizer.encode). Install a supported one: pip install 'tokenizers>=0.19,<1'"
        )


def _token_name(value: object, default: str) -> str:
    """A special-token name from an HF config value (plain string or AddedToken dict)."""
    if value is None:
        return default
    if isinstance(value, str):
        return value
    if isinstance(value, dict) and isinstance(value.get("content"), str):
        return value["content"]
    raise ValueError(f"unsupported special-token entry in tokenizer_config.json: {value!r}")


class PromptTokenizer:
    """Turns a task instruction into OpenVLA's prompt ids, on top of a ``tokenizers.Tokenizer``.

    OpenVLA tokenizes the formatted prompt with the Hugging Face Llama tokenizer (which adds
    ``<s>``) and then appends the empty ``▁`` piece (29871) when the ids do not already end
    with it; :meth:`prompt_ids` reproduces that rule exactly, without needing transformers.
    """

    def __init__(self, tokenizer: Tokenizer, bos_id: int = BOS_ID) -> None:
        require_supported_tokenizers()
        if not isinstance(tokenizer, Tokenizer):
            raise TypeError(f"expected a tokenizers.Tokenizer, got {type(tokenizer).__name__}")
        if tokenizer.id_to_token(bos_id) is None:
            raise ValueError(f"bos id {bos_id} is not in the tokenizer vocabulary")
        self._tokenizer = tokenizer
        self._bos_id = int(bos_id)

    @classmethod
    def from_dir(cls, path: str | Path) -> PromptTokenizer:
        """Load ``tokenizer.json`` (and, if present, ``tokenizer_config.json``) from a checkpoint dir."""
        directory = Path(path)
        tokenizer_file = directory / "tokenizer.json"
        if not tokenizer_file.is_file():
            raise FileNotFoundError(
                f"missing tokenizer file: {tokenizer_file} (an OpenVLA checkpoint directory "
                "must contain the Hugging Face fast-tokenizer file 'tokenizer.json')"
            )
        require_supported_tokenizers()
        tokenizer = Tokenizer.from_file(str(tokenizer_file))
        bos_name = BOS_TOKEN
        config_file = directory / "tokenizer_config.json"
        if config_file.is_file():
            config = json.loads(config_file.read_text(encoding="utf-8"))
            bos_name = _token_name(config.get("bos_token"), BOS_TOKEN)
        bos_id = tokenizer.token_to_id(bos_name)
        if bos_id is None:
            raise ValueError(f"bos token {bos_name!r} is not in {tokenizer_file}")
        return cls(tokenizer, bos_id)

    @property
    def tokenizer(self) -> Tokenizer:
        """The wrapped ``tokenizers.Tokenizer``."""
        return self._tokenizer

    @property
    def bos_id(self) -> int:
        """Id prepended to every prompt."""
        return self._bos_id

    @property
    def vocab_size(self) -> int:
        """Base plus added tokens (32001 for OpenVLA); the embedding matrix pads this to 32064."""
        return self._tokenizer.get_vocab_size(with_added_tokens=True)

    def save(self, directory: str | Path) -> Path:
        """Write ``tokenizer.json``, ``tokenizer_config.json`` and ``special_tokens_map.json``."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        self._tokenizer.save(str(out / "tokenizer.json"), pretty=True)
        bos_name = self._tokenizer.id_to_token(self._bos_id)
        special = {
            "bos_token": bos_name,
            "eos_token": EOS_TOKEN,
            "unk_token": UNK_TOKEN,
            "pad_token": PAD_TOKEN,
        }
        config = {
            "add_bos_token": True,
            "add_eos_token": False,
            **special,
            "clean_up_tokenization_spaces": False,
            "legacy": False,
            "model_max_length": _MODEL_MAX_LENGTH,
            "padding_side": "right",
            "tokenizer_class": "LlamaTokenizer",
            "use_default_system_prompt": False,
        }
        (out / "tokenizer_config.json").write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
        (out / "special_tokens_map.json").write_text(json.dumps(special, indent=2) + "\n", encoding="utf-8")
        return out

    @staticmethod
    def prompt_text(instruction: str) -> str:
        """The OpenVLA prompt for ``instruction`` (lower-cased, as OpenVLA's LIBERO eval does)."""
        if not isinstance(instruction, str):
            raise ValueError(
                f"instruction must be a non-empty str (a task description such as 'open the "
                f"top drawer'), got {type(instruction).__name__}"
            )
        if not instruction.strip():
            raise ValueError(
                "instruction must be a non-empty str with at least one non-whitespace character "
                f"(a task description such as 'open the top drawer'), got {instruction!r}"
            )
        return PROMPT_TEMPLATE.format(instruction=instruction.lower())

    def encode(self, text: str) -> list[int]:
        """Ids of ``text`` with no special tokens added."""
        return list(self._tokenizer.encode(text, add_special_tokens=False).ids)

    def prompt_ids(self, instruction: str) -> list[int]:
        """``[bos] + ids(prompt)``, then ``29871`` appended unless already last (OpenVLA's rule)."""
        ids = [self._bos_id, *self.encode(self.prompt_text(instruction))]
        if ids[-1] != EMPTY_PIECE_ID:
            ids.append(EMPTY_PIECE_ID)
        return ids

    def decode(self, ids: Sequence[int], skip_special_tokens: bool = True) -> str:
        """Text for ``ids``; specials such as ``<s>`` are dropped unless asked for."""
        return self._tokenizer.decode([int(i) for i in ids], skip_special_tokens=skip_special_tokens)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(vocab_size={self.vocab_size}, bos_id={self._bos_id})"
