import json

import numpy as np
import pytest
from PIL import Image

from ttf_vla.cli import main
from ttf_vla.quickstart import DEMO_INSTRUCTION, DEMO_UNNORM_KEY, format_table, run_demo

FIELDS = {"step", "keyframe", "action", "reused", "recompute", "ms", "flops"}


def act(capsys, checkpoint, frames, ttf):
    code = main(
        ["act", "--checkpoint", str(checkpoint), "--frames", str(frames), "--instruction", DEMO_INSTRUCTION,
         "--unnorm-key", DEMO_UNNORM_KEY, "--ttf", ttf, "--json"]
    )
    out = capsys.readouterr().out
    assert code == 0
    return [json.loads(line) for line in out.splitlines()]


def test_act_json_lines(capsys, tmp_path, tiny_checkpoint_dir, moving_frames):
    np.save(tmp_path / "frames.npy", moving_frames[:4])
    lines = act(capsys, tiny_checkpoint_dir, tmp_path / "frames.npy", "libero:keyframe=2")
    assert len(lines) == 4 and all(set(line) == FIELDS for line in lines)
    assert [line["keyframe"] for line in lines] == [True, False, True, False]
    assert lines[1]["reused"]["dino"] == 256 - len(lines[1]["recompute"]["dino"]) > 0
    assert all(len(line["action"]) == 7 for line in lines)

    folder = tmp_path / "pngs"
    folder.mkdir()
    for i, frame in enumerate(moving_frames[:2]):
        Image.fromarray(frame).save(folder / f"{i:03d}.png")
    off = act(capsys, tiny_checkpoint_dir, folder, "off")
    assert all(line["reused"] == {"dino": 0, "siglip": 0} and len(line["recompute"]["siglip"]) == 256 for line in off)
    assert off[0]["action"] == lines[0]["action"]  # keyframe = baseline
    assert all(line["flops"] > 0 for line in off + lines)

    kqv = act(capsys, tiny_checkpoint_dir, tmp_path / "frames.npy", "ttf-kqv:keyframe=2")
    assert [line["action"] for line in kqv[::2]] == [line["action"] for line in lines[::2]]  # keyframes
    assert kqv[1]["flops"] < lines[1]["flops"]  # the fused tokens skipped the decoder
    assert len(act(capsys, tiny_checkpoint_dir, tmp_path / "frames.npy", "vla-cache")) == 4


def test_act_errors_are_clear(capsys, tmp_path, tiny_checkpoint_dir, moving_frames):
    np.save(tmp_path / "frames.npy", moving_frames[:1])
    code = main(["act", "--checkpoint", str(tiny_checkpoint_dir), "--frames", str(tmp_path / "frames.npy"),
                 "--instruction", "x", "--ttf", "libero:keyframe=0", "--json"])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == "" and "keyframe (K) must be an integer >= 1" in captured.err
    np.save(tmp_path / "bad.npy", np.zeros((2, 8, 8), np.uint8))
    code = main(["act", "--checkpoint", str(tiny_checkpoint_dir), "--frames", str(tmp_path / "bad.npy"), "--instruction", "x"])
    assert code == 2 and "[T, H, W, 3] uint8" in capsys.readouterr().err


def test_demo_runs_and_keyframes_match(tmp_path):
    result = run_demo(tmp_path / "demo", num_frames=4, passes=2)
    assert result.picture.is_file()
    baseline, ttf, kqv = result.rows
    assert [r["setting"] for r in result.rows] == ["off (baseline)", "libero", "ttf-kqv"]
    assert ttf["keyframes_equal"] and kqv["keyframes_equal"] and 0 < ttf["fusion_rate"] < 1
    # Counted FLOPs: TTF recomputes every patch (its masks cost a little), ttf-kqv skips the fused tokens' K/V.
    assert baseline["flops_ratio"] == 1.0 and 1.0 <= ttf["flops_ratio"] < 1.02 and kqv["flops_ratio"] < 0.9
    table = format_table(result)
    assert "| libero |" in table and "| ttf-kqv |" in table and "least of 2 interleaved passes" in table


