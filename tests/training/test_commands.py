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
