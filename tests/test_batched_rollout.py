"""``--num-envs N`` on the CPU: N episodes side by side in worker processes, the policy acting on them as one
batch, give each seed the episode the single-env path gives it."""

from __future__ import annotations

import pytest

from bvcf.batched_rollout import EnvSpec, WorkerError, run_episodes
from bvcf.evaluate import EvaluateConfig, evaluate, resolved
from bvcf.report import read_trials
from bvcf.rollout import PrivilegedExpertPolicy
from bvcf.tasks.disturbances import level_disturbance

SEEDS = [100000, 100001, 100002, 100003]


def outcomes(results):
    return {r.seed: (r.success, r.first_success, r.steps, r.metrics, r.positions.round(6).tolist())
            for r in results}


def test_the_expert_at_strong_gives_the_same_per_seed_episodes_with_two_envs_as_with_one():
    spec = EnvSpec("UR5eGrasp-v1", 32, level_disturbance("strong"))
    one = list(run_episodes(spec, SEEDS, env_policy=PrivilegedExpertPolicy, num_envs=1))
    two = list(run_episodes(spec, SEEDS, env_policy=PrivilegedExpertPolicy, num_envs=2))
    assert [r.seed for r in one] == SEEDS and sorted(r.seed for r in two) == SEEDS
    assert outcomes(two) == outcomes(one)
    assert all(r.success for r in one)  # the expert solves these: the comparison is not of empty episodes
    assert all(r.steps == len(r.positions) for r in two)


def test_a_batched_evaluation_with_a_policy_in_the_driver_writes_the_trials_and_recordings_of_the_single_one(
        tmp_path):
    def run(num_envs: int):
        out = tmp_path / f"n{num_envs}"
        evaluate(EvaluateConfig(methods=("ibvs",), tasks=("UR5eGrasp-v1",), trials=2, camera_size=32,
                                image_stride=20, out=out, runs=tmp_path, num_envs=num_envs))
        return out, {t["seed"]: t for t in read_trials(out)}

    out1, single = run(1)
    out2, batched = run(2)
    assert sorted(batched) == sorted(single) == [100000, 100001]
    for seed, trial in single.items():
        for key in ("success", "steps", "trajectory_error", "path_deviation", "peak_contact_force"):
            assert batched[seed][key] == pytest.approx(trial[key], rel=1e-6), (seed, key)
        assert (out2 / batched[seed]["recording"]).is_file()


def test_bad_batch_settings_are_refused_with_the_option_named():
    with pytest.raises(ValueError, match="--num-envs"):
        resolved(EvaluateConfig(methods=("ibvs",), num_envs=0))
    with pytest.raises(ValueError, match="give exactly one"):
        list(run_episodes(EnvSpec("UR5eGrasp-v1", 32), SEEDS))


def test_a_failing_worker_reports_its_traceback():
    spec = EnvSpec("UR5eGrasp-v1", 32, disturbance="no_such_level")
    with pytest.raises(WorkerError, match="no_such_level"):
        list(run_episodes(spec, SEEDS[:2], env_policy=PrivilegedExpertPolicy, num_envs=2))


def test_the_gpu_waves_loop_run_with_one_cpu_env_gives_the_single_env_episodes(tmp_path):
    """The physx_cuda path's loop (waves of seeds in one batched env), exercised on the CPU with one env: the
    same episodes, recordings and all, as the single-env path."""
    from bvcf.batched_rollout import RecordingSpec, _run_waves

    spec = EnvSpec("UR5eGrasp-v1", 32, level_disturbance("strong"), scene_camera=True)
    meta = dict(method="expert", task="UR5eGrasp-v1")
    one = list(run_episodes(spec, SEEDS[:2], env_policy=PrivilegedExpertPolicy,
                            recording=RecordingSpec(tmp_path / "one", meta, "strong", 20)))
    waves = list(_run_waves(spec, SEEDS[:2], None, PrivilegedExpertPolicy, 1,
                            RecordingSpec(tmp_path / "waves", meta, "strong", 20), "cpu"))
    assert outcomes(waves) == outcomes(one)
    assert [r.recording.name for r in waves] == [r.recording.name for r in one]
    assert all(r.recording.is_file() for r in waves)