def test_demo_refuses_a_setting_that_fuses_nothing(tmp_path):
    with pytest.raises(ValueError, match="fuses none"):
        run_demo(tmp_path / "demo", num_frames=2, ttf="off")


def test_act_starts_on_the_embedded_model(capsys, tmp_path, moving_frames):
    np.save(tmp_path / "frames.npy", moving_frames[:2])
    code = main(["act", "--frames", str(tmp_path / "frames.npy"), "--instruction", DEMO_INSTRUCTION, "--ttf", "off", "--json"])
    captured = capsys.readouterr()
    assert code == 0 and captured.err.startswith("model: libero-object-small")
    assert [json.loads(line)["step"] for line in captured.out.splitlines()] == [0, 1]


def test_rolling_refresh_keeps_the_staleness_bound_in_act_json(capsys, tmp_path, tiny_checkpoint_dir, moving_frames):
    """From `act --json`'s recompute lists alone: no patch goes K steps without a recompute, for the TTF
    preset and for ttf-kqv (whose masks are TTF's), and step 0 is the baseline's step."""
    np.save(tmp_path / "frames.npy", moving_frames[:7])
    off = act(capsys, tiny_checkpoint_dir, tmp_path / "frames.npy", "off")
    for setting in ("libero:refresh=rolling,K=3", "ttf-kqv:refresh=rolling,K=3", "ttf-kqv:towers=1,refresh=rolling,K=3",
                    "vla-cache+ttf:refresh=rolling,K=3"):
        lines = act(capsys, tiny_checkpoint_dir, tmp_path / "frames.npy", setting)
        assert [line["keyframe"] for line in lines] == [True] + [False] * 6
        assert lines[0]["action"] == off[0]["action"]
        for tower in ("dino", "siglip"):
            last = {i: 0 for i in range(256)}
            for line in lines[1:]:
                assert all(line["step"] - last[i] <= 3 for i in range(256)), setting
                assert set(range(line["step"] % 3, 256, 3)) <= set(line["recompute"][tower])
                last.update({i: line["step"] for i in line["recompute"][tower]})


def test_act_prints_tail_latency_without_json(capsys, tmp_path, tiny_checkpoint_dir, moving_frames):
    np.save(tmp_path / "frames.npy", moving_frames[:3])
    code = main(["act", "--checkpoint", str(tiny_checkpoint_dir), "--frames", str(tmp_path / "frames.npy"),
                 "--instruction", DEMO_INSTRUCTION, "--unnorm-key", DEMO_UNNORM_KEY, "--ttf", "libero"])
    out = capsys.readouterr().out
    assert code == 0 and "ms (p50 / p90 / p99 / max) over 3 steps" in out


