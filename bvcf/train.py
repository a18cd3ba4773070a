"""Train a policy from expert demonstrations: ``python -m bvcf.train``.

With no arguments: BVCF on UR5eGrasp-v1 at 64 x 64, the demonstrations
collected first when missing (``python -m bvcf.collect``), then evaluated on
validation seeds (bvcf.seeds). One loop serves every trainable method of
:mod:`bvcf.registry`, each inside its task's scaffold (:mod:`bvcf.scaffold`);
``--no-uaaf``, ``--no-gat-tf``, ``--no-graph-attention``,
``--no-temporal-memory`` and ``--no-e2e`` are the ablations, ``--no-scaffold``
the run without the scaffold.

The run folder holds ``checkpoint.pt`` (written atomically every
``--checkpoint-every`` steps, with the optimizer and every random state, so
``--resume`` continues exactly where it was, losing at most one interval),
TensorBoard scalars under ``tb/`` (every loss term, mean w_v, evaluation
success) and ``result.json`` with the final evaluation.

``torchrun --nproc_per_node 2 -m bvcf.train ...`` trains with DDP (gloo on
the CPU, nccl on GPUs): each rank samples its own windows, gradients are
averaged, rank 0 writes and evaluates.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
import time
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import torch
import torch.distributed as dist
import tyro
from torch import nn
from tqdm import tqdm

from bvcf.data.demonstrations import CollectConfig, collect, task_options, trajectory_stem
from bvcf.data.dagger import check_labellable, collect_round, round_file
from bvcf.data.dataset import augment, check_calibration, check_lighting, load_demonstrations, window_buffer
from bvcf.model.perception import WHITE_BALANCE
from bvcf.model.policy import BVCFConfig
from bvcf.baselines.diffusion_policy import IMAGE_ENCODERS, DiffusionPolicyConfig
from bvcf.baselines.rl_ppo import RLPPOConfig
from bvcf.baselines.vla_fusion import ACTION_HEADS, PATCH_ENCODERS, VLAFusionConfig
from bvcf.checkpoint import (CHECKPOINT_NAME, RESULT_NAME, TrainingClock, atomic_save, clean_run_folder,  # noqa: F401
                             checkpoint_of, plain_config, resume_checkpoint)
from bvcf.cli import run_command
from bvcf.curves import point_episodes
from bvcf.envs import POLICY_CAMERA_SIZE
from bvcf.rollout import evaluate_policy
from bvcf.scaffold import scaffold_batch, task_scaffold, with_scaffold
from bvcf.seeds import DEMO_LEVEL_SEED_START, VALIDATION_SEEDS, check_not_test_seeds
from bvcf.files import atomic_write_json
from bvcf.tasks import setting_suffix, task_class
from bvcf.tasks.disturbances import PRESETS
from bvcf.tasks.experts import expert_revision
from bvcf.train_ppo import train_ppo
from bvcf.checkpoint import identity_label
from bvcf.registry import ABLATIONS, METHODS, NO_SCAFFOLD, build_policy, is_trainable, learns_online, method_config


@dataclass
class TrainConfig:
    task: str = "UR5eGrasp-v1"
    method: str = "bvcf"
    """what to train (bvcf.registry); ``--method NAME --help`` lists the options that apply to it"""
    no_uaaf: bool = False
    """ablation: fixed fusion weights 1/2"""
    no_gat_tf: bool = False
    """ablation: neither graph attention nor temporal memory (a concatenation MLP; the paper's w/o GAT-TF)"""
    no_graph_attention: bool = False
    """ablation: the nodes concatenated into the LSTM (temporal memory kept)"""
    no_temporal_memory: bool = False
    """ablation: graph attention on the current step alone (no LSTM)"""
    no_e2e: bool = False
    """ablation: the control losses' gradients stop at the visual features (perception learns from its own)"""
    no_scaffold: bool = False
    """train (and later evaluate) without the task scaffold (bvcf.scaffold): no hold, no privileged labels"""
    scaffold_parts: Optional[tuple[str, ...]] = None
    """the parts of the task scaffold to use (hold, goal, target_position, target_yaw_error); default: all the
    task offers"""
    camera_size: int = POLICY_CAMERA_SIZE
    objects: Optional[tuple[str, ...]] = None
    """tabletop-object tasks: draw the object from these only (a narrowed setting, for quick experiments; default:
    all), in demonstrations, DAgger rounds and the evaluation alike"""
    pose_scale: float = 1.0
    """tabletop-object tasks: scale of the object's placement ranges (0: the centre, yaw 0), likewise"""
    demos: Optional[int] = None
    """demonstration episodes: the first this many of the default file, collected or topped up first where it
    holds fewer (all the episodes of a --demo-path); default: the task's (TASK_BUDGETS)"""
    demo_path: Optional[Path] = None
    """one demonstration file instead of the default ones,
    demos/<task>-<camera_size>[-noise<n>]-<level>/trajectory.rgbd.pd_ee_delta_pose.physx_cpu.h5"""
    demo_levels: tuple[str, ...] = ("none", "moderate", "strong")
    """disturbance levels the demonstrations are drawn at, in shares of --demos (--demo-weights; equal by
    default); each level's episodes from its own seeds (bvcf.seeds.DEMO_LEVEL_SEED_START)"""
    demo_weights: Optional[tuple[float, ...]] = None
    """the weight of each of --demo-levels in --demos (``2 1 1``: half at the first level); default: equal"""
    demo_action_noise: float = 0.05
    """noise on the expert's commands while collecting (see bvcf.collect --action-noise)"""
    demo_yaw_noise: float = 0.0
    """noise on the expert's turn about the vertical while collecting (see bvcf.collect --yaw-noise)"""
    demo_hold_steps: int = 0
    """steps recorded after the expert's first success while collecting (see bvcf.collect --hold-steps)"""
    epochs: Optional[int] = None
    """passes over the demonstration steps, each step once as a supervised one (a window is one sample for a method
    that supervises one step of it, as Diffusion Policy's chunk); default: the task's (TASK_BUDGETS)"""
    batch_size: Optional[int] = None
    """windows per gradient step; default: the method's recipe (Diffusion Policy's 64), else 16"""
    window: int = 8
    """consecutive steps per window (the LSTM's horizon in training)"""
    lr: Optional[float] = None
    """the peak learning rate; default: the method's recipe (Diffusion Policy's 1e-4), else 3e-4"""
    lr_schedule: str = "cosine"
    """constant, or cosine: the rate rises linearly over the first 2% of a phase's steps, then decays to zero
    along a cosine (each DAgger phase again); a constant rate leaves the last weights wherever the noise of the
    last batches put them"""
    weight_average: float = 0.999
    """decay of the exponential moving average of the weights that the run evaluates, saves and hands on, reached
    after a warm-up (step n's rate is min(decay, (1 + n) / (10 + n))); 0: the last weights. A method that
    averages its own weights (Diffusion Policy) keeps its own"""
    # BVCF's options default to BVCFConfig's own values, so that the method's defaults have one home
    lambda_1: float = BVCFConfig.lambda_1
    lambda_2: float = BVCFConfig.lambda_2
    beta: float = BVCFConfig.beta
    joint_dropout: float = BVCFConfig.joint_dropout
    """BVCF and static attention: the probability that a training step's joint node is zeroed (BVCFConfig)"""
    relative_arm: bool = BVCFConfig.relative_arm
    """BVCF and static attention: the arm's state relative to the visual target estimate, not absolute
    (BVCFConfig.relative_arm)"""
    keypoint_cell: int = BVCFConfig.keypoint_cell
    """BVCF and static attention: image pixels per side of a cell of the keypoint grid, 4 or 2
    (BVCFConfig.keypoint_cell)"""
    estimate_refinement: bool = BVCFConfig.estimate_refinement
    """BVCF and static attention: the visual target estimate plus a regressed correction, with a Huber term in mm
    (BVCFConfig.estimate_refinement)"""
    relative_estimate: bool = BVCFConfig.relative_estimate
    """BVCF and static attention: the visual target estimate from the TCP and the seen offset of the target from
    keypoints that move with the TCP, which the camera's calibration error cancels out of
    (BVCFConfig.relative_estimate)"""
    horizontal_servo: bool = BVCFConfig.horizontal_servo
    """BVCF and static attention: the horizontal motion is the servo to the target estimate alone
    (BVCFConfig.horizontal_servo)"""
    aligned_descent: float = BVCFConfig.aligned_descent
    """BVCF and static attention: m, in closed loop a step down is held back by the servo's remaining error across,
    0 off (BVCFConfig.aligned_descent)"""
    contact_guard: float = BVCFConfig.contact_guard
    """BVCF and static attention: N, in closed loop a step down is held back by the wrist's contact force, 0 off
    (BVCFConfig.contact_guard)"""
    jam_wiggle: float = BVCFConfig.jam_wiggle
    """BVCF and static attention: degrees, while the contact guard holds the descent the arm turns to and fro
    about the vertical by about this much either side, 0 off (BVCFConfig.jam_wiggle)"""
    level_camera: bool = BVCFConfig.level_camera
    """BVCF and static attention: the wrist camera's reported rotation levelled by the horizontal surfaces its depth
    sees, before anything is back-projected (BVCFConfig.level_camera)"""
    delay_steps: int = BVCFConfig.delay_steps
    """BVCF and static attention: the action delay (control steps) the control branch's servo gain is designed for
    (BVCFConfig.delay_steps)"""
    inflight_commands: bool = BVCFConfig.inflight_commands
    """BVCF and static attention: the control node reads the commands of the last steps, still in flight under
    actuation delay (BVCFConfig.inflight_commands)"""
    white_balance: bool = WHITE_BALANCE
    """every method that reads the wrist RGB: the picture white-balanced by its grey world before it goes in
    (bvcf.model.perception.gray_world)"""
    image_encoder: str = DiffusionPolicyConfig.encoder
    """Diffusion Policy: its image encoder, resnet18 (the reference's) or small (DiffusionPolicyConfig.encoder)"""
    image_encoder_width: int = DiffusionPolicyConfig.encoder_width
    """Diffusion Policy: the ResNet-18's first-stage channels, a multiple of 16 (64 is ResNet-18's)"""
    state_token: bool = True
    """VLA fusion: a robot-state token beside the image and instruction tokens, the inputs every learned method
    gets (off: OpenVLA's own, image and instruction)"""
    action_chunk: int = VLAFusionConfig.chunk
    """VLA fusion: actions predicted at once and executed before the next prediction (1: one action a step)"""
    state_dropout: float = VLAFusionConfig.state_dropout
    """VLA fusion: the share of training samples whose state token is hidden, in [0, 1)"""
    action_head: str = VLAFusionConfig.action_head
    """VLA fusion: bins (OpenVLA's 256-way classification per dimension) or l1 (OpenVLA-OFT's continuous
    regression)"""
    patch_encoder: str = VLAFusionConfig.patch_encoder
    """VLA fusion: linear (ViT's linear map of each patch) or conv (a small convolutional stem, Octo's)"""
    augment_shift: int = 3
    """pixels of random shift of the wrist RGB-D"""
    augment_gain: float = 0.2
    """relative range of the random brightness of the training images, in [0, 1) (bvcf.data.dataset.augment)"""
    augment_color: float = 0.0
    """relative range of each colour channel's random gain, a coloured light, in [0, 1)"""
    augment_sensor_noise: float = 0.0
    """each training window's depth and wrist wrench get strong's sensor noise times U[0, this] on top of what
    they carry (bvcf.data.dataset.noisier_sensors), so that the sensors' noise does not tell a demonstration's
    level; 0: off"""
    augment_shading: float = 0.0
    """largest relative brightness change of a random linear ramp across the image, a tilted light, in [0, 1)"""
    augment_roll: float = 0.0
    """degrees, in [0, 45]: each training window's wrist picture is turned about the line of sight by U[-this,
    this], the extrinsics and labels kept (bvcf.data.dataset.rolled), as a camera turned on its mount shows the
    scene; strong turns each camera by 3 degrees about a random axis. 0: off"""
    augment_turn: float = 0.0
    """degrees, in [0, 45]: each training window's wrist picture is the one the camera turned on its mount by
    U[0, this] about a random axis takes (bvcf.data.dataset.turned), the extrinsics and labels kept, as strong's
    calibration error turns each camera by 3 degrees: a tilt moves the whole picture, which a head that reads
    where things lie in the image takes for a moved target. 0: off"""
    augment_calibration: tuple[float, float] = (0.0, 0.0)
    """DEGREES MM: each training window of every phase reports its camera extrinsics turned by up to DEGREES about a
    random axis and moved by up to MM, the picture unchanged (bvcf.data.dataset.miscalibrated), as strong's
    calibration error (3 degrees, 8 mm) does; --dagger-augment-calibration, where given, replaces it in the DAgger
    phases. A turned camera moves the difference of two back-projected points by its angle times their distance,
    so this trains an estimate from points near each other. 0 0: none"""
    seed: int = 0
    device: str = "cpu"
    run_dir: Path = Path("runs/train")
    checkpoint_every: int = 200
    eval_every: int = 0
    """evaluate every this many epochs of each training phase, the end of each phase before the last included
    (0: only at the end)"""
    eval_episodes: int = 100
    workers: int = 1
    """CPU worker processes that collect the demonstrations and run the evaluation's episodes side by side (the
    same episodes as one process gives); where the CPU renderer already spreads over every core, more workers
    gain nothing"""
    eval_seed_start: int = VALIDATION_SEEDS.start
    """the end-of-training (and --eval-every) evaluation's seeds start here: validation seeds (bvcf.seeds), apart
    from the demonstrations' and from the test seeds of the published tables"""
    allow_test_seeds: bool = False
    """let the training-time evaluation use test seeds (refused otherwise: they serve the published tables only)"""
    resume: bool = False
    """go on with the run in --run-dir"""
    overwrite: bool = False
    """replace the run in --run-dir (without it, a folder holding a run is refused)"""
    rl_frames: int = RLPPOConfig.total_frames
    """rl_ppo: the sample budget, simulator steps"""
    rl_frames_per_batch: int = RLPPOConfig.frames_per_batch
    """rl_ppo: steps collected per PPO update"""
    rl_num_envs: int = RLPPOConfig.num_envs
    """rl_ppo: envs collecting side by side, one process each"""
    rl_gamma: float = RLPPOConfig.gamma
    """rl_ppo: the discount (ManiSkill's PPO baseline's)"""
    rl_gae_lambda: float = RLPPOConfig.gae_lambda
    """rl_ppo: GAE's lambda (ManiSkill's PPO baseline's)"""
    rl_eval_every: int = 0
    """rl_ppo: evaluate during training after the update that passes each multiple of this many frames, on a
    quarter of --eval-episodes (the learning curve's points; 0: only at the end)"""
    dagger_rounds: Optional[int] = None
    """DAgger: after training, this many rounds of rolling the policy out, labelling the states it visits with
    the privileged expert's commands (bvcf.data.dagger), and training on everything so far; default: the task's
    (TASK_BUDGETS; 0 for a method that learns online)"""
    dagger_episodes: int = 30
    """episodes rolled out per DAgger round"""
    dagger_epochs: int = 20
    """passes over the aggregated data after each DAgger round"""
    dagger_level: Optional[str] = None
    """disturbance level the DAgger rounds roll out at (none, moderate, strong); default: the task's own. At
    strong the rounds label the states that pushes, delay and a bad picture lead the policy into"""
    dagger_lr: Optional[float] = None
    """the peak learning rate of each DAgger phase, whose cosine schedule starts again there; default: --lr. A
    lower one fine-tunes a converged policy on the labels instead of training it afresh"""
    dagger_labels: str = "commands"
    """what a DAgger round's states teach: ``commands``, the expert's command (the action loss) and the task
    scaffold's labels; ``targets``, the scaffold's labels alone (the target estimate and the yaw), the action
    loss left to the demonstrations, for a policy whose control is right and whose picture of the target fails
    on the states it reaches itself (the expert's commands there are what earlier rounds were hurt by)"""
    dagger_augment_calibration: tuple[float, float] = (0.0, 0.0)
    """DEGREES MM: each training window of the DAgger phases reports its camera extrinsics turned by up to DEGREES
    about a random axis and moved by up to MM, the picture unchanged (bvcf.data.dataset.miscalibrated), as the
    task's calibration error does; 0 0: none. It trains what back-projects the picture to meet a camera whose
    reported pose is wrong"""
    dagger_from: Optional[Path] = None
    """the checkpoint of a finished run of the same command without DAgger: the rounds start from it, and its
    learning curve is carried over, instead of training the demonstrations' phase again"""
    stop_after_steps: Optional[int] = None
    """end this invocation (checkpointed) once this many steps are done; --resume goes on"""


DAGGER_LABELS = ("commands", "targets")
"""the values of --dagger-labels"""

TASK_BUDGETS = {"UR5eGrasp-v1": dict(demos=150, epochs=100, dagger_rounds=1),
                "UR5ePegInsertion-v1": dict(demos=4000, epochs=20, dagger_rounds=0),
                "UR5eDynamicOps-v1": dict(demos=250, epochs=50, dagger_rounds=0)}
"""the demonstration budget of each task where --demos, --epochs and --dagger-rounds are not given, the same for
every method that learns from demonstrations (grasp's on validation seeds; the others' under the old protocol:
docs/protocol.md, docs/experiments.md)"""
DEFAULT_BUDGET = dict(demos=150, epochs=100, dagger_rounds=0)
"""the budget of a task not in TASK_BUDGETS"""
DEFAULT_RECIPE = dict(lr=3e-4, batch_size=16)
"""--lr and --batch-size where neither the command line nor the method's ``training_defaults`` give them"""


def phase_calibration(config: TrainConfig, phase: int) -> tuple[float, float]:
    """(degrees, mm): the calibration error phase ``phase``'s training windows report (0: the demonstrations')."""
    if phase and any(config.dagger_augment_calibration):
        return tuple(config.dagger_augment_calibration)
    return tuple(config.augment_calibration)


def lighting_augmentation(config: TrainConfig) -> dict[str, float]:
    """The lighting ranges of ``augment`` a run trains with (--augment-gain, --augment-color, --augment-shading)."""
    return dict(gain=config.augment_gain, color=config.augment_color, shading=config.augment_shading)


DEFAULT_LIGHTING = lighting_augmentation(TrainConfig)
"""the default lighting augmentation, which leaves a run's identity as it was before the option existed"""


def with_task_budget(config: TrainConfig) -> TrainConfig:
    """``config`` with --demos, --epochs and --dagger-rounds, where not given, from the task's budget (no DAgger
    for a method that learns online), and --lr and --batch-size from the method's recipe."""
    budget = dict(TASK_BUDGETS.get(config.task, DEFAULT_BUDGET))
    if learns_online(config.method):
        budget["dagger_rounds"] = 0
    recipe = METHODS[config.method][1].training_defaults if config.method in METHODS else {}
    budget.update({name: recipe.get(name, value) for name, value in DEFAULT_RECIPE.items()})
    return dataclasses.replace(config, **{name: value for name, value in budget.items()
                                          if getattr(config, name) is None})


def policy_fields(config: TrainConfig) -> dict:
    task = task_class(config.task)
    # each method keeps the fields it has: the task's sentence (VLA), its goal input, image size, ...
    fields = {field: getattr(config, option) for option, field in METHOD_OPTIONS.items()}
    scaffold = run_scaffold(config)
    fields.update(memory=config.window, instruction=task.instruction, image_size=config.camera_size,
                  task=config.task, goal=task_scaffold(config.task).goal,
                  yaw_period=0.0 if scaffold is None else scaffold.yaw_period,
                  minibatch=min(250, config.rl_frames_per_batch))
    for switch, changes in ABLATIONS.items():
        if getattr(config, switch):
            fields.update(changes)
    return fields


METHOD_OPTIONS = {"lambda_1": "lambda_1", "lambda_2": "lambda_2", "beta": "beta", "rl_frames": "total_frames",
                  "rl_frames_per_batch": "frames_per_batch", "rl_num_envs": "num_envs", "rl_gamma": "gamma",
                  "rl_gae_lambda": "gae_lambda", "state_token": "state_token",
                  "joint_dropout": "joint_dropout", "relative_arm": "relative_arm", "keypoint_cell": "keypoint_cell",
                  "estimate_refinement": "estimate_refinement", "horizontal_servo": "horizontal_servo",
                  "relative_estimate": "relative_estimate", "aligned_descent": "aligned_descent",
                  "contact_guard": "contact_guard", "jam_wiggle": "jam_wiggle",
                  "level_camera": "level_camera",
                  "delay_steps": "delay_steps", "inflight_commands": "inflight_commands",
                  "white_balance": "white_balance", "image_encoder": "encoder",
                  "image_encoder_width": "encoder_width", "action_chunk": "chunk", "state_dropout": "state_dropout",
                  "action_head": "action_head", "patch_encoder": "patch_encoder"}
"""options of one method family -> the method config field each sets (an option applies to the methods whose config
has the field)"""
DEMONSTRATION_OPTIONS = ("demos", "demo_path", "demo_levels", "demo_weights", "demo_action_noise", "demo_yaw_noise",
                         "demo_hold_steps",
                         "epochs", "batch_size", "window", "augment_shift", "augment_gain",
                         "augment_color", "augment_shading", "augment_sensor_noise", "augment_roll",
                         "augment_turn", "augment_calibration", "dagger_rounds", "dagger_episodes",
                         "dagger_epochs", "dagger_level", "dagger_lr", "dagger_labels", "dagger_augment_calibration",
                         "dagger_from", "no_scaffold", "scaffold_parts", "lr_schedule", "weight_average",
                         "eval_every")
"""options of learning from demonstrations, which a method that learns in the simulator has no use for"""
SIMULATOR_OPTIONS = {"epochs": "rl_frames", "eval_every": "rl_eval_every"}
"""options of learning from demonstrations -> their counterpart for a method that learns in the simulator"""


def options_not_for(method: str) -> dict[str, list[str]]:
    """The TrainConfig options ``method`` has no use for -> the methods they are for (empty: the methods that learn
    from demonstrations)."""
    fields = {f.name for f in dataclasses.fields(METHODS[method][0])}
    hidden: dict[str, list[str]] = {}
    for name, target in METHOD_OPTIONS.items():
        if target not in fields:
            hidden[name] = [m for m in METHODS if target in {f.name for f in dataclasses.fields(METHODS[m][0])}]
    if method != "bvcf":
        hidden.update({name: ["bvcf"] for name in (*ABLATIONS, NO_SCAFFOLD)})
    if learns_online(method):
        hidden.update({name: [] for name in DEMONSTRATION_OPTIONS})
    else:
        hidden.update({counterpart: [m for m in METHODS if learns_online(m)]
                       for counterpart in SIMULATOR_OPTIONS.values() if counterpart not in METHOD_OPTIONS})
    return hidden


def check_options_apply(config: TrainConfig) -> None:
    """A ValueError for an option set away from its default that the chosen method does not use (``--method dvs
    --beta 2`` would otherwise change nothing)."""
    defaults = TrainConfig()
    for name, users in options_not_for(config.method).items():
        if getattr(config, name) == getattr(defaults, name):
            continue
        if not users:
            counterpart = SIMULATOR_OPTIONS.get(name)
            hint = f" (its counterpart for {config.method}: --{counterpart.replace('_', '-')})" if counterpart else ""
            raise ValueError(f"--{name.replace('_', '-')}: {config.method} learns in the simulator from rewards, "
                             f"not from demonstrations; the option is for "
                             f"{', '.join(m for m in METHODS if METHODS[m][1].learns == 'offline')}{hint}")
        raise ValueError(f"--{name.replace('_', '-')} does not apply to --method {config.method}; it is an "
                         f"option of {', '.join(users)}")


def method_command_line(method: str) -> type:
    """TrainConfig as the command line of one method: the options it has no use for are hidden from ``--help``
    and refused by the parser, so ``--method dvs --help`` lists what DVS takes."""
    if method not in METHODS:
        return TrainConfig  # check_config names the valid methods
    hints = typing.get_type_hints(TrainConfig)
    defaults = TrainConfig()
    hidden = [(name, Annotated[hints[name], tyro.conf.Suppress], dataclasses.field(default=getattr(defaults, name)))
              for name in options_not_for(method)]
    cli = dataclasses.make_dataclass(f"TrainConfig_{method}", hidden, bases=(TrainConfig,))
    cli.__doc__ = f"Train --method {method}: the options that apply to it."
    return cli


def chosen_method(args: list[str]) -> str:
    """The ``--method`` of a command line (the default where it has none)."""
    for k, arg in enumerate(args):
        if arg == "--method" and k + 1 < len(args):
            return args[k + 1]
        if arg.startswith("--method="):
            return arg.split("=", 1)[1]
    return TrainConfig.method


class LossModule(nn.Module):
    """Wraps ``policy.loss`` as a forward call, so that DDP sees the computation it must synchronise."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, batch):
        return self.policy.loss(batch)


def level_episodes(total: int, weights: tuple[float, ...]) -> list[int]:
    """``total`` episodes split in proportion to ``weights``, each share rounded down and the remainder given to
    the largest fractions (the first shares on a tie), so that the shares sum to ``total``."""
    exact = [total * w / sum(weights) for w in weights]
    shares = [int(x) for x in exact]
    for k in sorted(range(len(exact)), key=lambda k: (shares[k] - exact[k], k))[:total - sum(shares)]:
        shares[k] += 1
    return shares


def demo_shares(config: TrainConfig) -> list[tuple[Optional[str], Optional[int], Path]]:
    """(disturbance level, episodes, file) of each share of the training demonstrations: one per level of
    ``--demo-levels`` by default, or the one ``--demo-path`` (all its episodes, at the level it was collected)."""
    if config.demo_path is not None:
        return [(None, None, Path(config.demo_path))]
    collect_config = CollectConfig(task=config.task, obs_mode="rgbd", camera_size=config.camera_size)
    noise = f"-noise{config.demo_action_noise:g}" if config.demo_action_noise > 0 else ""
    noise += f"-yawnoise{config.demo_yaw_noise:g}" if config.demo_yaw_noise > 0 else ""
    hold = f"-hold{config.demo_hold_steps}" if config.demo_hold_steps else ""
    revision = f"-expert{expert_revision(config.task)}" if expert_revision(config.task) > 1 else ""
    setting = setting_suffix(task_options(config)) + hold + revision
    levels = config.demo_levels
    shares = []
    for level, episodes in zip(levels, level_episodes(config.demos, config.demo_weights or (1.0,) * len(levels))):
        folder = f"{config.task}-{config.camera_size}{noise}{setting}-{level}"
        shares.append((level, episodes, Path("demos") / folder / f"{trajectory_stem(collect_config)}.h5"))
    return [share for share in shares if share[1] > 0]


def demo_collections(config: TrainConfig) -> list[CollectConfig]:
    """The collection that fills (or tops up) each share's folder of the default demonstrations, one per level;
    none for a ``--demo-path``, which is used as it is."""
    if config.demo_path is not None:
        return []
    return [CollectConfig(task=config.task, episodes=episodes, obs_mode="rgbd", disturbance=level,
                          seed_start=DEMO_LEVEL_SEED_START[level], camera_size=config.camera_size, out=path.parent,
                          action_noise=config.demo_action_noise, yaw_noise=config.demo_yaw_noise,
                          hold_steps=config.demo_hold_steps,
                          objects=config.objects, pose_scale=config.pose_scale, num_envs=config.workers)
            for level, episodes, path in demo_shares(config)]


def ensure_demonstrations(config: TrainConfig) -> list[Path]:
    """The demonstration files; by default each level's collected, or topped up to its share, first."""
    for collection in demo_collections(config):
        collect(collection)
    return [path for _, _, path in demo_shares(config)]


def load_shares(config: TrainConfig):
    """Every share's steps in one TensorDict, episode ids made unique over the shares."""
    parts = []
    for _, episodes, path in demo_shares(config):
        steps = load_demonstrations(path, config.task, episodes)
        if parts:
            steps["episode"] += int(parts[-1]["episode"].max()) + 1
        parts.append(steps)
    return torch.cat(parts) if len(parts) > 1 else parts[0]


RUN_OUTPUTS = (CHECKPOINT_NAME, RESULT_NAME, "tb", "recordings", "dagger")
"""what a run leaves in its folder"""


def prepare_run_folder(config: TrainConfig) -> Path:
    """The run folder, made ready: a folder that holds a run is refused unless ``--resume`` (go on with
    it) or ``--overwrite`` (its outputs are deleted); temporary files of a killed run are removed."""
    import shutil

    run_dir = Path(config.run_dir)
    if config.resume and config.overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    held = [name for name in RUN_OUTPUTS if (run_dir / name).exists()]
    if held and not (config.resume or config.overwrite):
        raise FileExistsError(f"{run_dir} holds a run ({', '.join(held)}); pass --resume to go on with it, "
                              f"--overwrite to replace it, or choose another --run-dir")
    if held and config.overwrite:
        for name in held:
            target = run_dir / name
            shutil.rmtree(target) if target.is_dir() else target.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    clean_run_folder(run_dir)
    return run_dir


def phase_zero_checkpoint(path: Path, identity: dict) -> dict:
    """The checkpoint ``--dagger-from`` names, refused unless it is of this run's command without DAgger."""
    without_dagger = {key: value for key, value in identity.items() if key != "dagger"}
    return checkpoint_of(path, without_dagger,
                         lambda difference: f"--dagger-from {path} is not this command without DAgger ({difference})")


def carry_learning_curve(source: Path, target: Path) -> None:
    """The TensorBoard events of the run DAgger starts from, copied so that the new run's curve begins with them."""
    import shutil

    if source.is_dir() and not target.exists():
        shutil.copytree(source, target)


def run_scaffold(config: TrainConfig):
    """The task scaffold a run learns and acts in (bvcf.scaffold): what the task tells every method alike, the
    parts of ``--scaffold-parts`` only where given; None with ``--no-scaffold`` (the row that measures it)."""
    if config.no_scaffold:
        return None
    scaffold = task_scaffold(config.task)
    return scaffold if config.scaffold_parts is None else scaffold.restricted(config.scaffold_parts)


LR_SCHEDULES = ("constant", "cosine")
WARMUP_SHARE = 0.02
"""the share of a phase's steps over which the cosine schedule's rate rises to --lr"""


def lr_factor(schedule: str, step: int, steps: int) -> float:
    """The multiple of --lr at ``step`` (0-based) of a phase of ``steps`` steps."""
    if schedule == "constant":
        return 1.0
    warmup = max(1, int(WARMUP_SHARE * steps))
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1.0 + math.cos(math.pi * (step - warmup) / max(1, steps - warmup)))


