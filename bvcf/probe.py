"""What a trained policy's action depends on: its action with one group of inputs swapped for another seed's.

``python -m bvcf.probe --checkpoint runs/NAME/checkpoint.pt`` drives the task's privileged expert on held-out
seeds, keeps the observations at a few steps of each episode, and asks the policy for its action on each of
them three ways: as observed, with the image (RGB-D) of another seed at the same step swapped in, and with
the arm's state (joint positions and velocities, TCP pose) swapped in. It prints, in action units (the
controller's [-1, 1]) and over the translation dimensions:

- ``imitation error``: |policy - expert| on the expert's own states;
- ``expert spread``: |expert - expert on the partner seed|, how much the right action differs between the
  two seeds, the scale the sensitivities compare with;
- one ``sensitivity`` per input group: |policy with the group swapped - policy|.

A policy that sees where the object is moves its action about as much as the expert's spread when the image
is swapped. One whose image sensitivity is near 0 while its imitation error is small reads the goal from
something else: every task starts the arm from one pose, so after the expert's first step the arm's pose
says where the expert is heading, and a policy can match the expert on the expert's states without looking
(causal confusion, de Haan et al., NeurIPS 2019); in closed loop it then goes wherever its first guess took
it. Each query starts from a fresh memory (``reset``) and the same random seed, so a stochastic policy
(Diffusion Policy) draws the same noise for the observed and the swapped input.

``--true-target-episodes N`` (a BVCF policy) also runs N closed-loop validation episodes twice: as trained,
and with its visual estimate of the servo target (and the arm state relative to it) replaced at every step by
the true one, the scaffold's ``target_position`` read from the simulator (:meth:`bvcf.tasks.base.
UR5eTableEnv.servo_target`). What the true target gains is what a perfect picture would; what it leaves is
the learned control's.

``--expert-part-episodes N`` (any learned policy) runs N closed-loop validation episodes as trained and, for
each part of ``--expert-parts`` (``translation``, ``rotation``), with that part of every command replaced by
the task's privileged expert's (the state-following one DAgger labels with). A part whose replacement turns
failures into successes is the one the policy has not learned.

``--knob K`` runs those closed-loop episodes under one knob of :data:`bvcf.sweep.KNOBS` alone at ``strong``'s
setting (``calibration_rotation``: a camera turned by 3 degrees), to tell which part of the policy a
disturbance breaks.

``--estimate-miss FILE ...`` (a BVCF policy) reads the first ``--estimate-miss-episodes`` episodes of each
recorded trajectory file (demonstrations, or a DAgger round's own rollouts) and prints the horizontal miss of
the visual target estimate, and of the servo target (the estimate plus the learned offset), against the
scaffold's ``target_position`` label: the median and 90th percentile over the steps where the TCP is within
:data:`NEAR_TARGET` above the label's height (the last approach, where a millimetre decides), and the median
over all steps; for a policy with a yaw head and files with the ``target_yaw_error`` label, the head's miss of the
turn in degrees too. A miss as large on the training data as on new states says the estimate underfits.
"""

from __future__ import annotations

from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional

import torch
from tensordict import TensorDict
from tqdm import tqdm

from bvcf.checkpoint import load_policy
from bvcf.cli import run_command
from bvcf.data.demonstrations import CONTROL_MODE
from bvcf.data.dataset import rolled
from bvcf.envs import POLICY_CAMERA_SIZE, flatten_observation
from bvcf.seeds import VALIDATION_SEEDS
from bvcf.files import atomic_write_json
from bvcf.tasks import make_task
from bvcf.tasks.experts import EXPERTS, run_expert_episode
from bvcf.tasks.experts.pick_place import wrap_angle

INPUT_GROUPS = {"image": ("rgb", "depth"), "arm state": ("qpos", "qvel", "tcp_pose")}
"""the observation keys swapped together, by the name the report gives them"""
TRANSLATION = slice(0, 3)
ACTION_PARTS = {"translation": TRANSLATION, "rotation": slice(3, 6)}
"""the parts of a command ``--expert-parts`` can take from the expert, by name"""
NEAR_TARGET = 0.04
"""m: ``--estimate-miss``'s near steps have the TCP at most this far above the label's height (and not below)"""


