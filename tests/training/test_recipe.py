"""The embedded model's recipe: its commands are valid `ttf-vla` command lines that chain, and it runs and resumes."""

import json
from pathlib import Path

import pytest

from ttf_vla.cli import build_parser
from ttf_vla.models.defaults import DEFAULT_CHECKPOINT, EMBEDDED_MODELS, checkpoint_arg
from ttf_vla.training.recipe import (EMBEDDED, EMBEDDED_OFT, FINAL_RUN, OFT_BC_RUN, OFT_RUN, RANDOMISED_RUN, RECIPES, SHIPPED_TASKS,
                                     Stage, run_recipe, ship, stage_names)


HANDLERS = {"demos": "_collect", "train": "_train", "eval": "_eval_libero"}


def _landed(parsed, raw: str) -> bool:
    """Whether `raw`, as the stage wrote it, is what the parser stored (typed, or an embedded model's folder)."""
    if isinstance(parsed, (int, float)) and not isinstance(parsed, bool):
        return parsed == type(parsed)(raw)
    return str(parsed) in (raw, checkpoint_arg(raw))


@pytest.mark.parametrize("model", sorted(RECIPES))
def test_every_stage_is_a_command_line_the_cli_accepts(model):
    parser = build_parser()
    stages, _ = RECIPES[model]
    for stage in stages:
        argv = stage.argv("/w")
        args = parser.parse_args(argv)
        assert args.command == argv[0] and args.run.__name__ == HANDLERS[argv[0]], stage.name
        pairs = [(flag, value) for flag, value in zip(argv, argv[1:]) if flag.startswith("--") and not value.startswith("--")]
        assert pairs, stage.name
        for flag, value in pairs:  # every value reaches its option unchanged: no option lost or renamed on the way
            assert _landed(getattr(args, flag[2:].replace("-", "_")), value), f"{stage.name}: {flag} {value}"
    assert len({s.name for s in stages}) == len(stages)


def _read_before_written(stages) -> set:
    """The folders the stages write, asserting that each reads only what an earlier one wrote."""
    written = set()
    parser = build_parser()
    for stage in stages:
        args = parser.parse_args(stage.argv("/w"))
        reads = [getattr(args, "init", ""), getattr(args, "policy", ""), getattr(args, "checkpoint", "") or ""]
        reads += (getattr(args, "demos", "") or "").split(",")
        for path in (p for p in reads if p and Path(p) not in EMBEDDED_MODELS.values()):  # the package's own models
            assert path.removesuffix("/checkpoint") in written, f"stage {stage.name} reads {path} before any stage writes it"
        written.add(args.out)
    return written


def test_stages_read_only_what_earlier_stages_wrote():
    parser = build_parser()
    assert f"/w/{FINAL_RUN}" in _read_before_written(EMBEDDED)
    evals = [parser.parse_args(s.argv("/w")) for s in EMBEDDED if s.args[:2] == ("eval", "libero")]
    # the table's episodes: one folder, the final run, 20 initial states, baseline first, four settings in all
    assert {(e.checkpoint, e.out, e.trials) for e in evals} == {(f"/w/{FINAL_RUN}/checkpoint", "/w/eval", 20)}
    settings = [s for e in evals if not e.perturb for s in e.ttf.split(",")]
    assert settings[0] == "off" and sorted(settings) == ["attention-only", "libero", "off", "pixel-only"]


