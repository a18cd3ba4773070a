"""The report's statistics: Wilson intervals, McNemar on shared seeds, per-cell tests, Cliff's delta direction,
robustness, and Tables 1-2 rendered from fixed trials byte for byte."""

import json
import math
from pathlib import Path

import pytest
from scipy import stats as sps

from bvcf.report import cell_rows, paper_task_order, write_report
from bvcf.seeds import PROTOCOL
from bvcf.stats import mcnemar_exact_p, rank_sum_p, ratio_interval, wilson_interval

Z95 = 1.959963984540054


def wilson_by_formula(k: int, n: int) -> tuple[float, float]:
    p = k / n
    centre = (p + Z95**2 / (2 * n)) / (1 + Z95**2 / n)
    half = Z95 / (1 + Z95**2 / n) * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k,n", [(20, 20), (0, 20), (8, 10), (89, 100), (1, 3)])
def test_wilson_intervals_match_the_formula(k, n):
    assert wilson_interval(k, n) == pytest.approx(wilson_by_formula(k, n), abs=1e-9)


def test_wilson_does_not_collapse_at_a_perfect_score():
    low, high = wilson_interval(20, 20)
    assert low == pytest.approx(0.8389, abs=1e-4) and high == pytest.approx(1.0)


def test_mcnemar_is_the_binomial_test_of_the_discordant_seeds():
    full = [True] * 12 + [False] * 3 + [True] * 5 + [False] * 10
    other = [False] * 12 + [True] * 3 + [True] * 5 + [False] * 10
    assert mcnemar_exact_p(full, other) == pytest.approx(sps.binomtest(12, 15, 0.5).pvalue)
    assert mcnemar_exact_p(full, full) == 1.0
    with pytest.raises(ValueError, match="paired"):
        mcnemar_exact_p([True], [True, False])


def test_robustness_ratio_and_its_interval():
    ratio, low, high = ratio_interval(18, 20, 20, 20)
    assert ratio == pytest.approx(0.9) and low < 0.9 < high
    assert all(math.isnan(x) for x in ratio_interval(3, 20, 0, 20))
    # a rate at 0 or 1 leaves the ratio uncertain: the interval must not collapse to a point
    ratio, low, high = ratio_interval(0, 100, 1, 100)
    assert ratio == 0.0 and high > 1.0
    ratio, low, high = ratio_interval(100, 100, 100, 100)
    assert low < 1.0 < high
    # more trials, a narrower interval
    assert ratio_interval(45, 100, 90, 100)[2] - ratio_interval(45, 100, 90, 100)[1] < \
        ratio_interval(9, 20, 18, 20)[2] - ratio_interval(9, 20, 18, 20)[1]


def trial(method, task, seed, success, level="default", disturbance="none", error=10.0, time=2.0):
    return dict(protocol=PROTOCOL, method=method, task=task, level=level, disturbance=disturbance, seed=seed,
                trial=seed,
                success=success, steps=50, completion_time=time if success else math.nan,
                trajectory_error=error, peak_contact_force=1.0, wall_s=1.0, steps_per_s=50.0, policy_hz=400.0)


def two_task_trials():
    """BVCF beats dvs on task A (18 vs 4 of 20) and loses on task B (4 vs 18): pooled, the two even out."""
    trials = []
    for seed in range(20):
        trials += [trial("bvcf", "A", seed, seed < 18), trial("dvs", "A", seed, seed < 4),
                   trial("bvcf", "B", seed, seed < 4), trial("dvs", "B", seed, seed < 18)]
    return trials


