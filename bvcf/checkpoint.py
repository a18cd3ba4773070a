"""Checkpoints: atomic save, safe load, identity, discovery under a runs folder, resume check, load_policy.

A checkpoint is a ``torch.save`` of a dict holding only tensors, numbers,
strings, lists and dicts (``identity``, ``model``, ``optimizer``, ``step``,
the random states, ``train_config``), so it loads with
``torch.load(weights_only=True)``: a checkpoint is a file people exchange,
and a pickle that names any other object is refused before anything in it
runs. The ``identity`` (method, task, camera size, the policy's config, and
whether it learned inside the task scaffold) says what was trained;
evaluation finds checkpoints by it and resuming checks it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import torch

from bvcf.cli import NotFoundError
from bvcf.files import remove_stale_temporaries, temporary_path
from bvcf.registry import METHODS, build_policy, method_config, method_label, parse_label

CHECKPOINT_NAME = "checkpoint.pt"
RESULT_NAME = "result.json"  # a run's outcome; ``finished`` marks a run that needs no more training


class CheckpointError(ValueError):
    """A checkpoint that is missing, unsafe, truncated or not ours; the message names the file."""


class MissingCheckpointError(NotFoundError):
    """No trained checkpoint of a method on a task where one was looked for; the message says how to train it."""


def identity_label(identity: dict) -> str:
    """The evaluation label of a checkpoint's identity (``bvcf-no_uaaf``, ``bvcf-no_scaffold``)."""
    return method_label(identity["method"], identity.get("policy", {}), identity.get("scaffold", True))


def retrain_command(identity: dict) -> str:
    return f"python -m bvcf.train --method {identity.get('method')} --task {identity.get('task')}"


def check_current(path: Path, identity: dict) -> None:
    """A CheckpointError, saying how to retrain, for a checkpoint of a method that learns from demonstrations
    written before the task scaffold (its identity has no ``scaffold``): its task knowledge lived in the policy
    then, and it would act differently now."""
    method = identity.get("method")
    if method in METHODS and METHODS[method][1].learns == "offline" and "scaffold" not in identity:
        raise CheckpointError(f"{path}: trained before the task scaffold (bvcf.scaffold), when task knowledge "
                              f"lived in the policy; retrain it: {retrain_command(identity)}")


def plain_config(config) -> dict:
    """The config's fields as plain data (paths as strings), as a checkpoint stores them."""
    return {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(config).items()}


def atomic_save(obj: dict, path: Path) -> None:
    path = Path(path)
    tmp = temporary_path(path)
    torch.save(obj, tmp)
    os.replace(tmp, path)


def clean_run_folder(run_dir: Path) -> list[Path]:
    """Remove the temporary checkpoint files that a killed run left behind."""
    return remove_stale_temporaries(run_dir, "checkpoint*.tmp")


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


