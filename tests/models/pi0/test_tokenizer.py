"""pi0's prompt as LeRobot's processor makes it, on the tiny tokenizer of PaliGemma's id layout."""

from __future__ import annotations

import pytest
import torch

from ttf_vla.models.openvla.tiny_tokenizer import build_tiny_tokenizer
from ttf_vla.models.pi0 import Pi0Tokenizer, tiny_pi0_tokenizer
from ttf_vla.models.pi0.tokenizer import BOS_ID, PAD_ID


def test_the_ids_sit_where_paligemmas_do():
    tok = tiny_pi0_tokenizer().tokenizer
    assert [tok.token_to_id(t) for t in ("<pad>", "<eos>", "<bos>", "<unk>", "\n")] == [0, 1, 2, 3, 108]
    assert tok.token_to_id("<0x00>") == 217 and tok.get_vocab_size() == 1024
    assert tok.encode("pick up", add_special_tokens=True).ids[0] == BOS_ID  # the file's own template adds <bos>


def test_a_newline_is_appended_once_then_bos_first_and_right_padding_to_48():
    prompt = tiny_pi0_tokenizer()
    tokens, mask = prompt.encode(["turn on the stove", "turn on the stove\n"])
    assert tokens.shape == mask.shape == (2, 48) and mask.dtype == torch.bool
    assert torch.equal(tokens[0], tokens[1])  # "\n" is not doubled
    n = int(mask[0].sum())
    assert tokens[0, 0] == BOS_ID and tokens[0, n - 1] == 108 and bool((tokens[0, n:] == PAD_ID).all())
    assert not mask[0, n:].any()
    assert prompt.tokenizer.decode(tokens[0, 1:n].tolist()) == "turn on the stove\n"
    first = prompt.tokenizer.id_to_token(int(tokens[0, 1]))
    assert not first.startswith("▁")  # no dummy prefix: Gemma's normaliser only replaces spaces
    assert prompt.ids("Turn On")[:2] != prompt.ids("turn on")[:2]  # no lower-casing (LeRobot's processor has none)


def test_a_long_prompt_is_truncated_to_max_length_with_bos_kept():
    prompt = tiny_pi0_tokenizer(max_length=8)
    tokens, mask = prompt.encode("pick up the black bowl between the plate and the ramekin and place it on the plate")
    assert tokens.shape == (1, 8) and bool(mask.all()) and tokens[0, 0] == BOS_ID and 108 not in tokens[0].tolist()


def test_a_tokenizer_of_another_layout_is_refused_by_name():
    with pytest.raises(ValueError, match="not a PaliGemma tokenizer: <pad> has id None, PaliGemma's is 0"):
        Pi0Tokenizer(build_tiny_tokenizer())  # OpenVLA's Llama-2 layout