class WeightAverage:
    """An exponential moving average of a policy's parameters and buffers (torch.optim.swa_utils), which is what
    a run evaluates and saves; ``swapped_in`` lends the average to the live policy for a rollout (DAgger,
    evaluation) and gives the live weights back after."""

    def __init__(self, policy: nn.Module, decay: float):
        from torch.optim.swa_utils import AveragedModel

        @torch.no_grad()
        def blend(averaged: list, current: list, n_averaged: torch.Tensor) -> None:
            # the warm-up of diffusers' EMAModel: early on the average follows the weights, as a short run needs
            rate = min((1 + float(n_averaged)) / (10 + float(n_averaged)), decay)
            if torch.is_floating_point(averaged[0]):  # one foreach kernel per dtype group, not one per tensor
                torch._foreach_lerp_(averaged, current, 1 - rate)
            else:
                for mean, value in zip(averaged, current):
                    mean.copy_(mean * rate + value * (1 - rate))

        self.policy = policy
        self.average = AveragedModel(policy, multi_avg_fn=blend, use_buffers=True)

    def update(self) -> None:
        self.average.update_parameters(self.policy)

    def state_dict(self) -> dict:
        return self.average.module.state_dict()

    def load(self, averaged: dict, n_averaged: int) -> None:
        self.average.module.load_state_dict(averaged)
        self.average.n_averaged.fill_(n_averaged)

    @property
    def n_averaged(self) -> int:
        return int(self.average.n_averaged)

    @contextlib.contextmanager
    def swapped_in(self):
        live = {k: v.clone() for k, v in self.policy.state_dict().items()}
        self.policy.load_state_dict(self.state_dict())
        try:
            yield
        finally:
            self.policy.load_state_dict(live)


