"""python -m bvcf.evaluate: statistics, seeds, resume, missing checkpoints, and the report of a tiny run."""

import csv
import dataclasses
import json

import numpy as np
import pytest
from scipy import stats as sps

from bvcf.baselines.rl_ppo import RL_SEED_BASE, rl_training_seed
from bvcf.evaluate import EVAL_SEED_START, EvaluateConfig, evaluate, read_trials
from bvcf.stats import bonferroni, bootstrap_ci, cliffs_delta, cliffs_magnitude, iqm, rank_sum_p


def test_cliffs_delta_and_its_magnitude():
    assert cliffs_delta([5, 6, 7], [1, 2, 3]) == 1.0
    assert cliffs_delta([1, 2, 3], [5, 6, 7]) == -1.0
    assert cliffs_delta([1, 2, 3], [1, 2, 3]) == 0.0
    assert [cliffs_magnitude(d) for d in (0.1, -0.2, 0.4, 0.9)] == ["negligible", "small", "medium", "large"]


def test_rank_sum_matches_scipy_and_bonferroni_caps_at_one():
    a, b = [1.2, 3.4, 2.2, 5.1, 4.4, 0.3], [2.9, 6.1, 7.7, 5.5, 8.0, 6.6]
    assert rank_sum_p(a, b) == pytest.approx(sps.mannwhitneyu(a, b, alternative="two-sided").pvalue)
    assert bonferroni([0.01, 0.2, 0.6]) == pytest.approx([0.03, 0.6, 1.0])
    low, high = bootstrap_ci([0, 1] * 50)
    assert low < 0.5 < high and high - low < 0.25
    assert iqm([1, 2, 3, 4, 100, -100, 2.5, 3.5]) == pytest.approx(np.mean([2, 2.5, 3, 3.5]))


