"""The installed simulator reproduces the benchmark's: reset frames, the bowl's seating, an open-loop sequence.

The reference (src/ttf_vla/envs/simulator_reference.json) was written under MuJoCo 3.3.2 by
tests/data/make_simulator_reference.py. Under MuJoCo 3.17 every check here fails: the libero_object floor
is 36 grey levels darker, the bowl settles 6.2 cm from the ramekin, and the replayed pick-and-place of a box
leaves it 0.9 mm from where it ends under 3.3.2. The rendering drift is all in how the textures are read:
3.3.2 reading the PNGs marked sRGB as sRGB (`texture:marked=1`) reproduces 3.17's frames.
"""

import copy

import numpy as np
import pytest

from ttf_vla.envs import fidelity


def test_patch_grey_is_the_mean_luma_of_each_block():
    frame = np.zeros((32, 48, 3), np.uint8)
    frame[:16, :16] = (255, 0, 0)
    frame[16:, 32:] = (10, 20, 30)
    grey = fidelity.patch_grey(frame)
    assert grey.shape == (2, 3) and grey[0, 0] == pytest.approx(0.299 * 255) and grey[1, 2] == pytest.approx(18.15)
    with pytest.raises(ValueError, match="divisible by 16"):
        fidelity.patch_grey(np.zeros((20, 32, 3), np.uint8))


def test_compare_names_what_drifted():
    reference = fidelity.load_reference()
    assert set(reference["reset_grey"]) == {f"{s}/{t}/{i}" for s, t, i in fidelity.RESET_SCENES}
    same = copy.deepcopy({k: reference[k] for k in ("reset_grey", "seating", "open_loop")})
    assert fidelity.compare(same, reference) == []
    drifted = copy.deepcopy(same)
    scene = "libero_object/0/0"
    drifted["reset_grey"][scene] = (np.asarray(drifted["reset_grey"][scene]) - 36).tolist()
    drifted["seating"]["0"] = 0.062
    drifted["open_loop"]["bodies"]["cream_cheese_1"][0] += 0.0009
    problems = fidelity.compare(drifted, reference)
    assert len(problems) == 3
    assert "libero_object/0/0" in problems[0] and "36.0 levels" in problems[0]
    assert "6.2 cm from the ramekin" in problems[1]
    assert "cream_cheese_1 ends 0.900 mm" in problems[2]


@pytest.mark.slow
def test_the_installed_simulator_reproduces_the_stored_reference():
    measured = fidelity.measure()
    assert fidelity.compare(measured) == []
    # The sampled initial states of libero_spatial task 5 (0, 10, 20, 30, 40) seat the bowl in the ramekin.
    assert max(measured["seating"].values()) < 0.02


@pytest.mark.slow
def test_reading_the_pngs_marked_srgb_as_srgb_reproduces_the_stored_317_frames():
    drift = fidelity.load_reference()["drift"]
    assert drift["simulator"]["mujoco"] == "3.17.0" and set(drift["reset_grey"]) == {f"{s}/{t}/{i}" for s, t, i in fidelity.DRIFT_SCENES}
    plain = fidelity.reset_grey(fidelity.DRIFT_SCENES)
    emulated = fidelity.reset_grey(fidelity.DRIFT_SCENES, fidelity.DRIFT_EMULATION)
    for scene, grey in drift["reset_grey"].items():
        assert np.abs(np.subtract(plain[scene], grey)).mean() > 20  # the benchmark's picture is not 3.17's
        assert np.abs(np.subtract(emulated[scene], grey)).max() < fidelity.DRIFT_TOLERANCE  # its emulation is