def test_the_oft_recipe_trains_oft_on_all_ten_tasks_from_the_shipped_openvla_model():
    parser = build_parser()
    assert f"/w/{OFT_RUN}" in _read_before_written(EMBEDDED_OFT)
    (train,) = [parser.parse_args(s.argv("/w")) for s in EMBEDDED_OFT if s.name == OFT_BC_RUN]
    assert train.arch == "oft" and train.init == str(DEFAULT_CHECKPOINT) and train.tasks == ""
    assert train.task_folders == "3=demos-bbq"  # task 3 from its own folder: the shared demos skip it
    # the DAgger round: the behaviour-cloned model drives on all ten tasks (the bbq sauce with its own expert,
    # as demos-bbq), and the model that ships learns from it
    rollouts = [parser.parse_args(s.argv("/w")) for s in EMBEDDED_OFT if "--policy" in s.args]
    (finetune,) = [parser.parse_args(s.argv("/w")) for s in EMBEDDED_OFT if s.name == OFT_RUN]
    assert {r.policy for r in rollouts} == {finetune.init} == {f"/w/{OFT_BC_RUN}/checkpoint"}
    assert sorted(t for r in rollouts for t in r.tasks.split(",")) == [str(t) for t in range(10)]
    (bbq,) = [r for r in rollouts if r.tasks == "3"]
    assert bbq.grip_below_top == 0.025 and all(r.grip_below_top != 0.025 for r in rollouts if r is not bbq)
    assert finetune.arch == "oft" and finetune.tasks == ""
    assert set(finetune.demos.split(",")) == set(train.demos.split(",")) | {r.out for r in rollouts}
    assert finetune.task_folders == f"3=demos-bbq+{Path(bbq.out).name}"
    collected = {t for s in EMBEDDED_OFT if s.args[:2] == ("demos", "collect") and "--policy" not in s.args
                 for t in parser.parse_args(s.argv("/w")).tasks.split(",")}
    assert collected == {str(t) for t in range(10)}
    evals = [parser.parse_args(s.argv("/w")) for s in EMBEDDED_OFT if s.args[:2] == ("eval", "libero")]
    assert {(e.checkpoint, e.out, e.tasks, e.trials) for e in evals} == {(f"/w/{OFT_RUN}/checkpoint", "/w/oft-eval", "0-9", 20)}
    assert [e.ttf for e in evals] == ["off,libero", "libero:cameras=primary,libero:topk_scope=joint"]


def test_run9_learns_only_randomised_scenes_from_run8_and_the_final_run_is_measured_in_the_drifted_look():
    from ttf_vla.envs.perturb import parse_perturbation

    parser = build_parser()
    names = stage_names(EMBEDDED)
    drift = EMBEDDED[names.index("run8") + 1:names.index(RANDOMISED_RUN) + 1]
    collections = [parser.parse_args(s.argv("/w")) for s in drift if s.args[:2] == ("demos", "collect")]
    assert {c.scene for c in collections} == {"texture:srgb=0.5,gain=0.15"}
    assert all((c.grip_below_top == 0.025) == (c.tasks == "3") for c in collections)  # the bbq sauce's deeper grip
    (train,) = [parser.parse_args(s.argv("/w")) for s in drift if s.args[0] == "train"]
    assert train.out == f"/w/{RANDOMISED_RUN}" and train.init == "/w/run8/checkpoint"
    assert {c.policy for c in collections} == {"", train.init}  # demos, and rollouts of run8
    assert set(train.demos.split(",")) == {c.out for c in collections}
    (drifted,) = [parser.parse_args(s.argv("/w")) for s in EMBEDDED if "--perturb" in s.args]
    assert (drifted.checkpoint, drifted.out, drifted.ttf, drifted.perturb_only) == (f"/w/{FINAL_RUN}/checkpoint", "/w/eval",
                                                                                   "off,libero", True)
    assert parse_perturbation(drifted.perturb).label == parse_perturbation("texture:marked=1").label


def test_the_final_run_is_run9_aligned_on_its_own_rollouts_in_both_looks():
    from ttf_vla.envs.perturb import parse_perturbation

    parser = build_parser()
    names = stage_names(EMBEDDED)
    pairs, aligned = (parser.parse_args(s.argv("/w")) for s in EMBEDDED[names.index(RANDOMISED_RUN) + 1:names.index(FINAL_RUN) + 1])
    assert pairs.policy == aligned.align_to == f"/w/{RANDOMISED_RUN}/checkpoint" and aligned.init == ""  # init: the teacher
    assert parse_perturbation(pairs.twin_look).label == parse_perturbation("texture:marked=1").label
    assert pairs.twin_drives == 0.5 and pairs.noise == 0 and pairs.tasks == SHIPPED_TASKS
    assert aligned.demos == pairs.out and aligned.out == f"/w/{FINAL_RUN}" and aligned.precision == "fp32"
    assert (aligned.brightness, aligned.contrast, aligned.saturation, aligned.hue) == (0, 0, 0, 0)


