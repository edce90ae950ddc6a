"""OpenVLA prompt tokenization and a tiny, offline, Llama-2-shaped test tokenizer.

OpenVLA's real checkpoints ship the Llama-2 ``tokenizer.json`` (a byte-fallback BPE over
``▁``-prefixed pieces) plus one added ``<PAD>`` token. Everything downstream of the
tokenizer only depends on a few facts about it: where the specials live, that id 29871 is
the bare ``▁`` piece OpenVLA appends to every prompt, that the last 256 base ids
(31744..31999) double as action tokens, and that the vocabulary has 32000 + 1 entries.
:func:`build_tiny_tokenizer` reproduces exactly that shape from a small embedded corpus so
that tests never need to download the 500 KB real file, and :class:`PromptTokenizer` turns a
task instruction into the same prompt ids OpenVLA's Hugging Face code computes.
"""

from __future__ import annotations

import functools
import json
import string
from collections.abc import Sequence
from pathlib import Path

from tokenizers import AddedToken, Tokenizer, decoders, normalizers, pre_tokenizers, processors
from tokenizers.models import BPE
from tokenizers.trainers import BpeTrainer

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
    "build_tiny_tokenizer",
    "tiny_corpus",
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

_BYTE_OFFSET = 3  # <0x00> .. <0xFF> occupy ids 3 .. 258, as in Llama-2.
_FIRST_LEARNED_ID = _BYTE_OFFSET + 256  # 259: first merged piece, as in Llama-2.
_MODEL_MAX_LENGTH = 2048

# LIBERO task instructions (spatial, object, goal and long suites), the text OpenVLA sees.
_LIBERO_INSTRUCTIONS: tuple[str, ...] = (
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl next to the ramekin and place it on the plate",
    "pick up the black bowl from table center and place it on the plate",
    "pick up the black bowl on the cookie box and place it on the plate",
    "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate",
    "pick up the black bowl on the ramekin and place it on the plate",
    "pick up the black bowl next to the cookie box and place it on the plate",
    "pick up the black bowl on the stove and place it on the plate",
    "pick up the black bowl next to the plate and place it on the plate",
    "pick up the black bowl on the wooden cabinet and place it on the plate",
    "pick up the alphabet soup and place it in the basket",
    "pick up the cream cheese and place it in the basket",
    "pick up the salad dressing and place it in the basket",
    "pick up the bbq sauce and place it in the basket",
    "pick up the ketchup and place it in the basket",
    "pick up the tomato sauce and place it in the basket",
    "pick up the butter and place it in the basket",
    "pick up the milk and place it in the basket",
    "pick up the chocolate pudding and place it in the basket",
    "pick up the orange juice and place it in the basket",
    "open the middle drawer of the cabinet",
    "put the bowl on the stove",
    "put the wine bottle on top of the cabinet",
    "open the top drawer and put the bowl inside",
    "put the bowl on top of the cabinet",
    "push the plate to the front of the stove",
    "put the cream cheese in the bowl",
    "turn on the stove",
    "put the bowl on the plate",
    "put the wine bottle on the rack",
    "put both the alphabet soup and the tomato sauce in the basket",
    "put both the cream cheese box and the butter in the basket",
    "turn on the stove and put the moka pot on it",
    "put the black bowl in the bottom drawer of the cabinet and close it",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
    "pick up the book and place it in the back compartment of the caddy",
    "put the white mug on the plate and put the chocolate pudding to the right of the plate",
    "put both the alphabet soup and the cream cheese box in the basket",
    "put both moka pots on the stove",
    "put the yellow and white mug in the microwave and close it",
)


def tiny_corpus() -> tuple[str, ...]:
    """The embedded training text: every LIBERO instruction wrapped in the prompt template."""
    return tuple(PROMPT_TEMPLATE.format(instruction=text) for text in _LIBERO_INSTRUCTIONS)


def _single_char_pieces() -> list[str]:
    """``▁`` first, then every printable, non-space ASCII character (Llama-2 keeps these at 29871+)."""
    printable = sorted(set(string.printable) - set(string.whitespace))
    return [SPACE_PIECE, *printable]


def _train_merges() -> list[tuple[str, str]]:
    """Learn BPE merges on the embedded corpus, word by word, in rank order.

    Training splits on ``▁`` boundaries, newlines, punctuation and digits, so no merge can
    span a word boundary; that is what lets the final tokenizer run without a pre-tokenizer
    (as the legacy Llama-2 file does) and still tokenize word by word.
    """
    trainer_tok = Tokenizer(BPE(unk_token=UNK_TOKEN))
    trainer_tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Metaspace(replacement=SPACE_PIECE, prepend_scheme="always", split=True),
            pre_tokenizers.Split("\n", behavior="removed"),
            pre_tokenizers.Punctuation(behavior="isolated"),
            pre_tokenizers.Digits(individual_digits=True),
        ]
    )
    trainer = BpeTrainer(
        vocab_size=4096,
        min_frequency=2,
        show_progress=False,
        special_tokens=[],
        initial_alphabet=_single_char_pieces(),
    )
    trainer_tok.train_from_iterator(list(tiny_corpus()), trainer=trainer)
    model = json.loads(trainer_tok.to_str())["model"]
    merges = []
    for merge in model["merges"]:
        left, right = merge if isinstance(merge, list) else merge.split(" ", 1)
        merges.append((left, right))
    return merges


