"""TextureLook: every frame of an episode rendered a second time, in a texture perturbation's look (slow: real
LIBERO)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero")

from ttf_vla.envs.libero import LiberoEnv  # noqa: E402
from ttf_vla.envs.looks import TextureLook  # noqa: E402
from ttf_vla.envs.perturb import parse_perturbation  # noqa: E402

MARKED = parse_perturbation("texture:marked=1")
ACTIONS = [np.array([0.5, 0.2, -0.3, 0.0, 0.0, 0.0, -1.0])] * 3  # the arm moves, so the states differ


def test_only_texture_perturbations_make_a_look():
    with pytest.raises(ValueError, match="textures only"):
        TextureLook(parse_perturbation("light:scale=0.5"))
    with pytest.raises(RuntimeError, match="no frame yet"):
        TextureLook(MARKED).frame


def _episode(env: LiberoEnv, scene=None, look=None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(the env's frames, the look's) over a reset and the ACTIONS."""
    obs = env.reset(0, scene=scene, look=look)
    frames, twins = [env.frame(obs)], [look.frame if look else None]
    for action in ACTIONS:
        obs, _ = env.step(action)
        frames.append(env.frame(obs))
        twins.append(look.frame if look else None)
    return frames, twins


@pytest.mark.slow
def test_a_look_renders_each_frame_in_the_perturbed_scene_and_the_env_keeps_its_own():
    with LiberoEnv("libero_object", 2) as env:  # the salad dressing: both of libero_object's marked textures in view
        marked, _ = _episode(env, scene=MARKED)
        plain, _ = _episode(env)
        look = TextureLook(MARKED)
        own, twins = _episode(env, look=look)
        assert len(look.changed) == 2  # the floor and the bottle
        for step in range(len(ACTIONS) + 1):
            np.testing.assert_array_equal(twins[step], marked[step])
            np.testing.assert_array_equal(own[step], plain[step])
        assert np.abs(twins[0].astype(int) - own[0]).mean() > 10  # the two looks do differ
        env.reset(0)
        with pytest.raises(RuntimeError, match="reset without this look"):
            look.frame
