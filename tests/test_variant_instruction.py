"""benchmarks/variant_instruction.py: the policy gets the replaced instruction, and the base wording is the base task's."""

import sys
from pathlib import Path

import pytest

from ttf_vla.evaluation.episode import EpisodeSpec, ModelSource, WorkerContext, run_episode

sys.path.insert(0, str(Path(__file__).parent / "evaluation"))  # fake_env
from fake_env import ScriptedEnv  # noqa: E402


@pytest.fixture(scope="module")
def script(benchmark_script):
    return benchmark_script("variant_instruction")


def test_the_episode_runs_with_the_replaced_instruction_and_nothing_else_changes(script, tiny_checkpoint_dir):
    factory = script.WordedFactory(make_env=ScriptedEnv)
    context = WorkerContext(ModelSource(str(tiny_checkpoint_dir)), env_factory=factory)
    spec = EpisodeSpec("libero_object_lan", 0, 0, "off", 4, "libero_object_no_noops")
    policy, heard = context.policy("off"), []
    act = policy.act
    policy.act = lambda image, instruction, key: heard.append(instruction) or act(image, instruction, key)
    own = run_episode(spec, context)
    factory.instructions = {0: "pick up the bbq sauce and place it in the basket"}
    context.close_env()
    worded = run_episode(spec, context)
    assert own["error"] is None and worded["error"] is None
    assert own["instruction"] == ScriptedEnv.instruction
    assert worded["instruction"] == "pick up the bbq sauce and place it in the basket"
    assert worded["steps"] == own["steps"] == 4 and worded["suite"] == "libero_object_lan"
    assert heard == [ScriptedEnv.instruction] * 4 + ["pick up the bbq sauce and place it in the basket"] * 4


def test_the_base_wording_is_the_base_suites_task_of_the_same_name(script):
    pytest.importorskip("libero")
    from ttf_vla.envs.tasks import task_instruction

    wording = script.base_wording("libero_object_lan")
    assert wording[3] == "pick up the bbq sauce and place it in the basket" == task_instruction("libero_object", 3)
    assert task_instruction("libero_object_lan", 3) != wording[3]