def acting_with(average: Optional[WeightAverage]):
    """The context a rollout during training runs in: the weight average lent to the policy, if there is one."""
    return average.swapped_in() if average is not None else contextlib.nullcontext()


def build_actor(config: TrainConfig, policy_config, scaffold):
    """(the policy that learns, the policy that acts in the simulator: it inside the scaffold)."""
    policy = build_policy(config.method, policy_config).to(config.device)
    return policy, with_scaffold(policy, scaffold)


def refuse_unless_method_can(method: str, capability: str, why: str) -> None:
    """Refused (``why``, then the methods that can) unless ``method``'s policy class has the ``capability``
    ClassVar of :class:`bvcf.policy_interface.Policy` set; a method not registered is left to its own check."""
    if method in METHODS and not getattr(METHODS[method][1], capability):
        raise ValueError(f"{why}: {', '.join(m for m in METHODS if getattr(METHODS[m][1], capability))}")


def check_config(config: TrainConfig) -> None:
    """Every field in its valid range (ValueError naming it), before anything runs."""
    task_class(config.task)
    task_options(config)
    if not is_trainable(config.method):
        raise ValueError(f"{config.method} has nothing to train (no learned parameters); evaluate it directly")
    check_options_apply(config)
    config = with_task_budget(config)
    for name, low in (("camera_size", 8), ("demos", 1), ("epochs", 1), ("batch_size", 1), ("window", 1),
                      ("checkpoint_every", 1), ("rl_frames", 1), ("rl_frames_per_batch", 1), ("rl_num_envs", 1)):
        if getattr(config, name) < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(config, name)}")
    for name, choices in (("image_encoder", IMAGE_ENCODERS), ("action_head", ACTION_HEADS),
                          ("patch_encoder", PATCH_ENCODERS), ("lr_schedule", LR_SCHEDULES),
                          ("dagger_labels", DAGGER_LABELS)):
        if getattr(config, name) not in choices:
            raise ValueError(f"--{name.replace('_', '-')} must be one of {', '.join(choices)}, got "
                             f"{getattr(config, name)!r}")
    if config.image_encoder_width < 16 or config.image_encoder_width % 16:
        raise ValueError(f"--image-encoder-width must be a multiple of 16, got {config.image_encoder_width}")
    if config.action_chunk < 1:
        raise ValueError(f"--action-chunk must be >= 1, got {config.action_chunk}")
    for name in ("rl_gamma", "rl_gae_lambda"):
        if not 0 < getattr(config, name) <= 1:
            raise ValueError(f"--{name.replace('_', '-')} must be in (0, 1], got {getattr(config, name)}")
    if not 0 <= config.state_dropout < 1:
        raise ValueError(f"--state-dropout must be in [0, 1), got {config.state_dropout}")
    if not 0 <= config.weight_average < 1:
        raise ValueError(f"--weight-average must be in [0, 1) (0: the last weights), got {config.weight_average}")
    if config.dagger_rounds:
        if learns_online(config.method):
            raise ValueError(f"--dagger-rounds: {config.method} learns in the simulator from rewards, not from "
                             f"labelled demonstrations")
        check_labellable(config.task)
    if config.dagger_level is not None and config.dagger_level not in PRESETS:
        raise ValueError(f"--dagger-level must be one of {', '.join(PRESETS)}, got {config.dagger_level!r}")
    if config.dagger_lr is not None and not (config.dagger_lr > 0 and math.isfinite(config.dagger_lr)):
        raise ValueError(f"--dagger-lr must be a finite number > 0, got {config.dagger_lr}")
    if config.dagger_labels != "commands":
        if not config.dagger_rounds:
            raise ValueError(f"--dagger-labels {config.dagger_labels} is what DAgger rounds teach: give "
                             "--dagger-rounds >= 1")
        refuse_unless_method_can(config.method, "masks_action_labels",
                                 f"--dagger-labels {config.dagger_labels}: {config.method}'s loss has no term to "
                                 "learn a state's labels without its command; methods whose loss has")
    check_calibration("--augment-calibration", config.augment_calibration)
    if any(config.augment_calibration):
        refuse_unless_method_can(config.method, "reads_extrinsics",
                                 f"--augment-calibration: {config.method} does not read the camera extrinsics, so a "
                                 "calibration error changes nothing it does; methods that read them")
    check_calibration("--dagger-augment-calibration", config.dagger_augment_calibration)
    if any(config.dagger_augment_calibration):
        if not config.dagger_rounds:
            raise ValueError("--dagger-augment-calibration augments the DAgger phases' training: give "
                             "--dagger-rounds >= 1")
        refuse_unless_method_can(config.method, "reads_extrinsics",
                                 f"--dagger-augment-calibration: {config.method} does not read the camera "
                                 "extrinsics, so a calibration error changes nothing it does; methods that read them")
    if config.dagger_from is not None:
        if not config.dagger_rounds:
            raise ValueError("--dagger-from starts DAgger rounds from a finished run: give --dagger-rounds >= 1")
        if not Path(config.dagger_from).is_file():
            raise FileNotFoundError(f"--dagger-from {config.dagger_from}: no such file")
    for name in ("dagger_episodes", "dagger_epochs", "workers"):
        if getattr(config, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(config, name)}")
    for name in ("eval_episodes", "eval_every", "rl_eval_every", "augment_shift", "seed", "lambda_1", "lambda_2",
                 "beta", "dagger_rounds"):
        if not getattr(config, name) >= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(config, name)}")
    check_lighting({f"--augment-{name}": value for name, value in lighting_augmentation(config).items()})
    if not 0 <= config.augment_sensor_noise <= 10:
        raise ValueError(f"--augment-sensor-noise must be in [0, 10] (1: strong's sensor noise at most), got "
                         f"{config.augment_sensor_noise}")
    for name in ("roll", "turn"):
        if not 0 <= getattr(config, f"augment_{name}") <= 45:
            raise ValueError(f"--augment-{name} must be in [0, 45] degrees, got {getattr(config, f'augment_{name}')}")
    if not config.allow_test_seeds:
        check_not_test_seeds(config.eval_seed_start, config.eval_episodes)
    if not (config.lr > 0 and math.isfinite(config.lr)):
        raise ValueError(f"--lr must be a finite number > 0, got {config.lr}")
    if not 0 <= config.demo_action_noise <= 1:
        raise ValueError(f"--demo-action-noise must be in [0, 1], got {config.demo_action_noise}")
    if not 0 <= config.demo_yaw_noise <= 1:
        raise ValueError(f"--demo-yaw-noise must be in [0, 1], got {config.demo_yaw_noise}")
    if config.demo_path is not None and not Path(config.demo_path).is_file():
        raise FileNotFoundError(f"--demo-path {config.demo_path}: no such file")
    if config.scaffold_parts is not None:
        if config.no_scaffold:
            raise ValueError("--no-scaffold and --scaffold-parts exclude each other")
        task_scaffold(config.task).restricted(config.scaffold_parts)
    unknown = [level for level in config.demo_levels if level not in DEMO_LEVEL_SEED_START]
    if unknown or not config.demo_levels or len(set(config.demo_levels)) != len(config.demo_levels):
        raise ValueError(f"--demo-levels {' '.join(config.demo_levels) or '(none)'}: give distinct levels of "
                         f"{', '.join(DEMO_LEVEL_SEED_START)}")
    if config.demo_weights is not None and (len(config.demo_weights) != len(config.demo_levels)
                                            or not all(w > 0 for w in config.demo_weights)):
        raise ValueError(f"--demo-weights {' '.join(map(str, config.demo_weights))}: give one weight > 0 for each "
                         f"of --demo-levels {' '.join(config.demo_levels)}")


