"""The OpenVLA prompt tokenizer (on the tiny tokenizer of tiny_tokenizer.py, the real id layout)."""

from __future__ import annotations

import json
import string
from pathlib import Path

import pytest

from ttf_vla.models.openvla.tokenizer import (
    BASE_VOCAB_SIZE,
    BOS_ID,
    EMPTY_PIECE_ID,
    PAD_ID,
    PAD_TOKEN,
    PROMPT_TEMPLATE,
    PromptTokenizer,
)
from ttf_vla.models.openvla.tiny_tokenizer import tiny_corpus

TYPICAL = "pick up the alphabet soup and place it in the basket"
ODD_TEXTS = (
    "put 3 bowls, 2 mugs & 1 pot (quickly!) on the stove #42",
    "place the crème brûlée café cup on the plate",
    "move it ~5cm -> left; then {grasp} [the] <handle> @ 90%",
    "tabs\tand\nnewlines and  double  spaces",
    string.printable,
)


@pytest.fixture(scope="module")
def saved_dir(tok: PromptTokenizer, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tok.save(tmp_path_factory.mktemp("openvla_tok"))


def test_constants() -> None:
    assert PROMPT_TEMPLATE == "In: What action should the robot take to {instruction}?\nOut:"
    assert (EMPTY_PIECE_ID, BOS_ID, PAD_TOKEN, PAD_ID) == (29871, 1, "<PAD>", 32000)


def test_prompt_ids_shape(tok: PromptTokenizer) -> None:
    ids = tok.prompt_ids(TYPICAL)
    assert ids[0] == BOS_ID
    assert ids[-1] == EMPTY_PIECE_ID
    assert 25 <= len(ids) <= 40
    assert all(0 <= i < BASE_VOCAB_SIZE for i in ids)
    pieces = [tok.tokenizer.id_to_token(i) for i in ids]
    assert pieces[1:10] == ["▁In", ":", "▁What", "▁action", "▁should", "▁the", "▁robot", "▁take", "▁to"]
    assert pieces[-5:] == ["?", "<0x0A>", "Out", ":", "▁"]


def test_prompt_lowercases_and_round_trips(tok: PromptTokenizer) -> None:
    mixed = "Pick Up The ALPHABET Soup and place it in the Basket"
    assert tok.prompt_ids(mixed) == tok.prompt_ids(mixed.lower())
    text = tok.prompt_text(mixed)
    assert text == PROMPT_TEMPLATE.format(instruction=mixed.lower())
    ids = tok.prompt_ids(mixed)
    assert tok.decode(ids[:-1]) == text
    assert tok.decode(ids) == text + " "  # the appended bare "▁" decodes to one space
    assert tok.decode(ids, skip_special_tokens=False).startswith("<s>")


@pytest.mark.parametrize("text", ODD_TEXTS)
def test_unusual_characters_encode_and_round_trip(tok: PromptTokenizer, text: str) -> None:
    ids = tok.encode(text)
    assert 0 not in ids  # never <unk>: single-char pieces or byte fallback cover everything
    assert tok.decode(ids) == text
    prompt_ids = tok.prompt_ids(text)
    assert tok.decode(prompt_ids[:-1]) == tok.prompt_text(text)


def test_byte_fallback_for_non_ascii(tok: PromptTokenizer) -> None:
    ids = tok.encode("é")
    pieces = [tok.tokenizer.id_to_token(i) for i in ids]
    assert pieces == ["▁", "<0xC3>", "<0xA9>"]
    assert tok.decode(ids) == "é"


def test_invalid_instruction_raises(tok: PromptTokenizer) -> None:
    for bad in ("", "   ", "\n\t"):
        with pytest.raises(ValueError, match="non-empty str"):
            tok.prompt_ids(bad)
    for bad in (None, 3, b"open the drawer", ["open"]):
        with pytest.raises(ValueError, match="non-empty str"):
            tok.prompt_ids(bad)  # type: ignore[arg-type]


def test_save_writes_hf_like_files(saved_dir: Path) -> None:
    assert {p.name for p in saved_dir.iterdir()} == {
        "tokenizer.json",
        "tokenizer_config.json",
        "special_tokens_map.json",
    }
    config = json.loads((saved_dir / "tokenizer_config.json").read_text())
    assert config["bos_token"] == "<s>"
    assert config["eos_token"] == "</s>"
    assert config["unk_token"] == "<unk>"
    assert config["pad_token"] == "<PAD>"
    assert config["add_bos_token"] is True
    assert config["model_max_length"] == 2048
    assert config["tokenizer_class"] == "LlamaTokenizer"
    special = json.loads((saved_dir / "special_tokens_map.json").read_text())
    assert special["pad_token"] == "<PAD>"


def test_save_from_dir_round_trip(tok: PromptTokenizer, saved_dir: Path) -> None:
    loaded = PromptTokenizer.from_dir(saved_dir)
    assert loaded.tokenizer.to_str() == tok.tokenizer.to_str()
    assert loaded.bos_id == tok.bos_id
    assert loaded.vocab_size == tok.vocab_size
    for prompt in (TYPICAL, *ODD_TEXTS):
        assert loaded.prompt_ids(prompt) == tok.prompt_ids(prompt)


def test_from_dir_without_config_defaults_bos(tok: PromptTokenizer, tmp_path: Path) -> None:
    tok.tokenizer.save(str(tmp_path / "tokenizer.json"))
    loaded = PromptTokenizer.from_dir(tmp_path)
    assert loaded.bos_id == BOS_ID


def test_from_dir_reads_bos_from_config(tok: PromptTokenizer, tmp_path: Path) -> None:
    tok.save(tmp_path)
    config_path = tmp_path / "tokenizer_config.json"
    config = json.loads(config_path.read_text())
    config["bos_token"] = {"__type": "AddedToken", "content": "</s>", "special": True}
    config_path.write_text(json.dumps(config))
    assert PromptTokenizer.from_dir(tmp_path).bos_id == 2


def test_from_dir_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="tokenizer.json"):
        PromptTokenizer.from_dir(tmp_path)
    with pytest.raises(FileNotFoundError, match="tokenizer.json"):
        PromptTokenizer.from_dir(tmp_path / "does_not_exist")


