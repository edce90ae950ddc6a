import copy

import pytest


@pytest.fixture
def copy_cache():
    """An independent copy of a KVCache (tests compare a cache before and after writes)."""

    def make(cache):
        new = copy.copy(cache)
        new.k, new.v = [t.clone() for t in cache.k], [t.clone() for t in cache.v]
        return new

    return make
