"""A tiny, offline tokenizer with the real OpenVLA / Llama-2 id layout, for the small models we build.

It is trained on an embedded corpus (every LIBERO instruction in OpenVLA's prompt template), so tests
and the embedded model never need the 500 KB real `tokenizer.json`, and its ids sit exactly where
Llama-2's do (`tokenizer.py`): the specials, the byte pieces, 29871 = the bare ``▁``, the action-token
ids 31744..31999 unreachable from text, ``<PAD>`` = 32000.
"""

from __future__ import annotations

import functools
import json
import string

from tokenizers import AddedToken, Tokenizer, decoders, normalizers, pre_tokenizers, processors
from tokenizers.models import BPE

from .tokenizer import (
    BASE_VOCAB_SIZE,
    BOS_ID,
    BOS_TOKEN,
    EMPTY_PIECE_ID,
    EOS_TOKEN,
    PAD_ID,
    PAD_TOKEN,
    PROMPT_TEMPLATE,
    SPACE_PIECE,
    UNK_TOKEN,
    PromptTokenizer,
    require_supported_tokenizers,
)

_BYTE_OFFSET = 3  # <0x00> .. <0xFF> occupy ids 3 .. 258, as in Llama-2.
_FIRST_LEARNED_ID = _BYTE_OFFSET + 256  # 259: first merged piece, as in Llama-2.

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
    require_supported_tokenizers()
    from tokenizers.trainers import BpeTrainer  # only here: building a tiny tokenizer is training, not start-up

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


def tiny_prompt_tokenizer() -> PromptTokenizer:
    """The prompt tokenizer of the small models (`build_tiny_tokenizer`)."""
    return PromptTokenizer(build_tiny_tokenizer(), BOS_ID)