def test_the_recipe_runs_its_commands_in_order_stops_and_names_a_failing_stage(tmp_path, capsys):
    stages = (
        Stage("first", ("make-tiny-checkpoint", "{work}/first"), 0.1, "a checkpoint"),
        Stage("broken", ("report", "{work}/nothing-here"), 0.1, "fails: no episodes"),
    )
    run_recipe(tmp_path, stages, until="first")
    assert (tmp_path / "first" / "config.json").is_file()
    with pytest.raises(RuntimeError, match="stage broken failed"):
        run_recipe(tmp_path, stages)
    with pytest.raises(ValueError, match="unknown stage 'nope'.*first, broken"):
        run_recipe(tmp_path, stages, until="nope")
    with pytest.raises(ValueError, match="'first' comes before 'broken'"):
        run_recipe(tmp_path, stages, start="broken", until="first")
    (tmp_path / "first" / "config.json").unlink()
    with pytest.raises(RuntimeError, match="stage broken failed"):
        run_recipe(tmp_path, stages, start="broken")
    assert not (tmp_path / "first" / "config.json").exists()  # taken as done: not run again
    assert "== stage first" in capsys.readouterr().err


def test_ship_copies_the_final_run_into_the_assets_folder(tmp_path, tiny_checkpoint_dir):
    import shutil

    run = tmp_path / "work" / FINAL_RUN
    shutil.copytree(tiny_checkpoint_dir, run / "checkpoint")
    (run / "train.json").write_text(json.dumps({"step": 1}))
    (run / "train_log.jsonl").write_text("{}\n")
    assets = tmp_path / "assets" / "model"
    assets.mkdir(parents=True)
    (assets / "stale.txt").write_text("from the model before")
    ship(tmp_path / "work", assets)
    assert (assets / "config.json").is_file() and (assets / "train.json").is_file() and not (assets / "stale.txt").exists()
    with pytest.raises(FileNotFoundError, match="no finished run"):
        ship(tmp_path / "empty", assets)


def test_the_recipe_is_listed_with_its_wall_time(capsys):
    from ttf_vla.cli import main

    assert main(["recipe", "--work", "/w", "--list"]) == 0
    out = capsys.readouterr().out
    assert out.count("\nttf-vla ") + out.startswith("ttf-vla ") == len(EMBEDDED) and "total: about" in out


def test_a_stage_past_the_time_limit_is_stopped_and_the_recipe_says_so(tmp_path, capsys):
    import sys
    import time

    from ttf_vla.training.recipe import run_command

    start = time.monotonic()
    assert run_command([sys.executable, "-c", "import time; time.sleep(60)"], 0.5) is None
    assert time.monotonic() - start < 30
    assert run_command([sys.executable, "-c", "raise SystemExit(4)"], 30) == 4
    stages = (Stage("first", ("make-tiny-checkpoint", "{work}/first"), 0.1, "a checkpoint"),)
    assert run_recipe(tmp_path, stages, max_minutes=1e-4) is False  # stopped in its first stage
    assert "out of time (--max-minutes 0.0001) in stage first" in capsys.readouterr().err
    assert run_recipe(tmp_path, stages, max_minutes=10) is True  # the rerun finishes it
    with pytest.raises(ValueError, match="max_minutes must be > 0"):
        run_recipe(tmp_path, stages, max_minutes=0)


def test_a_training_stage_gets_the_time_left_and_saves_itself(tmp_path, monkeypatch):
    from ttf_vla.training import recipe

    commands = []
    monkeypatch.setattr(recipe, "run_command", lambda command, seconds: commands.append((command, seconds)) or 0)
    stages = (Stage("run", ("train", "--demos", "d", "--out", "{work}/run"), 1, "training"),
              Stage("eval", ("report", "{work}/run"), 1, "a report"))
    assert run_recipe(tmp_path, stages, max_minutes=30) is True
    (train, no_limit), (report, limit) = commands
    assert no_limit is None and train[-2] == "--max-minutes" and 29.9 < float(train[-1]) <= 30
    assert "--max-minutes" not in report and 0 < limit <= 30 * 60


