"""Demonstrations from ManiSkill trajectory files into a torchrl replay buffer of time windows.

``load_demonstrations`` reads a ``bvcf.collect`` file (rgbd obs) into one
flat TensorDict of steps with the policy's observation keys (and the task
scaffold's hold latch, :mod:`bvcf.tasks.scaffold`, from the executed actions,
and its privileged training labels), the action
label (the expert's clean command, ``expert_actions``, where the file has
it; else the executed action), the executed action and an ``episode`` index; ``window_buffer`` puts it in a ``LazyTensorStorage``
with a ``SliceSampler`` that draws windows of consecutive steps from one
episode, as the LSTM of GAT-TF needs. ``augment`` shifts RGB and depth by
the same random crop (moving the principal point with them) and changes the
picture's lighting as the disturbance levels do (brightness, contrast, a
colour cast and a shading ramp), leaving depth values untouched, and can
report the camera's extrinsics with a calibration error.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional, Sequence

import h5py
import numpy as np
import torch
from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_matrix
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from bvcf.envs import COMMAND_HISTORY, flatten_observation
from bvcf.files import hdf5_external_reference
from bvcf.tasks.disturbances import PRESETS
from bvcf.tasks.disturbances.scene import unit_vectors
from bvcf.tasks.disturbances.sensors import perturb_depth
from bvcf.tasks.experts.pick_place import object_yaw, wrap_angle
from bvcf.tasks.scaffold import hold_latch

LABEL_DATASET = "expert_actions"
"""per-episode dataset (T, A) beside ManiSkill's ``actions`` (what was executed): the labeller's command"""


class DemonstrationError(ValueError):
    """Demonstrations that are missing, unsafe or unreadable; the message names the file."""


def collect_command(task: str, obs_mode: str = "rgbd") -> str:
    return f"python -m bvcf.collect --task {task} --obs-mode {obs_mode}"


def _read(group) -> dict:
    return {k: _read(v) if isinstance(v, h5py.Group) else torch.from_numpy(np.asarray(v[:])) for k, v in group.items()}


def _task_attribute(env_id: str, name: str):
    from mani_skill.utils.registration import REGISTERED_ENVS

    spec = REGISTERED_ENVS.get(env_id)
    return getattr(spec.cls, name, None) if spec is not None else None


def visual_target_actor(env_id: str):
    """The actor whose recorded position is the task's target state (None when the task names none)."""
    return _task_attribute(env_id, "visual_target_actor")