def test_make_tiny_checkpoint_writes_the_oft_layout_that_act_runs(capsys, tmp_path, moving_frames) -> None:
    from ttf_vla.models.oft import inspect_oft_checkpoint
    from ttf_vla.models.oft.tiny import PROPRIO_Q01

    assert main(["make-tiny-checkpoint", "--arch", "oft", str(tmp_path / "oft")]) == 0
    assert "tiny random OpenVLA-OFT checkpoint" in capsys.readouterr().out
    assert inspect_oft_checkpoint(tmp_path / "oft").chunk == 8
    np.save(tmp_path / "frames.npy", moving_frames[:3])
    np.save(tmp_path / "wrist.npy", moving_frames[3:6])
    np.save(tmp_path / "proprio.npy", np.tile(np.array(PROPRIO_Q01, np.float32), (3, 1)))
    base = ["act", "--checkpoint", str(tmp_path / "oft"), "--frames", str(tmp_path / "frames.npy"),
            "--instruction", DEMO_INSTRUCTION, "--unnorm-key", DEMO_UNNORM_KEY]
    oft_inputs = ["--wrist-frames", str(tmp_path / "wrist.npy"), "--proprio", str(tmp_path / "proprio.npy")]
    assert main(base + oft_inputs + ["--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["step"] for line in lines] == [0, 1, 2]
    assert all(len(line["chunk"]) == 8 and all(len(a) == 7 for a in line["chunk"]) for line in lines)
    assert lines[0]["chunk"] != lines[1]["chunk"]  # other frames, another chunk

    assert main(base) != 0
    assert "pass --wrist-frames and --proprio" in capsys.readouterr().err
    np.save(tmp_path / "proprio.npy", np.zeros((2, 8), np.float32))
    assert main(base + oft_inputs) != 0
    assert "got 3 frames, 3 wrist frames, 2 proprio rows" in capsys.readouterr().err


def test_make_tiny_checkpoint_writes_a_pi0_that_act_runs_without_a_key(capsys, tmp_path, moving_frames) -> None:
    assert main(["make-tiny-checkpoint", "--arch", "pi0", str(tmp_path / "pi0")]) == 0
    assert "tiny random pi0 checkpoint" in capsys.readouterr().out
    np.save(tmp_path / "frames.npy", moving_frames[:2])
    np.save(tmp_path / "wrist.npy", moving_frames[2:4])
    np.save(tmp_path / "proprio.npy", np.zeros((2, 8)))
    base = ["act", "--checkpoint", str(tmp_path / "pi0"), "--frames", str(tmp_path / "frames.npy"), "--wrist-frames",
            str(tmp_path / "wrist.npy"), "--proprio", str(tmp_path / "proprio.npy"), "--instruction", DEMO_INSTRUCTION]
    assert main(base + ["--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["step"] for line in lines] == [0, 1] and all(len(line["chunk"]) == 50 for line in lines)
    assert main(base + ["--unnorm-key", DEMO_UNNORM_KEY]) == 2  # one set of statistics: refused before the load
    assert (f"--unnorm-key {DEMO_UNNORM_KEY!r}: this pi0 checkpoint carries one set of statistics, not one per dataset"
            in capsys.readouterr().err)


def test_every_command_of_the_robustness_study_parses():
    """`make robustness-study` runs for many hours: a typo in a setting or a perturbation must fail here, not there."""
    import shlex
    import subprocess
    from pathlib import Path

    from ttf_vla.cli import build_parser
    from ttf_vla.envs.perturb import parse_perturbation, parse_perturbation_list
    from ttf_vla.settings import parse_setting_list

    root = Path(__file__).resolve().parents[1]
    # The commands as `make robustness-study` (and its -status) loops over them.
    listing = 'study-commands: ; @for arm in $(STUDY_ARMS); do echo "$(STUDY_EVAL) $$arm"; done'
    dry = subprocess.run(["make", "-s", "--no-print-directory", f"--eval={listing}", "study-commands"], cwd=root,
                         capture_output=True, text=True, check=True)
    commands = [shlex.split(line)[1:] for line in dry.stdout.splitlines() if "ttf-vla eval libero" in line]
    assert len(commands) == 6
    arms = []
    for argv in commands:
        args = build_parser().parse_args(argv)
        assert {label for label, _ in parse_setting_list(args.ttf)} >= {"off", "libero", "ttf-kqv"}
        arms += [p.label for p in parse_perturbation_list(args.perturb)] if args.perturb else args.suite.split(",")
    assert parse_perturbation("texture:marked=1").label in arms and "libero_object_swap" in arms


def test_eval_libero_first_init_shifts_the_initial_states(capsys, tmp_path, tiny_checkpoint_dir):
    from ttf_vla.envs.simulator import simulator_stack

    out = tmp_path / "run"
    out.mkdir()
    # One finished episode on initial state 3: in the plan of states 3-4, not in that of states 0-1.
    line = dict(suite="libero_object", task=0, init_state=3, setting="off", success=True, error=None, episode_s=10.0,
                simulator=simulator_stack())
    (out / "episodes.jsonl").write_text(json.dumps(line) + "\n")
    argv = ["eval", "libero", "--checkpoint", str(tiny_checkpoint_dir), "--tasks", "0", "--ttf", "off", "--trials", "2",
            "--out", str(out), "--dry-run"]
    assert main([*argv, "--first-init", "3"]) == 0
    assert capsys.readouterr().out.startswith(f"{out}: 1 of 2 planned episodes done")
    assert main(argv) == 0
    assert capsys.readouterr().out.startswith(f"{out}: 0 of 2 planned episodes done")
