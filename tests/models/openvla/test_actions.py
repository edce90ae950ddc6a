import numpy as np
import pytest

from ttf_vla.models.openvla.actions import ActionTokenizer, resolve_unnorm_key, unnormalize


def test_forced_token_ids_decode_to_bin_centres():
    tokenizer = ActionTokenizer()
    decoded = tokenizer.decode([31999, 31872, 31744, 32000, 31000, 31998])
    # d = 32000 - id; index = clip(d - 1, 0, 254); centre = -1 + (2 index + 1) / 255
    expected = [-1 + 1 / 255, -1 + 255 / 255, -1 + 509 / 255, -1 + 1 / 255, -1 + 509 / 255, -1 + 3 / 255]
    np.testing.assert_allclose(decoded, expected, atol=1e-12)
    values = np.array([-0.99, -0.3, 0.0, 0.42, 1.0])
    np.testing.assert_allclose(tokenizer.decode(tokenizer.encode(values)), values, atol=1 / 255)


def test_unnormalize_respects_the_gripper_mask():
    stats = {"action": {"q01": [-1.0, 0.0, -2, -2, -2, -2, 0.0], "q99": [1.0, 4.0, 2, 2, 2, 2, 1.0], "mask": [True] * 6 + [False]}}
    normalized = np.array([0.5, 0.5, 0.0, -1.0, 1.0, 0.25, -0.8])
    out = unnormalize(normalized, stats)
    np.testing.assert_allclose(out, [0.5, 3.0, 0.0, -2.0, 2.0, 0.5, -0.8])


def test_unnorm_key_resolution():
    assert resolve_unnorm_key({"only": {}}, None) == "only"
    with pytest.raises(ValueError, match="one of: a, b"):
        resolve_unnorm_key({"b": {}, "a": {}}, None)
    with pytest.raises(ValueError, match="unknown unnorm_key 'c'; this checkpoint has: a, b"):
        resolve_unnorm_key({"a": {}, "b": {}}, "c")