def load_demonstrations(path: Path, task: str = "<task>", first: Optional[int] = None) -> TensorDict:
    """All steps of all episodes in ``path`` (of the ``first`` ones where given): observation keys, ``action``,
    ``episode``, ``step``, ``previous_actions`` among the observations (:func:`previous_actions`), and the
    scaffold's labels (:data:`bvcf.tasks.scaffold.LABELS`, from the recorded env
    states): ``target_position`` where the task names a ``visual_target_actor`` (m, world: the actor's position,
    or, where the task names a ``visual_held_actor``, the TCP position that puts the held body's working point
    on it), and ``target_yaw_error`` (rad the held body must turn about the vertical) where it names
    ``visual_yaw_actors``."""
    path = Path(path)
    json_path = path.with_suffix(".json")
    if not path.exists() or not json_path.exists():
        raise DemonstrationError(f"no demonstrations at {path} (and its .json); make them with: {collect_command(task)}")
    try:
        meta = json.loads(json_path.read_text())
        target_actor = visual_target_actor(meta["env_info"]["env_id"])
        yaw_actors = _task_attribute(meta["env_info"]["env_id"], "visual_yaw_actors")
        yaw_period = _task_attribute(meta["env_info"]["env_id"], "visual_yaw_period")
        held_actor = _task_attribute(meta["env_info"]["env_id"], "visual_held_actor")
        servo_target_from = _task_attribute(meta["env_info"]["env_id"], "servo_target_from")
        with h5py.File(path, "r") as h5:
            unsafe = hdf5_external_reference(h5)
            if unsafe is not None:
                raise DemonstrationError(f"{path}: refused, {unsafe} (a demonstration file must hold its own data)")
            episodes = []
            for index, episode in enumerate(meta["episodes"][:first]):
                group = h5[f"traj_{episode['episode_id']}"]
                if "obs" not in group or "sensor_data" not in group["obs"]:
                    raise DemonstrationError(f"{path} holds no rgbd observations; make them with: "
                                             f"{collect_command(meta['env_info']['env_id'])}")
                obs = flatten_observation(_read(group["obs"]))
                executed = torch.from_numpy(group["actions"][:]).float()
                # the label: the expert's own command where the executed one was perturbed (DART) or
                # another's (DAgger); the executed command is what the robot did
                label = torch.from_numpy(group[LABEL_DATASET][:]).float() if LABEL_DATASET in group else executed
                steps = len(executed)
                td = TensorDict({k: v[:steps] for k, v in obs.items()}, batch_size=[steps])
                td["hold_latched"], td["hold_position"], td["hold_steps"] = hold_latch(executed[:, -1],
                                                                                     td["tcp_pose"][:, :3].float())
                td["previous_actions"] = previous_actions(executed)
                episode_td = TensorDict(observation=td, action=label, executed_action=executed,
                                        episode=torch.full((steps,), index, dtype=torch.long),
                                        step=torch.arange(steps), batch_size=[steps])
                if target_actor is not None:
                    target = torch.from_numpy(group["env_states"]["actors"][target_actor][:steps, :3]).float()
                    held = None if held_actor is None else \
                        torch.from_numpy(group["env_states"]["actors"][held_actor][:steps, :7]).float()
                    episode_td["target_position"] = servo_target_from(target, td["tcp_pose"][:, :3].float(), held)
                if yaw_actors is not None:
                    target, held = (torch.from_numpy(group["env_states"]["actors"][name][:steps, 3:7]).double()
                                    for name in yaw_actors)
                    turn = wrap_angle(object_yaw(target) - object_yaw(held), yaw_period)
                    episode_td["target_yaw_error"] = turn.float()
                episodes.append(episode_td)
    except DemonstrationError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as error:
        raise DemonstrationError(f"cannot read the demonstrations in {path} ({error}); make them again with: "
                                 f"{collect_command(task)} --overwrite") from error
    if not episodes:
        raise DemonstrationError(f"{path} holds no episodes; make them with: {collect_command(task)}")
    return torch.cat(episodes)


def previous_actions(executed: torch.Tensor) -> torch.Tensor:
    """An episode's executed commands (T, A) -> (T, COMMAND_HISTORY * A): at step t the commands of steps t-1,
    t-2, ..., zeros before the episode's start (:data:`bvcf.envs.COMMAND_HISTORY`)."""
    steps = len(executed)
    padded = torch.cat([executed.new_zeros(COMMAND_HISTORY, executed.shape[-1]), executed])
    return torch.cat([padded[COMMAND_HISTORY - k: COMMAND_HISTORY - k + steps] for k in range(1, COMMAND_HISTORY + 1)],
                     -1)


def pad_episodes(steps: TensorDict, before: int, after: int) -> TensorDict:
    """Each episode with its first step repeated ``before`` times and its last ``after`` times (Chi et al.'s
    padding), so that strict windows reach every step, the last ones included; ``padded`` marks the copies."""
    if before == 0 and after == 0:
        return steps
    episodes = []
    for index in steps["episode"].unique(sorted=True).tolist():
        episode = steps[steps["episode"] == index]
        order = torch.cat([torch.zeros(before, dtype=torch.long), torch.arange(len(episode)),
                           torch.full((after,), len(episode) - 1, dtype=torch.long)])
        padded = episode[order].clone()
        padded["padded"] = torch.ones(len(order), dtype=torch.bool)
        padded["padded"][before: before + len(episode)] = False
        episodes.append(padded)
    return torch.cat(episodes)


def window_buffer(steps: TensorDict | Sequence[TensorDict], window: int, batch_windows: int,
                  padding: tuple[int, int] = (0, 0)) -> TensorDictReplayBuffer:
    """Replay buffer sampling ``batch_windows`` windows of ``window`` consecutive steps (flat, B * window).
    ``steps``: one set of episodes or several with distinct episode ids (DAgger's aggregate), each padded
    (:func:`pad_episodes`, ``padding`` = before, after) and stored in turn, so that no concatenated copy of
    them is held beside the storage: the insertion budget's demonstrations alone fill a third of this machine's
    memory."""
    parts = [steps] if isinstance(steps, TensorDictBase) else list(steps)
    keys = set(parts[0].keys(True, True))
    for part in parts[1:]:
        differing = keys ^ set(part.keys(True, True))
        if differing:  # the storage takes its entries from the first part and would fill a missing one with zeros
            names = ", ".join(sorted(map(str, differing)))
            raise ValueError(f"window_buffer: the parts hold different entries ({names}); every part of an "
                             "aggregate must come with the same ones")
    before, after = padding
    size = sum(len(part) + (before + after) * part["episode"].unique().numel() for part in parts)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(size),
        sampler=SliceSampler(slice_len=window, traj_key="episode", strict_length=True),
        batch_size=batch_windows * window)
    for part in parts:
        buffer.extend(pad_episodes(part, before, after))
    return buffer


