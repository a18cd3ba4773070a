"""Success against each disturbance knob alone: ``python -m bvcf.sweep``.

A knob (:data:`KNOBS`) is the group of :class:`~bvcf.tasks.disturbances.DisturbanceConfig` fields that make one
kind of disturbance: sensor noise, light, occlusion, pushes, control delay, camera calibration error. Each is
swept alone, every other knob off (as at ``none``), from 0 to beyond ``strong``: at a scale s its fields are
s times their ``strong`` values (clipped to a field's valid range; the delay rounded to whole steps), so s = 1
is ``strong``'s setting of that knob. A rate or a period (how often pushes come, how fast the light drifts) is
``strong``'s whenever the knob is on: the scale sets how hard, not how often.

Every (method, knob, scale) cell is ``--trials`` episodes on seeds from ``--seed-start`` (test seeds by
default: the sweep is a published figure), written one line per trial to ``<out>/trials/`` as it ends, so an
interrupted sweep goes on where it stopped. At the end ``<out>/<task>.csv`` has one row per cell (successes,
trials, rate, Wilson 95% interval, the fields' values), ``<out>/<task>.png`` a panel per knob, and
``<out>/README.md`` the table.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from bvcf.batched_rollout import EnvSpec, run_episodes
from bvcf.checkpoint import MissingCheckpointError, discover_checkpoints
from bvcf.cli import run_command
from bvcf.evaluate import camera_size_of, make_policy
from bvcf.files import append_jsonl, atomic_write_json, read_jsonl
from bvcf.registry import EXPERT_LABEL, parse_label
from bvcf.rollout import PrivilegedExpertPolicy
from bvcf.seeds import TEST_SEEDS
from bvcf.stats import wilson_interval
from bvcf.tasks import TASK_IDS
from bvcf.tasks.disturbances import PRESETS, DisturbanceConfig
from bvcf.tasks.disturbances.config import FIELD_RANGES

KNOBS: dict[str, tuple[str, ...]] = {
    "sensor_noise": ("rgb_noise_std", "depth_noise_coeff", "depth_dropout_prob", "ft_force_noise_std",
                     "ft_torque_noise_std"),
    "sensor_rgb": ("rgb_noise_std",),
    "sensor_depth": ("depth_noise_coeff", "depth_dropout_prob"),
    "sensor_ft": ("ft_force_noise_std", "ft_torque_noise_std"),
    "light": ("light_intensity_range", "light_color_jitter", "light_direction_jitter_deg"),
    "light_intensity": ("light_intensity_range",),
    "light_color": ("light_color_jitter",),
    "light_direction": ("light_direction_jitter_deg",),
    "occlusion": ("occlusion_prob", "occluder_size"),
    "push": ("push_force_n", "push_object_speed"),
    "delay": ("action_delay_steps",),
    "calibration": ("camera_position_jitter_mm", "camera_rotation_jitter_deg"),
    "calibration_position": ("camera_position_jitter_mm",),
    "calibration_rotation": ("camera_rotation_jitter_deg",),
}
"""knob -> the disturbance fields it scales together (``sensor_*``, ``light_*``, ``calibration_*``: one part of the
sensor noise, the light or the calibration error alone)"""
DEFAULT_KNOBS = ("sensor_noise", "light", "occlusion", "push", "delay", "calibration")
"""the knobs a sweep runs unless told: every kind of disturbance, the light as one"""
HELD_WHILE_ON = {"push": ("push_rate_hz",),
                 **{knob: ("light_change_period_s",) for knob in KNOBS if knob.startswith("light")}}
"""knob -> fields set to ``strong``'s value whenever the knob is on (a period or a rate, not a strength)"""


def check_scale(scale: float) -> None:
    if not 0 <= scale <= 10:
        raise ValueError(f"a sweep scale must be in [0, 10] (1 is strong), got {scale}")


def knob_disturbance(knob: str, scale: float) -> DisturbanceConfig:
    """The disturbance of ``knob`` alone at ``scale`` times its ``strong`` values, every other knob off."""
    if knob not in KNOBS:
        raise ValueError(f"unknown knob {knob!r}; valid: {', '.join(KNOBS)}")
    check_scale(scale)
    strong = PRESETS["strong"]
    values = {}
    for name in KNOBS[knob]:
        value = getattr(strong, name) * scale
        high = FIELD_RANGES.get(name, (0.0, float("inf")))[1]
        values[name] = int(round(value)) if name == "action_delay_steps" else min(value, high)
    if scale > 0:
        values.update({name: getattr(strong, name) for name in HELD_WHILE_ON.get(knob, ())})
    return dataclasses.replace(PRESETS["none"], **values)