def _openvla_hf_ids(hf_tokenizer: object, prompt: str) -> list[int]:
    """What OpenVLA's HF code computes: tokenizer(prompt).input_ids, then +29871 if missing."""
    ids = list(hf_tokenizer(prompt).input_ids)  # type: ignore[operator]
    if ids[-1] != EMPTY_PIECE_ID:
        ids.append(EMPTY_PIECE_ID)
    return ids


@pytest.mark.parametrize("loader", ["fast_file", "auto"])
def test_parity_with_transformers(tok: PromptTokenizer, saved_dir: Path, loader: str) -> None:
    transformers = pytest.importorskip("transformers")
    if loader == "fast_file":
        hf = transformers.PreTrainedTokenizerFast(tokenizer_file=str(saved_dir / "tokenizer.json"))
    else:
        hf = transformers.AutoTokenizer.from_pretrained(str(saved_dir))
        assert hf.pad_token_id == PAD_ID
        assert hf.bos_token_id == BOS_ID
    assert len(hf) == tok.vocab_size
    prefix_len = len("In: What action should the robot take to ")
    instructions = [p[prefix_len : -len("?\nOut:")] for p in tiny_corpus()]
    for instruction in (*instructions, "Turn ON the Stove", *ODD_TEXTS):
        prompt = tok.prompt_text(instruction)
        hf_ids = list(hf(prompt).input_ids)
        ours = tok.prompt_ids(instruction)
        assert hf_ids == [BOS_ID] + tok.encode(prompt)
        assert _openvla_hf_ids(hf, prompt) == ours, instruction


def test_tokenizers_1_is_refused_by_name(monkeypatch, tok: PromptTokenizer) -> None:
    """tokenizers 1.0 has no Tokenizer.encode: a clear error naming the supported range, not an AttributeError."""
    import tokenizers

    from ttf_vla.models.openvla.tokenizer import PromptTokenizer

    monkeypatch.setattr(tokenizers, "__version__", "1.0.0")
    with pytest.raises(RuntimeError, match=r"tokenizers 1\.0\.0 is installed.*pip install 'tokenizers>=0.19,<1'"):
        PromptTokenizer(tok.tokenizer)
