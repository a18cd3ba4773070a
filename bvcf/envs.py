"""torchrl environment over our ManiSkill tasks, and the one observation layout every policy reads.

``flatten_observation`` turns ManiSkill's nested rgbd observation into the
flat keys of :data:`bvcf.model.policy.OBS_KEYS` (wrist camera RGB-D with its
intrinsics and extrinsics, joint state, TCP pose, wrist wrench) plus
``scene_rgb``/``scene_depth`` of the fixed camera (where it is on). ``ManiSkillTorchRLEnv``
is a native torchrl ``EnvBase`` with ``batch_size=[num_envs]``.
"""

from __future__ import annotations

from typing import Optional

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

import bvcf  # noqa: F401  registers the tasks
from bvcf.tasks import make_task
from bvcf.tasks.disturbances import DisturbanceConfig

WRIST, SCENE = "wrist_camera", "scene_camera"
PROPRIO_SIZES = dict(qpos=8, qvel=8, tcp_pose=7, ft_wrench=6)
"""the proprioceptive and F/T observation keys and their sizes (UR5e: 6 arm + 2 finger joints; TCP position +
wxyz; flange force + torque)"""
ESTIMATE_SIZE = 7
"""``object_estimate``: position + wxyz"""
GOAL_SIZE = 3
"""``goal_position``"""
OBS_KEYS = ("rgb", "depth", "intrinsic", "extrinsic", "qpos", "qvel", "tcp_pose", "ft_wrench")
"""what the vision-based policies read: the wrist camera's RGB-D, intrinsics and extrinsics, joint state, TCP pose,
wrist wrench"""


def policy_inputs(goal: bool) -> tuple[str, ...]:
    """The observation keys every learned vision-based method receives alike: :data:`OBS_KEYS`, and
    ``goal_position`` where the task gives a goal."""
    return OBS_KEYS + (("goal_position",) if goal else ())


POLICY_CAMERA_SIZE = 64
"""width and height of the wrist images the learned methods train and act on by default (the tasks' cameras
default to 128 x 128 otherwise)"""
ACTION_DIM = 7
"""``pd_ee_delta_pose``: 3 translation, 3 rotation, gripper, each in [-1, 1]"""
COMMAND_HISTORY = 2
"""steps of executed commands a policy may read as ``previous_actions`` ((COMMAND_HISTORY * ACTION_DIM,), the
last step's first, zeros before an episode's start): the tasks' largest actuation delay (``strong``: 2 steps),
so that every command still in flight is among them"""


def state_size(keys) -> int:
    """The length of the proprioceptive / F/T keys' vectors concatenated."""
    return sum(PROPRIO_SIZES[key] for key in keys)


def flatten_observation(obs: dict) -> dict[str, torch.Tensor]:
    """ManiSkill ``rgbd`` observation (nested dict, batch first) -> flat dict of tensors."""
    wrist = obs["sensor_data"][WRIST]
    params = obs["sensor_param"][WRIST]
    flat = dict(rgb=wrist["rgb"], depth=wrist["depth"], intrinsic=params["intrinsic_cv"],
                extrinsic=params["extrinsic_cv"], qpos=obs["agent"]["qpos"], qvel=obs["agent"]["qvel"],
                tcp_pose=obs["extra"]["tcp_pose"], ft_wrench=obs["extra"]["ft_wrench"])
    if SCENE in obs["sensor_data"]:  # absent when the task was made with scene_camera=False
        flat.update(scene_rgb=obs["sensor_data"][SCENE]["rgb"], scene_depth=obs["sensor_data"][SCENE]["depth"])
    return _with_goal(flat, obs)


def _with_goal(flat: dict, obs: dict) -> dict:
    """``goal_position`` added where the task gives the robot a goal (``extra/goal_pos``, as ManiSkill's
    PickCube-v1 does: the task's specification, not a perception)."""
    if "goal_pos" in obs.get("extra", {}):
        flat["goal_position"] = obs["extra"]["goal_pos"]
    return flat


def flatten_state(obs: dict) -> dict[str, torch.Tensor]:
    """ManiSkill ``state_dict`` observation -> the proprioceptive and F/T keys of :func:`flatten_observation`."""
    return _with_goal(dict(qpos=obs["agent"]["qpos"], qvel=obs["agent"]["qvel"], tcp_pose=obs["extra"]["tcp_pose"],
                           ft_wrench=obs["extra"]["ft_wrench"]), obs)


ESTIMATE_NOISE_M = 0.005
"""std of the noise on ``object_estimate``: a pose estimator of about 5 mm (per axis, fresh each step)"""


