"""Reproduce every measured table: ``python -m bvcf.reproduce`` (``make reproduce``).

Trains every learned method of Tables 1 and 2 on every task with its
documented default budget (``python -m bvcf.train``'s defaults, evaluation
left to the harness), then evaluates Table 1, Table 2 and the robustness
levels (``default``, ``strong``, and ``none`` where a task's own level is not
``none``) with :mod:`bvcf.evaluate` on the same held-out seeds, and writes
the report (:mod:`bvcf.report`) with every trial.

Resumable after a kill at any point: a training cell whose run folder
holds a finished run (``result.json`` says so) is skipped and an unfinished
one goes on from its last checkpoint (``--resume``, which refuses a
checkpoint of another configuration); the evaluation appends each trial as
it finishes and skips those on disk. One progress bar runs over the cells,
with the time left estimated from the cells done. ``--tasks``,
``--methods`` and ``--trials`` narrow it; ``--dry-run`` prints the plan.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from tqdm import tqdm

import bvcf.train as training
from bvcf.checkpoint import training_state
from bvcf.cli import run_command
from bvcf.evaluate import EvaluateConfig, evaluate, run_folder, train_command
from bvcf.registry import EXPERT_LABEL, TABLE1_ROWS, TABLE2_METHODS, is_trainable, parse_label
from bvcf.tasks import TASK_IDS, task_class
from bvcf.tasks.disturbances import DEFAULT_LEVEL

ALL_ROWS = tuple(dict.fromkeys((*TABLE1_ROWS, *TABLE2_METHODS)))
"""every row of Tables 1 and 2, each once"""


@dataclass
class ReproduceConfig:
    tasks: tuple[str, ...] = TASK_IDS
    methods: tuple[str, ...] = ALL_ROWS
    """rows of Tables 1-2 (evaluation labels: bvcf-no_uaaf etc. for the ablations, expert for the reference row)"""
    trials: int = 100
    """held-out trials per (method, task, level) cell"""
    runs: Path = Path("runs/reproduce")
    """where the training runs go (one folder per method and task)"""
    out: Path = Path("results")
    """the evaluation: per-trial JSONL, results.json, the tables and figures"""
    dry_run: bool = False
    """print the cells and the commands they run, run nothing"""


def levels_of(task: str) -> tuple[str, ...]:
    """The evaluation levels of a task: its own, ``strong``, and ``none`` where its own level is not ``none``
    (robustness is success at strong over success at none on the same seeds)."""
    own = task_class(task).default_disturbance
    return (DEFAULT_LEVEL, "strong") if own == "none" else (DEFAULT_LEVEL, "none", "strong")


def train_config(label: str, task: str, runs: Path, **budget):
    """The ``bvcf.train`` config of one training cell: the method's default budget (``budget`` overrides it,
    for quick checks), no evaluation at the end (the harness evaluates)."""
    method, switches = parse_label(label)
    config = training.TrainConfig(method=method, task=task, run_dir=run_folder(runs, label, task), eval_episodes=0,
                         **{switch: True for switch in switches})
    hidden = training.options_not_for(method)
    return dataclasses.replace(config, **{name: value for name, value in budget.items() if name not in hidden})


def plan(config: ReproduceConfig) -> list[tuple]:
    """The cells in order: ("train", label, task) for every learned method, then ("evaluate", label, task,
    level)."""
    for task in config.tasks:
        if task not in TASK_IDS:
            raise ValueError(f"--tasks: unknown task {task!r}; our tasks: {', '.join(TASK_IDS)}")
    for label in config.methods:
        if label != EXPERT_LABEL:
            parse_label(label)
    if config.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {config.trials}")
    learned = [label for label in config.methods if label != EXPERT_LABEL and is_trainable(parse_label(label)[0])]
    cells = [("train", label, task) for label in learned for task in config.tasks]
    cells += [("evaluate", label, task, level) for task in config.tasks for level in levels_of(task)
              for label in config.methods]
    return cells


def _command(cell: tuple, config: ReproduceConfig) -> str:
    if cell[0] == "train":
        return f"{train_command(*cell[1:], config.runs)} --eval-episodes 0"
    _, label, task, level = cell
    return (f"python -m bvcf.evaluate --methods {label} --tasks {task} --levels {level} --trials {config.trials} "
            f"--runs {config.runs} --out {config.out}")


def reproduce(config: ReproduceConfig, **budget) -> Optional[dict]:
    """Run (or finish) every cell, then write the report over all of them; returns the evaluation's results
    (None for a dry run). ``budget`` overrides training fields of every cell (quick checks and tests)."""

    cells = plan(config)
    if config.dry_run:
        for cell in cells:
            state = f" [{training_state(run_folder(config.runs, *cell[1:]))}]" if cell[0] == "train" else ""
            print(f"{' '.join(cell[:1])}{state}: {_command(cell, config)}")
        return None
    evaluation = dict(trials=config.trials, runs=Path(config.runs), out=Path(config.out))
    started = time.monotonic()
    with tqdm(total=len(cells), desc="reproduce", unit="cell") as progress:
        for done, cell in enumerate(cells):
            progress.set_postfix_str(" ".join(cell))
            if cell[0] == "train":
                _, label, task = cell
                train_cfg = train_config(label, task, config.runs, **budget)
                state = training_state(train_cfg.run_dir)
                if state != "done":
                    training.train(dataclasses.replace(train_cfg, resume=state == "partial"))
            else:
                _, label, task, level = cell
                evaluate(EvaluateConfig(methods=(label,), tasks=(task,), levels=(level,), **evaluation))
            progress.update(1)
            elapsed = time.monotonic() - started
            progress.set_description(f"reproduce (about {elapsed / (done + 1) * (len(cells) - done - 1) / 60:.0f} "
                                     f"min left)")
    return evaluate(EvaluateConfig(methods=tuple(config.methods), tasks=tuple(config.tasks),
                                   levels=tuple(dict.fromkeys(level for task in config.tasks
                                                              for level in levels_of(task))), **evaluation))


def main(config: ReproduceConfig) -> None:
    reproduce(config)


if __name__ == "__main__":
    run_command(main, ReproduceConfig)
