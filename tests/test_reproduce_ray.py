"""python -m bvcf.reproduce --ray: the cells as Ray tasks on a local two-CPU cluster give the sequential run's
trials and results.json, a failed cell fails only the cells that wait on it (naming it) while the others go on,
and a rerun redoes no finished cell."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

import torch  # noqa: E402

import bvcf.reproduce  # noqa: E402
from bvcf.cli import NotFoundError, run_command  # noqa: E402
from bvcf.files import read_jsonl  # noqa: E402
from bvcf.reproduce import (CellsFailed, ReproduceConfig, main, plan, ray_address_given,  # noqa: E402
                            reproduce)

TASK = "UR5eGrasp-v1"
BUDGET = dict(demos=2, epochs=1, dagger_rounds=0, camera_size=32, batch_size=2, window=4)
"""the tiny training cells of tests/test_reproduce.py"""


def tiny(root: Path, trials: int = 2, **fields) -> ReproduceConfig:
    """DVS and the expert on the grasp task at its two levels, writing under ``root`` only."""
    return ReproduceConfig(tasks=(TASK,), methods=("dvs", "expert"), trials=trials, runs=root / "runs",
                           out=root / "results", **fields)


def test_the_dry_run_prints_each_cells_resources_and_the_cells_it_waits_on(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args = ["--tasks", TASK, "--methods", "dvs", "expert", "--runs", "runs", "--dry-run", "--ray"]
    assert ray_address_given(args)[-1] == "local"
    assert ray_address_given(["--ray", "--dry-run"]) == ["--ray", "local", "--dry-run"]
    run_command(main, ReproduceConfig, args=ray_address_given([*args, "--train-cpus", "2", "--device", "cuda"]))
    printed = capsys.readouterr().out
    collections = [line.split(" [")[0] for line in printed.splitlines() if line.startswith("collect ")]
    assert collections == [f"collect demos/{TASK}-64-noise0.05-{level}" for level in ("none", "moderate", "strong")]
    assert "as Ray tasks (local)" in printed
    assert f"collect demos/{TASK}-64-noise0.05-none [needed] (1 CPU): python -m bvcf.collect --task {TASK}" in printed
    assert f"train dvs {TASK} [new] (2 CPU, 1 GPU; after {', '.join(collections)}): python -m bvcf.train" in printed
    assert f"evaluate dvs {TASK} strong (1 CPU; after train dvs {TASK}): python -m bvcf.evaluate" in printed
    assert f"evaluate expert {TASK} default (1 CPU): python -m bvcf.evaluate" in printed
    assert not any(tmp_path.iterdir())  # a dry run writes nothing


def test_without_ray_or_with_no_cluster_at_the_address_it_stops_with_one_line(tmp_path, monkeypatch):
    assert not ray.is_initialized(), "runs before the cluster fixture: a connected process stays on its cluster"
    monkeypatch.chdir(tmp_path)
    with monkeypatch.context() as without_ray:
        without_ray.setitem(sys.modules, "ray", None)  # import ray fails, as where it is not installed
        with pytest.raises(NotFoundError, match=r"pip install 'bvcf\[ray\]'"):
            reproduce(tiny(tmp_path, ray="local"), **BUDGET)
    with pytest.raises(ConnectionError, match="--ray 127.0.0.1:1: no Ray cluster answers there"):
        reproduce(tiny(tmp_path, ray="127.0.0.1:1"), **BUDGET)
    with pytest.raises(ValueError, match="--ray nowhere: not an address"):
        reproduce(tiny(tmp_path, ray="nowhere"), **BUDGET)


@pytest.fixture(scope="module")
def local_cluster():
    """Two CPUs of this machine as a Ray cluster, shared by the tests below (reproduce runs on the one the
    process is connected to)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20)
    yield
    ray.shutdown()


def outcomes(out: Path) -> dict[str, list[tuple]]:
    """Trial file -> (seed, success, steps) of each trial: what a trial measured, its wall times aside."""
    return {path.name: sorted((t["seed"], t["success"], t["steps"]) for t in read_jsonl(path))
            for path in sorted((out / "trials").glob("*.jsonl"))}