@dataclass
class ProbeConfig:
    checkpoint: Path
    """a bvcf.train checkpoint"""
    task: Optional[str] = None
    """the task to probe on; default the checkpoint's own"""
    seeds: int = 8
    """validation episodes (seeds from bvcf.seeds.VALIDATION_SEEDS' first): a probe informs choices"""
    steps: tuple[int, ...] = (0, 1, 5, 10)
    """the steps of each expert episode whose observations are probed"""
    out: Optional[Path] = None
    """also write the figures as JSON here"""
    true_target_episodes: int = 0
    """BVCF: also this many closed-loop validation episodes as trained and with the true servo target in place
    of the visual estimate (0: none)"""
    expert_part_episodes: int = 0
    """also this many closed-loop validation episodes as trained and with each of --expert-parts taken from the
    expert (0: none)"""
    expert_parts: tuple[str, ...] = tuple(ACTION_PARTS)
    """the parts of the command (translation, rotation) that --expert-part-episodes takes from the expert, one
    at a time"""
    estimate_miss: tuple[Path, ...] = ()
    """BVCF: recorded trajectory files (demonstrations, DAgger rounds) on whose steps to measure the visual
    estimate's miss of the scaffold's target label"""
    estimate_miss_episodes: int = 60
    """the first episodes of each --estimate-miss file that are read"""
    knob: Optional[str] = None
    """the closed-loop episodes (--true-target-episodes, --expert-part-episodes) under this knob of
    bvcf.sweep.KNOBS alone at strong's setting (calibration_rotation: a turned camera); default: the task's own
    level"""


def seeds_from(count: int) -> list[int]:
    """The first ``count`` validation seeds (bvcf.seeds): a probe informs choices."""
    return list(range(VALIDATION_SEEDS.start, VALIDATION_SEEDS.start + count))


def partner_index(seeds: int, steps: int) -> torch.Tensor:
    """For observations ordered step-major (step 0 of every seed, then step 1, ...), the index of the next
    seed's observation at the same step (the last seed's partner is the first)."""
    if seeds < 2:
        raise ValueError(f"the probe swaps inputs between seeds: it needs at least 2 seeds, got {seeds}")
    index = torch.arange(seeds * steps).view(steps, seeds)
    return index.roll(-1, dims=1).flatten()


def probe_actions(policy, obs: TensorDict, noise_seed: int = 0) -> torch.Tensor:
    """(N, 7) actions of ``policy`` on a batch of observations, from a fresh memory and a fixed noise seed."""
    policy.reset()
    torch.manual_seed(noise_seed)
    with torch.no_grad():
        return policy.act(obs)["action"].float()


def swap_sensitivities(policy, obs: TensorDict, expert_actions: torch.Tensor, partner: torch.Tensor,
                       groups: dict[str, tuple[str, ...]] = INPUT_GROUPS) -> dict[str, float]:
    """The probe's figures (see the module docstring) for observations ``obs`` (N,), the expert's actions on
    them (N, 7) and each one's partner index (N,)."""
    own = probe_actions(policy, obs)
    figures = {"imitation error": (own - expert_actions.float()).abs()[:, TRANSLATION].mean().item(),
               "expert spread": (expert_actions - expert_actions[partner]).float().abs()[:, TRANSLATION].mean().item()}
    for name, keys in groups.items():
        swapped = obs.clone()
        for key in keys:
            if key in swapped.keys():
                swapped[key] = obs[key][partner]
        figures[f"{name} sensitivity"] = (probe_actions(policy, swapped) - own).abs()[:, TRANSLATION].mean().item()
    return figures


def expert_states(task: str, seeds: list[int], steps: tuple[int, ...], camera_size: int
                  ) -> tuple[TensorDict, torch.Tensor]:
    """(observations (len(steps) * len(seeds),) step-major, the expert's actions on them) of the privileged
    expert's own episodes."""
    if not steps or min(steps) < 0:
        raise ValueError(f"--steps must be steps of an episode (0 or more), got {steps}")
    env = make_task(task, obs_mode="rgbd", control_mode=CONTROL_MODE, render_mode="rgb_array",
                    camera_width=camera_size, camera_height=camera_size)
    expert = EXPERTS[task](env)
    kept: dict[int, list] = {step: [] for step in steps}
    try:
        for seed in tqdm(seeds, desc=f"expert episodes on {task}", unit="ep", leave=False):
            observations, labels = [], []
            run_expert_episode(env, expert, seed, max_steps=max(steps) + 1, labels=labels, observations=observations)
            if len(observations) <= max(steps):
                raise ValueError(f"the expert's episode on seed {seed} ended at step {len(observations) - 1}, "
                                 f"before step {max(steps)} of --steps; probe earlier steps")
            for step in steps:
                kept[step].append((TensorDict(flatten_observation(observations[step]), batch_size=[1]),
                                   labels[step].reshape(1, -1)))
    finally:
        env.close()
    pairs = [pair for step in steps for pair in kept[step]]
    return torch.cat([p[0] for p in pairs]), torch.cat([p[1] for p in pairs]).float()


