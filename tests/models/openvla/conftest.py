import copy

import pytest

from ttf_vla.models.openvla.tiny_tokenizer import tiny_prompt_tokenizer


@pytest.fixture
def copy_cache():
    """An independent copy of a KVCache (tests compare a cache before and after writes)."""

    def make(cache):
        new = copy.copy(cache)
        new.k, new.v = [t.clone() for t in cache.k], [t.clone() for t in cache.v]
        return new

    return make


@pytest.fixture(scope="module")
def tok():
    """The prompt tokenizer of the small models (the tiny tokenizer, the real id layout)."""
    return tiny_prompt_tokenizer()
