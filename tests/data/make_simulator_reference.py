"""Rebuild src/ttf_vla/envs/simulator_reference.json under the benchmark's simulator stack (MuJoCo 3.3.2).

    .venv/bin/python tests/data/make_simulator_reference.py

It records the scripted expert's closed-loop pick-and-place of the cream cheese (libero_object task 1,
initial state 0, no noise, the side approach) as the open-loop action sequence, checks that replaying it gives the same end
state, then stores the three signatures of `ttf_vla.envs.fidelity` and checks the bowl's seating on all 50
initial states of libero_spatial task 5.

    PYTHONPATH=DIR .venv/bin/python tests/data/make_simulator_reference.py --drift

with DIR holding MuJoCo 3.17 (`pip install --no-deps --target DIR mujoco==3.17.0`) records only the `drift`
part: the reset frames of `fidelity.DRIFT_SCENES` under that renderer, kept beside the rest.
"""

import json
import sys
import time

import numpy as np

from ttf_vla.demos.expert import ScriptedExpert
from ttf_vla.envs import fidelity
from ttf_vla.envs.libero import LiberoEnv
from ttf_vla.envs.simulator import BENCHMARK_STACK, check_simulator, simulator_stack


def expert_actions(suite: str, task: int, init: int) -> tuple[np.ndarray, dict]:
    with LiberoEnv(suite, task) as env:
        obs = env.reset(init)
        expert = ScriptedExpert(env, side_approach=fidelity.OPEN_LOOP_SIDE_APPROACH)
        expert.reset(obs)
        actions = []
        for _ in range(280):
            actions.append(np.round(expert.act(obs), 6))  # as stored, so the replay executes the same numbers
            obs, done = env.step(actions[-1])
            if done:
                break
        assert done, "the expert did not finish the reference episode"
        end = {"eef": np.asarray(obs["robot0_eef_pos"]).tolist(), "bodies": fidelity._body_positions(env)}
        replayed = fidelity.replay(env, init, np.stack(actions))
    gap = max(np.abs(np.subtract(replayed["eef"], end["eef"])).max(),
              *(np.abs(np.subtract(replayed["bodies"][n], p)).max() for n, p in end["bodies"].items()))
    assert gap < 1e-9, f"replaying the expert's actions did not reproduce its episode (off by {gap} m)"
    return np.stack(actions), end


def record_drift() -> None:
    stack = simulator_stack()
    if stack["mujoco"] == BENCHMARK_STACK["mujoco"]:
        sys.exit(f"--drift records another renderer's frames; this is MuJoCo {stack['mujoco']}")
    reference = fidelity.load_reference()
    reference["drift"] = {"simulator": stack, "reset_grey": fidelity.reset_grey(fidelity.DRIFT_SCENES)}
    fidelity.REFERENCE_FILE.write_text(json.dumps(reference, sort_keys=True) + "\n")
    print(f"wrote the drift frames of MuJoCo {stack['mujoco']} into {fidelity.REFERENCE_FILE}")


def main() -> None:
    if "--drift" in sys.argv[1:]:
        return record_drift()
    stack = check_simulator()  # refuses anything but the benchmark's stack
    start = time.time()
    actions, _ = expert_actions(*fidelity.OPEN_LOOP_SCENE)
    reference = {"simulator": stack, "open_loop": {"actions": actions.tolist()}}
    if "drift" in fidelity.load_reference():
        reference["drift"] = fidelity.load_reference()["drift"]
    measured = fidelity.measure(reference)
    reference.update(reset_grey=measured["reset_grey"], seating=measured["seating"])
    reference["open_loop"].update(measured["open_loop"])
    assert not fidelity.compare(measured, reference)
    with LiberoEnv(*fidelity.SEATING_TASK) as env:
        offsets = fidelity.seating_offsets(env, range(50))
    print(f"{fidelity.SEATING_TASK}: bowl-ramekin offset over all 50 initial states: {min(offsets):.4f}..{max(offsets):.4f} m")
    assert max(offsets) < fidelity.SEATED_WITHIN
    fidelity.REFERENCE_FILE.write_text(json.dumps(reference, sort_keys=True) + "\n")
    print(f"wrote {fidelity.REFERENCE_FILE} ({fidelity.REFERENCE_FILE.stat().st_size / 1e3:.0f} kB, "
          f"{len(actions)} open-loop steps) in {time.time() - start:.0f} s")


if __name__ == "__main__":
    main()
