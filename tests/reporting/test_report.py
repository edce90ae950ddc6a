import json
import sys

import pytest

from ttf_vla.reporting.markdown import format_markdown
from ttf_vla.reporting.report import read_episodes, summarize, write_report


def test_rates_errors_fusion_and_average(episode):
    episodes = [
        episode("off", "libero_object", init_state=0, success=True),
        episode("off", "libero_object", init_state=1, success=False),
        episode("off", "libero_object", init_state=2, success=False, error="RuntimeError: boom"),
        episode("off", "libero_spatial", init_state=0, success=True),
        episode("off", "libero_spatial", init_state=1, success=True),
        # Fusion rate is slot-weighted, not a mean of the per-episode rates (0.5 and 0.1 -> 0.2, not 0.3).
        episode("libero", "libero_object", init_state=0, success=True, reused_slots=500, total_slots=1000),
        episode("libero", "libero_object", init_state=1, success=True, reused_slots=400, total_slots=4000),
        episode("libero", "libero_spatial", init_state=0, success=False, reused_slots=300, total_slots=1000),
        episode("libero", "libero_spatial", init_state=1, success=True, reused_slots=100, total_slots=1000),
    ]
    summary = summarize(episodes)
    assert summary["settings"] == ["off", "libero"]
    assert summary["suites"] == ["libero_object", "libero_spatial"]
    cell = summary["cells"]["off"]["libero_object"]
    assert (cell["n"], cell["successes"], cell["failures"], cell["errors"]) == (3, 1, 1, 1)
    assert cell["success_rate"] == pytest.approx(0.5)  # 1 / (3 - 1): the error is not a failure
    assert summary["errors"] == 1
    assert summary["error_episodes"][0] == {
        "suite": "libero_object",
        "task": 0,
        "init_state": 2,
        "setting": "off",
        "error": "RuntimeError: boom",
    }
    assert summary["cells"]["libero"]["libero_object"]["fusion_rate"] == pytest.approx(900 / 5000)
    assert summary["cells"]["libero"]["libero_spatial"]["fusion_rate"] == pytest.approx(0.2)
    assert summary["cells"]["off"]["libero_spatial"]["fusion_rate"] == 0.0
    # Avg = mean of the suite success rates.
    assert summary["average"]["off"]["success_rate"] == pytest.approx((0.5 + 1.0) / 2)
    assert summary["average"]["libero"]["success_rate"] == pytest.approx((1.0 + 0.5) / 2)
    assert summary["average"]["libero"]["fusion_rate"] == pytest.approx(1300 / 7000)
    assert summary["cells"]["off"]["libero_object"]["policy_ms_per_step"] == pytest.approx(150.0)
    assert summary["cells"]["off"]["libero_object"]["env_ms_per_step"] == pytest.approx(60.0)
    assert summary["cells"]["off"]["libero_object"]["mean_steps"] == pytest.approx(100.0)
    json.dumps(summary)


def test_paired_difference_ci_and_exact_sign_test(paired_case):
    summary = summarize(paired_case())
    comparison = summary["comparisons"]["libero"]["all"]
    assert comparison["pairs"] == 10  # unpaired episodes and the pair with an error are ignored
    assert (comparison["setting_only"], comparison["baseline_only"]) == (4, 1)
    assert (comparison["both_success"], comparison["both_fail"]) == (3, 2)
    assert comparison["unpaired"] == 2  # no partner, or the partner errored
    assert comparison["difference"] == pytest.approx(0.3)
    assert comparison["setting_rate"] == pytest.approx(0.7) and comparison["baseline_rate"] == pytest.approx(0.4)
    # By hand: 2 * (C(5,0) + C(5,1)) / 2**5 = 2 * 6 / 32.
    assert comparison["p_value"] == pytest.approx(0.375)
    low, high = comparison["ci"]
    assert -1 <= low < 0.3 < high <= 1
    assert summary["comparisons"]["libero"]["suites"]["libero_object"]["pairs"] == 10
    assert "off" not in summary["comparisons"]


def test_missing_baseline_skips_comparisons(episode):
    episodes = [episode("libero", init_state=0), episode("pixel-only", init_state=0)]
    summary = summarize(episodes)
    assert summary["baseline_present"] is False and summary["comparisons"] == {}
    text = format_markdown(summary)
    assert "Δ vs" not in text and "absent" in text
    summary = summarize(episodes, baseline="libero")
    assert summary["comparisons"]["pixel-only"]["all"]["pairs"] == 1


def test_read_episodes_tolerates_truncated_last_line_and_keeps_last_duplicate(tmp_path, episode):
    path = tmp_path / "episodes.jsonl"
    first = episode("off", init_state=0, success=False)
    other = episode("libero", init_state=0, success=True)
    rerun = episode("off", init_state=0, success=True, steps=42)
    path.write_text(
        "\n".join(json.dumps(e) for e in (first, other, rerun)) + "\n" + json.dumps(episode("off", init_state=1))[:37]
    )
    episodes = read_episodes(path)
    assert len(episodes) == 2
    assert [e["setting"] for e in episodes] == ["off", "libero"]  # first-appearance order kept
    assert episodes[0]["success"] is True and episodes[0]["steps"] == 42


def test_read_episodes_rejects_corruption_before_the_end(tmp_path, episode):
    path = tmp_path / "episodes.jsonl"
    path.write_text(json.dumps(episode())[:20] + "\n" + json.dumps(episode(init_state=1)) + "\n")
    with pytest.raises(ValueError, match=r"episodes.jsonl:1 is not valid JSON"):
        read_episodes(path)


