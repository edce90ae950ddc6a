"""LIBERO tasks and environments, set up as OpenVLA (and the TTF paper) evaluate them.

Importing this module is cheap: LIBERO, robosuite and MuJoCo are imported when an environment is first
built, headless (`headless`: ``MUJOCO_GL=egl`` unless the user chose otherwise) and with LIBERO's stdout
sent to stderr. Suites and tasks: `tasks`.

Protocol (OpenVLA's ``run_libero_eval``): ``OffScreenRenderEnv`` from the task's BDDL file with a
256x256 camera, ``env.seed(0)`` (``seed``: openpi's protocol seeds it with the run's seed, `envs.protocols`); per episode ``env.reset()``, ``env.set_init_state(states[i])``,
:data:`NUM_WAIT_STEPS` steps of :data:`WAIT_ACTION` while objects settle, then up to
:func:`max_steps` policy steps; success is the ``done`` flag of ``env.step``.
"""

from __future__ import annotations

import warnings
import weakref
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from .headless import stdout_to_stderr
from .tasks import bddl_path, benchmark_suite, check_task_index, load_states, task_instruction

if TYPE_CHECKING:
    from .perturb import Perturbation
    from .looks import TextureLook

NUM_WAIT_STEPS = 10
"""Steps of :data:`WAIT_ACTION` after setting the initial state, while the objects settle."""

WAIT_ACTION: list[float] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
"""No motion, gripper open (LIBERO convention: -1 = open)."""


WRIST_CAMERA = "robot0_eye_in_hand"
"""LIBERO's wrist camera (OpenVLA-OFT's second image)."""
# robosuite renders into whichever GL context is current, not its own, and building or resetting an env makes
# its new context current: with two envs in one process, the other one's frames come out as garbage from then
# on, silently. So only the env built or reset last may step.
_rendering: "weakref.ReferenceType[LiberoEnv] | None" = None


def proprio(obs: dict[str, Any], dtype=np.float32) -> np.ndarray:
    """The 8-D proprioceptive state OpenVLA-OFT and pi0 read: end-effector position (3), its orientation as an
    axis-angle vector (3) and the two finger joints (2), computed in float64, returned as `dtype` (float32 for
    OFT's episodes; openpi's LIBERO client sends the float64 itself)."""
    return np.concatenate(
        [np.asarray(obs["robot0_eef_pos"], np.float64), quat_to_axis_angle(obs["robot0_eef_quat"]),
         np.asarray(obs["robot0_gripper_qpos"], np.float64)]
    ).astype(dtype)