def bvcf_inside(policy, option: str):
    """The BVCF policy inside ``policy`` (a scaffold's wrapping included); ValueError naming ``option`` for a
    policy without BVCF's visual estimate."""
    from bvcf.model.policy import BVCFPolicy

    inner = policy
    while not isinstance(inner, BVCFPolicy):
        if not hasattr(inner, "policy"):
            raise ValueError(f"{option} reads BVCF's visual estimate; {type(policy).__name__} has none")
        inner = inner.policy
    return inner


@torch.no_grad()
def estimate_misses(policy, steps: TensorDict, batch: int = 256) -> dict[str, float]:
    """mm: the horizontal miss of BVCF's visual estimate and of its servo target against ``steps``'
    ``target_position`` label (recorded steps, as :func:`bvcf.data.dataset.load_demonstrations` gives them),
    near the target (:data:`NEAR_TARGET`) and over all steps."""
    inner = bvcf_inside(policy, "--estimate-miss")
    if "target_position" not in steps.keys():
        raise ValueError("--estimate-miss needs the scaffold's target_position label; this task's files have none")
    obs, label = steps["observation"], steps["target_position"].float()
    with_yaw = inner.yaw_head is not None and "target_yaw_error" in steps.keys()
    height = obs["tcp_pose"][:, 2].float() - label[:, 2]
    near = (height >= 0) & (height <= NEAR_TARGET)
    if not bool(near.any()):
        raise ValueError(f"no recorded step has the TCP within {NEAR_TARGET * 1000:.0f} mm above the target")
    estimate, servo, turn = [], [], []
    for start in range(0, steps.batch_size[0], batch):
        seen = inner._perceive(obs[start:start + batch])
        estimate.append(seen["estimate"])
        servo.append(seen["estimate"] + seen["offset"])
        if with_yaw:
            turn.append(seen["yaw_turn"])
    miss, servo_miss = ((torch.cat(points) - label)[:, :2].norm(dim=-1) * 1000.0 for points in (estimate, servo))
    figures = {"near steps": int(near.sum()), "estimate near median": float(miss[near].median()),
               "estimate near p90": float(miss[near].quantile(0.9)), "estimate median": float(miss.median()),
               "servo target near median": float(servo_miss[near].median())}
    if with_yaw:
        figures.update(yaw_misses(torch.cat(turn), steps["target_yaw_error"].float().reshape(-1),
                                  inner.yaw_head.period, near))
        near_obs = obs[near]  # the figure is read near the target alone: the turned pictures are only made there
        response = [yaw_roll_response(inner, near_obs[start:start + batch])
                    for start in range(0, near_obs.batch_size[0], batch)]
        figures["yaw near roll response"] = float(torch.cat(response).median())
    return figures


ROLL_PROBE_DEG = 3.0
"""degrees the probe turns the wrist picture about the line of sight each way: ``strong``'s camera turn"""


def yaw_roll_response(inner, obs: TensorDict) -> torch.Tensor:
    """(N,) degrees of the yaw head's estimate per degree of a turn of the wrist picture about the line of sight
    (:func:`bvcf.data.dataset.rolled`, +-:data:`ROLL_PROBE_DEG`, the extrinsics kept): a turned camera turns the
    hole and the held body in the picture alike and leaves the turn still to make as it was, so an estimate that
    reads the pair gives 0 and one that reads the hole's outline alone about 1 in size."""
    turns = []
    for degrees in (ROLL_PROBE_DEG, -ROLL_PROBE_DEG):
        turned = obs.clone(False)
        turned["rgb"], turned["depth"] = rolled(obs["rgb"], obs["depth"], obs["intrinsic"],
                                                torch.full((obs.batch_size[0],), degrees))
        turns.append(inner._perceive(turned)["yaw_turn"])
    period = inner.yaw_head.period
    return torch.rad2deg(wrap_angle(turns[0] - turns[1], period)) / (2 * ROLL_PROBE_DEG)