@dataclass
class SweepConfig:
    task: str = "UR5eGrasp-v1"
    methods: tuple[str, ...] = (EXPERT_LABEL,)
    """method labels as bvcf.evaluate takes them (expert, ibvs, bvcf, a baseline, an ablation)"""
    knobs: tuple[str, ...] = DEFAULT_KNOBS
    """knobs of KNOBS to sweep; sensor_rgb, sensor_depth and sensor_ft split the sensor noise into its parts,
    light_intensity, light_color and light_direction the light, calibration_position and calibration_rotation the
    calibration error"""
    scales: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)
    """multiples of each knob's strong values (1 = strong)"""
    trials: int = 50
    seed_start: int = TEST_SEEDS.start
    runs: Path = Path("runs")
    """searched for checkpoint.pt files of trained methods"""
    checkpoint: tuple[str, ...] = ()
    """explicit checkpoints, label=path"""
    camera_size: int | None = None
    """wrist image size; default: each checkpoint's own"""
    out: Path = Path("results/sweep")
    workers: int = 1
    """processes running cells side by side"""


def check_config(config: SweepConfig) -> None:
    if config.task not in TASK_IDS:
        raise ValueError(f"unknown task {config.task!r}; valid: {', '.join(TASK_IDS)}")
    for knob in config.knobs:
        knob_disturbance(knob, 0.0)  # the error naming the valid knobs
    for scale in config.scales:
        check_scale(scale)
    for label in config.methods:
        if label != EXPERT_LABEL:
            parse_label(label)  # the error naming the valid labels
    if config.trials < 1 or config.workers < 1:
        raise ValueError(f"--trials and --workers must be >= 1, got {config.trials} and {config.workers}")


def cell_file(out: Path, label: str, task: str, knob: str, scale: float) -> Path:
    """Where a cell's trials are; scale 0 is one cell for every knob (each knob off is the same episode)."""
    return Path(out) / "trials" / f"{label}__{task}__{knob if scale > 0 else 'off'}__{scale:g}.jsonl"


def knob_values(knob: str, scale: float) -> dict:
    """The values of ``knob``'s fields at ``scale``."""
    disturbance = knob_disturbance(knob, scale)
    return {name: getattr(disturbance, name) for name in KNOBS[knob]}