def test_evaluation_seeds_are_disjoint_from_training_seeds():
    evaluation = set(range(EVAL_SEED_START, EVAL_SEED_START + 10_000))
    demonstrations = set(range(0, 10_000))  # bvcf.collect's seeds 0, 1, ... (tried ones included)
    rl = {rl_training_seed(run_seed, frames) for run_seed in range(3) for frames in (0, 50_000, 99_999)}
    assert not evaluation & demonstrations
    assert min(rl) >= RL_SEED_BASE > max(evaluation)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A runs folder with a tiny BVCF checkpoint on UR5eGrasp-v1 at 32 x 32."""
    from bvcf.data.demonstrations import CollectConfig, collect
    from bvcf.train import TrainConfig, train

    root = tmp_path_factory.mktemp("runs")
    demos = collect(CollectConfig(task="UR5eGrasp-v1", episodes=1, obs_mode="rgbd", camera_size=32,
                                  out=root / "demos")).trajectory_path
    train(dataclasses.replace(TrainConfig(), demo_path=demos, dagger_rounds=0, camera_size=32, epochs=1, batch_size=2, window=4,
                              run_dir=root / "bvcf-UR5eGrasp-v1", eval_episodes=0))
    return root


def tiny(runs, out, **changes):
    config = EvaluateConfig(methods=("bvcf", "ibvs", "dvs"), tasks=("UR5eGrasp-v1",), levels=("moderate",),
                            trials=2, runs=runs, out=out, camera_size=32)
    return dataclasses.replace(config, **changes)


def test_a_tiny_run_writes_tables_figures_report_and_reports_the_missing_method(runs, tmp_path, capsys):
    results = evaluate(tiny(runs, tmp_path))
    for name in ("table1.md", "table1.csv", "table2.md", "table2.csv", "figure2_success_vs_trials.png",
                 "figure3_trajectory_error.png", "figure4_fusion_weights.png", "figure5_attention.png",
                 "figure6_sim_to_sim.png", "report.md", "results.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    # dvs has no checkpoint: named with the command that trains it; bvcf and ibvs ran
    assert {t["method"] for t in results["trials"]} == {"bvcf", "ibvs"}
    (missing,) = results["missing"]
    assert missing["method"] == "dvs" and "python -m bvcf.train --method dvs" in missing["message"]
    assert "dvs" in capsys.readouterr().out
    table = (tmp_path / "table1.md").read_text()
    assert "| bvcf |" in table and "| ibvs |" in table and "(reference)" in table
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["checkpoints"]["bvcf/UR5eGrasp-v1"]["sha256"] and saved["versions"]["torch"]
    # what the checkpoint's training took, from the checkpoint itself, and the report's cost table
    trained = saved["checkpoints"]["bvcf/UR5eGrasp-v1"]
    from bvcf.checkpoint import load_checkpoint

    written = load_checkpoint(runs / "bvcf-UR5eGrasp-v1" / "checkpoint.pt")
    assert written["train_wall_s"] > 0  # a tiny run can train in under the 0.1 s the report rounds to
    assert trained["train_wall_s"] == round(written["train_wall_s"], 1) and trained["train_wall_source"] == "checkpoint"
    assert trained["steps"] == written["step"] > 0
    cost = {row[0]: row for row in csv.reader((tmp_path / "cost.csv").read_text().splitlines()[1:])}
    assert float(cost["bvcf"][2]) == pytest.approx(trained["train_wall_s"] / 60, abs=0.05)
    ibvs_seconds = sum(t["wall_s"] for t in results["trials"] if t["method"] == "ibvs")
    assert cost["ibvs"][2] == "no training (scripted)" and cost["ibvs"][4] == f"{ibvs_seconds / 60:.1f}"
    # both methods met the same seeds and the same disturbance draws
    seeds = {m: sorted(t["seed"] for t in results["trials"] if t["method"] == m) for m in ("bvcf", "ibvs")}
    assert seeds["bvcf"] == seeds["ibvs"] == [EVAL_SEED_START, EVAL_SEED_START + 1]
    from bvcf.data.recording import load_recording

    for seed in seeds["bvcf"]:
        a, b = (load_recording(tmp_path / next(t["recording"] for t in results["trials"]
                                               if t["method"] == m and t["seed"] == seed)) for m in ("bvcf", "ibvs"))
        n = min(len(a), len(b))
        for name in a.events:
            np.testing.assert_array_equal(a.events[name][:n], b.events[name][:n], err_msg=name)
        np.testing.assert_array_equal(a.images["scene_camera"].rgb[0].shape, b.images["scene_camera"].rgb[0].shape)


def test_the_checkpoint_of_an_unfinished_run_is_not_evaluated_unless_named(runs, tmp_path):
    """A run stopped halfway (or still training) leaves a checkpoint and no finished result.json: found under
    --runs it would stand in its cell for the trained method, so it is ignored, saying how to finish it."""
    import os
    import shutil

    from bvcf.checkpoint import discover_checkpoints

    finished = tmp_path / "runs" / "bvcf-UR5eGrasp-v1"
    shutil.copytree(runs / "bvcf-UR5eGrasp-v1", finished)
    stopped = tmp_path / "runs" / "bvcf-stopped"
    stopped.mkdir()
    shutil.copy(finished / "checkpoint.pt", stopped / "checkpoint.pt")  # the newer of the two, no result.json
    os.utime(stopped / "checkpoint.pt", (2e9, 2e9))
    found, ignored = discover_checkpoints(tmp_path / "runs")
    assert found == {("bvcf", "UR5eGrasp-v1"): finished / "checkpoint.pt"}
    assert list(ignored) == [stopped / "checkpoint.pt"]
    assert "has not finished" in ignored[stopped / "checkpoint.pt"] and "--resume" in ignored[stopped / "checkpoint.pt"]
    (stopped / "result.json").write_text(json.dumps(dict(finished=False, steps=3)))
    assert discover_checkpoints(tmp_path / "runs")[0][("bvcf", "UR5eGrasp-v1")] == finished / "checkpoint.pt"
    shutil.rmtree(finished)
    assert discover_checkpoints(tmp_path / "runs")[0] == {}
    named, _ = discover_checkpoints(tmp_path / "runs", (f"bvcf={stopped / 'checkpoint.pt'}",))
    assert named == {("bvcf", "UR5eGrasp-v1"): stopped / "checkpoint.pt"}  # asked for by name: as it is


def test_resume_reruns_nothing_and_an_interrupted_run_keeps_its_finished_trials(runs, tmp_path, monkeypatch):
    from bvcf.rollout import EpisodeStepper

    calls = []
    original = EpisodeStepper.begin

    def counting(stepper, seed):
        calls.append(seed)
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed during the second trial
        return original(stepper, seed)

    monkeypatch.setattr(EpisodeStepper, "begin", counting)
    config = tiny(runs, tmp_path, methods=("ibvs",))
    with pytest.raises(KeyboardInterrupt):
        evaluate(config)
    assert [t["seed"] for t in read_trials(tmp_path)] == [EVAL_SEED_START]  # the finished one is on disk
    calls.clear()
    monkeypatch.setattr(EpisodeStepper, "begin", lambda stepper, seed: (calls.append(seed), original(stepper, seed))[1])
    evaluate(config)
    assert calls == [EVAL_SEED_START + 1]  # only what was missing
    calls.clear()
    evaluate(config)
    assert calls == []  # nothing reruns
    assert sorted(t["seed"] for t in read_trials(tmp_path)) == [EVAL_SEED_START, EVAL_SEED_START + 1]


def test_a_folder_filled_over_several_runs_reports_every_cell_in_it(runs, tmp_path, monkeypatch):
    """A second run on another level adds its cells to results.json and the tables without dropping the first
    run's, and both commands are kept."""
    import sys

    monkeypatch.setattr(sys, "argv", ["evaluate", "--methods", "ibvs"])
    first = evaluate(tiny(runs, tmp_path, methods=("ibvs",), trials=1))
    monkeypatch.setattr(sys, "argv", ["evaluate", "--methods", "ibvs", "bvcf", "--levels", "strong"])
    second = evaluate(tiny(runs, tmp_path, methods=("ibvs", "bvcf"), levels=("strong",), trials=1))
    assert {(t["method"], t["level"]) for t in first["trials"]} == {("ibvs", "moderate")}
    assert {(t["method"], t["level"]) for t in second["trials"]} == {("ibvs", "moderate"), ("ibvs", "strong"),
                                                                      ("bvcf", "strong")}
    saved = json.loads((tmp_path / "results.json").read_text())
    assert len(saved["commands"]) == 2 and "trials" not in saved  # the trials are in trials/*.jsonl
    assert {(c["method"], c["level"], c["trials"]) for c in saved["cells"]} == {
        ("ibvs", "moderate", 1), ("ibvs", "strong", 1), ("bvcf", "strong", 1)}
    assert all((tmp_path / c["trial_file"]).is_file() for c in saved["cells"])
    assert "bvcf/UR5eGrasp-v1" in saved["checkpoints"]
    assert "--levels strong" in (tmp_path / "report.md").read_text()
