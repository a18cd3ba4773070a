"""Where a grasp policy closes the gripper, read from its recordings: ``python -m bvcf.closing FOLDER...``.

Each FOLDER holds episode recordings (a run's ``recordings/``, an evaluation's ``recordings/``) of a task with
one object on the table (``UR5eGrasp-v1``). For each episode it finds the first step whose gripper command
closes (< 0) and measures there the TCP's height above the object's centre (``dz``, mm; the expert's
demonstrations close at about 0) and its horizontal distance from it (mm), and, where the policy reports its
visual target estimate (``visual_target``), that estimate's height error three steps before. Per kind of object
(the object's name without its ``-k`` index) it prints episodes, successes and the means; and the policy's
mean normalised downward command before the close, binned by the TCP's height above the object: a policy that
descends slowly hovers above the object and closes there.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import tyro

from bvcf.data.recording import measure_recordings

HEIGHT_BINS_MM = ((0, 10), (10, 20), (20, 40), (40, 70), (70, 120))
"""mm above the object's centre, the bins of the descent's speed"""
ESTIMATE_LEAD = 3
"""steps before the close at which the visual estimate's error is read"""


@dataclass
class ClosingConfig:
    folders: tyro.conf.Positional[tuple[Path, ...]]
    """folders of recordings (*.h5)"""
    out: Optional[Path] = None
    """also write the tables to this markdown file"""


def episode_close(recording) -> dict:
    """One recording's close: object kind, success, the close step (None: never closed), dz and the horizontal
    distance there (mm), the estimate's height error (mm; None without a ``visual_target``), and per step before
    the close the TCP's height above the object (mm) with the downward command."""
    bodies = [o for o in recording.objects if o.name != "table"]
    if len(bodies) != 1:
        raise ValueError(f"{recording.meta.get('task', '?')} seed {recording.meta.get('seed', '?')}: "
                         f"{len(bodies)} bodies besides the table; the closing analysis needs one object")
    body = bodies[0]
    closes = np.flatnonzero(recording.action[:, 6] < 0)
    step = int(closes[0]) if len(closes) else None
    end = len(recording) if step is None else step
    above = 1000 * (recording.tcp[:end, 2] - body.poses[:end, 2])
    out = dict(kind=body.name.rsplit("-", 1)[0], success=bool(np.asarray(recording.success).any()), step=step,
               above=above, descent=recording.action[:end, 2], dz=None, dxy=None, estimate_dz=None)
    if step is not None:
        out["dz"] = float(1000 * (recording.tcp[step, 2] - body.poses[step, 2]))
        out["dxy"] = float(1000 * np.linalg.norm(recording.tcp[step, :2] - body.poses[step, :2]))
        target = recording.diagnostics.get("visual_target")
        if target is not None:
            lead = max(step - ESTIMATE_LEAD, 0)
            out["estimate_dz"] = float(1000 * (target[lead, 2] - body.poses[lead, 2]))
    return out


def _mean_sd(values: list[float]) -> str:
    values = [v for v in values if v is not None]
    return f"{np.mean(values):.1f} +- {np.std(values):.1f}" if values else "-"


def tables(closes: list[dict]) -> str:
    """The per-object table and the descent table, as markdown."""
    lines = ["| object | episodes | successes | closed | dz at the close (mm) | horizontal distance (mm) | "
             "estimate's height error (mm) |", "|---|---|---|---|---|---|---|"]
    kinds = sorted({c["kind"] for c in closes})
    for kind in kinds + ["all"]:
        rows = [c for c in closes if kind in ("all", c["kind"])]
        lines.append(f"| {kind} | {len(rows)} | {sum(c['success'] for c in rows)} | "
                     f"{sum(c['step'] is not None for c in rows)} | {_mean_sd([c['dz'] for c in rows])} | "
                     f"{_mean_sd([c['dxy'] for c in rows])} | {_mean_sd([c['estimate_dz'] for c in rows])} |")
    above = np.concatenate([c["above"] for c in closes]) if closes else np.zeros(0)
    descent = np.concatenate([c["descent"] for c in closes]) if closes else np.zeros(0)
    lines += ["", "| height above the object (mm) | steps | mean downward command |", "|---|---|---|"]
    for low, high in HEIGHT_BINS_MM:
        inside = (above >= low) & (above < high)
        mean = f"{descent[inside].mean():+.3f}" if inside.any() else "-"
        lines.append(f"| {low}-{high} | {int(inside.sum())} | {mean} |")
    return "\n".join(lines) + "\n"


def main(config: ClosingConfig) -> list[dict]:
    command = " ".join(["python -m bvcf.closing", *sys.argv[1:]])
    return measure_recordings(config.folders, episode_close, tables, command, config.out)


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, ClosingConfig)