def augment(observation: TensorDict, max_shift: int, generator: torch.Generator | None = None,
            gain: float = 0.2, color: float = 0.0, shading: float = 0.0,
            calibration: tuple[float, float] = (0.0, 0.0), sensor_noise: float = 0.0,
            roll: float = 0.0, turn: float = 0.0) -> TensorDict:
    """Random shift of the wrist RGB-D and a random change of the RGB's lighting, one draw per window ((B, T, ...)
    batches share it over T). Lighting, on 0-255 values: ``gain`` scales the whole picture by 1 + U[-gain, gain]
    (with a bias of U[-20, 20]), ``color`` each channel by 1 + U[-color, color] (a coloured light), ``shading`` by
    a linear ramp across the image, 1 + a (u cos t + v sin t) with a in U[0, shading] and u, v in [-1, 1] (a
    tilted key light); each in [0, 1). ``calibration`` (degrees, mm): the reported extrinsics are miscalibrated
    (:func:`miscalibrated`), the picture left as it was. ``sensor_noise`` (>= 0): each window's depth and wrist
    wrench get ``strong``'s depth noise, dropouts and wrench noise scaled by U[0, sensor_noise], on top of what
    they carry, so that how noisy the sensors are does not tell which level a demonstration was drawn at.
    ``roll`` (degrees, >= 0): each window's pictures are turned about the line of sight by U[-roll, roll]
    (:func:`rolled`), the extrinsics left nominal, as a camera turned about its axis reports them. ``turn``
    (degrees, >= 0): each window's pictures are those of the camera turned on its mount by U[0, turn] about a
    random axis (:func:`turned`), the extrinsics left nominal, as the task's calibration error turns it."""
    rgb, depth = observation["rgb"], observation["depth"]
    b = rgb.shape[0]
    height, width = rgb.shape[-3:-1]
    shifts = torch.randint(-max_shift, max_shift + 1, (b, 2), generator=generator)
    # clamping the crop's indices to the image is replicate padding, done in the images' own dtypes
    rows = (shifts[:, 1, None] + torch.arange(height)).clamp(0, height - 1)[:, :, None]
    cols = (shifts[:, 0, None] + torch.arange(width)).clamp(0, width - 1)[:, None, :]
    rgb_out, depth_out = remapped(rgb, rows, cols), remapped(depth, rows, cols)
    intrinsic = observation["intrinsic"].clone()
    offset = shifts.to(intrinsic.dtype).view((b,) + (1,) * (intrinsic.dim() - 3) + (2,))
    intrinsic[..., 0, 2] -= offset[..., 0]
    intrinsic[..., 1, 2] -= offset[..., 1]
    rgb_out = relit(rgb_out, generator, gain, color, shading)
    out = observation.clone(False)
    out["rgb"], out["depth"], out["intrinsic"] = rgb_out, depth_out, intrinsic
    if any(calibration):  # drawn after the lighting, so that a run without it draws what it drew before
        out["extrinsic"] = miscalibrated(observation["extrinsic"], generator, *calibration)
    if sensor_noise > 0:  # drawn after the calibration, so that a run without it draws what it drew before
        out["depth"], out["ft_wrench"] = noisier_sensors(out["depth"], observation["ft_wrench"], generator,
                                                         sensor_noise)
    if roll > 0:  # drawn last, so that a run without it draws what it drew before
        angle = roll * (2 * torch.rand(b, generator=generator, dtype=torch.float64) - 1)
        out["rgb"], out["depth"] = rolled(out["rgb"], out["depth"], out["intrinsic"], angle)
    if turn > 0:  # drawn after the roll, so that a run without it draws what it drew before
        out["rgb"], out["depth"] = turned(out["rgb"], out["depth"], out["intrinsic"],
                                          random_turns(b, generator, turn))
    return out