def test_keyframe_sweep_detected_and_sorted(episode):
    labels = ["off", "libero:keyframe=2", "libero", "libero:keyframe=10"]
    episodes = []
    for label in labels:
        for init in range(4):
            success = init < 2 + (label == "libero")
            episodes.append(episode(label, init_state=init, success=success, reused_slots=10 * init, total_slots=100))
    summary = summarize(episodes)
    sweep = summary["keyframe_sweep"]["suites"]
    assert list(sweep) == ["libero_object"]
    rows = sweep["libero_object"]
    assert [row[0] for row in rows] == [2, 3, 10]
    assert rows[1] == [3, pytest.approx(0.75), pytest.approx(60 / 400), 4]
    assert rows[0][1] == pytest.approx(0.5)
    expected = [[2, ["libero:keyframe=2"]], [3, ["libero"]], [10, ["libero:keyframe=10"]]]
    assert summary["keyframe_sweep"]["settings"] == expected
    assert "## Keyframe sweep" in format_markdown(summary)


def test_no_keyframe_sweep_for_different_modes(episode):
    episodes = [episode(label, init_state=0) for label in ("off", "libero", "pixel-only")]
    assert summarize(episodes)["keyframe_sweep"] is None
    assert "Keyframe sweep" not in format_markdown(summarize(episodes))


def test_write_report_outputs_and_is_deterministic(tmp_path, episode, paired_case):
    episodes = paired_case()
    for label in ("libero:keyframe=2", "libero:keyframe=30"):
        episodes += [episode(label, init_state=init, success=init % 2 == 0) for init in range(10)]
    lines = [json.dumps(e) for e in episodes]
    (tmp_path / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (tmp_path / "run.json").write_text(json.dumps({"ttf": "off,libero", "seed": 7}))
    result = write_report(tmp_path)
    for name in ("summary.md", "summary.json", "summary.png", "keyframe_sweep.png"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0
    assert result["paths"]["figure"] == str(tmp_path / "summary.png")
    assert result["paths"]["keyframe_figure"] == str(tmp_path / "keyframe_sweep.png")
    text = (tmp_path / "summary.md").read_text()
    for label in ("off", "libero", "libero:keyframe=2", "libero:keyframe=30"):
        assert f"`{label}`" in text
    assert "episode errored** (not counted as failures)" in text
    stored = json.loads((tmp_path / "summary.json").read_text())
    assert stored["comparisons"]["libero"]["all"]["difference"] == pytest.approx(0.3)
    assert stored["run"] == {"ttf": "off,libero", "seed": 7}
    first_md, first_json = text, (tmp_path / "summary.json").read_text()
    write_report(tmp_path)
    assert (tmp_path / "summary.md").read_text() == first_md
    assert (tmp_path / "summary.json").read_text() == first_json


def test_write_report_without_matplotlib_keeps_the_tables(tmp_path, monkeypatch, paired_case):
    (tmp_path / "episodes.jsonl").write_text("\n".join(json.dumps(e) for e in paired_case()) + "\n")
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match=r"ttf-vla\[libero\]"):
        write_report(tmp_path)
    assert (tmp_path / "summary.md").is_file() and (tmp_path / "summary.json").is_file()
    assert not (tmp_path / "summary.png").exists()


def test_write_report_needs_the_episode_log(tmp_path):
    with pytest.raises(FileNotFoundError, match="episodes.jsonl"):
        write_report(tmp_path)


def test_tail_latency_pools_every_step_and_needs_every_episode_to_have_recorded_them(episode):
    from ttf_vla.reporting.report import summarize
    from ttf_vla.reporting.markdown import format_markdown

    steps = [[10.0] * 8 + [40.0, 41.0], [12.0] * 10]
    episodes = [episode("off", init_state=i, policy_step_ms=s) for i, s in enumerate(steps)]
    summary = summarize(episodes)
    assert summary["timing"]["off"]["policy_step_tail_ms"] == {"p50": 12.0, "p90": 12.0, "p99": 41.0, "max": 41.0}
    assert "| `off` | 150.0 | 12.0 / 12.0 / 41.0 / 41.0 |" in format_markdown(summary)
    older = summarize([*episodes, episode("off", init_state=5)])  # a line from before step times were recorded
    assert older["timing"]["off"]["policy_step_tail_ms"] is None


def test_timing_shows_counted_flops_per_step_beside_the_clock(episode):
    """GFLOPs/step = an episode's counted FLOPs over its steps, pooled like the times; older lines have none."""
    from ttf_vla.reporting.markdown import format_markdown
    from ttf_vla.reporting.report import summarize

    episodes = [episode("off", init_state=0, policy_flops=300 * 10**9), episode("off", init_state=1, policy_flops=100 * 10**9),
                episode("libero", init_state=0, policy_flops=202 * 10**9), episode("libero", init_state=1, policy_flops=202 * 10**9)]
    summary = summarize(episodes)
    assert summary["timing"]["off"]["policy_gflops_per_step"] == pytest.approx(2.0)  # 400 GFLOPs over 2 x 100 steps
    text = format_markdown(summary)
    assert "| GFLOPs/step | GFLOPs / `off` |" in text and "| 2.000 | 1.000 |" in text and "| 2.020 | 1.010 |" in text
    older = summarize([*episodes, episode("off", init_state=2)])
    assert older["timing"]["off"]["policy_gflops_per_step"] is None and "GFLOPs / `off`" not in format_markdown(older)
    assert "GFLOPs/step" not in format_markdown(summarize([episode("off", init_state=2)]))