def test_every_statistic_is_per_cell_and_differs_from_the_pooled_one():
    rows = {(r["method"], r["task"]): r for r in cell_rows(two_task_trials(), ("bvcf", "dvs"), ["A", "B"], "default")}
    pooled = rank_sum_p([t["success"] for t in two_task_trials() if t["method"] == "dvs"],
                        [t["success"] for t in two_task_trials() if t["method"] == "bvcf"])
    assert pooled == pytest.approx(1.0)
    for task in ("A", "B"):
        cell = rows[("dvs", task)]
        assert cell["p_mcnemar"] == pytest.approx(sps.binomtest(14, 14, 0.5).pvalue)
        assert cell["p_rank_sum"] < 0.01 < pooled
        assert cell["p_mcnemar_corrected"] == pytest.approx(min(1.0, 2 * cell["p_mcnemar"]))  # 2 comparisons
    # Cliff's delta is Full (BVCF) vs the method: positive where BVCF succeeds more
    assert rows[("dvs", "A")]["delta"] > 0.5 and rows[("dvs", "B")]["delta"] < -0.5
    assert rows[("bvcf", "A")]["successes"] == 18 and rows[("bvcf", "B")]["successes"] == 4
    assert math.isnan(rows[("bvcf", "A")]["robustness"][0])  # strong was not run: n/a, not a number


def test_robustness_is_per_task_on_the_same_seeds():
    trials = [trial("bvcf", "A", s, True, level=level, disturbance=level) for s in range(10)
              for level in ("none", "strong")]
    trials += [trial("bvcf", "B", s, level == "none" or s < 5, level=level, disturbance=level) for s in range(10)
               for level in ("none", "strong")]
    rows = {r["task"]: r for r in cell_rows(trials, ("bvcf",), ["A", "B"], "none")}
    assert rows["A"]["robustness"][0] == pytest.approx(1.0)
    assert rows["B"]["robustness"][0] == pytest.approx(0.5)


EXPECTED = Path(__file__).parent / "data" / "report"
"""Tables 1 of :func:`two_task_trials`, rendered once and checked by hand (Wilson 18/20 = [0.70, 0.97], ...)"""


def test_tables_list_our_tasks_in_the_papers_order_whatever_the_trial_files_sort_in():
    assert paper_task_order(["UR5eDynamicOps-v1", "Other-v0", "UR5eGrasp-v1", "UR5eDynamicOps-v1",
                             "UR5ePegInsertion-v1"]) == \
        ["UR5eGrasp-v1", "UR5ePegInsertion-v1", "UR5eDynamicOps-v1", "Other-v0"]


def test_the_report_renders_fixed_trials_byte_for_byte(tmp_path):
    trials = two_task_trials()
    results = dict(trials=trials, command="python -m bvcf.evaluate --tasks A B", config=dict(trials=20, seed_start=0),
                   versions={}, checkpoints={}, missing=[])
    write_report(tmp_path, results)
    assert (tmp_path / "table1.md").read_text() == (EXPECTED / "table1.md").read_text()
    assert (tmp_path / "table1.csv").read_text() == (EXPECTED / "table1.csv").read_text()
    report = (tmp_path / "report.md").read_text()
    assert "over the 2 comparisons of this table" in report and "Wilson" in report
    assert "disturbance knob" not in report
    (tmp_path / "sweep").mkdir()
    (tmp_path / "sweep" / "UR5eGrasp-v1.png").write_bytes(b"")
    write_report(tmp_path, results)  # beside a sweep, the report shows it
    assert "![UR5eGrasp-v1](sweep/UR5eGrasp-v1.png)" in (tmp_path / "report.md").read_text()
    assert "Learning curves" not in (tmp_path / "report.md").read_text()
    (tmp_path / "curves").mkdir()
    (tmp_path / "curves" / "README.md").write_text("Command: `python -m bvcf.curves runs/a`\n\n| run | method |\n"
                                                    "|---|---|\n| a | bvcf |\n")
    write_report(tmp_path, results)  # beside the learning curves, the report shows their figure and table
    report = (tmp_path / "report.md").read_text()
    assert "![learning curves](curves/curves.png)" in report and "| a | bvcf |" in report


