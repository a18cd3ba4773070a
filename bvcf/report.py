"""The evaluation's report: Tables 1-2 (Markdown and CSV), Figures 2-6 (PNG) and ``report.md``.

Tables 1 (methods) and 2 (ablations) have one row per (method, task) cell,
every statistic computed within the cell (:func:`cell_rows`): success with
its Wilson interval, the trajectory error's IQM with a bootstrap interval,
the mean completion time of the successful trials, closed-loop steps/s and
policy Hz, robustness (success under ``strong`` / under ``none`` on the
same seeds, n/a where not run), and the comparison with BVCF on the seeds
both ran: exact McNemar and Mann-Whitney U p-values, Bonferroni-corrected
over the table's family of comparisons (stated under the table), and
Cliff's delta of BVCF (Full) against the method. Figure 2: success rate
against the number of trials; Figure 3: trajectory error over time with the
disturbance events marked; Figure 4: BVCF's fusion weights over time with
the events; Figure 5: GAT-TF's attention at key moments (the first step and
the first steps after disturbance events), from the episode recordings.
Figure 6 of the paper compares the methods on a real robot, which cannot be
measured here; in its place the report shows the sim-to-sim transfer that
can: success at ``none``, ``moderate`` and ``strong`` per method and task.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import os
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

from bvcf.data.recording import Recording, RecordingError, load_recording  # noqa: E402
from bvcf.files import atomic_write_text, temporary_path  # noqa: E402
from bvcf.tasks import TASK_IDS  # noqa: E402
from bvcf.tasks.disturbances import DEFAULT_LEVEL  # noqa: E402
from bvcf.stats import (bonferroni, bootstrap_ci, cliffs_delta, cliffs_magnitude, iqm, mcnemar_exact_p,  # noqa: E402
                        rank_sum_p, ratio_interval, wilson_interval)

from bvcf.cli import run_command  # noqa: E402
from bvcf.files import read_jsonl  # noqa: E402
from bvcf.model.gat_tf import NODE_NAMES  # noqa: E402
from bvcf.policy_interface import METHODS  # noqa: E402
from bvcf.registry import EXPERT_LABEL, TABLE1_ROWS as TABLE1, TABLE2_METHODS as TABLE2, learns_online  # noqa: E402
from bvcf.seeds import predates_protocol  # noqa: E402
REFERENCE = "bvcf"
EVENT_COLORS = {"object_push": "tab:red", "arm_push": "tab:orange", "occluded": "0.6"}


def save_figure(fig, path: Path) -> None:
    """A PNG written beside its place and renamed into it, like every file the report writes."""
    tmp = temporary_path(path)
    fig.savefig(tmp, dpi=110, format="png")
    os.replace(tmp, path)


def _trials(trials: list[dict], method: str, task: Optional[str] = None, level: Optional[str] = None) -> list[dict]:
    return [t for t in trials if t["method"] == method and (task is None or t["task"] == task)
            and (level is None or t["level"] == level)]


def _fmt(value: float, digits: int = 1) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def read_trials(out: Path) -> list[dict]:
    """Every finished trial of an evaluation folder (``trials/*.jsonl``, a file per cell)."""
    return [t for path in sorted((Path(out) / "trials").glob("*.jsonl")) for t in read_jsonl(path)]


def _cell_seed(*names: str) -> int:
    """A bootstrap seed of its own for each cell (resampling seeds differ per cell, reproducibly)."""
    return zlib.crc32("|".join(names).encode())


def _by_seed(cell: list[dict]) -> dict[int, bool]:
    return {int(t["seed"]): bool(t["success"]) for t in cell}


def _robustness(trials: list[dict], method: str, task: str) -> tuple[float, float, float]:
    """Success at ``strong`` over success at ``none`` on the seeds both ran, with its interval (NaNs
    where a level was not run or nothing succeeded at ``none``)."""
    none = _by_seed([t for t in _trials(trials, method, task) if t["disturbance"] == "none"])
    strong = _by_seed([t for t in _trials(trials, method, task) if t["disturbance"] == "strong"])
    seeds = sorted(set(none) & set(strong))
    return ratio_interval(sum(strong[s] for s in seeds), len(seeds), sum(none[s] for s in seeds), len(seeds),
                          seed=_cell_seed(method, task, "robustness"))


def cell_rows(trials: list[dict], methods: tuple[str, ...], tasks: list[str], level: str) -> list[dict]:
    """One row per (method, task) cell at ``level``, every statistic computed within the cell: success with
    its Wilson interval; the trajectory error's IQM with a bootstrap interval; the mean completion time of the
    successful trials; the median closed-loop steps/s and policy Hz; robustness; and, for each method other
    than BVCF and the expert, the comparison with BVCF on the seeds both ran: exact McNemar and Mann-Whitney
    U p-values, each Bonferroni-corrected over every comparison the table makes (methods x tasks), and
    Cliff's delta of BVCF (Full) against the method."""
    rows, compared = [], []
    for task in tasks:
        reference = _by_seed(_trials(trials, REFERENCE, task, level))
        for method in methods:
            cell = _trials(trials, method, task, level)
            if not cell:
                continue
            k, n = sum(bool(t["success"]) for t in cell), len(cell)
            errors = [t["trajectory_error"] for t in cell if not math.isnan(t["trajectory_error"])]
            times = [t["completion_time"] for t in cell if t["success"]]
            rates = [t["steps_per_s"] for t in cell if not math.isnan(t.get("steps_per_s", math.nan))]
            hz = [t["policy_hz"] for t in cell if not math.isnan(t.get("policy_hz", math.nan))]
            row = dict(method=method, task=task, n=n, successes=k, rate=k / n, interval=wilson_interval(k, n),
                       trajectory_error_iqm=float(iqm(errors)) if errors else math.nan,
                       trajectory_error_ci=bootstrap_ci(errors, iqm, seed=_cell_seed(method, task)),
                       completion_time=float(np.mean(times)) if times else math.nan,
                       steps_per_s=float(np.median(rates)) if rates else math.nan,
                       policy_hz=float(np.median(hz)) if hz else math.nan,
                       robustness=_robustness(trials, method, task),
                       old_protocol=predates_protocol(cell))
            mine = _by_seed(cell)
            shared = sorted(set(mine) & set(reference))
            if method not in (REFERENCE, EXPERT_LABEL) and shared:
                full, other = [reference[s] for s in shared], [mine[s] for s in shared]
                delta = cliffs_delta(np.array(full, float), np.array(other, float))
                row.update(pairs=len(shared), p_mcnemar=mcnemar_exact_p(full, other),
                           p_rank_sum=rank_sum_p(np.array(other, float), np.array(full, float)),
                           delta=delta, magnitude=cliffs_magnitude(delta))
                compared.append(row)
            rows.append(row)
    for key in ("p_mcnemar", "p_rank_sum"):
        for row, corrected in zip(compared, bonferroni([row[key] for row in compared])):
            row[key + "_corrected"] = corrected
    return rows


def comparisons(rows: list[dict]) -> int:
    """The size of the family of comparisons the table's p-values are corrected for."""
    return sum("p_mcnemar" in row for row in rows)


TABLE_HEADER = ["method", "task", "success % [95% Wilson]", "traj. error IQM mm [95% CI]", "completion s",
                "closed-loop steps/s", "policy Hz", "robustness strong/none [95% CI]",
                "p McNemar vs BVCF (Bonf.)", "p Mann-Whitney vs BVCF (Bonf.)", "Cliff's delta (Full vs method)"]


OLD_PROTOCOL_MARK = "(old protocol)"
"""beside a cell whose trials predate the fair protocol (docs/protocol.md): not comparable with the others"""


IMAGE_READING_THRESHOLD = 0.1
"""a policy whose action moves, when another seed's image is swapped in, by less than this fraction of how much
the expert's own action differs between the two seeds (``bvcf.probe``: image sensitivity over expert spread) is
marked as ignoring its image. A policy that locates the object from the picture moves about as much as the
expert (BVCF's probe: 0.79 of the spread); one that learned the average motion moves by a thousandth (Diffusion
Policy's first grasp run: 0.001); a tenth lies far from both"""
IGNORES_IMAGE_MARK = "(ignores its image)"
"""beside a cell whose checkpoint's probe falls below :data:`IMAGE_READING_THRESHOLD`"""
OTHER_DAGGER_MARK = "(other DAgger rounds than BVCF's)"
"""beside a cell trained from demonstrations with another number of DAgger rounds than BVCF's cell of its task
(a checkpoint whose evaluation did not record its rounds counts as none: such cells were all evaluated
before a task budget held a round): the comparison then measures the rounds as well as the method"""
PROBES_FOLDER = "probes"
"""the folder of an evaluation's results where the probes of its checkpoints are kept"""


def ignores_image(row: dict) -> bool:
    """Whether a table row's checkpoint was probed and falls below :data:`IMAGE_READING_THRESHOLD`."""
    return row.get("image_reading", math.inf) < IMAGE_READING_THRESHOLD


def other_dagger_rounds(checkpoints: dict) -> set[str]:
    """The ``method/task`` cells whose checkpoints were trained with another number of DAgger rounds than
    BVCF's checkpoint of the task (:data:`OTHER_DAGGER_MARK`); none on a task where BVCF's rounds are not
    recorded, and never a method that learns online (DAgger is not part of its recipe)."""
    marked = set()
    for cell, entry in checkpoints.items():
        label, task = cell.split("/", 1)
        reference = checkpoints.get(f"{REFERENCE}/{task}", {})
        method = label.split("-", 1)[0]
        if not isinstance(entry, dict) or reference.get("dagger_rounds") is None or \
                (method in METHODS and learns_online(method)):
            continue
        if (entry.get("dagger_rounds") or 0) != reference["dagger_rounds"]:
            marked.add(cell)
    return marked


def image_reading(probes: Path, checkpoints: dict) -> dict[str, float]:
    """``method/task`` -> the image sensitivity over the expert spread of the probe (``probes/*.json``, written by
    ``python -m bvcf.probe --out``) of that cell's checkpoint; cells without a probe are absent."""
    by_path = {}
    for path in sorted(Path(probes).glob("*.json")):
        try:
            probe = json.loads(path.read_text())
            by_path[str(probe["checkpoint"])] = float(probe["image sensitivity"]) / float(probe["expert spread"])
        except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError):
            continue
    return {cell: by_path[str(entry["path"])] for cell, entry in checkpoints.items()
            if isinstance(entry, dict) and str(entry.get("path")) in by_path}


ROW_NAMES = {EXPERT_LABEL: "privileged expert (reference: sees the true state)",
             "rl_ppo": "rl_ppo (reads the state, no images)"}
"""how a table names a row that reads more than the vision-based methods do"""


def _table(rows: list[dict]) -> tuple[list[str], list[list[str]]]:
    body = []
    for row in rows:
        method = ROW_NAMES.get(row["method"], row["method"]) + (f" {OLD_PROTOCOL_MARK}" if row.get("old_protocol")
                                                                 else "")
        if ignores_image(row):
            method += f" {IGNORES_IMAGE_MARK}"
        if row.get("other_dagger_rounds"):
            method += f" {OTHER_DAGGER_MARK}"
        low, high = row["interval"]
        error_low, error_high = row["trajectory_error_ci"]
        ratio, ratio_low, ratio_high = row["robustness"]
        cells = [method, row["task"], f"{100 * row['rate']:.0f} [{100 * low:.0f}, {100 * high:.0f}] "
                 f"({row['successes']}/{row['n']})",
                 f"{_fmt(row['trajectory_error_iqm'])} [{_fmt(error_low)}, {_fmt(error_high)}]",
                 _fmt(row["completion_time"], 2), _fmt(row["steps_per_s"], 0), _fmt(row["policy_hz"], 0),
                 "n/a" if math.isnan(ratio) else f"{ratio:.2f} [{ratio_low:.2f}, {ratio_high:.2f}]"]
        if "p_mcnemar" in row:
            cells += [f"{row['p_mcnemar_corrected']:.3g}", f"{row['p_rank_sum_corrected']:.3g}",
                      f"{row['delta']:+.2f} ({row['magnitude']})"]
        elif row["method"] == EXPERT_LABEL:
            cells += ["(not compared)", "(not compared)", "-"]
        else:
            cells += ["(reference)", "(reference)", "-"]
        body.append(cells)
    return TABLE_HEADER, body


def run_commands(results: dict) -> list[str]:
    """Every command that filled the evaluation folder (one, for results written before several were kept)."""
    return results.get("commands") or [results["command"]]


def table_note(rows: list[dict], results: dict, level: str) -> str:
    """What stands under a table: seeds, trials, level, the comparisons' family and the command."""
    config = results["config"]
    trials = max((row["n"] for row in rows), default=0)
    commands = run_commands(results)
    return (f"Seeds {config.get('seed_start')}.. (held out from training), up to {trials} trials per cell, "
            f"disturbance level `{level}`; every method met the same seeds. p-values are Bonferroni-corrected "
            f"over the {comparisons(rows)} comparisons of this table (methods x tasks). Cliff's delta is BVCF "
            f"(Full) against the method: positive where BVCF succeeds more. "
            + (f"A cell marked {OLD_PROTOCOL_MARK} predates the fair protocol (docs/protocol.md: BVCF then "
               f"carried task knowledge no baseline had, choices were made on these seeds, and the disturbances "
               f"drew other values per seed); its comparison with a cell of the new protocol means little. "
               if any(row.get("old_protocol") for row in rows) else "")
            + (f"A cell marked {IGNORES_IMAGE_MARK} is a policy whose action, with another seed's image swapped "
               f"in, moves by less than {IMAGE_READING_THRESHOLD:g} of how much the expert's action differs "
               f"between the two seeds (`python -m bvcf.probe`, `{PROBES_FOLDER}/`): it did not learn to read the "
               f"picture. " if any(ignores_image(row) for row in rows) else "")
            + (f"A cell marked {OTHER_DAGGER_MARK} was trained with another number of DAgger rounds than BVCF's "
               f"cell of its task (a cell whose evaluation did not record its rounds had none), so its comparison "
               f"with BVCF measures the rounds too. " if any(row.get("other_dagger_rounds") for row in rows) else "")
            + ("Commands (one folder, filled over several runs): " if len(commands) > 1 else "Command: ")
            + "; ".join(f"`{c}`" for c in commands) + "\n")


def _minutes(seconds) -> str:
    return "not recorded" if seconds is None else f"{seconds / 60:.1f}"


def cost_rows(trials: list[dict], checkpoints: dict) -> list[list[str]]:
    """Per (method, task): the minutes its checkpoint's training took (the loop, and collecting demonstrations
    in that run) and the minutes its evaluation took over every level run (the trials' wall times summed)."""
    evaluated: dict[tuple[str, str], float] = {}
    for t in trials:
        key = (t["method"], t["task"])
        evaluated[key] = evaluated.get(key, 0.0) + float(t.get("wall_s") or 0.0)
    rows = []
    for (method, task), seconds in sorted(evaluated.items()):
        cost = checkpoints.get(f"{method}/{task}")
        training = ["no training (scripted)"] * 2 if cost is None else \
            [_minutes(cost.get("train_wall_s")), _minutes(cost.get("collect_wall_s"))]
        rows.append([method, task, *training, f"{seconds / 60:.1f}"])
    return rows


def _write_table(out: Path, name: str, header: list[str], body: list[list[str]]) -> str:
    rows = io.StringIO(newline="")
    writer = csv.writer(rows)
    writer.writerow(header)
    writer.writerows(body)
    atomic_write_text(out / f"{name}.csv", rows.getvalue())
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / f"{name}.md", text)
    return text


@functools.lru_cache(maxsize=32)
def _read(path: str, modified_ns: int) -> Optional[Recording]:
    """A recording, read once per version of the file: Figures 3-5 draw on the same episodes."""
    try:
        return load_recording(Path(path))
    except RecordingError:
        return None


def _load(out: Path, trial: dict) -> Optional[Recording]:
    path = out / trial["recording"] if "recording" in trial else None
    if path is None or not path.is_file():
        return None
    return _read(str(path), path.stat().st_mtime_ns)


def _mark_events(ax, recording: Recording) -> None:
    dt = float(recording.meta.get("control_dt", 0.05))
    for name, color in EVENT_COLORS.items():
        for k, (start, end) in enumerate(recording.event_intervals(name)):
            label = name if k == 0 else None
            if name == "object_push":
                ax.axvline(start * dt, color=color, lw=0.8, ls="--", label=label)
            else:
                ax.axvspan(start * dt, end * dt, color=color, alpha=0.2, lw=0, label=label)


def figure_success_vs_trials(trials: list[dict], methods, tasks, level, path: Path) -> None:
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for method in methods:
            cell = sorted(_trials(trials, method, task, level), key=lambda t: t["trial"])
            if cell:
                success = np.array([float(t["success"]) for t in cell])
                ax.plot(np.arange(1, len(cell) + 1), 100 * np.cumsum(success) / np.arange(1, len(cell) + 1),
                        label=method, lw=2.5 if method == REFERENCE else 1.2)
        ax.set(title=task, xlabel="trial", ylabel="success rate so far (%)", ylim=(-3, 103))
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Figure 2: success rate over trials")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


TRANSFER_LEVELS = ("none", "moderate", "strong")
"""the disturbance levels of Figure 6's substitute, from the clean simulation to the harshest"""


def transfer_rates(trials: list[dict], methods, tasks) -> dict[tuple[str, str], dict[str, tuple[int, int]]]:
    """(task, method) -> {disturbance level: (successes, trials)} for the levels of ``TRANSFER_LEVELS`` that
    ran (by the disturbance each trial met, so a task's own level counts as the level it is)."""
    rates = {}
    for task in tasks:
        for method in methods:
            cell = {}
            for level in TRANSFER_LEVELS:
                ran = [t for t in _trials(trials, method, task) if t["disturbance"] == level]
                if ran:
                    cell[level] = (sum(bool(t["success"]) for t in ran), len(ran))
            if cell:
                rates[(task, method)] = cell
    return rates


def figure_transfer(trials: list[dict], methods, tasks, path: Path) -> None:
    """Figure 6's substitute: success (95% Wilson intervals) at each disturbance level, per method and task."""
    rates = transfer_rates(trials, methods, tasks)
    fig, axes = plt.subplots(1, max(len(tasks), 1), figsize=(4.8 * max(len(tasks), 1), 3.6), squeeze=False)
    width = 0.8 / len(TRANSFER_LEVELS)
    for ax, task in zip(axes[0], tasks):
        shown = [m for m in methods if (task, m) in rates]
        for j, level in enumerate(TRANSFER_LEVELS):
            xs, ys, errs = [], [], [[], []]
            for i, method in enumerate(shown):
                if level in rates[(task, method)]:
                    k, n = rates[(task, method)][level]
                    low, high = wilson_interval(k, n)
                    xs.append(i + (j - 1) * width)
                    ys.append(100 * k / n)
                    errs[0].append(100 * (k / n - low))
                    errs[1].append(100 * (high - k / n))
            if xs:  # one colour per level on every panel, whichever levels a panel has
                ax.bar(xs, ys, width, yerr=errs, capsize=2, label=level, color=f"C{j}")
        ax.set_xticks(range(len(shown)), shown, rotation=30, ha="right", fontsize=7)
        ax.set(title=task, ylabel="success (%)", ylim=(0, 105))
    axes[0][0].legend(title="disturbance", fontsize=7)
    fig.suptitle("Figure 6 (in place of the real-robot comparison): success across disturbance levels")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def _first_recordings(out: Path, trials: list[dict], methods, task: str, level: str) -> dict[str, Recording]:
    found = {}
    for method in methods:
        cell = sorted(_trials(trials, method, task, level), key=lambda t: t["trial"])
        recording = _load(out, cell[0]) if cell else None
        if recording is not None:
            found[method] = recording
    return found


def figure_trajectory_error(out: Path, trials, methods, task: str, level: str, path: Path) -> None:
    recordings = _first_recordings(out, trials, methods, task, level)
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for method, r in recordings.items():
        ax.plot(r.time, r.path_deviation, label=method, lw=2.5 if method == REFERENCE else 1.2)
    if recordings:
        _mark_events(ax, next(iter(recordings.values())))
        seed = next(iter(recordings.values())).meta.get("seed")
        ax.set_title(f"Figure 3: path deviation over time, {task}, seed {seed} (events marked)")
    ax.set(xlabel="time (s)", ylabel="distance to the reference path (mm)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def figure_fusion_weights(out: Path, trials, methods, task: str, level: str, path: Path) -> None:
    recordings = {m: r for m, r in _first_recordings(out, trials, methods, task, level).items()
                  if "w_v" in r.diagnostics}
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for method, r in recordings.items():
        line, = ax.plot(r.time, r.diagnostics["w_v"], label=f"w_v {method}", lw=2 if method == REFERENCE else 1)
        if "w_c" in r.diagnostics:
            ax.plot(r.time, r.diagnostics["w_c"], ls="--", color=line.get_color(), label=f"w_c {method}",
                    lw=2 if method == REFERENCE else 1)
    if recordings:
        _mark_events(ax, next(iter(recordings.values())))
    ax.set(title=f"Figure 4: fusion weights over time, {task} ({level})", xlabel="time (s)", ylabel="weight",
           ylim=(-0.02, 1.02))
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def key_moments(recording: Recording, count: int = 4) -> list[int]:
    """The first step, then the step after each disturbance event in order, then evenly spread steps."""
    moments = [0]
    events = sorted({int(s) + 1 for name in recording.events for s in recording.event_steps(name)})
    moments += [s for s in events if s < len(recording)]
    moments += list(np.linspace(0, len(recording) - 1, count + 2).astype(int)[1:-1])
    unique = list(dict.fromkeys(moments))
    return sorted(unique[:count])


def figure_attention(out: Path, trials, task: str, level: str, path: Path) -> None:
    recording = _first_recordings(out, trials, (REFERENCE,), task, level).get(REFERENCE)
    attention = None if recording is None else recording.diagnostics.get("attention")
    if attention is None:
        fig, ax = plt.subplots(figsize=(6, 2))
        ax.text(0.5, 0.5, "no BVCF recording with attention in this evaluation", ha="center", va="center")
        ax.axis("off")
    else:
        moments = key_moments(recording)
        heads = attention.shape[1]
        fig, axes = plt.subplots(len(moments), heads, figsize=(2.2 * heads, 2.2 * len(moments)), squeeze=False)
        for row, step in enumerate(moments):
            active = [name for name, flags in recording.events.items() if flags[step]]
            for head in range(heads):
                ax = axes[row][head]
                ax.imshow(attention[step, head], vmin=0, vmax=1, cmap="magma")
                ax.set_xticks(range(len(NODE_NAMES)), NODE_NAMES, fontsize=6, rotation=45)
                ax.set_yticks(range(len(NODE_NAMES)), NODE_NAMES, fontsize=6)
                ax.set_title(f"t={recording.time[step]:.2f}s head {head}" + (f" ({', '.join(active)})" if active and
                             head == 0 else ""), fontsize=7)
        fig.suptitle(f"Figure 5: GAT-TF attention at key moments, {task}, seed {recording.meta.get('seed')}")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def paper_task_order(tasks) -> list[str]:
    """``tasks`` once each, ours in the paper's order (grasp, insertion, dynamic operations) whatever order
    the trial files' names sort in, any other after them as met."""
    return sorted(dict.fromkeys(tasks), key=lambda task: TASK_IDS.index(task) if task in TASK_IDS else len(TASK_IDS))


def write_report(out: Path, results: dict) -> Path:
    """Tables, figures and ``report.md`` under ``out``; returns the report's path."""
    out = Path(out)
    trials = results["trials"]
    tasks = paper_task_order([t["task"] for t in trials] or results["config"].get("tasks", []))
    levels = list(dict.fromkeys(t["level"] for t in trials)) or [DEFAULT_LEVEL]
    level = DEFAULT_LEVEL if DEFAULT_LEVEL in levels else levels[0]
    sections = ["# Evaluation report\n\n" + "\n".join(f"`{c}`  " for c in run_commands(results)) + "\n",
                f"Trials per cell: up to {results['config'].get('trials')}; seeds from "
                f"{results['config'].get('seed_start')} (held out from training); level `{level}` in the tables. "
                "Every statistic is computed per (method, task) cell. Success: 95% Wilson score intervals. "
                "Trajectory error: per trial the mean distance (mm) from the TCP at each step to the privileged "
                "expert's TCP at the same step on the same seed (its last position once it has finished; "
                "`bvcf.tasks.base.time_aligned_error`), so standing still or wandering scores large; per cell its "
                "IQM with a 95% percentile bootstrap interval (10,000 resamples, a seed per cell); the trials also "
                "keep the path deviation (`path_deviation`, distance to the reference polyline). Completion time: "
                "mean over the cell's successful trials. Closed-loop steps/s: simulation, "
                "rendering and the policy together, recording excluded; policy Hz: the policy's `act` alone at "
                "batch 1 (the paper's 43 FPS is an inference rate: compare it with policy Hz). Robustness: success "
                "at `strong` over success at `none` on the same seeds, with the 95% interval of the ratio of the two "
                "rates' Jeffreys posteriors (a bootstrap would shrink to a point where a rate is 0 or 1); n/a "
                "where a level was not run or nothing succeeded at `none`. Comparisons with BVCF use the seeds "
                "both ran: the exact McNemar test on the discordant seeds (paired) and the paper's two-sided "
                "Mann-Whitney U, each Bonferroni-corrected over the table's family of comparisons; Cliff's delta "
                "is BVCF (Full) against the method (negligible < 0.147 <= small < 0.33 <= medium < 0.474 <= "
                "large).\n"]
    reading = image_reading(out / PROBES_FOLDER, results.get("checkpoints", {}))
    other_rounds = other_dagger_rounds(results.get("checkpoints", {}))
    for name, methods, title in (("table1", TABLE1, "Table 1: methods"), ("table2", TABLE2, "Table 2: ablations")):
        rows = cell_rows(trials, methods, tasks, level)
        for row in rows:
            cell_reading = reading.get(f"{row['method']}/{row['task']}")
            if cell_reading is not None:
                row["image_reading"] = cell_reading
            row["other_dagger_rounds"] = f"{row['method']}/{row['task']}" in other_rounds
        header, body = _table(rows)
        sections.append(f"## {title}\n\n" + (_write_table(out, name, header, body) + "\n" +
                                                table_note(rows, results, level) if body else "no trials\n"))
    all_methods = tuple(dict.fromkeys(TABLE1 + TABLE2))
    figure_success_vs_trials(trials, all_methods, tasks, level, out / "figure2_success_vs_trials.png")
    precise = "UR5ePegInsertion-v1" if "UR5ePegInsertion-v1" in tasks else tasks[0] if tasks else ""
    dynamic = "UR5eDynamicOps-v1" if "UR5eDynamicOps-v1" in tasks else tasks[0] if tasks else ""
    figure_trajectory_error(out, trials, all_methods, precise, level, out / "figure3_trajectory_error.png")
    figure_fusion_weights(out, trials, all_methods, dynamic, level, out / "figure4_fusion_weights.png")
    figure_attention(out, trials, dynamic, level, out / "figure5_attention.png")
    figure_transfer(trials, all_methods, tasks, out / "figure6_sim_to_sim.png")
    sections.append("## Figures\n\n" + "\n\n".join(
        f"![{name}]({name}.png)" for name in ("figure2_success_vs_trials", "figure3_trajectory_error",
                                               "figure4_fusion_weights", "figure5_attention",
                                               "figure6_sim_to_sim")) + "\n\n"
        "Figure 6 of the paper is a real-robot comparison: there is no robot here, so it is not measured. "
        "In its place, the sim-to-sim transfer this project can measure: each method's success at the "
        "`none`, `moderate` and `strong` disturbance levels that ran, per task (95% Wilson intervals).\n")
    cost = cost_rows(trials, results.get("checkpoints", {}))
    if cost:
        sections.append("## Cost\n\n" + _write_table(out, "cost", ["method", "task", "training min",
                                                                      "collecting demonstrations min",
                                                                      "evaluation min (all levels)"], cost) +
                        "\nTraining: the training loop of the evaluated checkpoint, every invocation of a resumed "
                        "run, the evaluation after it excluded (read from the training curve for checkpoints "
                        "saved before they carried it). Collecting: the demonstrations collected in that run "
                        "(about 0 where an earlier run's file was reused). Evaluation: the trials' wall times, "
                        "which ran two cells at a time where `--workers 2`. All the trials in the folder: "
                        f"{sum(float(t.get('wall_s') or 0.0) for t in trials) / 3600:.2f} h of trial time "
                        f"({len(trials)} trials).\n")
    sweeps = sorted((out / "sweep").glob("*.png"))
    if sweeps:  # python -m bvcf.sweep --out <folder>/sweep
        sections.append("## Success against each disturbance knob\n\n" + "\n\n".join(
            f"![{path.stem}](sweep/{path.name})" for path in sweeps) + "\n\n"
            "Each knob alone, every other one off, from 0 to twice its `strong` value (`python -m bvcf.sweep`); "
            "the table, its command and the 95% Wilson intervals: [sweep/README.md](sweep/README.md).\n")
    curves = out / "curves" / "README.md"
    if curves.is_file():  # python -m bvcf.curves --out <folder>/curves
        table = [line for line in curves.read_text().splitlines() if line.startswith("|")]
        sections.append("## Learning curves\n\n![learning curves](curves/curves.png)\n\n" + "\n".join(table) +
                        "\n\nValidation success against training steps (PPO: frames) of the runs behind the "
                        "cells, each point on a quarter of the validation episodes during training and the last "
                        "on all of them (`python -m bvcf.curves`; flat: the last two points within its "
                        "`--flat-within`). "
                        "The command and the points: [curves/README.md](curves/README.md).\n")
    if results.get("missing"):
        sections.append("## Not evaluated\n\n" + "\n".join(f"- {m['message']}" for m in results["missing"]) + "\n")
    sections.append("## Versions and checkpoints\n\n" + "\n".join(
        [f"- {k} {v}" for k, v in results["versions"].items()] +
        [f"- {k}: `{v['path']}` sha256 {v['sha256'][:16]}" for k, v in results["checkpoints"].items()]) + "\n")
    path = out / "report.md"
    atomic_write_text(path, "\n".join(sections))
    return path


@dataclass
class ReportConfig:
    folder: tyro.conf.Positional[Path]
    """an evaluation folder: its trials/*.jsonl (and results.json, for the command, versions and checkpoints)"""


def regenerate(folder: Path) -> Path:
    """Every table and figure of ``folder`` again, from its trial files alone (``results.json`` adds the
    command, versions and checkpoints where it exists); returns the report's path."""
    folder = Path(folder)
    trials = read_trials(folder)
    if not trials:
        raise FileNotFoundError(f"{folder}: no trial files (trials/*.jsonl); run python -m bvcf.evaluate "
                                f"--out {folder} first")
    saved = json.loads((folder / "results.json").read_text()) if (folder / "results.json").is_file() else {}
    config = dict(saved.get("config", {}))
    config.setdefault("trials", max(t["trial"] for t in trials) + 1)
    config.setdefault("seed_start", min(t["seed"] - t["trial"] for t in trials))
    results = dict(command=saved.get("command", f"python -m bvcf.report {folder}"),
                   commands=saved.get("commands", []), config=config,
                   versions=saved.get("versions", {}), checkpoints=saved.get("checkpoints", {}),
                   missing=saved.get("missing", []), trials=trials)
    return write_report(folder, results)


def main(config: ReportConfig) -> None:
    print(f"report: {regenerate(config.folder)}")


if __name__ == "__main__":
    run_command(main, ReportConfig)
