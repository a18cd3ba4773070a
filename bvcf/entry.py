"""How the peg meets the hole, read from insertion recordings: ``python -m bvcf.entry FOLDER...``.

Each FOLDER holds episode recordings of ``UR5ePegInsertion-v1`` (a run's ``recordings/``, an evaluation's
``recordings/``). For each episode it finds the entry: the first step at which the peg's tip (the centre of its
lower face) is less than :data:`ENTRY_HEIGHT_MM` above the hole's rim, before the two can touch. There, in the
hole's frame, it measures the tip's offset across (mm), the peg's turn about the vertical against the hole's
(degrees, modulo the square's quarter turn), how far the policy's yaw head's estimate of the turn still to make
misses the true one (where the recording holds it, ``yaw_turn``), the peg's tilt, and whether the peg's lower
face lies inside the hole's opening (``fits``: every corner within the hole's half width; the clearance is 1 mm
a side, so a turn of a degree and a half alone uses most of it). After the entry it measures how far the peg moved in the hand
(mm, against where the hand held it at the entry: a peg pushed onto the rim slips up and tilts in the fingers)
and the largest wrist force (N). It prints the medians for the episodes that inserted and those that did not,
and how often a peg that fitted at the entry went in.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import tyro
from scipy.spatial.transform import Rotation

from bvcf.data.recording import measure_recordings
from bvcf.tasks.peg_insertion import HOLE_DEPTH, HOLE_HALF_WIDTH, PEG_HALF_LENGTH, PEG_HALF_WIDTH

ENTRY_HEIGHT_MM = 5.0
"""mm of the peg's tip above the rim at which the entry is measured"""
MEASURES = ("offset_mm", "yaw_deg", "yaw_head_miss_deg", "tilt_deg", "slip_mm", "peak_wrench_n")
"""what :func:`episode_entry` measures of an episode that reached the rim"""


@dataclass
class EntryConfig:
    folders: tyro.conf.Positional[tuple[Path, ...]]
    """folders of insertion recordings (*.h5)"""
    out: Optional[Path] = None
    """also write the table to this markdown file"""


def _rotations(poses: np.ndarray) -> Rotation:
    """(T, 7) poses (position, wxyz) -> their rotations."""
    return Rotation.from_quat(poses[:, [4, 5, 6, 3]])


def episode_entry(recording) -> dict:
    """One insertion recording's entry: success, the entry step (None: the tip never came near the rim), and
    there :data:`MEASURES` and ``fits`` (None where there is no entry)."""
    bodies = {o.name: o for o in recording.objects}
    if "peg" not in bodies or "hole_fixture" not in bodies:
        raise ValueError(f"{recording.meta.get('task', '?')} seed {recording.meta.get('seed', '?')}: no peg and "
                         f"hole_fixture; the entry analysis reads UR5ePegInsertion-v1 recordings")
    peg, hole = bodies["peg"].poses, bodies["hole_fixture"].poses
    peg_rotation, hole_rotation = _rotations(peg), _rotations(hole)
    tip = peg[:, :3] - PEG_HALF_LENGTH * peg_rotation.as_matrix()[:, :, 2]
    above_rim = 1000 * (tip[:, 2] - (hole[:, 2] + HOLE_DEPTH))
    near = np.flatnonzero(above_rim < ENTRY_HEIGHT_MM)
    out = dict(success=bool(np.asarray(recording.success).any()), step=None, fits=None,
               **{name: None for name in MEASURES})
    if not len(near):
        return out
    t = int(near[0])
    in_hole = hole_rotation[t].inv()
    offset = in_hole.apply(tip[t] - hole[t, :3])
    relative = in_hole * peg_rotation[t]
    axis = relative.apply([0.0, 0.0, 1.0])
    yaw = _quarter(np.degrees(np.arctan2(*relative.apply([1.0, 0.0, 0.0])[[1, 0]])))  # the peg's turn on the hole's
    corners = np.array([[sx * PEG_HALF_WIDTH, sy * PEG_HALF_WIDTH, -PEG_HALF_LENGTH]
                        for sx in (-1, 1) for sy in (-1, 1)])
    footprint = in_hole.apply(peg_rotation[t].apply(corners) + peg[t, :3] - hole[t, :3])[:, :2]
    hand = _rotations(recording.tcp)
    held = hand.inv().apply(peg[:, :3] - recording.tcp[:, :3])  # the peg's centre in the hand's frame
    out.update(step=t, fits=bool(np.abs(footprint).max() <= HOLE_HALF_WIDTH),
               offset_mm=float(1000 * np.linalg.norm(offset[:2])), yaw_deg=float(abs(yaw)),
               tilt_deg=float(np.degrees(np.arccos(np.clip(axis[2], -1, 1)))),
               slip_mm=float(1000 * np.linalg.norm(held[t:] - held[t], axis=1).max()),
               peak_wrench_n=float(np.linalg.norm(recording.ft_wrench[t:, :3], axis=1).max()))
    head = recording.diagnostics.get("yaw_turn")
    if head is not None:  # the turn still to make, by the yaw head, against the true one (minus the peg's)
        out["yaw_head_miss_deg"] = float(abs(_quarter(np.degrees(float(np.asarray(head)[t].reshape(-1)[0])) + yaw)))
    return out


def _quarter(degrees: float) -> float:
    """An angle about the vertical modulo the square's quarter turn, in [-45, 45)."""
    return (degrees + 45) % 90 - 45


def _median(values: list) -> str:
    values = [v for v in values if v is not None]
    return f"{np.median(values):.2f}" if values else "-"


def table(entries: list[dict]) -> str:
    """The entries' medians by outcome, and the inserted share of those that fitted and did not, as markdown."""
    lines = ["| episodes | n | reached the rim | fitted at the entry | offset across (mm) | turn (deg) | "
             "the yaw head's miss (deg) | tilt (deg) | slip in the hand (mm) | peak wrist force (N) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, rows in (("inserted", [e for e in entries if e["success"]]),
                       ("not inserted", [e for e in entries if not e["success"]]), ("all", entries)):
        lines.append(f"| {name} | {len(rows)} | {sum(e['step'] is not None for e in rows)} | "
                     f"{sum(bool(e['fits']) for e in rows)} | "
                     + " | ".join(_median([e[m] for e in rows]) for m in MEASURES) + " |")
    reached = [e for e in entries if e["step"] is not None]
    fitted = [e for e in reached if e["fits"]]
    missed = [e for e in reached if not e["fits"]]
    lines += ["", f"Fitted at the entry: {sum(e['success'] for e in fitted)} of {len(fitted)} inserted; "
                  f"not fitted: {sum(e['success'] for e in missed)} of {len(missed)}."]
    return "\n".join(lines) + "\n"


def main(config: EntryConfig) -> list[dict]:
    command = " ".join(["python -m bvcf.entry", *sys.argv[1:]])
    return measure_recordings(config.folders, episode_entry, table, command, config.out)


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, EntryConfig)