def load_checkpoint(path: Path, map_location: str = "cpu", mmap: bool = False) -> dict:
    """The checkpoint's dict, loaded with ``weights_only=True``; :class:`CheckpointError` otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as error:  # noqa: BLE001  unsafe pickles, truncated zips, text files alike
        if "Weights only load failed" in str(error):
            raise CheckpointError(f"{path}: refused, it holds objects other than tensors and plain data "
                                  f"(a checkpoint from elsewhere can run code when unpickled)") from None
        raise CheckpointError(f"{path}: not a readable checkpoint ({_first_line(error)})") from None
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("identity"), dict) \
            or "method" not in checkpoint["identity"] or "task" not in checkpoint["identity"]:
        raise CheckpointError(f"{path}: not a bvcf.train checkpoint (no identity)")
    return checkpoint


def checkpoint_identity(path: Path) -> dict:
    """The identity alone (memory-mapped: the weights and optimizer state are not read)."""
    return load_checkpoint(path, mmap=True)["identity"]


def training_state(run_dir: Path) -> str:
    """``done`` (a finished run: its ``result.json`` says so), ``partial`` (a checkpoint to go on from: the
    training was stopped or still runs) or ``new``."""
    result = Path(run_dir) / RESULT_NAME
    if result.is_file():
        try:
            if json.loads(result.read_text()).get("finished"):
                return "done"
        except (json.JSONDecodeError, AttributeError):
            pass
    return "partial" if (Path(run_dir) / CHECKPOINT_NAME).is_file() else "new"


def discover_checkpoints(root: Path, explicit: tuple[str, ...] = ()) -> tuple[dict[tuple[str, str], Path],
                                                                              dict[Path, str]]:
    """((method label, task) -> checkpoint, ignored file -> why).

    The newest checkpoint of a finished run under ``root`` for each label and task, then the explicit
    ``label=path`` ones, which must load and be of the label they are given for. A checkpoint whose run has
    not finished (stopped, or still training) is ignored, saying so: evaluated, it would stand in its cell
    for the trained method."""

    pairs = []
    for item in explicit:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise ValueError(f"--checkpoint takes label=path, got {item!r}")
        parse_label(label)
        pairs.append((label, Path(path)))
    found: dict[tuple[str, str], Path] = {}
    ignored: dict[Path, str] = {}
    root = Path(root)
    paths = sorted(root.rglob(CHECKPOINT_NAME), key=lambda p: p.stat().st_mtime) if root.is_dir() else []
    for path in paths:
        try:
            identity = checkpoint_identity(path)
            check_current(path, identity)
            key = (identity_label(identity), identity["task"])
        except (CheckpointError, ValueError, TypeError) as error:
            ignored[path] = str(error)
            continue
        if training_state(path.parent) != "done":
            ignored[path] = (f"{path}: its training has not finished (no result.json in its run folder says so); "
                             f"finish it (python -m bvcf.train with the same options, --run-dir {path.parent} "
                             f"--resume, or python -m bvcf.reproduce), or name it with --checkpoint to evaluate "
                             f"it as it is")
            continue
        found[key] = path
    for label, path in pairs:
        identity = checkpoint_identity(path)
        check_current(path, identity)
        actual = identity_label(identity)
        if actual != label:
            raise CheckpointError(f"{path}: a checkpoint of {actual}, given as {label}")
        found[(label, identity["task"])] = path
    return found, ignored


def describe_difference(saved: dict, current: dict) -> str:
    keys = sorted(set(saved) | set(current))
    return ", ".join(f"{k}: checkpoint {saved.get(k)!r} vs now {current.get(k)!r}"
                     for k in keys if saved.get(k) != current.get(k))


def completed_identity(identity: dict) -> dict:
    """A checkpoint's identity with its policy config completed by :func:`saved_policy_fields`, so that a config
    field added since it was written counts at the value it was trained with: it compares equal to today's
    identity of the same run where that value is still the default."""
    if not identity.get("policy"):
        return identity
    return dict(identity, policy=saved_policy_fields(identity))


def checkpoint_of(path: Path, identity: dict, refusal: Callable[[str], str]) -> dict:
    """The checkpoint at ``path`` if its (completed) identity is ``identity``; otherwise a CheckpointError whose
    message is ``refusal`` of what differs."""
    checkpoint = load_checkpoint(path)
    saved = completed_identity(checkpoint["identity"])
    if saved != identity:
        raise CheckpointError(refusal(describe_difference(saved, identity)))
    return checkpoint


def resume_checkpoint(path: Path, identity: dict) -> dict:
    """The checkpoint to go on from; one of another method or config is refused, saying what differs."""
    return checkpoint_of(path, identity, lambda difference: f"{path} is from a different run ({difference}); "
                                                            f"use another --run-dir or drop --resume")


def saved_policy_fields(identity: dict) -> dict:
    """The policy config a checkpoint was trained with: its saved fields, and for a field added to the config
    since it was written, the value it then had (the config class's ``added_fields``), never today's default."""
    saved = identity.get("policy", {})
    config_class = METHODS[identity["method"]][0] if identity.get("method") in METHODS else None
    added = getattr(config_class, "added_fields", {}) if saved else {}
    return {**added, **saved}


def load_policy(path: Path, device: str = "cpu") -> tuple[Any, dict]:
    """(policy in eval mode, the checkpoint's identity: method, task, camera_size, policy config)."""

    from bvcf.scaffold import task_scaffold, with_scaffold

    checkpoint = load_checkpoint(path, map_location=device)
    identity = checkpoint["identity"]
    check_current(path, identity)
    try:
        policy = build_policy(identity["method"], method_config(identity["method"], **saved_policy_fields(identity)))
        policy.load_state_dict(checkpoint["model"])
    except (KeyError, TypeError, RuntimeError, ValueError) as error:
        raise CheckpointError(f"{path}: does not fit {identity['method']} ({_first_line(error)})") from None
    scaffold = task_scaffold(identity["task"]) if identity.get("scaffold") else None
    return with_scaffold(policy.to(device), scaffold).eval(), identity


class TrainingClock:
    """Seconds a run has trained, over every invocation of it: those of the invocations before a --resume (the
    ``train_wall_s`` the resumed checkpoint carries) plus this one's since the clock was made."""

    def __init__(self, resumed: dict | None = None):
        self.earlier = float((resumed or {}).get("train_wall_s", 0.0))
        self.started = time.monotonic()

    def seconds(self) -> float:
        return self.earlier + time.monotonic() - self.started


def _curve_span_s(tb_dir: Path) -> float | None:
    """Seconds from the first to the last training-curve point, summed over the event files (one per invocation
    of a resumed run); None without events. For checkpoints saved before they carried their training time."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    total, found = 0.0, False
    for events in sorted(Path(tb_dir).glob("events.out.tfevents.*")):
        times = [e.wall_time for e in EventFileLoader(str(events)).Load()
                 if e.HasField("summary") and any(v.tag.startswith("train/") for v in e.summary.value)]
        if times:
            total, found = total + max(times) - min(times), True
    return total if found else None


TRAINING_COST_KEYS = ("train_wall_s", "collect_wall_s", "steps", "train_wall_source", "dagger_rounds")


def training_cost(path: Path) -> dict:
    """What training the checkpoint at ``path`` took: ``train_wall_s`` (the training loop, every invocation of
    a resumed run; the evaluation after it excluded), ``collect_wall_s`` (collecting demonstrations in that run:
    about 0 where the file already held them; None where not recorded), ``steps``, ``train_wall_source`` and
    ``dagger_rounds`` (the DAgger rounds it was trained with; None where not recorded)."""
    path = Path(path)
    checkpoint = load_checkpoint(path, mmap=True)
    wall, source = checkpoint.get("train_wall_s"), "checkpoint"
    if not isinstance(wall, (int, float)):
        wall, source = _curve_span_s(path.parent / "tb"), "training curve (first to last point)"
    collect = None
    try:
        result = json.loads((path.parent / RESULT_NAME).read_text())
        value = result.get("collect_wall_s") if isinstance(result, dict) else None
        collect = round(float(value), 1) if isinstance(value, (int, float)) else None
    except (OSError, ValueError):
        pass
    step = checkpoint.get("step")
    rounds = (checkpoint.get("train_config") or {}).get("dagger_rounds")
    return dict(train_wall_s=None if wall is None else round(float(wall), 1), collect_wall_s=collect,
                steps=int(step) if isinstance(step, (int, float)) else None,
                train_wall_source=source if wall is not None else "not recorded",
                dagger_rounds=int(rounds) if isinstance(rounds, int) else None)
