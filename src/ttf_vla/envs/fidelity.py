"""Measurements that tell the benchmark's simulator from another one, and the stored reference they match.

Three signatures, each cheap and each known to change between MuJoCo 3.3.2 and newer releases
(docs/simulator.md):

- **Reset frames**: per-patch mean grey (16 x 16 patches) of the raw agentview frame after the protocol's
  reset (initial state, then the wait steps), for one scene of each of the four suites.
- **Seating**: libero_spatial task 5 stores its bowl about 1 cm above the ramekin and relies on the settle
  after the reset to seat it; the horizontal distance between bowl and ramekin tells seated from fallen off.
- **Open loop**: a stored action sequence (the scripted expert's pick-and-place of the cream cheese box,
  recorded once in closed loop) replayed from the same initial state. The fingers' pads and the box
  are boxes, and the grasp, lift and drop are box-box contact physics, which MuJoCo 3.4.0 changed; the
  replay is deterministic to 1e-15 m on one stack, so the end positions move when the physics does.

`measure()` takes all three on the installed stack; `compare()` checks them against
`simulator_reference.json`, which `tests/data/make_simulator_reference.py` wrote under the benchmark's stack.
Its `drift` part holds reset frames of libero_object under MuJoCo 3.17, which the benchmark's stack reproduces
when it reads the PNGs marked sRGB as sRGB (`texture:marked=1`): that reading is the whole rendering drift.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

REFERENCE_FILE = Path(__file__).with_name("simulator_reference.json")

RESET_SCENES = (("libero_spatial", 5, 0), ("libero_object", 0, 0), ("libero_goal", 0, 0), ("libero_10", 0, 0))
PATCH = 16  # pixels per patch side on the 256 x 256 frame

SEATING_TASK = ("libero_spatial", 5)
SEATING_BODIES = ("akita_black_bowl_1_main", "glazed_rim_porcelain_ramekin_1_main")
SEATED_WITHIN = 0.03  # m between the bowl's and the ramekin's centres, horizontally (seated: 0.015, off: 0.06)

DRIFT_SCENES = (("libero_object", 0, 0), ("libero_object", 2, 0))  # task 2's salad dressing is marked sRGB too
DRIFT_EMULATION = "texture:marked=1"

OPEN_LOOP_SCENE = ("libero_object", 1, 0)
OPEN_LOOP_SIDE_APPROACH = 0.06  # the expert of the embedded model's recipe (`ScriptedExpert(side_approach=...)`)

# Tolerances: what two runs of the same stack may differ by (rendering is software, physics deterministic).
GREY_TOLERANCE = 1.0  # grey levels, per patch
DRIFT_TOLERANCE = 1.5  # grey levels per patch between 3.17 and its emulation under 3.3.2 (measured: 0.9 at most)
POSITION_TOLERANCE = 1e-5  # m (a replay on one stack: 1e-15; under MuJoCo 3.17 the box ends 0.9 mm away)


def patch_grey(frame: np.ndarray, patch: int = PATCH) -> np.ndarray:
    """Mean grey (ITU-R 601 luma) of each `patch` x `patch` block of an HxWx3 uint8 frame: [H/patch, W/patch]."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] % patch or frame.shape[1] % patch:
        raise ValueError(f"frame must be HxWx3 with sides divisible by {patch}, got {frame.shape}")
    grey = frame.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    h, w = grey.shape
    return grey.reshape(h // patch, patch, w // patch, patch).mean(axis=(1, 3))


def reset_grey(scenes, scene: str = "") -> dict[str, list]:
    """`patch_grey` of each (suite, task, init) scene's reset frame, keyed "suite/task/init"; `scene` is a scene
    perturbation label applied at the reset (e.g. `DRIFT_EMULATION`)."""
    from .libero import LiberoEnv
    from .perturb import parse_perturbation

    perturbation = parse_perturbation(scene) if scene else None
    out = {}
    for suite, task, init in scenes:
        with LiberoEnv(suite, task) as env:
            out[f"{suite}/{task}/{init}"] = np.round(patch_grey(env.frame(env.reset(init, scene=perturbation))), 3).tolist()
    return out


def _body_positions(env: Any) -> dict[str, list[float]]:
    raw = env.raw_env.env
    data = raw.sim.data._data
    return {name: data.xpos[body].tolist() for name, body in sorted(raw.obj_body_id.items())}


def seating_offsets(env: Any, states: range | list[int]) -> list[float]:
    """Horizontal bowl-ramekin distance after the protocol's reset to each initial state (libero_spatial task 5)."""
    offsets = []
    for index in states:
        env.reset(index)
        raw = env.raw_env.env
        data, model = raw.sim.data._data, raw.sim.model._model
        bowl, ramekin = (data.xpos[model.body(name).id] for name in SEATING_BODIES)
        offsets.append(float(np.linalg.norm(bowl[:2] - ramekin[:2])))
    return offsets


def replay(env: Any, init: int, actions: np.ndarray) -> dict:
    """Reset to `init`, execute `actions` open loop; the hand's and every object's end position."""
    obs = env.reset(init)
    for action in np.asarray(actions, dtype=np.float64):
        obs, _ = env.step(action)
    return {"eef": np.asarray(obs["robot0_eef_pos"]).tolist(), "bodies": _body_positions(env)}


def load_reference() -> dict:
    return json.loads(REFERENCE_FILE.read_text())


def measure(reference: dict | None = None, seating_states: range | list[int] = range(0, 50, 10)) -> dict:
    """All three signatures on the installed stack (six envs: about two minutes on 2 cores). The open-loop
    actions come from `reference` (default: the stored one)."""
    from .libero import LiberoEnv
    from .simulator import simulator_stack

    reference = reference or load_reference()
    out: dict[str, Any] = {"simulator": simulator_stack(), "reset_grey": {}}
    for suite, task, init in RESET_SCENES:
        with LiberoEnv(suite, task) as env:
            out["reset_grey"][f"{suite}/{task}/{init}"] = np.round(patch_grey(env.frame(env.reset(init))), 3).tolist()
            if (suite, task) == SEATING_TASK:
                out["seating"] = dict(zip(map(str, seating_states), seating_offsets(env, seating_states)))
    suite, task, init = OPEN_LOOP_SCENE
    with LiberoEnv(suite, task) as env:
        out["open_loop"] = replay(env, init, reference["open_loop"]["actions"])
    return out


def compare(measured: dict, reference: dict | None = None) -> list[str]:
    """What in `measured` differs from the reference beyond the tolerances; empty = the benchmark's simulator."""
    reference = reference or load_reference()
    problems = []
    for scene, grey in reference["reset_grey"].items():
        if scene not in measured.get("reset_grey", {}):
            continue
        diff = np.abs(np.asarray(measured["reset_grey"][scene]) - np.asarray(grey))
        if diff.max() > GREY_TOLERANCE:
            problems.append(f"reset frame of {scene}: per-patch grey differs by up to {diff.max():.1f} levels "
                            f"(mean {diff.mean():.1f}; tolerance {GREY_TOLERANCE})")
    for state, offset in measured.get("seating", {}).items():
        if offset > SEATED_WITHIN:
            problems.append(f"{SEATING_TASK[0]} task {SEATING_TASK[1]} initial state {state}: the bowl settles "
                            f"{100 * offset:.1f} cm from the ramekin's centre, not on it (within {100 * SEATED_WITHIN:.0f} cm)")
    if "open_loop" in measured:
        ref, got = reference["open_loop"], measured["open_loop"]
        moved = {"eef": float(np.abs(np.subtract(got["eef"], ref["eef"])).max())}
        moved.update({name: float(np.abs(np.subtract(got["bodies"][name], pos)).max()) for name, pos in ref["bodies"].items()})
        worst = max(moved, key=moved.get)
        if moved[worst] > POSITION_TOLERANCE:
            problems.append(f"open-loop sequence on {'/'.join(map(str, OPEN_LOOP_SCENE))}: {worst} ends "
                            f"{1000 * moved[worst]:.3f} mm from the reference (tolerance {1000 * POSITION_TOLERANCE:.3f} mm)")
    return problems
