"""Learning curves: validation success against training steps, ``python -m bvcf.curves RUN_DIR...``.

A run of ``bvcf.train`` with ``--eval-every E`` logs ``eval/success_rate`` to its TensorBoard folder every E
epochs (on a quarter of ``--eval-episodes`` validation seeds) and at the end (on all of them); a PPO run logs it
against frames. This reads every run's points and writes, under ``--out``:

- ``curves.csv``: one row per point (run, method, task, step, success rate);
- ``curves.png``: a panel per task, a line per run;
- ``README.md``: per run its points, its last two and whether the curve is flat at the end (the last two points
  within ``--flat-within`` of each other; if not, by how much over how many steps; with fewer than two points it
  cannot say).
"""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from bvcf.checkpoint import CHECKPOINT_NAME, CheckpointError, checkpoint_identity, identity_label

SUCCESS_TAG = "eval/success_rate"
"""the TensorBoard scalar of a validation evaluation during and after training"""
MIN_POINTS = 5
"""points a curve needs before it can show convergence"""


def point_episodes(eval_episodes: int) -> int:
    """Validation episodes of a learning-curve point during training: a quarter of the end-of-training
    evaluation's ``eval_episodes`` (at least one), so that the points cost little beside the training."""
    return max(1, eval_episodes // 4)


@dataclass
class CurvesConfig:
    runs: tyro.conf.Positional[tuple[Path, ...]]
    """run folders of bvcf.train (each with tb/ and checkpoint.pt)"""
    out: Path = Path("results/curves")
    keep: bool = False
    """keep the curves already in OUT/curves.csv of the runs not given (their folders may be gone: run folders
    are not kept with the results); a run given again replaces its rows"""
    flat_within: float = 0.05
    """a curve is flat at the end when its last two points differ by at most this much (0.05: 5 points)"""


def scalar_points(tb_dir: Path, tag: str) -> list[tuple[int, float]]:
    """(step, value) of every point of the scalar ``tag`` in a TensorBoard folder, by step; a step logged twice
    (a resumed run) keeps its last value."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    points: dict[int, float] = {}
    for events in sorted(Path(tb_dir).glob("events.out.tfevents.*")):
        for event in EventFileLoader(str(events)).Load():
            if not event.HasField("summary"):
                continue
            for value in event.summary.value:
                if value.tag == tag:
                    scalar = value.simple_value if value.HasField("simple_value") else \
                        float(value.tensor.float_val[0])
                    points[int(event.step)] = float(scalar)
    return sorted(points.items())


def success_points(tb_dir: Path) -> list[tuple[int, float]]:
    """The learning curve's points in a TensorBoard folder: :func:`scalar_points` of ``eval/success_rate``."""
    return scalar_points(tb_dir, SUCCESS_TAG)


def run_curve(run_dir: Path) -> dict:
    """One run's curve: its method label and task (from the checkpoint; the folder's name where it has none) and
    its points. A folder without a TensorBoard log is a FileNotFoundError naming it."""
    run_dir = Path(run_dir)
    if not (run_dir / "tb").is_dir():
        raise FileNotFoundError(f"{run_dir}: no tb/ folder (train with python -m bvcf.train --eval-every E)")
    try:
        identity = checkpoint_identity(run_dir / CHECKPOINT_NAME)
        method, task = identity_label(identity), identity["task"]
    except CheckpointError:
        method, task = run_dir.name, "?"
    try:  # a run still training, or stopped before its end, has not finished its budget
        finished = bool(json.loads((run_dir / "result.json").read_text()).get("finished"))
    except (OSError, ValueError, AttributeError):
        finished = False
    return dict(run=str(run_dir), method=method, task=task, points=success_points(run_dir / "tb"), finished=finished)


def kept_curves(table: Path, replaced: set[str]) -> list[dict]:
    """The curves of ``table`` (a curves.csv) of every run not in ``replaced``, in the table's order."""
    if not table.is_file():
        return []
    curves: dict[str, dict] = {}
    with open(table, newline="") as f:
        for row in csv.DictReader(f):
            if row["run"] in replaced:
                continue
            # a table written before it said whether a run had finished held finished runs only
            curve = curves.setdefault(row["run"], dict(run=row["run"], method=row["method"], task=row["task"],
                                                       points=[], finished=row.get("finished", "true") == "true"))
            curve["points"].append((int(row["step"]), float(row["success_rate"])))
    return list(curves.values())


def flatness(points: list[tuple[int, float]], within: float) -> str:
    """``flat``, ``not flat (+x points over the last n steps)`` (the slope a reader extrapolates from) or ``too
    few points``, from the last two points."""
    if len(points) < 2:
        return "too few points"
    (step_before, before), (step, now) = points[-2:]
    change, gap = now - before, step - step_before
    return "flat" if abs(change) <= within else \
        f"not flat ({100 * change:+.0f} points over the last {gap:,} step{'s' if gap != 1 else ''})"


def write_outputs(config: CurvesConfig, curves: list[dict]) -> tuple[Path, Path, Path]:
    """The csv, the figure and the README of the curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    table = out / "curves.csv"
    with open(table, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["run", "method", "task", "step", "success_rate", "finished"])
        for curve in curves:
            finished = "true" if curve["finished"] else "false"
            writer.writerows([curve["run"], curve["method"], curve["task"], step, rate, finished]
                             for step, rate in curve["points"])
    tasks = list(dict.fromkeys(curve["task"] for curve in curves))
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for curve in (c for c in curves if c["task"] == task):
            steps = [step for step, _ in curve["points"]]
            ax.plot(steps, [100 * rate for _, rate in curve["points"]], marker="o",
                    label=f"{curve['method']} ({Path(curve['run']).name})")
        ax.set_title(task)
        ax.set_xlabel("training step (PPO: frames)")
        ax.set_ylabel("validation success (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    image = out / "curves.png"
    fig.savefig(image, dpi=120)
    plt.close(fig)
    command = " ".join(["python -m bvcf.curves", *sys.argv[1:]])
    given = {str(run) for run in config.runs}
    kept = [curve["run"] for curve in curves if curve["run"] not in given]
    lines = [f"Command: `{command}`" + (f", keeping the curves of {', '.join(kept)} from an earlier "
                                         f"command" if kept else ""), "",
             f"Validation success against training steps; flat: the last two points within "
             f"{100 * config.flat_within:g} points. A curve of fewer than {MIN_POINTS} points does not show "
             f"convergence.", "", "![learning curves](curves.png)", "",
             "| run | method | task | points | last two | at the end |", "|---|---|---|---|---|---|"]
    for curve in curves:
        last = " -> ".join(f"{100 * rate:.0f}" for _, rate in curve["points"][-2:]) or "-"
        lines.append(f"| {Path(curve['run']).name} | {curve['method']} | {curve['task']} | {len(curve['points'])} | "
                     f"{last} | {'' if curve['finished'] else 'training not finished; '}"
                     f"{flatness(curve['points'], config.flat_within)} |")
    readme = out / "README.md"
    readme.write_text("\n".join(lines) + "\n")
    return table, image, readme


def main(config: CurvesConfig) -> list[dict]:
    if not config.runs:
        raise ValueError("give at least one run folder")
    curves = [run_curve(run) for run in config.runs]
    for curve in curves:
        if not curve["points"]:
            print(f"{curve['run']}: no {SUCCESS_TAG} points", file=sys.stderr)
    if config.keep:
        curves = kept_curves(Path(config.out) / "curves.csv", {curve["run"] for curve in curves}) + curves
    paths = write_outputs(config, curves)
    print("curves: " + ", ".join(map(str, paths)))
    return curves


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, CurvesConfig)