@pytest.mark.parametrize("task", ["UR5eGrasp-v1", "UR5ePegInsertion-v1", "UR5eDynamicOps-v1"])
def test_the_trajectory_error_is_large_for_standing_still_and_small_for_the_expert(task):
    import numpy as np

    from bvcf.tasks.base import time_aligned_error
    from bvcf.tasks.experts import expert_reference

    reference = expert_reference(task, 100_000)
    still = np.repeat(reference[:1], len(reference) + 20, axis=0)  # a policy that does nothing
    assert time_aligned_error(still, reference) > 40.0
    again = expert_reference(task, 100_000)  # the expert once more on the same seed and disturbance draws
    assert time_aligned_error(again, reference) < 10.0
    wander = reference + np.array([0.0, 0.05, 0.0])  # the expert's motion, 5 cm to the side
    assert time_aligned_error(wander, reference) == pytest.approx(50.0, abs=0.01)


def test_python_m_bvcf_report_regenerates_the_tables_from_the_trial_files_alone(tmp_path):
    import subprocess
    import sys

    from bvcf.files import append_jsonl

    for t in two_task_trials():
        append_jsonl(tmp_path / "trials" / f"{t['method']}__{t['task']}__default.jsonl", t)
    result = subprocess.run([sys.executable, "-m", "bvcf.report", str(tmp_path)], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "table1.md").read_text() == (EXPECTED / "table1.md").read_text()
    assert (tmp_path / "figure2_success_vs_trials.png").stat().st_size > 0
    empty = subprocess.run([sys.executable, "-m", "bvcf.report", str(tmp_path / "nothing")], capture_output=True,
                           text=True, timeout=300)
    assert empty.returncode == 1 and "no trial files" in empty.stderr


def test_a_cell_run_before_the_fair_protocol_is_marked_in_the_table_and_its_note(tmp_path):
    from bvcf.report import OLD_PROTOCOL_MARK, _table, table_note

    trials = two_task_trials()
    for t in trials:
        if t["method"] == "dvs":
            del t["protocol"]
    rows = cell_rows(trials, ("bvcf", "dvs"), ["A"], "default")
    names = [cells[0] for cells in _table(rows)[1]]
    assert names == ["bvcf", f"dvs {OLD_PROTOCOL_MARK}"]
    note = table_note(rows, dict(config=dict(seed_start=0), command="c"), "default")
    assert OLD_PROTOCOL_MARK in note and "docs/protocol.md" in note


def test_a_cell_whose_probe_shows_it_ignores_its_image_is_marked_and_one_that_reads_it_is_not(tmp_path):
    from bvcf.report import IGNORES_IMAGE_MARK, IMAGE_READING_THRESHOLD, _table, image_reading, table_note

    probes = tmp_path / "probes"
    probes.mkdir()
    for name, sensitivity in (("blind", 7e-5), ("seeing", 0.058)):
        (probes / f"{name}.json").write_text(json.dumps({"checkpoint": f"runs/{name}/checkpoint.pt",
                                                         "image sensitivity": sensitivity,
                                                         "expert spread": 0.074}))
    (probes / "broken.json").write_text("{")
    checkpoints = {"bvcf/A": {"path": "runs/seeing/checkpoint.pt"}, "dvs/A": {"path": "runs/blind/checkpoint.pt"},
                   "dvs/B": {"path": "runs/unprobed/checkpoint.pt"}}
    reading = image_reading(probes, checkpoints)
    assert set(reading) == {"bvcf/A", "dvs/A"}
    assert reading["dvs/A"] < IMAGE_READING_THRESHOLD < reading["bvcf/A"]
    rows = cell_rows(two_task_trials(), ("bvcf", "dvs"), ["A"], "default")
    for row in rows:
        row["image_reading"] = reading[f"{row['method']}/A"]
    names = [cells[0] for cells in _table(rows)[1]]
    assert names == ["bvcf", f"dvs {IGNORES_IMAGE_MARK}"]
    note = table_note(rows, dict(config=dict(seed_start=0), command="c"), "default")
    assert IGNORES_IMAGE_MARK in note and "bvcf.probe" in note