def test_precision_overrides_the_training_stages_alone(tmp_path, monkeypatch, capsys):
    from ttf_vla.cli import main
    from ttf_vla.training import recipe

    run1 = next(s for s in EMBEDDED if s.name == "run1")
    assert run1.argv("/w")[run1.argv("/w").index("--precision") + 1] == "bf16"
    fp32 = run1.argv("/w", "fp32")
    assert fp32.count("--precision") == 1 and fp32[fp32.index("--precision") + 1] == "fp32"
    demos = next(s for s in EMBEDDED if s.name == "demos")
    assert demos.argv("/w", "fp32") == demos.argv("/w")
    assert Stage("t", ("train", "--demos", "d"), 1, "").argv("/w", "fp32")[-2:] == ["--precision", "fp32"]
    commands = []
    monkeypatch.setattr(recipe, "run_command", lambda command, seconds: commands.append(command) or 0)
    assert run_recipe(tmp_path, (run1,), precision="fp32") is True
    assert commands[0][commands[0].index("--precision") + 1] == "fp32"
    assert main(["recipe", "--work", "/w", "--list", "--precision", "fp32"]) == 0
    assert "--precision bf16" not in capsys.readouterr().out


def test_auto_precision_runs_fp32_where_bf16_would_be_emulated(monkeypatch, capsys):
    import torch

    from ttf_vla.cli import main

    for native in (False, True):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
        assert main(["recipe", "--work", "/w", "--list"]) == 0
        out, err = capsys.readouterr()
        run1 = next(line for line in out.splitlines() if line.startswith("ttf-vla train") and "/w/run1" in line)
        assert ("--precision bf16" in run1) is native and ("--precision fp32" in run1) is not native
        assert ("emulated" in err) is not native
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert main(["recipe", "--work", "/w", "--list", "--precision", "bf16"]) == 0  # forced on an emulating CPU
    out, err = capsys.readouterr()
    assert "--precision fp32" not in out and "--precision bf16" in out and "emulated" not in err


def test_the_status_says_how_far_each_stage_is_and_names_a_refused_resume(fake_demos, tmp_path, capsys):
    import io

    from ttf_vla.cli import main
    from ttf_vla.training.recipe import recipe_status

    assert all("--out" in stage.args for stages, _ in RECIPES.values() for stage in stages)  # the status reads it
    assert main(["recipe", "--work", str(tmp_path / "empty"), "--status"]) == 0
    assert capsys.readouterr().out.count("  not started (") == len(EMBEDDED)
    training = ("train", "--demos", str(fake_demos), "--out", "{work}/run", "--size", "tiny", "--steps", "2", "--batch-size",
                "2", "--save-every", "2", "--log-every", "1", "--threads", "1", "--val-every-nth-episode", "0")
    stages = (Stage("run", training, 1, "training"),
              Stage("rollouts", ("demos", "collect", "--tasks", "0", "--episodes", "1", "--out", "{work}/rollouts"), 1, "rollouts"))
    assert main(list(stages[0].argv(tmp_path))) == 0
    stream = io.StringIO()
    assert recipe_status(tmp_path, stages, stream=stream) is True
    assert stream.getvalue() == (f"run: training\n  {tmp_path}/run: done, trained to step 2 on these demonstrations\n"
                                 f"rollouts: rollouts\n  not started ({tmp_path}/rollouts does not exist)\n")
    other = (Stage("run", (*training, "--lr", "0.01"), 1, "training again"),)
    stream = io.StringIO()
    assert recipe_status(tmp_path, other, stream=stream) is False
    assert "  its resume would be refused: " in stream.getvalue() and "different settings (lr:" in stream.getvalue()
