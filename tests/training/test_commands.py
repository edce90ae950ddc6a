import json

from ttf_vla.cli import main


def test_train_command_writes_a_checkpoint_and_resumes(fake_demos, tmp_path, capsys):
    args = ["train", "--demos", str(fake_demos), "--out", str(tmp_path / "run"), "--size", "tiny", "--steps", "2",
            "--batch-size", "2", "--save-every", "2", "--log-every", "1", "--threads", "1"]
    assert main(args) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["step"] == 2 and "[2/2] loss" in out.err
    assert (tmp_path / "run" / "checkpoint" / "config.json").is_file()
    assert main(args + ["--lr", "0.01"]) == 2  # other settings on the same run folder
    assert "different settings" in capsys.readouterr().err


def test_demos_commands_explain_bad_input(tmp_path, capsys):
    assert main(["demos", "collect", "--tasks", "a,b", "--out", str(tmp_path)]) == 2
    assert "comma-separated task indices" in capsys.readouterr().err
    assert main(["demos", "collect", "--suite", "libero_goal", "--out", str(tmp_path)]) == 2
    assert "libero_object only" in capsys.readouterr().err
    assert main(["train", "--demos", str(tmp_path / "nothing"), "--out", str(tmp_path / "run"), "--size", "tiny"]) == 2
    assert "demos.json" in capsys.readouterr().err


def test_train_refuses_demos_of_another_simulator_stack_unless_allowed(tmp_path, capsys):
    from ttf_vla.envs.simulator import BENCHMARK_STACK

    from .conftest import write_fake_demos

    benchmark = write_fake_demos(tmp_path / "benchmark", episodes_per_task=1, steps=3)
    drifted = write_fake_demos(tmp_path / "drifted", episodes_per_task=1, steps=3, seed=1)
    unrecorded = write_fake_demos(tmp_path / "unrecorded", episodes_per_task=1, steps=3, seed=2)
    for root, mujoco in ((benchmark, BENCHMARK_STACK["mujoco"]), (drifted, "3.17.0")):
        manifest = json.loads((root / "demos.json").read_text())
        stack = {**BENCHMARK_STACK, "mujoco": mujoco, "MUJOCO_GL": "egl"}
        (root / "demos.json").write_text(json.dumps({**manifest, "simulator": stack}))
    args = ["train", "--demos", f"{benchmark},{drifted},{unrecorded}", "--out", str(tmp_path / "run"), "--size", "tiny",
            "--steps", "1", "--batch-size", "2", "--save-every", "1", "--threads", "1", "--val-every-nth-episode", "0"]

    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{drifted} (mujoco 3.17.0 (benchmark: {BENCHMARK_STACK['mujoco']}))" in err and "--allow-sim-drift" in err
    assert str(benchmark) + " (" not in err and not (tmp_path / "run").exists()

    assert main(args + ["--allow-sim-drift"]) == 0
    err = capsys.readouterr().err
    assert f"warning: {unrecorded} records no simulator stack" in err and f"{benchmark} records" not in err
    recorded = json.loads((tmp_path / "run" / "train.json").read_text())["data"]["simulators"]
    assert recorded["../drifted"]["mujoco"] == "3.17.0" and recorded["../unrecorded"] is None  # relative to the run
    assert recorded["../benchmark"]["mujoco"] == BENCHMARK_STACK["mujoco"]


def test_demos_summary_says_which_simulator_stack_collected_them(tmp_path, capsys):
    from ttf_vla.envs.simulator import BENCHMARK_STACK

    from .conftest import write_fake_demos

    root = write_fake_demos(tmp_path / "demos", episodes_per_task=1, steps=3)
    assert main(["demos", "summary", str(root)]) == 0
    out = capsys.readouterr().out
    assert "| 0 | pick up the butter" in out and "simulator: not recorded" in out
    manifest = json.loads((root / "demos.json").read_text())
    for mujoco, verdict in ((BENCHMARK_STACK["mujoco"], "(the benchmark's)"), ("3.17.0", "(not the benchmark's: mujoco 3.17.0")):
        (root / "demos.json").write_text(json.dumps({**manifest, "simulator": {**BENCHMARK_STACK, "mujoco": mujoco}}))
        assert main(["demos", "summary", str(root)]) == 0
        line = capsys.readouterr().out.splitlines()[-1]
        assert line.startswith(f"simulator: mujoco {mujoco}, robosuite") and verdict in line
    assert main(["demos", "summary", str(tmp_path / "nothing")]) == 2
    assert "demos.json is missing" in capsys.readouterr().err
