"""python -m bvcf.reproduce: the plan covers Tables 1-2 and the robustness levels, and a killed run resumes
without redoing or losing a finished cell."""

from __future__ import annotations

import pytest

from bvcf.reproduce import ALL_ROWS, ReproduceConfig, levels_of, plan, reproduce, training_state
from bvcf.registry import TABLE1_ROWS, TABLE2_METHODS
from bvcf.tasks import TASK_IDS


def test_the_plan_trains_every_learned_row_and_evaluates_every_cell_at_the_robustness_levels():
    cells = plan(ReproduceConfig())
    trained = {(c[1], c[2]) for c in cells if c[0] == "train"}
    assert ("bvcf-no_uaaf", "UR5ePegInsertion-v1") in trained and ("ibvs", "UR5eGrasp-v1") not in trained
    assert ("expert", "UR5eGrasp-v1") not in trained
    evaluated = {c[1:] for c in cells if c[0] == "evaluate"}
    assert len(evaluated) == len(ALL_ROWS) * sum(len(levels_of(t)) for t in TASK_IDS)
    assert set(TABLE1_ROWS) | set(TABLE2_METHODS) == set(ALL_ROWS)
    assert levels_of("UR5eGrasp-v1") == ("default", "strong")  # its own level is none
    assert levels_of("UR5eDynamicOps-v1") == ("default", "none", "strong")
    with pytest.raises(ValueError, match="unknown task"):
        plan(ReproduceConfig(tasks=("UR5eNope-v1",)))
    with pytest.raises(ValueError):
        plan(ReproduceConfig(methods=("bvcf-no_typo",)))


def test_a_killed_reproduction_resumes_without_redoing_a_finished_cell(tmp_path, monkeypatch):
    import bvcf.evaluate
    import bvcf.train

    monkeypatch.chdir(tmp_path)  # demonstrations go under ./demos
    config = ReproduceConfig(tasks=("UR5eGrasp-v1",), methods=("dvs", "expert"), trials=1, runs=tmp_path / "runs",
                             out=tmp_path / "results")
    budget = dict(demos=2, epochs=1, dagger_rounds=0, camera_size=32, batch_size=2, window=4)
    real_run_cell = bvcf.evaluate.run_cell
    calls = {"n": 0}

    def killed_on_the_third_cell(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_run_cell(*args, **kwargs)

    monkeypatch.setattr(bvcf.evaluate, "run_cell", killed_on_the_third_cell)
    with pytest.raises(KeyboardInterrupt):
        reproduce(config, **budget)
    assert training_state(tmp_path / "runs" / "dvs-UR5eGrasp-v1") == "done"
    finished = {p.name: p.read_bytes() for p in (tmp_path / "results" / "trials").glob("*.jsonl")}
    assert len(finished) == 2

    monkeypatch.setattr(bvcf.evaluate, "run_cell", real_run_cell)

    def must_not_train(config):
        raise AssertionError(f"trained {config.method} again")

    monkeypatch.setattr(bvcf.train, "train", must_not_train)
    results = reproduce(config, **budget)
    for name, content in finished.items():  # the finished cells are kept as they were
        assert (tmp_path / "results" / "trials" / name).read_bytes() == content
    cells = {(t["method"], t["level"]) for t in results["trials"]}
    assert cells == {("dvs", "default"), ("expert", "default"), ("dvs", "strong"), ("expert", "strong")}
    assert (tmp_path / "results" / "table1.md").is_file()