def quat_to_axis_angle(quat_xyzw) -> np.ndarray:
    """An (x, y, z, w) unit quaternion as an axis-angle vector (axis times angle in radians), as robosuite's."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    sine = np.sqrt(1.0 - w * w)
    if np.isclose(sine, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(w) / sine


class LiberoEnv:
    """One LIBERO task rendered off-screen, with OpenVLA's reset protocol.

    Only ``camera`` is rendered (the policy reads the ``agentview`` image alone), at
    ``resolution`` x ``resolution``; ``wrist=True`` renders the wrist camera too (`wrist_frame`).
    In one process only the env built or reset last can step (robosuite renders into the current GL context).
    """

    def __init__(self, suite: str, task_index: int, resolution: int = 256, camera: str = "agentview", wrist: bool = False,
                 seed: int = 0):
        name = suite.lower()
        task_index = check_task_index(name, task_index)
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 1:
            raise ValueError(f"resolution must be a positive int, got {resolution!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {seed!r}")
        self.suite = name
        self.task_index = task_index
        self.resolution = int(resolution)
        self.camera = str(camera)
        self.wrist = bool(wrist)
        self.seed = int(seed)
        self._states = load_states(name, task_index)
        task = benchmark_suite(name).get_task(task_index)
        self.task_name: str = task.name
        self._instruction: str = task_instruction(name, task_index)
        self.bddl_file = bddl_path(name, task_index)
        self._env: Any = None
        with stdout_to_stderr(), warnings.catch_warnings():
            # robosuite 1.4 logs through the deprecated Logger.warn at import time.
            warnings.filterwarnings("ignore", message="The 'warn' method is deprecated", category=DeprecationWarning)
            from libero.libero.envs import OffScreenRenderEnv

            env = OffScreenRenderEnv(
                bddl_file_name=self.bddl_file,
                camera_heights=self.resolution,
                camera_widths=self.resolution,
                camera_names=[self.camera, WRIST_CAMERA] if self.wrist else [self.camera],
            )
            env.seed(self.seed)  # OpenVLA's protocol: 0; openpi's: the run's seed (it moves objects even from a fixed state)
        self._env = env
        self._claim_renderer()
        self._scene_change: Any = None  # called once, on the model of the next hard reset, before it renders
        simulation = env.env
        initialize_sim = simulation._initialize_sim

        def initialize_then_change(*args: Any, **kwargs: Any) -> None:
            # robosuite's reset: load the XML, make the sim (here), then the render context, which copies
            # the textures to the GPU: a scene change must land between the two.
            initialize_sim(*args, **kwargs)
            change, self._scene_change = self._scene_change, None
            if change is not None:
                change(simulation.sim.model._model)

        simulation._initialize_sim = initialize_then_change

    # ----------------------------------------------------------------- properties
    @property
    def instruction(self) -> str:
        """The task's language instruction (as OpenVLA's prompt uses it)."""
        return self._instruction

    @property
    def num_init_states(self) -> int:
        return int(self._states.shape[0])

    @property
    def raw_env(self) -> Any:
        """The underlying ``OffScreenRenderEnv``."""
        self._require_open()
        return self._env

    def _claim_renderer(self) -> None:
        global _rendering
        _rendering = weakref.ref(self)

    def _require_renderer(self) -> None:
        latest = _rendering() if _rendering is not None else None
        if latest is not self:
            other = repr(latest) if latest is not None else "another LiberoEnv (since gone)"
            raise RuntimeError(f"{other} was built or reset in this process after this env; robosuite renders into "
                               "whichever GL context is current, so this env's frames would come out wrong. Reset this "
                               "env again before stepping it, or run each env in its own process (`eval libero --envs N`)")

    def _require_open(self) -> None:
        if self._env is None:
            raise RuntimeError("LiberoEnv is closed")

    # ----------------------------------------------------------------- episode
    def reset(self, init_state_index: int, scene: Perturbation | None = None, scene_seed: Sequence[int] = (),
              look: "TextureLook | None" = None) -> dict[str, Any]:
        """Reset, set initial state ``init_state_index``, run the wait steps; return the observation.

        ``scene`` (a light, camera or texture `Perturbation`) changes the freshly loaded scene before it is
        rendered; a random one (texture) draws from ``scene_seed`` (the episode's `episode_seed`). ``look``
        (`envs.looks.TextureLook`) renders every frame of the episode a second time, in its look.
        """
        self._require_open()
        n = self.num_init_states
        if isinstance(init_state_index, bool) or not isinstance(init_state_index, (int, np.integer)):
            raise TypeError(f"init_state_index must be an int, got {type(init_state_index).__name__}")
        if not 0 <= int(init_state_index) < n:
            raise IndexError(
                f"init_state_index {init_state_index} out of range for {self.suite} task "
                f"{self.task_index}: valid 0..{n - 1}"
            )
        with stdout_to_stderr():
            self._reset_scene(scene, scene_seed, look)
            obs = self._env.set_init_state(self._states[int(init_state_index)])
            wait = np.asarray(WAIT_ACTION, dtype=np.float64)
            for _ in range(NUM_WAIT_STEPS):
                obs, _reward, _done, _info = self._env.step(wait)
        return obs

    def reset_random(self, seed: int, scene: Perturbation | None = None, look: "TextureLook | None" = None) -> dict[str, Any]:
        """Reset to a fresh placement drawn from the task's own placement sampler, then wait.

        Demonstrations are collected from such placements so that the 50 fixed evaluation states
        stay unseen. LIBERO's samplers draw from NumPy's global RNG, so ``seed`` fixes the layout;
        ``scene`` (as in `reset`) draws from the same seed; ``look`` as in `reset`.
        """
        self._require_open()
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        with stdout_to_stderr():
            np.random.seed(int(seed))
            obs = self._reset_scene(scene, (int(seed),), look)
            wait = np.asarray(WAIT_ACTION, dtype=np.float64)
            for _ in range(NUM_WAIT_STEPS):
                obs, _reward, _done, _info = self._env.step(wait)
        return obs

    def _reset_scene(self, scene: Perturbation | None, seed: Sequence[int], look: "TextureLook | None" = None) -> dict[str, Any]:
        """The env's reset, with ``scene`` applied to the model it loads (none: LIBERO's scene untouched), and
        ``look`` attached to it (its twin frames start with the settling steps that follow)."""
        obs = self._reset_model(scene, seed)
        self._claim_renderer()
        if look is not None:
            look.attach(self)
        return obs

    def _reset_model(self, scene: Perturbation | None, seed: Sequence[int]) -> dict[str, Any]:
        if scene is None:
            return self._env.reset()
        rng = np.random.default_rng([*map(int, seed), 7])  # 7: apart from the streams the same seed starts elsewhere
        self._scene_change = lambda model: self.change_scene(model, scene, rng)
        try:
            obs = self._env.reset()
            missed = self._scene_change is not None  # the hook clears it when it runs
        finally:
            self._scene_change = None
        if missed:
            raise RuntimeError(f"{scene.label} needs robosuite's hard reset (a fresh model per reset); this env "
                               "reset without reloading its model")
        return obs

    def change_scene(self, model: Any, scene: Perturbation, rng: np.random.Generator | None) -> None:
        """`perturb.apply_scene` on the model this env's reset has just loaded, given the model's XML when the
        perturbation reads the texture files it names."""
        from .perturb import apply_scene, reads_texture_files

        apply_scene(model, scene, self.camera, rng, self._env.env.model.get_xml() if reads_texture_files(scene) else "")

    def step(self, action7: Sequence[float] | np.ndarray) -> tuple[dict[str, Any], bool]:
        """Apply a 7-D LIBERO action (already post-processed); return ``(obs, done)``, done = success."""
        self._require_open()
        self._require_renderer()
        action = np.asarray(action7, dtype=np.float64)
        if action.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action.tolist()}")
        with stdout_to_stderr():
            obs, _reward, done, _info = self._env.step(action)
        return obs, bool(done)

    def frame(self, obs: dict[str, Any], camera: str | None = None) -> np.ndarray:
        """The camera image of ``obs`` as rendered (HxWx3 uint8, upside down: rotate before use)."""
        key = f"{camera or self.camera}_image"
        if key not in obs:
            raise KeyError(f"observation has no {key!r}; keys: {sorted(obs)}")
        return np.asarray(obs[key])

    def proprio(self, obs: dict[str, Any], dtype=np.float32) -> np.ndarray:
        """The 8-D proprio of ``obs`` (see `proprio`)."""
        return proprio(obs, dtype)

    def wrist_frame(self, obs: dict[str, Any]) -> np.ndarray:
        """The wrist camera's image (an env built with ``wrist=True``), as rendered."""
        if not self.wrist:
            raise RuntimeError("this LiberoEnv renders no wrist camera; build it with wrist=True")
        return self.frame(obs, WRIST_CAMERA)

    # ----------------------------------------------------------------- lifetime
    def close(self) -> None:
        env, self._env = self._env, None
        if env is not None:
            with stdout_to_stderr():
                env.close()

    def __enter__(self) -> "LiberoEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._env is None else "open"
        return (
            f"LiberoEnv(suite={self.suite!r}, task_index={self.task_index}, "
            f"resolution={self.resolution}, camera={self.camera!r}, wrist={self.wrist}, seed={self.seed}, {state})"
        )