def yaw_misses(turn: torch.Tensor, label: torch.Tensor, period: float, near: torch.Tensor) -> dict[str, float]:
    """Degrees: the yaw head's miss, ``turn`` (N,) rad against the ``target_yaw_error`` ``label`` (N,) rad, wrapped
    to the label's ``period``: its median size near the target (``near`` (N,) bool) and on all steps, and the
    median signed miss near it (a bias the servo would follow to the end); and the label's own median size near
    it, the turn the file shows still to make there (a head that says 0 near the target misses by this much); and
    the head's gain near it, the least-squares slope of its turn on the label's (1: it sees the whole turn, 0:
    none of it), the scale of :func:`yaw_roll_response`."""
    signed = wrap_angle(turn - label, period)
    degrees = torch.rad2deg(signed)
    shown = label[near].double()
    seen = shown + signed[near].double()  # the turn, as the nearest pose to the label's
    gain = float((seen * shown).sum() / (shown * shown).sum().clamp(min=1e-12))
    return {"yaw near gain": gain, "yaw near median": float(degrees[near].abs().median()), "yaw near p90": float(degrees[near].abs().quantile(0.9)),
            "yaw median": float(degrees.abs().median()), "yaw near signed median": float(degrees[near].median()),
            "yaw label near median": float(torch.rad2deg(label[near]).abs().median())}


@contextmanager
def true_visual_target(policy, truth: Callable[[], torch.Tensor]) -> Iterator[None]:
    """Within it, the BVCF policy inside ``policy`` (a scaffold's wrapping included) takes ``truth()`` (N, 3) for
    its visual estimate of the servo target at every step, and the arm state relative to it; ValueError for a
    policy without that estimate."""
    inner = bvcf_inside(policy, "--true-target-episodes")
    perceive = inner._perceive

    def perceive_true(obs: TensorDict) -> dict:
        seen = perceive(obs)
        seen["estimate"] = truth().to(seen["estimate"])
        seen["arm"] = inner._arm_state(obs, seen["estimate"])
        return seen

    inner._perceive = perceive_true
    try:
        yield
    finally:
        del inner._perceive  # the class's own again


def check_expert_parts(parts) -> None:
    """ValueError naming the valid parts unless every one of ``parts`` is in :data:`ACTION_PARTS`."""
    unknown = [part for part in parts if part not in ACTION_PARTS]
    if unknown:
        raise ValueError(f"unknown --expert-parts {unknown}; valid: {', '.join(ACTION_PARTS)}")


class WithExpertPart:
    """``policy`` acting with the ``part`` (:data:`ACTION_PARTS`) of each command replaced by ``expert``'s, a
    task expert that reads the state at every step (``follow_state``)."""

    def __init__(self, policy, expert, part: str):
        self.policy, self.expert, self.part = policy, expert, ACTION_PARTS[part]

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        self.policy.reset(env_ids)
        self.expert.reset()

    def act(self, obs: TensorDict) -> TensorDict:
        out = self.policy.act(obs)
        action = out["action"].clone()
        action[:, self.part] = self.expert.act()[:, self.part].to(action)
        out["action"] = action
        self.policy.executed(action)
        return out


def closed_loop_successes(policy, task: str, seeds: list[int], camera_size: int, true_target: bool = False,
                          expert_parts: tuple[str, ...] = (), knob: Optional[str] = None) -> dict[str, int]:
    """Closed-loop successes on ``seeds``: as trained, with ``true_target`` also with the true servo target for
    the estimate (:func:`true_visual_target`), and with each of ``expert_parts`` taken from the expert; under
    ``knob`` alone at ``strong``'s setting where given (:func:`bvcf.sweep.knob_disturbance`)."""
    from bvcf.envs import ManiSkillTorchRLEnv
    from bvcf.rollout import run_episode
    from bvcf.sweep import knob_disturbance

    check_expert_parts(expert_parts)
    disturbance = None if knob is None else knob_disturbance(knob, 1.0)
    env = ManiSkillTorchRLEnv(task, camera_size=camera_size, seed=seeds[0], disturbance=disturbance)
    base = env.maniskill_env.unwrapped
    variants = [("as trained", nullcontext(), policy)]
    if true_target:
        variants.append(("true target", true_visual_target(policy, base.servo_target), policy))
    for part in expert_parts:
        expert = EXPERTS[task](env.maniskill_env, follow_state=True)
        variants.append((f"expert {part}", nullcontext(), WithExpertPart(policy, expert, part)))
    counts = {}
    try:
        for name, replacement, actor in variants:
            with replacement:
                counts[name] = sum(bool(run_episode(env, actor, seed)[0])
                                   for seed in tqdm(seeds, desc=f"{name} on {task}", unit="ep", leave=False))
    finally:
        env.close()
    return counts


