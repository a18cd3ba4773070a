"""Success over several training runs of one configuration: ``python -m bvcf.replicates FOLDER...``.

Each FOLDER is the evaluation folder (``python -m bvcf.evaluate --out FOLDER``) of one training run. One
training run of a configuration is one draw: the same command trained again (another ``--seed``, another
machine) lands elsewhere, so a cell's number is the mean over runs, with an interval that holds both the
spread between runs and each run's binomial noise (:func:`bvcf.stats.runs_bootstrap_ci`). Cells are grouped
by (method, task, level); ``--out`` writes the table as markdown and csv.
"""

from __future__ import annotations

import csv
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import tyro

from bvcf.report import read_trials
from bvcf.stats import runs_bootstrap_ci


@dataclass
class ReplicatesConfig:
    folders: tyro.conf.Positional[tuple[Path, ...]]
    """evaluation folders, one per training run"""
    trials: int = 100
    """the first this many trials of each cell count (runs are compared on the same seeds)"""
    out: Optional[Path] = None
    """write <out>.md and <out>.csv"""


def summarise(config: ReplicatesConfig) -> list[dict]:
    """One row per (method, task, level) found in the folders: each run's successes, their mean, the
    standard deviation between runs and the two-stage bootstrap interval."""
    cells: dict[tuple, dict[str, list[bool]]] = {}
    for folder in config.folders:
        trials = read_trials(folder)
        if not trials:
            raise FileNotFoundError(f"{folder}: no trial files (trials/*.jsonl); evaluate the run with --out {folder}")
        for t in trials:
            if t["trial"] < config.trials:
                cells.setdefault((t["method"], t["task"], t["level"]), {}).setdefault(str(folder), []).append(
                    bool(t["success"]))
    rows = []
    for (method, task, level), runs in sorted(cells.items()):
        outcomes = list(runs.values())
        rates = np.array([np.mean(r) for r in outcomes])
        low, high = runs_bootstrap_ci(outcomes)
        rows.append(dict(method=method, task=task, level=level, runs=len(outcomes),
                         per_run=" ".join(f"{sum(r)}/{len(r)}" for r in outcomes), mean=float(rates.mean()),
                         between_run_sd=float(rates.std(ddof=1)) if len(rates) > 1 else float("nan"),
                         ci_low=low, ci_high=high, folders=" ".join(runs)))
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| method | task | level | runs | per run | mean | sd between runs | 95% CI (runs and trials) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sd = "-" if np.isnan(r["between_run_sd"]) else f"{100 * r['between_run_sd']:.1f}"
        lines.append(f"| {r['method']} | {r['task']} | {r['level']} | {r['runs']} | {r['per_run']} | "
                     f"{100 * r['mean']:.1f} | {sd} | [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}] |")
    return "\n".join(lines) + "\n"


def main(config: ReplicatesConfig) -> list[dict]:
    rows = summarise(config)
    text = markdown(rows)
    print(text, end="")
    if config.out is not None:
        out = Path(config.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        command = " ".join(["python -m bvcf.replicates", *sys.argv[1:]])
        out.with_suffix(".md").write_text(f"Command: `{command}`\n\n{text}")
        with open(out.with_suffix(".csv"), "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return rows


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, ReplicatesConfig)