def _filler_piece(token_id: int) -> str:
    """A unique multi-character piece that no merge produces, so normal text never yields it."""
    return f"<unused_{token_id:05d}>"


@functools.lru_cache(maxsize=1)
def _tiny_tokenizer_json() -> str:
    """Serialized tiny tokenizer; cached as an immutable string, parsed fresh by each caller."""
    singles = _single_char_pieces()
    single_set = set(singles)
    merges = _train_merges()

    learned: list[str] = []
    seen: set[str] = set()
    for left, right in merges:
        piece = left + right
        if piece not in seen and piece not in single_set:
            seen.add(piece)
            learned.append(piece)
    if _FIRST_LEARNED_ID + len(learned) > EMPTY_PIECE_ID:
        raise RuntimeError(f"too many learned pieces ({len(learned)}) for the Llama-2 id layout")
    if EMPTY_PIECE_ID + len(singles) > BASE_VOCAB_SIZE - 256:
        raise RuntimeError("single-character pieces would overlap the action-token ids")

    pieces: list[str] = [UNK_TOKEN, BOS_TOKEN, EOS_TOKEN]
    pieces += [f"<0x{byte:02X}>" for byte in range(256)]
    pieces += learned
    pieces += [_filler_piece(i) for i in range(len(pieces), EMPTY_PIECE_ID)]
    pieces += singles
    pieces += [_filler_piece(i) for i in range(len(pieces), BASE_VOCAB_SIZE)]
    vocab = {piece: index for index, piece in enumerate(pieces)}
    if len(vocab) != BASE_VOCAB_SIZE or vocab[SPACE_PIECE] != EMPTY_PIECE_ID:
        raise RuntimeError("tiny tokenizer id layout is inconsistent")

    tok = Tokenizer(
        BPE(
            vocab=vocab,
            merges=merges,
            unk_token=UNK_TOKEN,
            fuse_unk=True,
            byte_fallback=True,
            dropout=None,
        )
    )
    tok.normalizer = normalizers.Sequence(
        [normalizers.Prepend(SPACE_PIECE), normalizers.Replace(" ", SPACE_PIECE)]
    )
    tok.pre_tokenizer = None
    tok.decoder = decoders.Sequence(
        [
            decoders.Replace(SPACE_PIECE, " "),
            decoders.ByteFallback(),
            decoders.Fuse(),
            decoders.Strip(content=" ", left=1, right=0),
        ]
    )
    tok.post_processor = processors.TemplateProcessing(
        single=f"{BOS_TOKEN}:0 $A:0",
        pair=f"{BOS_TOKEN}:0 $A:0 {BOS_TOKEN}:1 $B:1",
        special_tokens=[(BOS_TOKEN, BOS_ID)],
    )
    tok.add_special_tokens(
        [
            AddedToken(name, special=True, normalized=False, lstrip=False, rstrip=False, single_word=False)
            for name in (UNK_TOKEN, BOS_TOKEN, EOS_TOKEN, PAD_TOKEN)
        ]
    )
    if tok.token_to_id(PAD_TOKEN) != PAD_ID:
        raise RuntimeError("<PAD> did not land on id 32000")
    return tok.to_str()


def build_tiny_tokenizer() -> Tokenizer:
    """A small-corpus tokenizer with the real OpenVLA / Llama-2 id layout, built offline.

    Ids 0..2 are ``<unk> <s> </s>``, 3..258 the byte pieces, 259.. the learned merges,
    29871 the bare ``▁``, 29872.. printable ASCII, 32000 base ids in total and ``<PAD>`` =
    32000 added. Unused ids hold unreachable filler pieces, so the action-token ids
    31744..31999 exist but never come out of encoding text. Each call returns a fresh,
    independent object with the same serialization.
    """
    return Tokenizer.from_str(_tiny_tokenizer_json())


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
        if not isinstance(tokenizer, Tokenizer):
            raise TypeError(f"expected a tokenizers.Tokenizer, got {type(tokenizer).__name__}")
        if tokenizer.id_to_token(bos_id) is None:
            raise ValueError(f"bos id {bos_id} is not in the tokenizer vocabulary")
        self._tokenizer = tokenizer
        self._bos_id = int(bos_id)

    @classmethod
    def tiny(cls) -> PromptTokenizer:
        """The offline test tokenizer from :func:`build_tiny_tokenizer`."""
        return cls(build_tiny_tokenizer(), BOS_ID)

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
