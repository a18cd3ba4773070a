"""Files people exchange are untrusted input, and no finished work is lost.

Each test first reproduces the attack or the fault (a malicious pickle, a
crafted client, an HDF5 file reaching outside itself, markup in metadata, a
death at the named point), then checks that it is refused or survived.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from bvcf.checkpoint import CheckpointError, discover_checkpoints, load_checkpoint, load_policy
from bvcf.data.recording import RecordingError, load_recording, recording_name
from bvcf.files import append_jsonl, atomic_write_text, read_jsonl, remove_stale_temporaries
from bvcf.registry import ABLATIONS, ablation_flag, parse_label
from bvcf.web.catalog import Catalog
from bvcf.web.markup import plain
from test_web import synthetic_recording


class _RunsCode:
    """Unpickling this calls ``Path.touch`` on the marker: code run by a checkpoint file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def malicious_checkpoint(path: Path, marker: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(dict(identity=dict(method="bvcf", task="UR5eGrasp-v1"), payload=_RunsCode(marker)), path)
    return path


# 1. code execution from a checkpoint ---------------------------------------------------------------------

def test_a_malicious_pickle_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "pwned"
    evil = malicious_checkpoint(tmp_path / "runs" / "evil" / "checkpoint.pt", marker)
    with pytest.raises(CheckpointError, match=r"evil/checkpoint\.pt: refused") as caught:
        load_checkpoint(evil)
    assert "\n" not in str(caught.value)
    with pytest.raises(CheckpointError, match="refused"):
        load_policy(evil)
    found, unreadable = discover_checkpoints(tmp_path / "runs")  # what evaluation does, for any --methods
    assert found == {} and list(unreadable) == [evil]
    assert not marker.exists()


def test_the_evaluate_command_refuses_a_malicious_checkpoint_in_one_line(tmp_path):
    marker = tmp_path / "pwned"
    evil = malicious_checkpoint(tmp_path / "evil.pt", marker)
    done = subprocess.run([sys.executable, "-m", "bvcf.evaluate", "--methods", "bvcf", "--checkpoint", f"bvcf={evil}",
                           "--runs", str(tmp_path), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1].startswith("error: ") and str(evil) in done.stderr
    assert "Traceback" not in done.stderr and not marker.exists()


# 2. the live mode runs only what the server listed; other page origins are refused ------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_mode_refuses_a_checkpoint_the_server_did_not_list(tmp_path):
    from bvcf.web.__main__ import WebConfig, serve

    (tmp_path / "runs").mkdir()
    outside = malicious_checkpoint(tmp_path / "elsewhere" / "checkpoint.pt", tmp_path / "pwned")
    server, app = serve(WebConfig(runs=tmp_path / "runs", port=_free_port()))
    try:
        # what viser's handler does with a crafted client's update: it sets the value without checking options
        app.checkpoint._impl.value = str(outside)
        app._start_live()
        assert app.live_thread is None and app.live_status.content.startswith("refused")
        app.live_level._impl.value = "hurricane"
        app._start_live()
        assert app.live_thread is None and not (tmp_path / "pwned").exists()
    finally:
        app.close()
        server.stop()


def test_websocket_connections_from_other_origins_are_refused(tmp_path):
    import viser
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from bvcf.web.__main__ import WebConfig, serve

    port = _free_port()
    server, app = serve(WebConfig(runs=tmp_path, port=port))
    subprotocols = [f"viser-v{viser.__version__}"]
    try:
        for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}"):
            with connect(f"ws://127.0.0.1:{port}", origin=origin, subprotocols=subprotocols, open_timeout=10):
                pass
        for origin in ("http://evil.example", f"http://127.0.0.1:{port + 1}", None):
            with pytest.raises(InvalidStatus, match="403"):
                kwargs = {} if origin is None else dict(origin=origin)
                with connect(f"ws://127.0.0.1:{port}", subprotocols=subprotocols, open_timeout=10, **kwargs):
                    pass
    finally:
        app.close()
        server.stop()


# 3. HDF5 files that read other files ----------------------------------------------------------------------

def _secret(tmp_path: Path) -> Path:
    secret = tmp_path / "secret.bin"
    secret.write_bytes(bytes(range(256)) * 16)
    with h5py.File(tmp_path / "secret.h5", "w") as f:
        f.create_dataset("rgb", data=np.zeros((12, 16, 16, 3), np.uint8))
    return secret


def _tamper(path: Path, how: str, tmp_path: Path) -> None:
    secret = _secret(tmp_path)
    with h5py.File(path, "a") as f:
        group = f["images/wrist_camera"]
        shape = group["rgb"].shape
        del group["rgb"]
        if how == "external_link":
            group["rgb"] = h5py.ExternalLink(str(tmp_path / "secret.h5"), "/rgb")
        elif how == "external_storage":
            group.create_dataset("rgb", shape=shape, dtype=np.uint8,
                                 external=[(str(secret), 0, int(np.prod(shape)))])
        elif how == "virtual":
            layout = h5py.VirtualLayout(shape=shape, dtype=np.uint8)
            layout[:] = h5py.VirtualSource(str(tmp_path / "secret.h5"), "rgb", shape=shape)
            group.create_virtual_dataset("rgb", layout)
        elif how == "soft_link":
            group["rgb"] = h5py.SoftLink("/images/wrist_camera/depth")


@pytest.mark.parametrize("how", ["external_link", "external_storage", "virtual", "soft_link"])
def test_recordings_that_reach_outside_their_file_are_refused(tmp_path, how):
    path = synthetic_recording().save(tmp_path / "runs" / "recordings" / "r.h5")
    _tamper(path, how, tmp_path)
    with pytest.raises(RecordingError, match=r"r\.h5: refused"):
        load_recording(path)
    catalog = Catalog(tmp_path / "runs")
    assert catalog.entries == [] and "refused" in catalog.errors[path]


def test_demonstrations_with_an_external_link_are_refused(tmp_path):
    from bvcf.data.dataset import DemonstrationError, load_demonstrations

    _secret(tmp_path)
    path = tmp_path / "trajectory.h5"
    with h5py.File(path, "w") as f:
        f["traj_0"] = h5py.ExternalLink(str(tmp_path / "secret.h5"), "/")
    path.with_suffix(".json").write_text(json.dumps(dict(env_info=dict(env_id="UR5eGrasp-v1"),
                                                         episodes=[dict(episode_id=0)])))
    with pytest.raises(DemonstrationError, match=r"trajectory\.h5: refused.*external link"):
        load_demonstrations(path, "UR5eGrasp-v1")


# 4. markup in metadata ---------------------------------------------------------------------------------------

def test_text_from_files_cannot_open_tags_or_links_in_markdown():
    hostile = '<iframe srcdoc="<script>parent.x=1</script>"></iframe> [a](javascript:alert(1)) `x` **b**'
    shown = plain(hostile)
    assert "<" not in shown and ">" not in shown
    assert "](" not in shown and "**" not in shown and "`" not in shown.replace("\\`", "")


# 5. labels are validated whole --------------------------------------------------------------------------------

@pytest.mark.parametrize("label, message", [
    ("bvcf-../../etc", "not an ablation"), ("dvs-no_uaaf", "not an ablation"), ("bvcf/../x", "unknown method"),
    ("bvcf-no_uaf", "did you mean bvcf-no_uaaf"), ("bvcf-no_e2e-no_uaaf", "bvcf-no_uaaf-no_e2e"),
    ("bvcf-no_uaaf-no_uaaf", "write it as"),
])
def test_a_label_must_be_a_method_and_its_ablations(label, message):
    with pytest.raises(ValueError, match=message):
        parse_label(label)


def test_every_ablation_label_parses_and_its_flag_exists():
    from bvcf.evaluate import train_command
    from bvcf.train import TrainConfig

    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    for switch in ABLATIONS:
        assert parse_label(f"bvcf-{switch}") == ("bvcf", (switch,))
        assert switch in fields and ablation_flag(switch) in train_command(f"bvcf-{switch}", "UR5eGrasp-v1")


# 6. a finished run is never destroyed ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from bvcf.data.demonstrations import CollectConfig, collect

    out = tmp_path_factory.mktemp("demos")
    return collect(CollectConfig(task="UR5eGrasp-v1", episodes=1, obs_mode="rgbd", camera_size=32, out=out)).trajectory_path


def _tiny_train(demos, run_dir, **changes):
    from bvcf.train import TrainConfig

    return dataclasses.replace(TrainConfig(demo_path=demos, dagger_rounds=0, camera_size=32, epochs=1, batch_size=2, window=4,
                                           run_dir=run_dir, eval_episodes=0), **changes)


def test_train_refuses_a_folder_holding_a_run_unless_resume_or_overwrite(demos, tmp_path):
    from bvcf.train import train

    train(_tiny_train(demos, tmp_path))
    finished = (tmp_path / "checkpoint.pt").read_bytes()
    stale = tmp_path / "checkpoint.pt.999999999.tmp"  # left by a writer that was killed
    stale.write_bytes(b"half")
    with pytest.raises(FileExistsError, match=r"--resume.*--overwrite"):
        train(_tiny_train(demos, tmp_path))
    assert (tmp_path / "checkpoint.pt").read_bytes() == finished
    train(_tiny_train(demos, tmp_path, resume=True))
    assert not stale.exists()
    train(_tiny_train(demos, tmp_path, overwrite=True, seed=1))
    assert (tmp_path / "checkpoint.pt").read_bytes() != finished


# 7. a torn trial line ---------------------------------------------------------------------------------------

def test_appending_after_a_torn_line_keeps_every_complete_trial(tmp_path):
    path = tmp_path / "trials" / "bvcf__UR5eGrasp-v1__none.jsonl"
    append_jsonl(path, dict(seed=1))
    with open(path, "a") as f:
        f.write('{"seed": 2, "succ')  # killed in the middle of a write
    append_jsonl(path, dict(seed=3))
    assert [t["seed"] for t in read_jsonl(path)] == [1, 3]
    assert path.read_text().endswith("\n") and path.read_text().count("\n") == 2


# 8. an evaluation folder made with other settings ------------------------------------------------------------

def test_evaluation_refuses_a_folder_of_other_settings_unless_overwrite(tmp_path):
    from bvcf.evaluate import EvaluateConfig, check_settings

    config = EvaluateConfig(methods=("ibvs",), out=tmp_path, runs=tmp_path)
    check_settings(config, {"bvcf/UR5eGrasp-v1": "a" * 64})
    append_jsonl(tmp_path / "trials" / "ibvs__UR5eGrasp-v1__default.jsonl", dict(seed=100_000))
    check_settings(config, {"bvcf/UR5eGrasp-v1": "a" * 64, "dvs/UR5eGrasp-v1": "b" * 64})  # same, plus a new one
    for changed, hashes in ((dict(seed_start=5), {}), (dict(trials=7), {}), (dict(camera_size=128), {}),
                            (dict(compile=True), {}), (dict(sim_backend="physx_cuda"), {}),
                            ({}, {"bvcf/UR5eGrasp-v1": "c" * 64}), ({}, {"dvs/UR5eGrasp-v1": "d" * 64})):
        with pytest.raises(ValueError, match="other settings.*--overwrite"):
            check_settings(dataclasses.replace(config, **changed), hashes)
    check_settings(dataclasses.replace(config, seed_start=5, overwrite=True), {})
    assert not (tmp_path / "trials").exists()
    assert json.loads((tmp_path / "settings.json").read_text())["seed_start"] == 5
    # a folder recorded before compile and the backend were: eager CPU trials, which the same settings resume
    settings = json.loads((tmp_path / "settings.json").read_text())
    (tmp_path / "settings.json").write_text(json.dumps({k: v for k, v in settings.items()
                                                        if k not in ("compile", "sim_backend")}))
    append_jsonl(tmp_path / "trials" / "ibvs__UR5eGrasp-v1__default.jsonl", dict(seed=5))
    check_settings(dataclasses.replace(config, seed_start=5), {})
    with pytest.raises(ValueError, match="compile: folder False vs now True"):
        check_settings(dataclasses.replace(config, seed_start=5, compile=True), {})


def test_replace_discards_only_the_retrained_cell(tmp_path):
    from bvcf.evaluate import EvaluateConfig, check_settings
    from bvcf.seeds import PROTOCOL

    config = EvaluateConfig(methods=("bvcf",), out=tmp_path, runs=tmp_path)
    old = {"bvcf/UR5eGrasp-v1": "a" * 64, "bvcf-no_uaaf/UR5eGrasp-v1": "b" * 64}
    check_settings(config, old)
    kept = [tmp_path / "trials" / "bvcf-no_uaaf__UR5eGrasp-v1__default.jsonl",
            tmp_path / "trials" / "bvcf__UR5ePegInsertion-v1__default.jsonl",
            tmp_path / "recordings" / "bvcf-no_uaaf__UR5eGrasp-v1__none__seed100000.h5"]
    stale = [tmp_path / "trials" / "bvcf__UR5eGrasp-v1__default.jsonl",
             tmp_path / "trials" / "bvcf__UR5eGrasp-v1__strong.jsonl",
             tmp_path / "recordings" / "bvcf__UR5eGrasp-v1__none__seed100000.h5"]
    for path in kept + stale:
        append_jsonl(path, dict(seed=100_000, protocol=PROTOCOL))
    retrained = {"bvcf/UR5eGrasp-v1": "c" * 64}
    with pytest.raises(ValueError, match="--replace"):
        check_settings(config, retrained)
    with pytest.raises(ValueError, match="other settings"):  # --replace is for a checkpoint, not other settings
        check_settings(dataclasses.replace(config, replace=True, trials=7), retrained)
    assert all(path.exists() for path in stale)
    check_settings(dataclasses.replace(config, replace=True), retrained)
    assert all(path.exists() for path in kept) and not any(path.exists() for path in stale)
    assert json.loads((tmp_path / "settings.json").read_text())["checkpoints"] == dict(old, **retrained)


def test_replace_discards_a_named_cell_of_the_old_protocol_and_keeps_the_current_ones(tmp_path):
    from bvcf.evaluate import EvaluateConfig, check_settings
    from bvcf.seeds import PROTOCOL

    config = EvaluateConfig(methods=("ibvs",), tasks=("UR5eDynamicOps-v1",), out=tmp_path, runs=tmp_path)
    check_settings(config, {})
    old = [tmp_path / "trials" / f"ibvs__UR5eDynamicOps-v1__{level}.jsonl" for level in ("default", "strong")]
    current = tmp_path / "trials" / "expert__UR5eDynamicOps-v1__default.jsonl"  # not named
    other_task = tmp_path / "trials" / "ibvs__UR5eGrasp-v1__default.jsonl"  # old, but not a named task
    append_jsonl(old[0], dict(seed=100_000, protocol=PROTOCOL))
    append_jsonl(old[1], dict(seed=100_000))  # one level from before the protocol makes the cell old
    for path in (current, other_task):
        append_jsonl(path, dict(seed=100_000))
    check_settings(config, {})  # without --replace nothing is discarded
    assert all(path.exists() for path in old)
    check_settings(dataclasses.replace(config, replace=True), {})
    assert not any(path.exists() for path in old) and current.exists() and other_task.exists()
    append_jsonl(old[0], dict(seed=100_000, protocol=PROTOCOL))
    check_settings(dataclasses.replace(config, replace=True), {})  # a cell of the current protocol is kept
    assert old[0].exists()


# 9. collection killed inside merge ----------------------------------------------------------------------------

def test_a_merge_that_dies_while_removing_parts_does_not_duplicate_episodes(tmp_path, monkeypatch):
    from bvcf.data import demonstrations as module

    config = module.CollectConfig(task="UR5eGrasp-v1", episodes=2, out=tmp_path)
    module.collect(config)
    original_unlink = Path.unlink

    def dies_on_parts(self, *args, **kwargs):
        if ".part" in self.name:
            raise KeyboardInterrupt  # killed after the merged file was renamed into place
        return original_unlink(self, *args, **kwargs)

    monkeypatch.setattr(Path, "unlink", dies_on_parts)
    with pytest.raises(KeyboardInterrupt):
        module.collect(dataclasses.replace(config, episodes=3))
    monkeypatch.setattr(Path, "unlink", original_unlink)
    result = module.collect(dataclasses.replace(config, episodes=3))
    episodes = json.loads(result.trajectory_path.with_suffix(".json").read_text())["episodes"]
    seeds = [ep["reset_kwargs"]["seed"] for ep in episodes]
    assert sorted(seeds) == [0, 1, 2] and not list(tmp_path.glob("*.part*"))


# 10. atomic writes ---------------------------------------------------------------------------------------------

def test_a_write_that_dies_leaves_the_old_file_whole(tmp_path, monkeypatch):
    path = atomic_write_text(tmp_path / "results.json", '{"old": true}')

    def dies(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", dies)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(path, '{"new": true, "much": "longer"}')
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"old": True}
    assert remove_stale_temporaries(tmp_path) == []  # this process's own temporary is not stale
    (tmp_path / "results.json.999999999.tmp").write_text("torn")
    assert [p.name for p in remove_stale_temporaries(tmp_path)] == ["results.json.999999999.tmp"]


# bad input: one line, no traceback, non-zero exit -----------------------------------------------------------

def _cli(module_main, config_class, args, capsys) -> tuple[int, str]:
    from bvcf.cli import run_command

    with pytest.raises(SystemExit) as exited:
        run_command(module_main, config_class, args=args)
    err = capsys.readouterr().err.strip()
    return exited.value.code, err


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    (root / "runs").mkdir()
    (root / "text.pt").write_text("just text")
    torch.save(dict(weights=torch.zeros(2)), root / "foreign.pt")
    torch.save(dict(identity=dict(method="bvcf", task="UR5eGrasp-v1"), model={}), root / "whole.pt")
    data = (root / "whole.pt").read_bytes()
    (root / "truncated.pt").write_bytes(data[: len(data) // 2])
    return root


EVALUATE_CASES = [
    (["--quick", "--tasks", "Bogus-v1"], "Bogus-v1"),
    (["--levels", "bogus"], "bogus"),
    (["--methods", "bvcf-no_uaf"], "did you mean bvcf-no_uaaf"),
    (["--checkpoint", "bvcf"], "label=path"),
    (["--checkpoint", "bvcf={bad}/missing.pt"], "missing.pt: no such checkpoint"),
    (["--checkpoint", "bvcf={bad}/text.pt"], "text.pt: not a readable checkpoint"),
    (["--checkpoint", "bvcf={bad}/truncated.pt"], "truncated.pt: not a readable checkpoint"),
    (["--checkpoint", "bvcf={bad}/foreign.pt"], "foreign.pt: not a bvcf.train checkpoint"),
    (["--trials", "0"], "--trials must be >= 1"),
    (["--runs", "{bad}/nowhere"], "--runs"),
]


@pytest.mark.parametrize("args, message", EVALUATE_CASES)
def test_bad_evaluate_input_is_one_line_naming_it(bad_files, tmp_path, capsys, args, message):
    from bvcf.evaluate import EvaluateConfig, main

    args = [a.replace("{bad}", str(bad_files)) for a in args]
    if "--runs" not in args:
        args += ["--runs", str(bad_files / "runs")]
    code, err = _cli(main, EvaluateConfig, [*args, "--out", str(tmp_path / "out")], capsys)
    assert code == 1 and message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out" / "trials").exists()  # refused before any work


COLLECT_CASES = [
    (["--task", "Bogus-v1"], "Bogus-v1"), (["--disturbance", "bogus"], "bogus"),
    (["--action-noise", "-0.5"], "--action-noise must be in [0, 1]"), (["--max-attempts", "0"], "--max-attempts"),
    (["--episodes", "0"], "--episodes"),
]


@pytest.mark.parametrize("args, message", COLLECT_CASES)
def test_bad_collect_input_is_one_line_naming_it(tmp_path, capsys, args, message):
    from bvcf.data.demonstrations import CollectConfig, main

    code, err = _cli(main, CollectConfig, [*args, "--out", str(tmp_path)], capsys)
    assert code == 1 and message in err and len(err.splitlines()) == 1, err


TRAIN_CASES = [
    (["--task", "Bogus-v1"], "Bogus-v1"), (["--method", "ibvs"], "nothing to train"),
    (["--demo-path", "{bad}/missing.h5"], "missing.h5"), (["--epochs", "0"], "--epochs"),
    (["--resume", "--run-dir", "{bad}/resume-truncated"], "checkpoint.pt: not a readable checkpoint"),
]


@pytest.mark.parametrize("args, message", TRAIN_CASES)
def test_bad_train_input_is_one_line_naming_it(bad_files, demos, tmp_path, capsys, args, message):
    from bvcf.train import TrainConfig, main

    run = bad_files / "resume-truncated"
    run.mkdir(exist_ok=True)
    (run / "checkpoint.pt").write_bytes((bad_files / "truncated.pt").read_bytes())
    args = [a.replace("{bad}", str(bad_files)) for a in args]
    if "--demo-path" not in args:
        args += ["--demo-path", str(demos)]
    if "--run-dir" not in args:
        args += ["--run-dir", str(tmp_path / "run")]
    code, err = _cli(main, TrainConfig, [*args, "--camera-size", "32", "--eval-episodes", "0"], capsys)
    assert code == 1 and message in err and len(err.splitlines()) == 1, err


def test_replay_of_a_missing_file_is_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "bvcf.replay", "--traj-path", str(tmp_path / "none.h5")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and done.stderr.strip() == f"error: {tmp_path / 'none.h5'}: no such trajectory file"


def test_an_infinite_noise_level_is_refused_naming_the_field():
    from bvcf.tasks.disturbances import DisturbanceConfig

    with pytest.raises(ValueError, match=r"rgb_noise_std = inf is out of range; valid: \[0.0, inf\), finite"):
        DisturbanceConfig(rgb_noise_std=float("inf"))


def _malformed(path: Path, how: str, seed: int) -> None:
    synthetic_recording(seed=seed).save(path)
    with h5py.File(path, "a") as f:
        meta = json.loads(f.attrs["meta"])
        if how == "meta_list":
            f.attrs["meta"] = json.dumps([meta])
        elif how == "seed_null":
            f.attrs["meta"] = json.dumps(dict(meta, seed=None))
        elif how == "events_dataset":
            del f["events"]
            f.create_dataset("events", data=np.zeros(3))
        elif how == "zero_steps":
            for name in ("qpos", "tcp", "ft_wrench", "action", "path_deviation", "success"):
                shape = f[name].shape
                del f[name]
                f.create_dataset(name, shape=(0, *shape[1:]), dtype=np.float32)
        elif how == "image_shape":
            del f["images/wrist_camera/rgb"]
            f.create_dataset("images/wrist_camera/rgb", data=np.zeros((12, 16, 16), np.uint8))


MALFORMED = ["meta_list", "seed_null", "events_dataset", "zero_steps", "image_shape"]


def test_malformed_recordings_are_listed_as_unreadable_and_the_app_serves_the_rest(tmp_path):
    from bvcf.web.__main__ import WebConfig, serve

    folder = tmp_path / "runs" / "eval" / "recordings"
    good = synthetic_recording().save(folder / recording_name("bvcf", "UR5eGrasp-v1", "moderate", 7))
    for seed, how in enumerate(MALFORMED, start=100):
        _malformed(folder / f"{how}.h5", how, seed)
        with pytest.raises(RecordingError, match=f"{how}.h5"):
            load_recording(folder / f"{how}.h5")
    server, app = serve(WebConfig(runs=tmp_path / "runs", port=_free_port()))
    try:
        unreadable = {Path(p).name for p in app.catalog.errors}
        for how in ("image_shape", "events_dataset", "zero_steps"):  # their headers read; loading finds them out
            entry = [e for e in app.catalog.entries if e.path.name == f"{how}.h5"]
            if entry:
                with pytest.raises(RecordingError):
                    app.catalog.load(entry[0])
                unreadable.add(f"{how}.h5")
        assert {"meta_list.h5", "seed_null.h5"} <= unreadable
        assert app.primary is not None and app.primary.meta["seed"] == 7
        assert app.catalog.find("bvcf", "UR5eGrasp-v1", "moderate", 7).path == good
    finally:
        app.close()
        server.stop()


def test_an_internal_error_keeps_its_traceback_and_a_user_error_is_one_line(capsys):
    """run_command reports bad input in one line; a KeyError from inside the code is a bug and is not
    dressed up as a message (it once read ``error: 'rgb'``)."""
    from dataclasses import dataclass

    from bvcf.cli import run_command

    @dataclass
    class Nothing:
        pass

    def bad_input(_):
        raise ValueError("--episodes must be >= 1, got 0")

    def bug(_):
        return {}["rgb"]

    with pytest.raises(SystemExit) as stopped:
        run_command(bad_input, Nothing, args=[])
    assert stopped.value.code == 1 and capsys.readouterr().err.strip() == "error: --episodes must be >= 1, got 0"
    with pytest.raises(KeyError, match="rgb"):
        run_command(bug, Nothing, args=[])
