from ttf_vla.reporting.markdown import format_markdown
from ttf_vla.reporting.report import summarize


def test_markdown_layout_flags_errors_and_uneven_cells(episode, paired_case):
    episodes = paired_case() + [episode("off", suite="libero_spatial", init_state=0)]
    text = format_markdown(summarize(episodes))
    assert "**1 episode errored** (not counted as failures): libero_object task 0 init 52 `off`" in text
    header = next(line for line in text.splitlines() if line.startswith("| setting | Object"))
    assert "Avg %" in header and "fusion Object %" in header and "Δ vs `off`" in header
    libero_row = next(line for line in text.splitlines() if line.startswith("| `libero` |"))
    assert "+30.0 [" in libero_row and "10 (+4/-1)" in libero_row and "0.375" in libero_row
    assert "n=12" in text  # cells differ in size, so each one says its n
    assert "## Timing" in text and "policy ms/step" in text


def test_episodes_off_the_benchmarks_simulator_mark_every_table(episode):
    from ttf_vla.envs.simulator import BENCHMARK_STACK

    pinned = {**BENCHMARK_STACK, "MUJOCO_GL": "egl"}
    clean = [episode(s, init_state=i, simulator=pinned) for i in range(3) for s in ("off", "libero")]
    summary = summarize(clean)
    assert summary["simulator"] == {"stacks": [pinned], "drift": []}
    assert "drift" not in format_markdown(summary).lower()

    drifted = [episode(s, init_state=i, simulator={**pinned, "mujoco": "3.17.0"}) for i in range(3) for s in ("off", "libero")]
    summary = summarize(drifted)
    assert summary["simulator"]["drift"] == ["mujoco 3.17.0 (benchmark: 3.3.2)"]
    text = format_markdown(summary)
    tables = text.count("| setting |")
    assert tables >= 2 and text.count("**Simulator drift: mujoco 3.17.0 (benchmark: 3.3.2).**") == tables
    # Before every table, not only once at the top.
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("| setting |"):
            assert lines[i - 2].startswith("**Simulator drift")
    # Episodes from before stacks were recorded are marked too: nobody can vouch for their simulator.
    assert summarize([episode()])["simulator"]["drift"] == ["simulator stack not recorded"]


def test_a_run_over_several_tasks_gets_a_per_task_table(episode):
    episodes = [episode(s, task=t, init_state=i, success=(t == 2 or i == 0))
                for t in (1, 2) for i in range(3) for s in ("off", "libero")]
    episodes.append(episode("libero", task=2, init_state=3, error="RuntimeError: env crashed"))
    summary = summarize(episodes)
    assert summary["per_task"]["libero"] == {"libero_object/1": [1, 3], "libero_object/2": [3, 3]}  # errors unscored
    lines = format_markdown(summary).splitlines()
    start = lines.index("| setting | task 1 | task 2 |", lines.index("## Per task (successes / scored episodes)"))
    assert lines[start:start + 4] == ["| setting | task 1 | task 2 |", "| --- | --- | --- |",
                                          "| `off` | 1/3 | 3/3 |", "| `libero` | 1/3 | 3/3 |"]
    assert "## Per task" not in format_markdown(summarize(episodes[:2]))  # one task: the main table says it all


def test_timings_of_concurrent_workers_say_so(episode, paired_case):
    summary = summarize(paired_case())
    assert "workers at once" not in format_markdown(summary)
    summary["run"] = {"workers": 1}
    assert "workers at once" not in format_markdown(summary)
    summary["run"] = {"workers": 2}
    assert "The episodes ran on 2 workers at once" in format_markdown(summary)


def test_chunked_queries_get_their_own_timing_columns(episode):
    """OpenVLA-OFT lines count their queries (a chunk of 8 actions each): per query and per action both show."""
    lines = [episode("off", init_state=i, steps=80, queries=10, policy_ms=500.0, policy_step_ms=[50.0] * 10) for i in range(2)]
    summary = summarize(lines)
    assert summary["timing"]["off"]["mean_queries"] == 10 and summary["timing"]["off"]["policy_ms_per_query"] == 50.0
    assert summary["timing"]["off"]["policy_ms_per_step"] == 500.0 / 80
    text = format_markdown(summary)
    assert "| mean queries | policy ms/query |" in text and "| 80.0 | 10.0 | 50.0 |" in text
    assert "its tail latencies are per query" in text
    plain = format_markdown(summarize([episode("off", init_state=0)]))
    assert "mean queries" not in plain  # one query per step: the table is as before


def test_oft_lines_with_ttf_get_a_fusion_table_per_camera(episode):
    lines = [episode("libero", init_state=i, steps=80, queries=10, reused_slots=300 + i, total_slots=1000,
                     reused_slots_per_camera={"primary": 250 + i, "wrist": 50}, total_slots_per_camera={"primary": 500, "wrist": 500})
             for i in range(2)]
    summary = summarize(lines)
    rates = summary["cells"]["libero"]["libero_object"]["fusion_rate_per_camera"]
    assert rates == {"primary": 501 / 1000, "wrist": 0.1}
    text = format_markdown(summary)
    assert "## Fusion per camera" in text and "| `libero` | Object | primary | 50.1 |" in text and "| wrist | 10.0 |" in text
    assert "## Fusion per camera" not in format_markdown(summarize([episode("libero")]))