def run_sweep_cell(config: SweepConfig, label: str, knob: str, scale: float, checkpoints: dict) -> dict:
    """The trials of one (method, knob, scale) cell not yet on disk."""
    path = cell_file(config.out, label, config.task, knob, scale)
    done = {t["seed"] for t in read_jsonl(path)}
    todo = [config.seed_start + k for k in range(config.trials) if config.seed_start + k not in done]
    if not todo:
        return dict(label=label, knob=knob, scale=scale, ran=0)
    try:
        policy, checkpoint = (None, None) if label == EXPERT_LABEL else \
            make_policy(label, config.task, checkpoints)
    except MissingCheckpointError as error:
        return dict(label=label, knob=knob, scale=scale, ran=0, missing=str(error))
    if policy is not None:
        policy.eval()
    disturbance = knob_disturbance(knob, scale)
    spec = EnvSpec(config.task, camera_size_of(config, checkpoint), disturbance)
    values = knob_values(knob, scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    for episode in run_episodes(spec, todo, policy, PrivilegedExpertPolicy if label == EXPERT_LABEL else None):
        append_jsonl(path, dict(method=label, task=config.task, knob=knob, scale=scale, values=values,
                                seed=episode.seed, success=episode.success, steps=episode.steps))
    return dict(label=label, knob=knob, scale=scale, ran=len(todo))


def _run_job(args):
    torch.set_num_threads(1)
    return run_sweep_cell(*args)


def summarise(config: SweepConfig) -> list[dict]:
    """One row per (method, knob, scale) cell of this sweep found on disk, its first ``--trials`` seeds."""
    rows = []
    seeds = range(config.seed_start, config.seed_start + config.trials)
    for label in config.methods:
        for knob in config.knobs:
            for scale in config.scales:
                trials = [t for t in read_jsonl(cell_file(config.out, label, config.task, knob, scale))
                          if t["seed"] in seeds]
                if not trials:
                    continue
                successes = sum(bool(t["success"]) for t in trials)
                low, high = wilson_interval(successes, len(trials))
                rows.append(dict(method=label, task=config.task, knob=knob, scale=scale, successes=successes,
                                 trials=len(trials), rate=successes / len(trials), ci_low=low, ci_high=high,
                                 values=json.dumps(knob_values(knob, scale), sort_keys=True)))
    return rows


def write_outputs(config: SweepConfig, rows: list[dict]) -> tuple[Path, Path]:
    """The csv, the figure and the README table of a sweep's rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(config.out)
    table = out / f"{config.task}.csv"
    with open(table, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["method"])
        writer.writeheader()
        writer.writerows(rows)
    knobs = list(dict.fromkeys(r["knob"] for r in rows)) or list(config.knobs)
    columns = min(3, len(knobs))
    grid_rows = -(-len(knobs) // columns)
    figure, axes = plt.subplots(grid_rows, columns, figsize=(4.2 * columns, 3.3 * grid_rows), squeeze=False)
    for ax, knob in zip(axes.flat, knobs):
        for label in config.methods:
            cell = sorted((r for r in rows if r["knob"] == knob and r["method"] == label), key=lambda r: r["scale"])
            if not cell:
                continue
            scales = [r["scale"] for r in cell]
            ax.plot(scales, [100 * r["rate"] for r in cell], marker="o", label=label)
            ax.fill_between(scales, [100 * r["ci_low"] for r in cell], [100 * r["ci_high"] for r in cell], alpha=0.15)
        ax.axvline(1.0, color="grey", lw=0.8, ls=":")
        ax.set_title(knob.replace("_", " "))
        ax.set_xlabel("scale (1 = strong)")
        ax.set_ylabel("success %")
        ax.set_ylim(-3, 103)
    for ax in list(axes.flat)[len(knobs):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    figure.suptitle(f"{config.task}: success against each disturbance knob alone "
                    f"({config.trials} seeds from {config.seed_start}, Wilson 95%)", fontsize=10)
    figure.tight_layout()
    image = out / f"{config.task}.png"
    figure.savefig(image, dpi=110)
    plt.close(figure)
    lines = [f"# {config.task}: success against each disturbance knob alone", "",
             f"Command: `python -m bvcf.sweep {' '.join(sys.argv[1:])}`; {config.trials} seeds from "
             f"{config.seed_start} per point; scale 1 is `strong`'s setting of the knob, every other knob off "
             f"(bvcf.sweep). Figure: [{image.name}]({image.name}), numbers: [{table.name}]({table.name}).", "",
             "| method | knob | scale | success | 95% CI | fields |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['knob']} | {r['scale']:g} | {r['successes']}/{r['trials']} | "
                     f"[{100 * r['ci_low']:.0f}, {100 * r['ci_high']:.0f}] | `{r['values']}` |")
    (out / "README.md").write_text("\n".join(lines) + "\n")
    return table, image


def sweep(config: SweepConfig) -> list[dict]:
    check_config(config)
    Path(config.out).mkdir(parents=True, exist_ok=True)
    checkpoints, ignored = discover_checkpoints(config.runs, config.checkpoint)
    for path, message in ignored.items():
        print(f"ignored: {message}", file=sys.stderr)
    cells = {cell_file(config.out, label, config.task, knob, scale): (label, knob, scale)
             for label in config.methods for knob in config.knobs for scale in config.scales}
    jobs = [(config, *cell, checkpoints) for cell in cells.values()]  # one job per file: scale 0 runs once
    outcomes = []
    with tqdm(total=len(jobs), desc=f"sweep {config.task}", unit="cell") as progress:
        if config.workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(config.workers) as pool:
                for outcome in pool.map(_run_job, jobs):
                    outcomes.append(outcome)
                    progress.update(1)
        else:
            for job in jobs:
                outcomes.append(run_sweep_cell(*job))
                progress.update(1)
    for message in dict.fromkeys(o["missing"] for o in outcomes if "missing" in o):
        print(f"skipped: {message}")
    rows = summarise(config)
    atomic_write_json(Path(config.out) / f"{config.task}.json", dict(command=" ".join(sys.argv), rows=rows), indent=1)
    table, image = write_outputs(config, rows)
    print(f"sweep: {table}, {image}")
    return rows


if __name__ == "__main__":
    run_command(sweep, SweepConfig)