def result_cells(out: Path) -> list[dict]:
    return [{k: v for k, v in cell.items() if k != "wall_s"}
            for cell in json.loads((out / "results.json").read_text())["cells"]]


def written(root: Path, skip: str) -> dict[str, tuple[int, bytes]]:
    """Every file of the run under ``root`` but its evaluation's summaries, by path: (mtime in ns, content)."""
    return {str(path.relative_to(root)): (path.stat().st_mtime_ns, path.read_bytes())
            for path in sorted(root.rglob("*")) if path.is_file() and skip not in path.name
            and path.parent != root / "results"}


def test_cells_as_ray_tasks_give_the_sequential_results_and_a_rerun_redoes_no_finished_cell(tmp_path, monkeypatch,
                                                                                          local_cluster):
    sequential, on_ray = tmp_path / "sequential", tmp_path / "ray"
    sequential.mkdir()
    on_ray.mkdir()
    monkeypatch.chdir(sequential)  # demonstrations go under ./demos
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the Ray tasks train: the same arithmetic, so the same checkpoint
    try:
        expected = reproduce(tiny(sequential), **BUDGET)
    finally:
        torch.set_num_threads(threads)
    failing = next(t for t in expected["trials"] if t["method"] == "dvs" and t["level"] == "strong")

    # the cell's first recording cannot be written: that evaluation fails, every other cell finishes
    monkeypatch.chdir(on_ray)
    blocked = on_ray / "results" / failing["recording"]
    blocked.mkdir(parents=True)
    with pytest.raises(CellsFailed) as failed:
        reproduce(tiny(on_ray, ray="local"), **BUDGET)
    assert list(failed.value.failures) == [("evaluate", "dvs", TASK, "strong")]
    assert failed.value.failures[("evaluate", "dvs", TASK, "strong")].startswith(f"evaluate dvs {TASK} strong: ")
    assert not (on_ray / "results" / "results.json").exists()  # written once every cell has finished
    finished = outcomes(on_ray / "results")
    assert len(finished) == 3 and all(len(trials) == 2 for trials in finished.values())
    before = written(on_ray, skip=f"dvs__{TASK}__strong")
    assert any(name.endswith("checkpoint.pt") for name in before) and any(".h5" in name for name in before)

    blocked.rmdir()
    results = reproduce(tiny(on_ray, ray="local"), **BUDGET)
    after = written(on_ray, skip=f"dvs__{TASK}__strong")
    redone = [name for name, content in before.items() if after.get(name) != content]
    assert not redone, f"a rerun wrote again: {redone}"
    assert outcomes(on_ray / "results") == outcomes(sequential / "results")
    assert result_cells(on_ray / "results") == result_cells(sequential / "results")
    assert len(results["trials"]) == len(expected["trials"]) == 8
    assert (on_ray / "results" / "table1.md").is_file()


def test_a_failed_collection_fails_the_cells_waiting_on_it_by_name_and_the_others_go_on(tmp_path, monkeypatch, capsys,
                                                                                     local_cluster):
    monkeypatch.chdir(tmp_path)
    config = tiny(tmp_path, trials=1, ray="local")
    folders = [cell[1] for cell in plan(config, **BUDGET) if cell[0] == "collect"]
    for folder in folders:  # a file where each demonstration folder goes: its collection fails
        (tmp_path / folder).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / folder).write_text("not a folder")
    original = bvcf.reproduce.reproduce
    monkeypatch.setattr(bvcf.reproduce, "reproduce", lambda c: original(c, **BUDGET))  # the command's tiny cells
    with pytest.raises(SystemExit) as exited:
        main(config)
    assert exited.value.code == 1
    reported = capsys.readouterr().err
    assert "5 cells failed" in reported
    for folder in folders:
        assert f"collect {folder}: FileExistsError" in reported
    assert f"train dvs {TASK}: not run, as {', '.join(f'collect {f}' for f in folders)} failed" in reported
    for level in ("default", "strong"):
        assert f"evaluate dvs {TASK} {level}: not run, as train dvs {TASK} failed" in reported
    assert sorted(outcomes(tmp_path / "results")) == [f"expert__{TASK}__default.jsonl", f"expert__{TASK}__strong.jsonl"]
