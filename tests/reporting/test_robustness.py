"""The report's robustness section: arms, pairs within an arm, fusion per arm, strength curves, the figure."""

import json

from ttf_vla.reporting.report import summarize, write_report


def study(episode):
    """off and libero on 4 initial states, clean and under two noise strengths; plus a LIBERO-PRO suite."""
    outcomes = {  # (off, libero) successes per initial state, per arm
        "": [(True, True)] * 4,
        "noise:std=0.02": [(True, True), (False, True), (False, True), (True, False)],
        "noise:std=0.1": [(False, False), (False, True), (False, False), (False, False)],
    }
    episodes = []
    for perturb, pairs in outcomes.items():
        for init, (off, ttf) in enumerate(pairs):
            extra = {"perturb": perturb} if perturb else {}
            episodes.append(episode("off", init_state=init, success=off, **extra))
            fused = {"reused_slots": 512 * 10 if not perturb else (512 * 4 if perturb.endswith("0.02") else 0)}
            episodes.append(episode("libero", init_state=init, success=ttf, **fused, **extra))
    for init in range(3):
        episodes.append(episode("off", suite="libero_object_swap", init_state=init, success=False))
        episodes.append(episode("libero", suite="libero_object_swap", init_state=init, success=init == 0))
    return episodes


def test_main_tables_hold_the_clean_base_suite_and_arms_are_apart(episode):
    summary = summarize(study(episode))
    assert summary["suites"] == ["libero_object"] and summary["episodes"] == 30
    assert summary["cells"]["off"]["libero_object"]["n"] == 4  # only the clean arm
    robustness = summary["robustness"]
    assert [a["label"] for a in robustness["arms"]] == ["clean", "noise:std=0.02", "noise:std=0.1", "libero_object_swap"]
    assert [a["kind"] for a in robustness["arms"]] == ["clean", "noise", "noise", "LIBERO-PRO"]


def test_each_arm_pairs_with_the_baseline_under_the_same_arm(episode):
    robustness = summarize(study(episode))["robustness"]
    cells = robustness["cells"]
    weak = cells["libero"]["libero_object|noise:std=0.02"]
    assert weak["successes"] == 3 and weak["paired"]["pairs"] == 4
    assert (weak["paired"]["setting_only"], weak["paired"]["baseline_only"]) == (2, 1)
    assert cells["off"]["libero_object|noise:std=0.1"]["success_rate"] == 0.0
    assert cells["libero"]["libero_object|noise:std=0.1"]["paired"]["difference"] == 0.25
    assert cells["libero"]["libero_object_swap|"]["paired"]["difference"] == 1 / 3
    assert "paired" not in cells["off"]["libero_object|"]
    # the fusion rate under each arm: 10 of 100 slots clean, 4 under weak noise, none under strong noise
    assert [cells["libero"][f"libero_object|{p}"]["fusion_rate"] for p in ("", "noise:std=0.02", "noise:std=0.1")] == [0.1, 0.04, 0.0]


def test_base_suites_come_before_variants_whichever_ran_first(episode):
    lines = study(episode)
    variants_first = [e for e in lines if e["suite"] != "libero_object"] + [e for e in lines if e["suite"] == "libero_object"]
    arms = summarize(variants_first)["robustness"]["arms"]
    assert [a["label"] for a in arms] == ["clean", "noise:std=0.02", "noise:std=0.1", "libero_object_swap"]


def test_each_cell_counts_its_tasks(episode):
    lines = study(episode) + [episode("off", task=3, init_state=0, success=True, perturb="noise:std=0.1")]
    cells = summarize(lines)["robustness"]["cells"]
    assert cells["off"]["libero_object|noise:std=0.1"]["per_task"] == {"0": [0, 4], "3": [1, 1]}
    assert cells["libero"]["libero_object|noise:std=0.02"]["per_task"] == {"0": [3, 4]}


def test_curves_run_from_the_clean_arm_through_each_strength(episode):
    curves = summarize(study(episode))["robustness"]["curves"]
    assert [(c["suite"], c["kind"]) for c in curves] == [("libero_object", "noise")]
    assert curves[0]["series"]["libero"] == [[0.0, 1.0, 0.1], [0.02, 0.75, 0.04], [0.1, 0.25, 0.0]]


def test_curves_put_the_clean_arm_in_order_where_its_neutral_strength_lies_between(episode):
    lines = [episode(s, init_state=0, success=True, **extra) for s in ("off", "libero")
             for extra in ({}, {"perturb": "light:scale=1.4"}, {"perturb": "light:scale=0.5"})]
    curves = summarize(lines)["robustness"]["curves"]
    assert [point[0] for point in curves[0]["series"]["off"]] == [0.5, 1.0, 1.4]


def test_a_run_without_arms_has_no_robustness_section(episode, paired_case):
    assert summarize(paired_case())["robustness"] is None


def test_the_report_renders_the_table_and_the_figure_and_a_perturb_only_run_too(tmp_path, episode):
    lines = study(episode)
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    result = write_report(tmp_path)
    text = (tmp_path / "summary.md").read_text()
    assert "## Robustness" in text and "| noise:std=0.02 % |" in text and "### Fusion rate under each arm" in text
    row = next(line for line in text.splitlines() if line.startswith("| `libero` | 100.0 (n=4)"))
    assert "75.0 (n=4) +25.0 [" in row
    won_lost = text.split("### Pairs won and lost under each arm")[1]
    assert "| `libero` | +0/-0, p 1.000 | +2/-1, p 1.000 | +1/-0, p 1.000 | +1/-0, p 1.000 |" in won_lost
    per_task = text.split("### Per task under each arm")[1]
    assert "| noise:std=0.02 | `libero` | 3/4 |" in per_task and "| libero_object_swap | `off` | 0/3 |" in per_task
    assert result["paths"]["robustness_figure"] and (tmp_path / "robustness.png").stat().st_size > 1000

    only = tmp_path / "only"
    only.mkdir()
    (only / "episodes.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines if line.get("perturb")))
    result = write_report(only)
    text = (only / "summary.md").read_text()
    assert "## Robustness" in text and result["paths"]["figure"] is None
    # no clean arm: the times pool the arms' episodes, and say so
    assert "these times pool every arm's episodes" in text and "| `off` | 150.0 |" in text.split("## Timing")[1]
    assert "suites: libero_object." in text
    fusion = text.split("### Fusion rate under each arm")[1]
    assert "| setting | noise:std=0.02 % | noise:std=0.1 % |" in fusion
    assert "| `libero` | 4.0 | 0.0 |" in fusion


def test_arms_of_earlier_invocations_come_before_those_the_latest_run_json_names(tmp_path, episode):
    lines = [episode(s, init_state=0, success=True, **extra) for extra in ({}, {"perturb": "noise:std=0.1"},
             {"perturb": "jitter:px=8"}, {"perturb": "texture:srgb=0,gain=0,marked=1"}) for s in ("off", "libero")]
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    (tmp_path / "run.json").write_text(json.dumps({"settings": ["off,libero"], "suites": ["libero_object"],
                                                   "perturb": ["texture:marked=1"]}))
    arms = write_report(tmp_path)["robustness"]["arms"]
    assert [a["kind"] for a in arms] == ["clean", "noise", "jitter", "texture"]
