"""The embedded default model: a trained policy, checked against stored artifacts."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ttf_vla.models.defaults import DEFAULT_TASKS, default_checkpoint
from ttf_vla.envs.preprocess import postprocess_action
from ttf_vla.models.openvla import inspect_checkpoint, load_checkpoint
from ttf_vla.policies import OpenVLAPolicy

HELD_OUT = Path(__file__).parents[1] / "data" / "heldout_demo_frames.npz"


@pytest.fixture(scope="module")
def shipped():
    torch.set_num_threads(1)
    return load_checkpoint(default_checkpoint(), dtype=torch.float32)


def test_the_shipped_checkpoint_is_small_and_complete():
    path = default_checkpoint()
    config = inspect_checkpoint(path)  # every tensor present with the architecture's shape
    assert config.ttf_attention_layer == 1 and config.text.num_hidden_layers == 3
    assert list(config.norm_stats) == ["libero_object_no_noops"]
    shards = sorted(path.glob("*.safetensors"))
    assert shards and max(p.stat().st_size for p in shards) < 20 * 1024**2  # git-friendly files
    assert sum(p.stat().st_size for p in shards) < 40 * 1024**2
    info = json.loads((path / "train.json").read_text())
    assert info["step"] == info["config"]["steps"]
    # What `ttf-vla eval libero` runs by default is what the model was trained on (an alignment run names no
    # tasks: its folder holds only those).
    from ttf_vla.envs.tasks import task_instruction

    assert [task_instruction("libero_object", t) for t in DEFAULT_TASKS] == info["data"]["instructions"]


def test_regression_on_held_out_demo_frames(shipped):
    """Frames of demo episodes the model never trained on: the stored tokens, and agreement with the expert."""
    data = np.load(HELD_OUT)
    policy = OpenVLAPolicy(shipped, setting="off")
    tokens, gripper_agrees, errors = [], [], []
    for frame, instruction, expert in zip(data["frames"], data["instructions"], data["expert_actions"]):
        policy.reset()
        action = policy.act(frame, str(instruction), "libero_object_no_noops")
        tokens.append(policy.last.token_ids)
        gripper_agrees.append(postprocess_action(action)[6] == postprocess_action(expert)[6])
        errors.append(np.abs(action[:3] - expert[:3]).mean())
    assert np.array_equal(np.array(tokens), data["tokens"])  # the model, bit for bit, as shipped
    # Two frames per held-out episode, at 1/4 (approach) and 3/4 (carry), of every task it was trained on
    # (LIBERO's look, held out by run8 and its ancestors, and run9's randomised scenes; run10 trained on its
    # teacher's rollouts alone): as shipped, the gripper command agrees with the expert's on 21 of 22 (random
    # weights: about half).
    trained = json.loads((default_checkpoint() / "train.json").read_text())["data"]["instructions"]
    assert {str(i) for i in data["instructions"]} == set(trained)
    # action units (1 = a 5 cm command): 0.04 as shipped, about 0.9 with random weights
    assert np.mean(gripper_agrees) > 0.9 and np.mean(errors) < 0.1


def test_an_embedded_model_name_stands_for_its_folder(tmp_path, monkeypatch):
    import argparse

    from ttf_vla.models.defaults import DEFAULT_NAME, EMBEDDED_MODELS, OFT_NAME, checkpoint_arg

    assert checkpoint_arg(DEFAULT_NAME) == str(default_checkpoint())
    assert checkpoint_arg("runs/x/checkpoint") == "runs/x/checkpoint"  # a path stays as given
    monkeypatch.chdir(tmp_path)
    (tmp_path / DEFAULT_NAME).mkdir()
    assert checkpoint_arg(DEFAULT_NAME) == DEFAULT_NAME  # a folder of that name here wins over the package's
    if not (EMBEDDED_MODELS[OFT_NAME] / "config.json").is_file():
        with pytest.raises(argparse.ArgumentTypeError, match="not shipped yet.*recipe --model oft"):
            checkpoint_arg(OFT_NAME)


def test_the_cli_takes_the_name_wherever_it_takes_a_checkpoint():
    from ttf_vla.cli import build_parser

    parser, folder = build_parser(), str(default_checkpoint())
    assert parser.parse_args(["eval", "libero", "--out", "o", "--checkpoint", "libero-object-small"]).checkpoint == folder
    assert parser.parse_args(["train", "--demos", "d", "--out", "o", "--init", "libero-object-small"]).init == folder
    assert parser.parse_args(["demos", "collect", "--out", "o", "--policy", "libero-object-small"]).policy == folder


def test_a_run_records_its_inputs_by_name_or_relative_to_its_folder(tmp_path):
    """No record names one machine's folders: an embedded model by its name, the rest relative to the run."""
    from ttf_vla.models.defaults import DEFAULT_NAME, recorded_location, recorded_path
    from ttf_vla.evaluation.libero_eval import EvalConfig, protocol

    run, checkpoint = tmp_path / "runs" / "eval", tmp_path / "models" / "run10" / "checkpoint"
    assert recorded_path(default_checkpoint(), run) == DEFAULT_NAME
    assert recorded_path(checkpoint, run) == "../../models/run10/checkpoint"
    assert recorded_location("../../models/run10/checkpoint", run) == checkpoint.resolve()
    assert recorded_location(DEFAULT_NAME, run) == default_checkpoint().resolve()
    assert recorded_location(str(checkpoint), tmp_path / "elsewhere") == checkpoint.resolve()  # older, absolute records
    recorded = protocol(EvalConfig(checkpoint=str(default_checkpoint()), suites=["libero_object"], settings=["off"], out=str(run)))
    assert recorded["checkpoint"] == DEFAULT_NAME and len(recorded["weights"]) == 16