def train(config: TrainConfig) -> dict:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if config.device.startswith("cuda") else "gloo")
    main_rank = rank == 0
    check_config(config)
    config = with_task_budget(config)
    run_dir = prepare_run_folder(config) if main_rank else Path(config.run_dir)
    checkpoint_path = run_dir / CHECKPOINT_NAME
    policy_config = method_config(config.method, **policy_fields(config))
    identity = dict(method=config.method, task=config.task, camera_size=config.camera_size,
                    policy=dataclasses.asdict(policy_config))
    setting = task_options(config)
    if setting:  # a narrowed setting is another experiment; the task's own keeps the identity it had
        identity["setting"] = setting
    if config.dagger_rounds:
        identity["dagger"] = dict(rounds=config.dagger_rounds, episodes=config.dagger_episodes,
                                  epochs=config.dagger_epochs)
        if config.dagger_level is not None:
            identity["dagger"]["level"] = config.dagger_level
        if config.dagger_lr is not None:
            identity["dagger"]["lr"] = config.dagger_lr
        if config.dagger_labels != "commands":
            identity["dagger"]["labels"] = config.dagger_labels
        if any(config.dagger_augment_calibration):
            identity["dagger"]["augment_calibration"] = list(config.dagger_augment_calibration)
    if learns_online(config.method):  # from the simulator, not from demonstrations
        return train_ppo(config, run_dir, identity, policy_config, setting)
    scaffold = run_scaffold(config)
    identity["scaffold"] = scaffold is not None
    if scaffold is not None and config.scaffold_parts is not None:
        identity["scaffold_parts"] = list(scaffold.parts)
    lighting = lighting_augmentation(config)
    if lighting != DEFAULT_LIGHTING:  # the images' lighting is part of the data; the default keeps its identity
        identity["lighting_augmentation"] = lighting
    if config.augment_sensor_noise > 0:  # the sensors' noise is part of the data too
        identity["sensor_noise_augmentation"] = config.augment_sensor_noise
    if config.augment_roll > 0:  # so is the pictures' turn
        identity["roll_augmentation"] = config.augment_roll
    if config.augment_turn > 0:  # and the camera's turn on its mount
        identity["turn_augmentation"] = config.augment_turn
    if any(config.augment_calibration):  # and what the reported extrinsics say
        identity["calibration_augmentation"] = list(config.augment_calibration)
    shares = demo_shares(config)
    identity["demonstrations"] = [dict(level=level, episodes=episodes) for level, episodes, _ in shares]
    if config.demo_yaw_noise > 0 and config.demo_path is None:  # other episodes than the default's
        identity["demonstration_yaw_noise"] = config.demo_yaw_noise

    paths = [path for _, _, path in shares]
    collect_started = time.monotonic()
    if main_rank:
        ensure_demonstrations(config)
    collect_wall = time.monotonic() - collect_started  # ~0 where the files already held enough episodes
    if world > 1:
        dist.barrier()
    # a default file may hold more than its share (collected for a longer run): the first episodes of it
    steps = scaffold_batch(load_shares(config), scaffold)

    torch.manual_seed(config.seed + rank)
    policy, actor = build_actor(config, policy_config, scaffold)
    missing = [k for k in policy.required_keys if k not in steps["observation"].keys()]
    if missing:
        raise ValueError(f"{config.method} needs the observation keys {', '.join(missing)}, which "
                         f"{', '.join(map(str, paths))} lack; they have "
                         f"{', '.join(sorted(steps['observation'].keys()))}")
    loss_module = LossModule(policy)
    if world > 1:
        # static: the same parameters take part in every step, some of them never (a switched-off term's)
        loss_module = nn.parallel.DistributedDataParallel(loss_module, static_graph=True)
    policy.fit_to_data(steps)  # dataset statistics the method keeps (normalisation, action ranges, bins)
    optimizer = policy.optimizer(config.lr)
    average = WeightAverage(policy, config.weight_average) \
        if config.weight_average > 0 and not policy.averages_own_weights else None
    augment_generator = torch.Generator().manual_seed(config.seed * 1000 + rank)
    window = policy.window or config.window  # a method may need longer windows (action chunks)
    step, resumed, from_phase_zero = 0, None, False
    checkpoint = None
    if config.resume and checkpoint_path.exists():
        checkpoint = resume_checkpoint(checkpoint_path, identity)
    elif config.dagger_from is not None:
        checkpoint = phase_zero_checkpoint(Path(config.dagger_from), identity)
        from_phase_zero = True
        if main_rank:
            carry_learning_curve(Path(config.dagger_from).parent / "tb", run_dir / "tb")
    if checkpoint is not None:
        policy.load_state_dict(checkpoint.get("live_model", checkpoint["model"]))
        if average is not None:
            average.load(checkpoint["model"], checkpoint["n_averaged"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        torch.set_rng_state(checkpoint["rng"][rank] if rank < len(checkpoint["rng"]) else checkpoint["rng"][0])
        augment_generator.set_state(checkpoint["augment_rng"])
        step = checkpoint["step"]
        resumed = checkpoint
    clock = TrainingClock(resumed)
    if resumed is not None:  # the demonstrations an earlier invocation (or --dagger-from's run) collected
        collect_wall += float(resumed.get("collect_wall_s") or 0.0)

    writer = None
    if main_rank:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"))
    last_good = step
    # phase 0 learns from the demonstrations; phase r >= 1 from them and DAgger rounds 1..r
    datasets, phase_start, total_steps, stopped = [steps], 0, 0, False
    for phase in range(config.dagger_rounds + 1):
        if phase > 0:  # reached only once the previous phase's training is done
            if main_rank:
                with acting_with(average):
                    collect_round(actor, config.task, run_dir, phase, config.dagger_episodes, config.camera_size,
                                  config.device, disturbance=config.dagger_level, task_options=setting)
                print(f"DAgger round {phase}: {config.dagger_episodes} episodes labelled in "
                      f"{round_file(run_dir, phase)}")
            if world > 1:
                dist.barrier()
            labelled = scaffold_batch(load_demonstrations(round_file(run_dir, phase), config.task), scaffold)
            # episode ids are per file; make them unique over the aggregate, as windows and padding go by them
            labelled["episode"] += int(datasets[-1]["episode"].max()) + 1
            if config.dagger_labels == "targets":  # the round's commands stay out of the action loss
                for part in datasets:
                    if "action_labelled" not in part.keys():
                        part["action_labelled"] = torch.ones(len(part), dtype=torch.bool)
                labelled["action_labelled"] = torch.zeros(len(labelled), dtype=torch.bool)
            datasets.append(labelled)
        buffer = None  # the previous phase's storage goes before this phase's is filled
        buffer = window_buffer(datasets, window, config.batch_size, policy.padding)
        aggregated_steps = sum(len(part) for part in datasets)
        steps_per_epoch = max(1, aggregated_steps // (config.batch_size * (policy.supervised_steps or window)))
        phase_steps = (config.epochs if phase == 0 else config.dagger_epochs) * steps_per_epoch
        phase_end = phase_start + phase_steps
        total_steps = phase_end
        if phase == 0 and from_phase_zero and step != phase_end:
            raise ValueError(f"--dagger-from {config.dagger_from}: its training stopped at step {step}, not at the "
                             f"end of the demonstrations' phase ({phase_end} steps); finish that run first")
        peak_lr = config.lr if phase == 0 or config.dagger_lr is None else config.dagger_lr
        end = phase_end if config.stop_after_steps is None else min(phase_end, config.stop_after_steps)
        progress = tqdm(total=phase_steps, initial=min(max(step - phase_start, 0), phase_steps),
                        desc=f"train {config.method} {config.task}" + (f" DAgger {phase}" if phase else ""),
                        disable=not main_rank or step >= phase_end)
        while step < end:
            batch = buffer.sample().reshape(config.batch_size, window).to(config.device)
            batch["observation"] = augment(batch["observation"], config.augment_shift, augment_generator, **lighting,
                                           calibration=phase_calibration(config, phase),
                                           sensor_noise=config.augment_sensor_noise, roll=config.augment_roll,
                                           turn=config.augment_turn)
            terms = loss_module(batch)
            for name, value in terms.items():
                if not torch.isfinite(value):
                    raise FloatingPointError(f"{name} is {float(value.detach())} at step {step}; stopped. The last "
                                             f"good checkpoint is {checkpoint_path} (step {last_good})")
            for group in optimizer.param_groups:
                group["lr"] = peak_lr * lr_factor(config.lr_schedule, step - phase_start, phase_steps)
            optimizer.zero_grad()
            terms["loss"].backward()
            optimizer.step()
            policy.after_optimizer_step(step)  # e.g. a method's own EMA of its weights
            if average is not None:
                average.update()
            step += 1
            if main_rank:
                scalars = {k: float(v.detach()) for k, v in terms.items()}
                for name, value in scalars.items():
                    writer.add_scalar(f"train/{name}", value, step)
                writer.add_scalar("train/lr", optimizer.param_groups[0]["lr"], step)
                progress.update(1)
                progress.set_postfix({k.replace("loss_", ""): f"{v:.3g}" for k, v in scalars.items()})
            if step % config.checkpoint_every == 0 or step == end:
                rng = [torch.get_rng_state()]
                if world > 1:
                    gathered = [None] * world
                    dist.all_gather_object(gathered, torch.get_rng_state())
                    rng = gathered
                if main_rank:
                    # "model" is what load_policy reads: the average where there is one, the live weights beside
                    weights = dict(model=policy.state_dict()) if average is None else \
                        dict(model=average.state_dict(), live_model=policy.state_dict(), n_averaged=average.n_averaged)
                    atomic_save(dict(identity=identity, **weights, optimizer=optimizer.state_dict(),
                                     step=step, phase=phase, rng=rng, augment_rng=augment_generator.get_state(),
                                     train_wall_s=clock.seconds(), collect_wall_s=collect_wall,
                                     train_config=plain_config(config) | dict(demo_paths=list(map(str, paths)))),
                                checkpoint_path)
                    last_good = step
            # every --eval-every epochs of each phase; the end of the run has its full evaluation below, the
            # end of an earlier phase is a point
            if main_rank and config.eval_every and (step - phase_start) % (config.eval_every * steps_per_epoch) == 0 \
                    and (step < phase_end or phase < config.dagger_rounds):
                with acting_with(average):
                    result = evaluate_policy(actor, config.task, point_episodes(config.eval_episodes),
                                             config.eval_seed_start, config.camera_size, config.device,
                                             task_options=setting, workers=config.workers)
                writer.add_scalar("eval/success_rate", result["success_rate"], step)
        progress.close()
        if step < phase_end:
            stopped = True
            break
        phase_start = phase_end
    finished = not stopped and step == total_steps and len(datasets) == config.dagger_rounds + 1

    result: dict = dict(finished=finished, steps=step, demonstrations=list(map(str, paths)), demo_steps=len(steps),
                        dagger_rounds=len(datasets) - 1, training_steps=sum(len(d) for d in datasets),
                        train_wall_s=round(clock.seconds(), 1),
                        collect_wall_s=round(collect_wall, 1))
    if average is not None:  # what the run hands on is the average
        policy.load_state_dict(average.state_dict())
    if main_rank and config.eval_episodes > 0 and finished:
        evaluation = evaluate_policy(actor, config.task, config.eval_episodes, config.eval_seed_start,
                                     config.camera_size, config.device, record_dir=run_dir / "recordings",
                                     meta=dict(method=identity_label(identity),
                                               checkpoint=str(checkpoint_path)), task_options=setting,
                                     workers=config.workers)
        writer.add_scalar("eval/success_rate", evaluation["success_rate"], step)
        result.update(evaluation)
        print(f"{config.method} on {config.task}: success {evaluation['successes']}/{evaluation['episodes']} "
              f"({evaluation['success_rate']:.0%}) on validation seeds {config.eval_seed_start}.."
              f"{config.eval_seed_start + config.eval_episodes - 1}")
    if main_rank:
        atomic_write_json(run_dir / RESULT_NAME, result)
        writer.close()
    if world > 1:
        dist.barrier()  # every rank leaves together: a rank that left early once left its peer hanging at exit
        dist.destroy_process_group()
    return dict(result, policy=actor)


def main(config: TrainConfig) -> None:
    train(config)


if __name__ == "__main__":
    run_command(main, method_command_line(chosen_method(sys.argv[1:])))
