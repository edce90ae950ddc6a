"""The tiny offline tokenizer: the real Llama-2 id layout, built from the embedded corpus."""

from __future__ import annotations

import json
import string

from ttf_vla.models.openvla.tiny_tokenizer import build_tiny_tokenizer, tiny_corpus
from ttf_vla.models.openvla.tokenizer import BASE_VOCAB_SIZE, BOS_ID, PAD_TOKEN, PromptTokenizer

ACTION_IDS = range(BASE_VOCAB_SIZE - 256, BASE_VOCAB_SIZE)  # 31744 .. 31999


def test_id_layout(tok: PromptTokenizer) -> None:
    t = tok.tokenizer
    assert [t.token_to_id(s) for s in ("<unk>", "<s>", "</s>")] == [0, 1, 2]
    assert t.token_to_id("<0x00>") == 3
    assert t.token_to_id("<0xFF>") == 258
    assert [t.id_to_token(3 + b) for b in range(256)] == [f"<0x{b:02X}>" for b in range(256)]
    assert t.token_to_id("\u2581") == 29871
    assert t.token_to_id(PAD_TOKEN) == 32000
    assert t.get_vocab_size(with_added_tokens=False) == 32000
    assert tok.vocab_size == t.get_vocab_size(with_added_tokens=True) == 32001
    action_pieces = [t.id_to_token(i) for i in ACTION_IDS]
    assert all(p is not None for p in action_pieces)
    assert all(t.token_to_id(p) == i for p, i in zip(action_pieces, ACTION_IDS))
    assert len(set(t.get_vocab(with_added_tokens=True).values())) == 32001


def test_tokenizer_components_are_llama2_shaped(tok: PromptTokenizer) -> None:
    spec = json.loads(tok.tokenizer.to_str())
    assert spec["model"]["type"] == "BPE"
    assert spec["model"]["byte_fallback"] is True
    assert spec["pre_tokenizer"] is None
    assert [n["type"] for n in spec["normalizer"]["normalizers"]] == ["Prepend", "Replace"]
    assert [d["type"] for d in spec["decoder"]["decoders"]] == ["Replace", "ByteFallback", "Fuse", "Strip"]
    assert spec["post_processor"]["type"] == "TemplateProcessing"
    assert tok.tokenizer.encode("open the drawer").ids[0] == BOS_ID
    specials = {a["content"]: a["id"] for a in spec["added_tokens"] if a["special"]}
    assert specials == {"<unk>": 0, "<s>": 1, "</s>": 2, "<PAD>": 32000}


def test_prompt_lengths_realistic_for_all_libero_tasks(tok: PromptTokenizer) -> None:
    prefix = "In: What action should the robot take to "
    suffix = "?\nOut:"
    for prompt in tiny_corpus():
        instruction = prompt[len(prefix) : -len(suffix)]
        ids = tok.prompt_ids(instruction)
        assert 18 <= len(ids) <= 45, (instruction, len(ids))
        assert not set(ids) & set(ACTION_IDS)


def test_every_printable_ascii_char_has_a_piece_or_bytes(tok: PromptTokenizer) -> None:
    for ch in string.printable:
        ids = tok.tokenizer.encode(ch, add_special_tokens=False).ids
        assert ids and 0 not in ids, repr(ch)
        assert tok.decode(ids) == ch


def test_fillers_are_unreachable(tok: PromptTokenizer) -> None:
    t = tok.tokenizer
    filler = t.id_to_token(31744)
    assert len(filler) > 1
    ids = t.encode(f"{filler} {' '.join(tiny_corpus())}", add_special_tokens=False).ids
    assert not set(ids) & set(ACTION_IDS)


def test_determinism() -> None:
    first, second = build_tiny_tokenizer(), build_tiny_tokenizer()
    assert first is not second
    assert first.to_str() == second.to_str()
    second.add_special_tokens(["<extra>"])  # a caller mutating its copy leaves later builds intact
    assert build_tiny_tokenizer().to_str() == first.to_str()