def test_a_cell_trained_with_other_dagger_rounds_than_bvcfs_is_marked_and_online_learners_are_not():
    from bvcf.report import OTHER_DAGGER_MARK, _table, other_dagger_rounds, table_note

    checkpoints = {"bvcf/A": dict(dagger_rounds=1), "dvs/A": dict(dagger_rounds=1),
                   "static_attention/A": {},  # evaluated before the rounds were recorded: none
                   "bvcf-no_e2e/A": dict(dagger_rounds=0), "rl_ppo/A": dict(dagger_rounds=0),
                   "dvs/B": dict(dagger_rounds=0)}  # no BVCF checkpoint on B: nothing to compare with
    assert other_dagger_rounds(checkpoints) == {"static_attention/A", "bvcf-no_e2e/A"}
    assert other_dagger_rounds({"bvcf/A": {}, "dvs/A": dict(dagger_rounds=2)}) == set()
    rows = cell_rows(two_task_trials(), ("bvcf", "dvs"), ["A"], "default")
    for row in rows:
        row["other_dagger_rounds"] = row["method"] == "dvs"
    names = [cells[0] for cells in _table(rows)[1]]
    assert names == ["bvcf", f"dvs {OTHER_DAGGER_MARK}"]
    assert OTHER_DAGGER_MARK in table_note(rows, dict(config=dict(seed_start=0), command="c"), "default")


def test_figure_6s_substitute_counts_success_at_each_disturbance_level_a_trial_met(tmp_path):
    """Success per (task, method) at none / moderate / strong, by the disturbance each trial met (a task whose own
    level is moderate counts its default trials there); levels not run are absent, not zero."""
    from bvcf.report import figure_transfer, transfer_rates

    trials = [trial("bvcf", "A", s, s < 9, level="default", disturbance="none") for s in range(10)]
    trials += [trial("bvcf", "A", s, s < 3, level="strong", disturbance="strong") for s in range(10)]
    trials += [trial("dvs", "B", s, s < 5, level="default", disturbance="moderate") for s in range(10)]
    rates = transfer_rates(trials, ("bvcf", "dvs"), ["A", "B"])
    assert rates == {("A", "bvcf"): {"none": (9, 10), "strong": (3, 10)}, ("B", "dvs"): {"moderate": (5, 10)}}
    figure_transfer(trials, ("bvcf", "dvs"), ["A", "B"], tmp_path / "figure6.png")
    assert (tmp_path / "figure6.png").stat().st_size > 0


def test_the_interval_over_training_runs_holds_their_spread_and_the_replicates_table_reports_it(tmp_path):
    from bvcf.files import append_jsonl
    from bvcf.replicates import ReplicatesConfig, main as replicates
    from bvcf.stats import runs_bootstrap_ci, wilson_interval

    def run(successes):
        return [True] * successes + [False] * (100 - successes)

    alike = runs_bootstrap_ci([run(70), run(70), run(70)])
    apart = runs_bootstrap_ci([run(55), run(70), run(85)])
    assert apart[0] < alike[0] < 0.7 < alike[1] < apart[1]
    pooled = wilson_interval(210, 300)
    assert apart[1] - apart[0] > 1.5 * (pooled[1] - pooled[0])  # pooling the trials would hide the spread
    for name, successes in (("a", 55), ("b", 85)):
        for k, outcome in enumerate(run(successes)):
            append_jsonl(tmp_path / name / "trials" / "bvcf__UR5eGrasp-v1__none.jsonl",
                         dict(method="bvcf", task="UR5eGrasp-v1", level="none", trial=k, seed=100000 + k,
                              success=outcome))
    (row,) = replicates(ReplicatesConfig(folders=(tmp_path / "a", tmp_path / "b"), out=tmp_path / "table"))
    assert (row["runs"], row["per_run"], row["mean"]) == (2, "55/100 85/100", 0.7)
    assert abs(row["between_run_sd"] - 0.2121) < 1e-3
    assert "| bvcf | UR5eGrasp-v1 | none | 2 | 55/100 85/100 | 70.0 |" in (tmp_path / "table.md").read_text()
