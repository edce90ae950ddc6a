"""A second look at the same state: every camera frame of a `LiberoEnv` rendered twice, in the scene's own
textures and in a texture perturbation's (`texture:marked=1`: MuJoCo >= 3.3.3's renderer drift).

A rollout then yields pairs of frames that differ in the textures' look alone. A second env in the process
cannot give them (robosuite renders into whichever GL context is current, so a `LiberoEnv` refuses to step
once another was built or reset after it), and rendering after `step` returns would not match either:
robosuite samples the camera inside the step, at its first physics substep. So the camera's own sensor
renders the twin, right after the observation's image: the perturbed texels are uploaded for it and the
scene's own put back.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .perturb import Perturbation, texels


class TextureLook:
    """Pass it to `LiberoEnv.reset(..., look=)` (or `reset_random`); after that reset and each step, `frame` is the
    twin of `env.frame(obs)` in this look. `rng` draws a random texture kind's changes (`texture:srgb=P`) anew at
    every reset, as `apply_scene` does; `texture:marked=1` draws nothing."""

    def __init__(self, perturbation: Perturbation, rng: np.random.Generator | None = None):
        if perturbation.kind != "texture":
            raise ValueError(f"a look changes textures only (texture:srgb=P,gain=G,marked=M), got {perturbation.label}")
        self.perturbation, self.rng = perturbation, rng
        self.env: Any = None
        self.model: Any = None
        self.changed: list[int] = []
        self._frame: np.ndarray | None = None

    @property
    def frame(self) -> np.ndarray:
        """The twin of the env's latest camera frame (HxWx3 uint8, oriented as `env.frame`)."""
        if self.env is None or self._frame is None:
            raise RuntimeError("no frame yet: pass this look to LiberoEnv.reset(..., look=) first")
        if self.env.raw_env.env.sim.model._model is not self.model:
            raise RuntimeError("the env was reset without this look since (a reset loads a fresh model): pass it to "
                               "every reset")
        return self._frame

    def attach(self, env: Any) -> None:
        """Called by `LiberoEnv` (`env`) on the model a reset has just loaded, before its settling steps."""
        robosuite_env = env.raw_env.env
        sim, model = robosuite_env.sim, robosuite_env.sim.model._model
        own = model.tex_data.copy()
        env.change_scene(model, self.perturbation, self.rng)
        perturbed = model.tex_data.copy()
        model.tex_data[:] = own
        self.env, self.model, self._frame = env, model, None
        self.changed = [t for t in range(model.ntex) if not np.array_equal(own[texels(model, t)], perturbed[texels(model, t)])]
        observable = robosuite_env._observables[f"{env.camera}_image"]
        sensor = observable._sensor

        def upload(data: np.ndarray) -> None:
            import mujoco

            model.tex_data[:] = data
            context = sim._render_context_offscreen
            context.gl_ctx.make_current()
            for texture in self.changed:
                mujoco.mjr_uploadTexture(model, context.con, texture)

        def both_looks(obs_cache: dict) -> np.ndarray:
            image = sensor(obs_cache)
            upload(perturbed)
            try:
                self._frame = np.array(sensor(obs_cache))
            finally:
                upload(own)
            return image

        both_looks.__modality__ = sensor.__modality__  # what robosuite's sensor decorator sets
        observable.set_sensor(both_looks)
