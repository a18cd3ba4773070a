"""Reproduce every measured table: ``python -m bvcf.reproduce`` (``make reproduce``).

Trains every learned method of Tables 1 and 2 on every task with its
documented default budget (``python -m bvcf.train``'s defaults, evaluation
left to the harness), then evaluates Table 1, Table 2 and the robustness
levels (``default``, ``strong``, and ``none`` where a task's own level is not
``none``) with :mod:`bvcf.evaluate` on the same held-out seeds, and writes
the report (:mod:`bvcf.report`) with every trial.

The plan (:func:`plan`) has three stages of cells: ``collect`` (each
demonstration folder the training cells read, once), ``train`` (one per
learned method and task) and ``evaluate`` (one per method, task and level).
Run one after another by default; with ``--ray`` every cell is a Ray task
(:func:`reproduce_on_ray`): on this machine (``--ray`` alone), or on a running
cluster whose nodes share this file system (``--ray ADDRESS``, ``--ray
auto``). A training waits on the collection of its folders, an evaluation on
its training; each cell asks Ray for the CPUs (or the GPU) it needs.

Resumable after a kill at any point: a training cell whose run folder
holds a finished run (``result.json`` says so) is skipped and an unfinished
one goes on from its last checkpoint (``--resume``, which refuses a
checkpoint of another configuration); the evaluation appends each trial as
it finishes and skips those on disk. One progress bar runs over the cells,
with the time left estimated from the cells done. ``--tasks``,
``--methods`` and ``--trials`` narrow it; ``--dry-run`` prints the plan: each
cell's state, resources, dependencies and command.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
from tqdm import tqdm

import bvcf.train as training
from bvcf.checkpoint import discover_checkpoints, training_state
from bvcf.cli import NotFoundError, run_command
from bvcf.data.demonstrations import CollectConfig, collect
from bvcf.evaluate import EvaluateConfig, checked_folder, evaluate, run_cell, run_folder, train_command
from bvcf.registry import EXPERT_LABEL, TABLE1_ROWS, TABLE2_METHODS, is_trainable, learns_online, parse_label
from bvcf.tasks import TASK_IDS, task_class
from bvcf.tasks.disturbances import DEFAULT_LEVEL

ALL_ROWS = tuple(dict.fromkeys((*TABLE1_ROWS, *TABLE2_METHODS)))
"""every row of Tables 1 and 2, each once"""

LOCAL_RAY = "local"
"""the ``--ray`` address that starts Ray on this machine (what ``--ray`` with no address means)"""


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
    """print the cells (state, resources, dependencies, command), run nothing"""
    ray: Optional[str] = None
    """run every cell as a Ray task: local (what --ray alone means) starts Ray on this machine; auto or an address
    (host:port, ray://host:port) joins a running cluster, whose nodes must see this working directory at the same
    path (a shared file system) and run this same installation"""
    train_cpus: int = 1
    """CPUs a training cell asks Ray for, and the torch threads it trains with there"""
    device: str = "cpu"
    """where the training cells train (bvcf.train --device): cpu, or cuda (each training cell then asks Ray for
    one GPU)"""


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


def plan_trainings(config: ReproduceConfig) -> list[tuple]:
    """The ``("train", label, task)`` cells: every learned method on every task."""
    learned = [label for label in config.methods if label != EXPERT_LABEL and is_trainable(parse_label(label)[0])]
    return [("train", label, task) for label in learned for task in config.tasks]


def cell_training(config: ReproduceConfig, cell: tuple, budget: dict):
    """The ``bvcf.train`` config of a ``("train", label, task)`` cell, on ``--device``."""
    _, label, task = cell
    return train_config(label, task, config.runs, **{"device": config.device, **budget})


def training_collections(train_cfg) -> list[CollectConfig]:
    """The collections whose folders a training reads (none for a method that learns in the simulator)."""
    if learns_online(train_cfg.method):
        return []
    return training.demo_collections(training.with_task_budget(train_cfg))


def demonstration_collections(config: ReproduceConfig, **budget) -> dict[str, CollectConfig]:
    """Demonstration folder -> the one collection that fills it for every training cell that reads it (the most
    episodes any of them takes), in the order the training cells first read them."""
    folders: dict[str, CollectConfig] = {}
    for cell in plan_trainings(config):
        for collection in training_collections(cell_training(config, cell, budget)):
            folder = str(collection.out)
            known = folders.get(folder)
            folders[folder] = collection if known is None or known.episodes < collection.episodes else known
    return folders


def plan(config: ReproduceConfig, **budget) -> list[tuple]:
    """The cells in order: ("collect", folder) for every demonstration folder the training cells read (each
    once), ("train", label, task) for every learned method, then ("evaluate", label, task, level).
    ``budget`` overrides training fields of every cell, as in :func:`reproduce`."""
    for task in config.tasks:
        if task not in TASK_IDS:
            raise ValueError(f"--tasks: unknown task {task!r}; our tasks: {', '.join(TASK_IDS)}")
    for label in config.methods:
        if label != EXPERT_LABEL:
            parse_label(label)
    if config.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {config.trials}")
    if config.train_cpus < 1:
        raise ValueError(f"--train-cpus must be >= 1, got {config.train_cpus}")
    if config.device != "cpu" and not config.device.startswith("cuda"):
        raise ValueError(f"--device must be cpu or cuda (cuda:N), got {config.device!r}")
    cells = [("collect", folder) for folder in demonstration_collections(config, **budget)]
    cells += plan_trainings(config)
    cells += [("evaluate", label, task, level) for task in config.tasks for level in levels_of(task)
              for label in config.methods]
    return cells


def cell_name(cell: tuple) -> str:
    """How messages name a cell: ``collect demos/<folder>``, ``train <label> <task>``, ``evaluate <label> <task>
    <level>``."""
    return " ".join(cell)


def dependencies(cell: tuple, config: ReproduceConfig, budget: dict) -> list[tuple]:
    """The cells that must finish before ``cell`` starts: a training's collections, an evaluation's training."""
    if cell[0] == "train":
        return [("collect", str(c.out)) for c in training_collections(cell_training(config, cell, budget))]
    if cell[0] == "evaluate" and ("train", *cell[1:3]) in plan_trainings(config):
        return [("train", *cell[1:3])]
    return []


def resources(cell: tuple, config: ReproduceConfig, budget: dict) -> dict[str, int]:
    """What a cell asks Ray for: ``num_cpus`` (``--train-cpus`` for a training, else 1) and ``num_gpus`` (1 for a
    training on cuda, else 0)."""
    if cell[0] == "train":
        on_gpu = cell_training(config, cell, budget).device.startswith("cuda")
        return dict(num_cpus=config.train_cpus, num_gpus=int(on_gpu))
    return dict(num_cpus=1, num_gpus=0)


def cell_states(cells: list[tuple], config: ReproduceConfig, budget: dict) -> dict[tuple, str]:
    """A training cell's :func:`bvcf.checkpoint.training_state` (``done`` ones are skipped) and a collection's
    ``needed`` (a training that reads it is not done) or ``not needed``; evaluations have none (a rerun skips
    the trials on disk)."""
    states = {cell: training_state(cell_training(config, cell, budget).run_dir)
              for cell in cells if cell[0] == "train"}
    needed = {collection for cell, state in states.items() if state != "done"
              for collection in dependencies(cell, config, budget)}
    states.update({cell: "needed" if cell in needed else "not needed" for cell in cells if cell[0] == "collect"})
    return states


def collect_command(collection: CollectConfig) -> str:
    """The ``bvcf.collect`` command of a collection: its task, episodes and folder, and every option it sets away
    from the default."""
    defaults = CollectConfig()
    flags = []
    for field in dataclasses.fields(CollectConfig):
        value = getattr(collection, field.name)
        if value == getattr(defaults, field.name) and field.name not in ("task", "episodes", "out"):
            continue
        flag = f"--{field.name.replace('_', '-')}"
        if isinstance(value, bool):
            flags.append(flag if value else f"--no-{flag[2:]}")
        elif isinstance(value, tuple):
            flags.append(f"{flag} {' '.join(map(str, value))}")
        else:
            flags.append(f"{flag} {value}")
    return " ".join(["python -m bvcf.collect", *flags])


def evaluation_config(config: ReproduceConfig, methods: tuple[str, ...], tasks: tuple[str, ...],
                      levels: tuple[str, ...]) -> EvaluateConfig:
    """The :mod:`bvcf.evaluate` config of the (method, task, level) cells given, into ``--out``."""
    return EvaluateConfig(methods=tuple(methods), tasks=tuple(tasks), levels=tuple(levels), trials=config.trials,
                          runs=Path(config.runs), out=Path(config.out))


def whole_evaluation(config: ReproduceConfig) -> EvaluateConfig:
    """The evaluation of every cell of the plan: what writes ``results.json`` and the report at the end."""
    levels = tuple(dict.fromkeys(level for task in config.tasks for level in levels_of(task)))
    return evaluation_config(config, config.methods, config.tasks, levels)


def _command(cell: tuple, config: ReproduceConfig, collections: dict[str, CollectConfig]) -> str:
    if cell[0] == "collect":
        return collect_command(collections[cell[1]])
    if cell[0] == "train":
        device = f" --device {config.device}" if config.device != "cpu" else ""
        return f"{train_command(*cell[1:], config.runs)} --eval-episodes 0{device}"
    _, label, task, level = cell
    return (f"python -m bvcf.evaluate --methods {label} --tasks {task} --levels {level} --trials {config.trials} "
            f"--runs {config.runs} --out {config.out}")


def print_plan(cells: list[tuple], config: ReproduceConfig, budget: dict) -> None:
    """One line per cell: its name, state, the resources it asks Ray for, the cells it waits on, its command."""
    collections = demonstration_collections(config, **budget)
    states = cell_states(cells, config, budget)
    where = f"as Ray tasks ({config.ray})" if config.ray else "one after another"
    print(f"{len(cells)} cells, run {where}:")
    for cell in cells:
        state = f" [{states[cell]}]" if cell in states else ""
        asks = resources(cell, config, budget)
        gpu = f", {asks['num_gpus']} GPU" if asks["num_gpus"] else ""
        after = dependencies(cell, config, budget)
        waits = f"; after {', '.join(map(cell_name, after))}" if after else ""
        print(f"{cell_name(cell)}{state} ({asks['num_cpus']} CPU{gpu}{waits}): {_command(cell, config, collections)}")


def train_unless_done(train_cfg) -> str:
    """Train one cell: skipped where its run is finished, resumed where it stopped; returns its state before."""
    state = training_state(train_cfg.run_dir)
    if state != "done":
        training.train(dataclasses.replace(train_cfg, resume=state == "partial"))
    return state


def reproduce(config: ReproduceConfig, **budget) -> Optional[dict]:
    """Run (or finish) every cell, then write the report over all of them; returns the evaluation's results
    (None for a dry run). ``budget`` overrides training fields of every cell (quick checks and tests). With
    ``--ray`` the cells run as Ray tasks (:func:`reproduce_on_ray`)."""

    cells = plan(config, **budget)
    if config.dry_run:
        print_plan(cells, config, budget)
        return None
    if config.ray is not None:
        return reproduce_on_ray(config, cells, budget)
    collections = demonstration_collections(config, **budget)
    states = cell_states(cells, config, budget)
    started = time.monotonic()
    with tqdm(total=len(cells), desc="reproduce", unit="cell") as progress:
        for done, cell in enumerate(cells):
            progress.set_postfix_str(cell_name(cell))
            if cell[0] == "collect":
                if states[cell] == "needed":
                    collect(collections[cell[1]])
            elif cell[0] == "train":
                train_unless_done(cell_training(config, cell, budget))
            else:
                _, label, task, level = cell
                evaluate(evaluation_config(config, (label,), (task,), (level,)))
            progress.update(1)
            elapsed = time.monotonic() - started
            progress.set_description(f"reproduce (about {elapsed / (done + 1) * (len(cells) - done - 1) / 60:.0f} "
                                     f"min left)")
    return evaluate(whole_evaluation(config))


# the cells as Ray tasks ---------------------------------------------------------------------------------------

class CellsFailed(Exception):
    """Cells of a reproduction on Ray that failed (the others ran): ``failures`` maps each failed cell to its
    message, which names the cell, and the failed cell it waited on where that is why."""

    def __init__(self, failures: dict[tuple, str]):
        self.failures = failures
        super().__init__("\n".join([f"{len(failures)} cells failed:", *failures.values(),
                                    "the finished cells are on disk; the same command goes on from them (results.json "
                                    "and the report are written once every cell has finished)"]))


def import_ray():
    """The ``ray`` module; a NotFoundError saying how to install it where it is missing (an optional extra)."""
    try:
        import ray
    except ImportError as error:
        raise NotFoundError(f"--ray needs Ray, which is not installed ({error}); install it with "
                            f"pip install 'bvcf[ray]' (make setup installs it)") from None
    return ray


def check_reachable(address: str) -> None:
    """A ConnectionError naming ``address`` where nothing answers at its host and port (Ray itself would retry
    for minutes); ``auto`` and ``local`` are Ray's to resolve."""
    if address in ("auto", LOCAL_RAY):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--ray {address}: not an address; give host:port (a cluster's head, as ray start "
                         f"--head prints it), ray://host:port, auto (the cluster this machine belongs to) or "
                         f"nothing (Ray on this machine)")
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as error:
        raise ConnectionError(f"--ray {address}: no Ray cluster answers there ({error}); start one with ray start "
                              f"--head, or pass --ray alone to run Ray on this machine") from None


def connect(ray, address: str) -> bool:
    """Connect this driver to Ray at ``address`` (:data:`LOCAL_RAY`: a new Ray on this machine); returns whether
    it connected here (False where the process was connected already, which it then stays)."""
    if ray.is_initialized():
        return False
    check_reachable(address)
    started = dict(include_dashboard=False) if address == LOCAL_RAY else {}  # options of a new Ray only
    try:
        ray.init(address=address, log_to_driver=False, **started)
    except ConnectionError as error:
        raise ConnectionError(f"--ray {address}: could not join a Ray cluster ({error}); start one with ray start "
                              f"--head, or pass --ray alone to run Ray on this machine") from None
    return True


def check_cluster_fits(ray, asks: list[dict], address: str) -> None:
    """Refuse (on this machine) or warn of (on a cluster, whose autoscaler may add nodes) a cell that asks for more
    CPUs or GPUs than any node of the cluster has: Ray would wait for it for ever."""
    nodes = [node["Resources"] for node in ray.nodes() if node.get("Alive")]
    for kind, resource, flag in (("num_cpus", "CPU", "--train-cpus"), ("num_gpus", "GPU", "--device")):
        most = max((ask[kind] for ask in asks), default=0)
        largest = max((node.get(resource, 0) for node in nodes), default=0)
        if most > largest:
            message = (f"{flag}: a cell asks for {most} {resource}, and no node of the Ray cluster has more than "
                       f"{largest:g}")
            if address == LOCAL_RAY:
                raise ValueError(message)
            print(f"warning: {message}; such cells wait until a node that has them joins", file=sys.stderr)


def enter_working_directory(workdir: str) -> None:
    """Work in the driver's working directory, where the plan's relative paths (``demos/``, ``--runs``,
    ``--out``) point: a Ray worker starts in a directory of its own."""
    if not os.path.isdir(workdir):
        raise FileNotFoundError(f"{workdir}, the driver's working directory, is not on the Ray node "
                                f"{socket.gethostname()}: --ray ADDRESS needs a file system every node shares")
    os.chdir(workdir)


def collection_task(workdir: str, collection: CollectConfig) -> str:
    """Ray task: fill one demonstration folder; returns its trajectory file."""
    enter_working_directory(workdir)
    torch.set_num_threads(1)
    return str(collect(collection).trajectory_path)


def training_task(workdir: str, train_cfg, threads: int, *collected: str) -> str:
    """Ray task: one training cell (skipped where done, resumed where stopped), once ``collected`` (the trajectory
    files of its collections, which Ray passes in when those tasks finish) are in place; returns its state
    before."""
    enter_working_directory(workdir)
    torch.set_num_threads(threads)
    return train_unless_done(train_cfg)


def evaluation_task(workdir: str, evaluation: EvaluateConfig, cell: tuple, *trained: str) -> dict:
    """Ray task: the trials of one evaluation cell not yet on disk (:func:`bvcf.evaluate.run_cell`), once its
    training (``trained``, passed in by Ray when it finishes) is done; returns what happened to the cell."""
    enter_working_directory(workdir)
    torch.set_num_threads(1)
    checkpoints, _ = discover_checkpoints(evaluation.runs, evaluation.checkpoint)
    return run_cell(evaluation, *cell[1:], checkpoints)


def reproduce_on_ray(config: ReproduceConfig, cells: list[tuple], budget: dict) -> dict:
    """Run the plan's cells as Ray tasks, each asking for its :func:`resources` and waiting on its
    :func:`dependencies`; the driver checks the evaluation folder's settings before the first cell and writes
    ``results.json`` and the report once every cell has finished. A failed cell fails the cells waiting on it and
    the others go on; then :class:`CellsFailed` names every failed cell."""
    ray = import_ray()
    connected_here = connect(ray, config.ray)
    refs: dict[tuple, object] = {}
    try:
        states = cell_states(cells, config, budget)
        to_run = [cell for cell in cells if states.get(cell) not in ("done", "not needed")]
        check_cluster_fits(ray, [resources(cell, config, budget) for cell in to_run], config.ray)
        Path(config.runs).mkdir(parents=True, exist_ok=True)  # the evaluation searches it for checkpoints
        checked_folder(whole_evaluation(config))  # once, by the driver, before any cell writes a trial
        workdir = str(Path.cwd().resolve())
        collections = demonstration_collections(config, **budget)
        remote = {kind: ray.remote(task) for kind, task in
                  (("collect", collection_task), ("train", training_task), ("evaluate", evaluation_task))}
        for cell in to_run:
            waits = [refs[dep] for dep in dependencies(cell, config, budget) if dep in refs]
            submit = remote[cell[0]].options(name=cell_name(cell), **resources(cell, config, budget)).remote
            if cell[0] == "collect":
                refs[cell] = submit(workdir, collections[cell[1]])
            elif cell[0] == "train":
                refs[cell] = submit(workdir, cell_training(config, cell, budget), config.train_cpus, *waits)
            else:
                _, label, task, level = cell
                refs[cell] = submit(workdir, evaluation_config(config, (label,), (task,), (level,)), cell, *waits)
        failures = wait_for_cells(ray, refs, len(cells), config, budget)
    except BaseException:  # an interrupted driver stops its cells (each resumes on the next run)
        for ref in refs.values():
            ray.cancel(ref, force=True)
        raise
    finally:
        if connected_here:
            ray.shutdown()
    if failures:
        raise CellsFailed(failures)
    return evaluate(whole_evaluation(config))


def wait_for_cells(ray, refs: dict[tuple, object], total: int, config: ReproduceConfig, budget: dict) \
        -> dict[tuple, str]:
    """Follow the cells' tasks as they finish, with a progress bar over all ``total`` cells (those that need no
    task count as done at once); returns each failed cell's message."""
    cell_of = {ref: cell for cell, ref in refs.items()}
    failures: dict[tuple, str] = {}

    def failed(cell) -> bool:
        if cell in failures:
            return True
        if cell not in refs or not ray.wait([refs[cell]], timeout=0)[0]:
            return False
        try:
            ray.get(refs[cell])
        except ray.exceptions.RayError:
            return True
        return False

    with tqdm(total=total, initial=total - len(refs), desc="reproduce on Ray", unit="cell") as progress:
        pending = list(refs.values())
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                cell = cell_of[ref]
                try:
                    ray.get(ref)
                except ray.exceptions.RayError as error:
                    upstream = [dep for dep in dependencies(cell, config, budget) if failed(dep)]
                    cause = getattr(error, "cause", None)
                    why = (f"not run, as {', '.join(map(cell_name, upstream))} failed" if upstream
                           else f"{type(cause).__name__}: {cause}" if isinstance(cause, BaseException)
                           else str(error).strip().splitlines()[0])
                    failures[cell] = f"{cell_name(cell)}: {why}"
                    progress.write(f"failed: {failures[cell]}", file=sys.stderr)
                progress.update(1)
                progress.set_postfix_str(cell_name(cell))
    return failures


def ray_address_given(args: list[str]) -> list[str]:
    """The command line with ``--ray`` alone (no address after it) read as ``--ray local``."""
    found = []
    for k, arg in enumerate(args):
        found.append(arg)
        if arg == "--ray" and (k + 1 == len(args) or args[k + 1].startswith("--")):
            found.append(LOCAL_RAY)
    return found


def main(config: ReproduceConfig) -> None:
    try:
        reproduce(config)
    except CellsFailed as failed:
        print(failed, file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    run_command(main, ReproduceConfig, args=ray_address_given(sys.argv[1:]))