def probe(config: ProbeConfig) -> dict:
    for name in ("true_target_episodes", "expert_part_episodes", "estimate_miss_episodes"):
        if getattr(config, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be 0 or more, got {getattr(config, name)}")
    check_expert_parts(config.expert_parts)
    if config.knob is not None:
        from bvcf.sweep import knob_disturbance

        knob_disturbance(config.knob, 1.0)  # an unknown knob is refused before anything runs
    policy, identity = load_policy(config.checkpoint)
    task = config.task or identity["task"]
    steps = tuple(sorted(set(config.steps)))
    partner = partner_index(config.seeds, len(steps))
    seeds = seeds_from(config.seeds)
    camera_size = int(identity.get("camera_size", POLICY_CAMERA_SIZE))
    obs, expert_actions = expert_states(task, seeds, steps, camera_size)
    figures = swap_sensitivities(policy, obs, expert_actions, partner)
    result = dict(checkpoint=str(config.checkpoint), method=identity["method"], task=task, seeds=seeds,
                  steps=list(steps), **figures)
    print(f"{identity['method']} on {task}, {config.seeds} held-out seeds x steps {list(steps)} of the expert's "
          f"episodes; mean |difference| over the translation actions (controller units):")
    for name, value in figures.items():
        print(f"  {name:<22} {value:.3f}")
    under = "" if config.knob is None else f" under {config.knob} alone at strong's setting"
    result["closed-loop knob"] = config.knob
    if config.true_target_episodes > 0:
        episodes = seeds_from(config.true_target_episodes)
        counts = closed_loop_successes(policy, task, episodes, camera_size, true_target=True, knob=config.knob)
        result["true target successes"] = counts
        print(f"  closed loop on {len(episodes)} validation seeds{under}: {counts['as trained']} successes as trained, "
              f"{counts['true target']} with the true servo target for its visual estimate")
    if config.expert_part_episodes > 0:
        episodes = seeds_from(config.expert_part_episodes)
        counts = closed_loop_successes(policy, task, episodes, camera_size, expert_parts=config.expert_parts,
                                       knob=config.knob)
        result["expert part successes"] = counts
        taken = ", ".join(f"{counts[f'expert {part}']} with the expert's {part}" for part in config.expert_parts)
        print(f"  closed loop on {len(episodes)} validation seeds{under}: {counts['as trained']} successes as trained, "
              f"{taken}")
    if config.estimate_miss:
        from bvcf.data.dataset import load_demonstrations

        result["estimate miss mm"] = {}
        for path in config.estimate_miss:
            figures = estimate_misses(policy, load_demonstrations(path, task, first=config.estimate_miss_episodes))
            result["estimate miss mm"][str(path)] = figures
            print(f"  {path}: the estimate misses the target label by {figures['estimate near median']:.1f} mm "
                  f"(90th percentile {figures['estimate near p90']:.1f}) across on the {figures['near steps']} "
                  f"steps within {NEAR_TARGET * 1000:.0f} mm above it, {figures['estimate median']:.1f} mm on all "
                  f"steps; the servo target by {figures['servo target near median']:.1f} mm near it")
            if "yaw near median" in figures:
                print(f"    the yaw head misses the turn by {figures['yaw near median']:.2f} deg near it (90th "
                      f"percentile {figures['yaw near p90']:.2f}, signed median {figures['yaw near signed median']:+.2f}),"
                      f" {figures['yaw median']:.2f} deg on all steps; the label turns by "
                      f"{figures['yaw label near median']:.2f} deg near it")
    if config.out is not None:
        atomic_write_json(config.out, result)
    return result


if __name__ == "__main__":
    run_command(probe, ProbeConfig)