def remapped(image: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """``image`` (B, ..., H, W, C) read at the pixel indices ``rows`` and ``cols`` (long, each broadcasting to
    (B, H, W), in the image), the same for every middle dimension: a crop, a rotation, nearest-neighbour."""
    batch = torch.arange(image.shape[0])[:, None, None]
    # advanced indices first, (B, H, W, ..., C), then back in place
    out = image.movedim(-3, 1).movedim(-2, 2)[batch, rows, cols]
    n = image.dim()
    return out.permute(0, *range(3, n - 1), 1, 2, n - 1)


def rolled(rgb: torch.Tensor, depth: torch.Tensor, intrinsic: torch.Tensor,
           degrees: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The pictures ``rgb`` (B, ..., H, W, 3) and ``depth`` (B, ..., H, W, 1) as the camera would take them
    turned by ``degrees`` (B,) about its optical axis (positive: from its x axis towards its y axis, OpenCV's
    camera frame): :func:`turned` about that axis alone. The extrinsics are left alone: this is a calibration
    error's turn about the line of sight, which the task's ``camera_rotation_jitter_deg`` gives a wrist camera
    looking down, and which no picture of a level scene shows apart from a turn of the scene."""
    axis = torch.zeros(len(degrees), 3, dtype=torch.float64)
    axis[:, 2] = torch.deg2rad(degrees.double())
    return turned(rgb, depth, intrinsic, axis_angle_to_matrix(axis))


def turned(rgb: torch.Tensor, depth: torch.Tensor, intrinsic: torch.Tensor,
           rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The pictures ``rgb`` (B, ..., H, W, 3) and ``depth`` (B, ..., H, W, 1, mm) as the camera would take them
    turned on its mount by ``rotation`` (B, 3, 3), which takes a direction in the turned camera's frame to the
    camera's own (OpenCV's frames: x right, y down, z forward), about its centre, one turn per row; nearest
    neighbour through the first ``intrinsic`` (B, ..., 3, 3), the border repeated, each depth the seen point's
    along the turned axis (0, no return, kept). The extrinsics are left alone, as the task's
    ``camera_rotation_jitter_deg`` leaves the reported ones: a tilt moves the whole picture by about f x angle
    pixels, a turn about the line of sight turns it."""
    b, height, width = rgb.shape[0], rgb.shape[-3], rgb.shape[-2]
    k = intrinsic.reshape(b, -1, 3, 3)[:, 0].double()
    fx, fy, cx, cy = k[:, 0, 0, None, None], k[:, 1, 1, None, None], k[:, 0, 2, None, None], k[:, 1, 2, None, None]
    rotation = rotation.double()
    # each output pixel's ray in the turned camera, at its centre, taken into the camera's frame
    x = (torch.arange(width, dtype=torch.float64)[None, None, :] + 0.5 - cx) / fx
    y = (torch.arange(height, dtype=torch.float64)[None, :, None] + 0.5 - cy) / fy
    ray = [rotation[:, i, 0, None, None] * x + rotation[:, i, 1, None, None] * y + rotation[:, i, 2, None, None]
           for i in range(3)]
    u, v = cx + fx * ray[0] / ray[2], cy + fy * ray[1] / ray[2]
    cols = u.floor().long().clamp(0, width - 1)
    rows = v.floor().long().clamp(0, height - 1)
    rgb_out, depth_in = remapped(rgb, rows, cols), remapped(depth, rows, cols)
    # the point seen at depth z on the ray (x', y', 1) of the camera lies at z / ray_z along the turned one's
    along = (1.0 / ray[2]).view((b,) + (1,) * (depth.dim() - 4) + (height, width, 1))
    depth_out = (depth_in.double() * along).round().to(depth.dtype)
    return rgb_out, depth_out


def noisier_sensors(depth: torch.Tensor, wrench: torch.Tensor, generator: torch.Generator | None,
                    scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows' (B, ...) int16 depth in mm and wrench (B, ..., 6) with ``strong``'s sensor noise times U[0, scale]
    per window added (``bvcf.tasks.disturbances.sensors.perturb_depth``, Gaussian force and torque noise)."""
    strong = PRESETS["strong"]
    levels = torch.rand(len(depth), generator=generator, dtype=torch.float64) * scale
    noisy = torch.stack([perturb_depth(window, strong.depth_noise_coeff * float(u),
                                       min(1.0, strong.depth_dropout_prob * float(u)), generator)
                         for window, u in zip(depth, levels)])
    std = torch.tensor([strong.ft_force_noise_std] * 3 + [strong.ft_torque_noise_std] * 3, dtype=wrench.dtype)
    view = (len(wrench),) + (1,) * (wrench.dim() - 1)
    noise = torch.randn(wrench.shape, generator=generator, dtype=wrench.dtype) * std * levels.to(wrench.dtype).view(view)
    return noisy, wrench + noise.to(wrench.device)


def check_calibration(name: str, calibration: Sequence[float]) -> None:
    """A calibration error to augment with is (degrees in [0, 45], mm >= 0), both finite."""
    if len(calibration) != 2 or not all(math.isfinite(v) for v in calibration) \
            or not 0 <= calibration[0] <= 45 or calibration[1] < 0:
        raise ValueError(f"{name} takes DEGREES MM, degrees in [0, 45] and mm >= 0, got "
                         f"{' '.join(map(str, calibration))}")


def random_turns(n: int, generator: torch.Generator | None, degrees: float) -> torch.Tensor:
    """(n, 3, 3) float64 rotations, each by U[0, degrees] about a random axis (the axes drawn first)."""
    axis = unit_vectors(n, generator)
    angle = math.radians(degrees) * torch.rand(n, 1, generator=generator, dtype=torch.float64)
    return axis_angle_to_matrix(axis * angle)


def miscalibrated(extrinsic: torch.Tensor, generator: torch.Generator | None, degrees: float,
                  mm: float) -> torch.Tensor:
    """World-to-camera extrinsics (B, ..., 3, 4) as a camera calibrated with an error would report them: each
    row's camera frame turned by U[0, degrees] about a random axis and moved by U[0, mm] in a random direction,
    one draw per row (the rest of the dimensions share it, as a mount's error holds over an episode). The task's
    ``camera_*_jitter`` moves the camera and reports the nominal pose; this keeps the picture and reports a moved
    one, the same disagreement between the two."""
    b = extrinsic.shape[0]
    turn = random_turns(b, generator, degrees)
    direction = unit_vectors(b, generator)
    shift = direction * (mm / 1000.0) * torch.rand(b, 1, generator=generator, dtype=torch.float64)
    rows = (b,) + (1,) * (extrinsic.dim() - 3)
    turn = turn.view(rows + (3, 3)).to(extrinsic.device)
    shift = shift.view(rows + (3, 1)).to(extrinsic.device)
    extrinsic_64 = extrinsic.double()
    # [R_e | s] applied after [R | t]: [R_e R | R_e t + s]
    return torch.cat([turn @ extrinsic_64[..., :3], turn @ extrinsic_64[..., 3:] + shift], -1).to(extrinsic.dtype)


def check_lighting(ranges: dict[str, float]) -> None:
    """Each of :func:`augment`'s lighting ranges (named as the caller calls them) is in [0, 1)."""
    for name, value in ranges.items():
        if not 0 <= value < 1:
            raise ValueError(f"{name} must be in [0, 1), got {value}")


def relit(rgb: torch.Tensor, generator: torch.Generator | None, gain: float, color: float,
          shading: float) -> torch.Tensor:
    """``rgb`` (B, ..., H, W, 3) uint8 under a random change of lighting, one per batch row (see :func:`augment`)."""
    check_lighting({"augmentation gain": gain, "augmentation color": color, "augmentation shading": shading})
    b, height, width = rgb.shape[0], rgb.shape[-3], rgb.shape[-2]
    middle = (1,) * (rgb.dim() - 4)
    scale = 1 + gain * (torch.rand(b, 1, 1, 1, generator=generator) * 2 - 1)
    bias = 20 * (torch.rand(b, 1, 1, 1, generator=generator) * 2 - 1)
    # the draws above come first and always, so that gain and bias stay the same draws whatever color and shading are
    if color > 0:
        scale = scale * (1 + color * (torch.rand(b, 1, 1, 3, generator=generator) * 2 - 1))
    if shading > 0:
        amplitude = shading * torch.rand(b, generator=generator)
        angle = 2 * math.pi * torch.rand(b, generator=generator)
        v, u = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        ramp = u * angle.cos()[:, None, None] + v * angle.sin()[:, None, None]
        scale = scale * (1 + amplitude[:, None, None, None] * ramp[..., None])
    shape = (b,) + middle + scale.shape[1:]
    return torch.addcmul(bias.view((b,) + middle + (1, 1, 1)), rgb.float(), scale.view(shape)) \
        .round_().clamp_(0, 255).to(torch.uint8)