class ManiSkillTorchRLEnv(EnvBase):
    """One of our tasks as a torchrl env: observations per :func:`flatten_observation`
    (``obs_mode="rgbd"``) or :func:`flatten_state` (``"state"``: no cameras, no rendering), plus
    ``object_estimate`` (the task's target pose with its position perturbed by ``ESTIMATE_NOISE_M``, the
    input of state-based policies), ``target_pose`` (the true one: privileged, for a policy disclosed as reading
    the state) and, where the task has one, ``goal_position``; ``action`` in [-1, 1]^7
    (``pd_ee_delta_pose``), ``reward`` (the task's normalised dense reward), ``done``/``terminated``
    (success)/``truncated`` (time limit) and ``success``. ``scene_camera=False`` renders the wrist camera alone
    (no ``scene_rgb``/``scene_depth``): what a run needs that neither records nor reads the scene camera.
    Each reset takes the next seed, ``seed_stride`` on from the last (several envs of one training then draw
    disjoint, interleaved seeds)."""

    def __init__(self, task: str = "UR5eGrasp-v1", num_envs: int = 1, camera_size: int = POLICY_CAMERA_SIZE,
                 disturbance: Optional[str | DisturbanceConfig] = None, sim_backend: str = "physx_cpu", seed: int = 0,
                 obs_mode: str = "rgbd", scene_camera: bool = True, seed_stride: int = 1, **kwargs):
        if obs_mode not in ("rgbd", "state"):
            raise ValueError(f"obs_mode must be 'rgbd' or 'state', got {obs_mode!r}")
        if seed_stride < 1:
            raise ValueError(f"seed_stride must be >= 1, got {seed_stride}")
        self.obs_mode, self.seed_stride = obs_mode, seed_stride
        kwargs = dict(kwargs, obs_mode="rgbd" if obs_mode == "rgbd" else "state_dict",
                      control_mode="pd_ee_delta_pose", num_envs=num_envs,
                      camera_width=camera_size, camera_height=camera_size, sim_backend=sim_backend,
                      scene_camera=scene_camera)
        if disturbance is not None:
            kwargs["disturbance"] = disturbance
        self.task = task
        self._env = make_task(task, **kwargs)
        device = self._env.unwrapped.device
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self._next_seed = seed
        self._estimate_noise = torch.Generator().manual_seed(seed)
        obs, _ = self._env.reset(seed=seed)
        self._make_specs(self._flatten(obs))

    def _make_specs(self, sample: dict[str, torch.Tensor]) -> None:
        shape = self.batch_size
        observation = {}
        for key, value in sample.items():
            if value.dtype == torch.uint8:
                observation[key] = Bounded(0, 255, shape=value.shape, dtype=torch.uint8, device=self.device)
            elif value.dtype == torch.int16:
                observation[key] = Bounded(0, 32767, shape=value.shape, dtype=torch.int16, device=self.device)
            else:
                observation[key] = Unbounded(shape=value.shape, dtype=value.dtype, device=self.device)
        self.observation_spec = Composite(**observation, success=Bounded(0, 1, shape=(*shape, 1), dtype=torch.bool,
                                                                         device=self.device), shape=shape)
        action_dim = self._env.action_space.shape[-1]
        self.action_spec = Bounded(-1.0, 1.0, shape=(*shape, action_dim), device=self.device)
        self.reward_spec = Unbounded(shape=(*shape, 1), device=self.device)
        flag = lambda: Bounded(0, 1, shape=(*shape, 1), dtype=torch.bool, device=self.device)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=shape)

    def _flatten(self, obs: dict) -> dict[str, torch.Tensor]:
        flat = flatten_observation(obs) if self.obs_mode == "rgbd" else flatten_state(obs)
        base = self._env.unwrapped
        if hasattr(base, "target_pose"):
            true_pose = base.target_pose()
            pose = true_pose.clone()
            noise = torch.randn(pose[:, :3].shape, generator=self._estimate_noise) * ESTIMATE_NOISE_M
            pose[:, :3] += noise.to(pose.device)
            flat["object_estimate"] = pose
            flat["target_pose"] = true_pose.clone()
        return flat

    def _observation_td(self, obs: dict, success: torch.Tensor) -> TensorDict:
        flat = self._flatten(obs)
        return TensorDict({**flat, "success": success.reshape(*self.batch_size, 1).to(torch.bool)},
                          batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDict:
        td = self._reset_from(self._next_seed)
        self._next_seed += self.seed_stride
        return td

    def reset_with_seeds(self, seeds: list[int]) -> TensorDict:
        """Reset every sub-env, sub-env ``i`` from ``seeds[i]`` (one seed per env: the batched episodes of
        ``bvcf.evaluate --num-envs`` on physx_cuda); returns the first observation."""
        if len(seeds) != self.batch_size[0]:
            raise ValueError(f"reset_with_seeds: {len(seeds)} seeds for {self.batch_size[0]} envs")
        return self._reset_from([int(seed) for seed in seeds])

    def _reset_from(self, seed) -> TensorDict:
        obs, info = self._env.reset(seed=seed)
        self._estimate_noise.manual_seed(seed if isinstance(seed, int) else seed[0])
        td = self._observation_td(obs, info["success"])
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        td.update(dict(done=done, terminated=done.clone(), truncated=done.clone()))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        obs, reward, terminated, truncated, info = self._env.step(tensordict["action"])
        td = self._observation_td(obs, info["success"])
        terminated = terminated.reshape(*self.batch_size, 1).to(torch.bool)
        truncated = torch.as_tensor(truncated, device=self.device).reshape(*self.batch_size, 1).to(torch.bool)
        td.update(dict(reward=reward.reshape(*self.batch_size, 1).float(), terminated=terminated,
                       truncated=truncated, done=terminated | truncated))
        return td

    def _set_seed(self, seed: Optional[int]) -> None:
        self._next_seed = int(seed or 0)

    @property
    def maniskill_env(self):
        return self._env

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)
