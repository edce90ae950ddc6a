"""Checkpoint identity: the weights fingerprint that results folders record."""

import shutil

import pytest

from ttf_vla.models.checkpoints import weights_fingerprint
from ttf_vla.models.openvla import make_checkpoint


def test_the_weights_fingerprint_tells_a_new_model_in_the_same_folder_from_the_old(tmp_path):
    folder = make_checkpoint(tmp_path / "model", seed=0)
    first = weights_fingerprint(folder)
    assert first == weights_fingerprint(folder) and len(first) == 16
    shutil.copytree(folder, tmp_path / "copy")
    assert weights_fingerprint(tmp_path / "copy") == first  # the weights count, not the path
    make_checkpoint(folder, seed=1)  # another model of the same architecture: the same files and sizes
    assert weights_fingerprint(folder) != first
    with pytest.raises(FileNotFoundError, match="no weight files"):
        weights_fingerprint(tmp_path)
