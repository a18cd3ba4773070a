"""Replays: one of our episode recordings as a video, and ManiSkill's trajectory replay with our tasks registered.

    python -m bvcf.replay --mp4 episode.mp4 runs/evaluation/recordings/bvcf__UR5eGrasp-v1__none__seed100000.h5
    python -m bvcf.replay --traj-path demos/UR5ePegInsertion-v1/trajectory.state.pd_ee_delta_pose.physx_cpu.h5

With ``--mp4`` (options: ``--mp4 X --help``) an episode recording (:mod:`bvcf.data.recording`, written by
``bvcf.evaluate``, ``bvcf.train`` and the web app's live mode) becomes an mp4 with one frame per control step,
the wrist camera and the scene camera side by side (:mod:`bvcf.data.video`). A recording keeps images only
every ``image_stride`` steps, so the episode is simulated again: the same task in the same setting at the
recorded disturbance level, reset with the recorded seed (a seed fixes the episode whatever is rendered), the
recorded actions stepped open-loop. The TCP path simulated again is checked against the recorded one; a path
that departs by more than :data:`DRIFT_TOLERANCE_M`, or an episode that ends at another step, is refused
(``--allow-drift`` writes the video anyway, with a warning). The cameras render at the recorded size unless
``--camera-size`` asks for another (the episode stays the same: the actions do not depend on the images).

Without ``--mp4`` the command takes every option of ``python -m mani_skill.trajectory.replay_trajectory``
(``--use-env-states``, ``-o rgbd --save-traj`` to render observations of a state-only collection, ...).
ManiSkill's own command cannot make our env ids because it never imports ``bvcf``. The file is checked
first: it and its ``.json`` must exist, and it must hold its own data (no external links).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import h5py
import numpy as np
import tyro

from bvcf.data.recording import Recording, RecordingError, load_recording
from bvcf.files import hdf5_external_reference

DRIFT_TOLERANCE_M = 0.001
"""m: the largest distance between the recorded TCP position and the one simulated again, at any step, for
the two to count as one episode"""


def check_trajectory_file(path: Path) -> None:
    """FileNotFoundError or ValueError naming ``path`` when it cannot be replayed safely."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such trajectory file")
    if not path.with_suffix(".json").is_file():
        raise FileNotFoundError(f"{path.with_suffix('.json')}: no such file (ManiSkill's replay needs the .json "
                                f"beside the .h5)")
    try:
        with h5py.File(path, "r") as f:
            unsafe = hdf5_external_reference(f)
    except OSError as error:
        raise ValueError(f"{path}: not an HDF5 trajectory file ({error})") from None
    if unsafe is not None:
        raise ValueError(f"{path}: refused, {unsafe} (a trajectory file must hold its own data)")


# an episode recording as a video --------------------------------------------------------------------------------

class ReplayDriftError(ValueError):
    """The episode simulated again from a recording is not the recorded one; the message names the file."""


@dataclass(frozen=True)
class EpisodeSetting:
    """What makes a recorded episode again: the task, its narrowed setting (gym.make kwargs), the disturbance
    preset, the seed and the camera size (pixels, both cameras)."""
    task: str
    setting: dict
    disturbance: str
    seed: int
    camera_size: int


def episode_setting(recording: Recording, path: Path, camera_size: Optional[int] = None) -> EpisodeSetting:
    """The :class:`EpisodeSetting` a recording was made in, each field checked (the file is untrusted input);
    :class:`RecordingError` naming ``path`` otherwise. ``camera_size``: render at this size instead of the
    recorded one."""
    from bvcf.envs import ACTION_DIM
    from bvcf.tasks import TASK_IDS, setting_options
    from bvcf.tasks.disturbances import PRESETS

    meta = recording.meta
    if meta["task"] not in TASK_IDS:
        raise RecordingError(f"{path}: task {meta['task']!r} is not one of ours ({', '.join(TASK_IDS)})")
    if meta["disturbance"] not in PRESETS:
        raise RecordingError(f"{path}: disturbance {meta['disturbance']!r} is not a preset ({', '.join(PRESETS)})")
    if meta["seed"] < 0:
        raise RecordingError(f"{path}: seed {meta['seed']} is negative")
    if recording.action.shape[1:] != (ACTION_DIM,) or not np.isfinite(recording.action).all():
        raise RecordingError(f"{path}: action has shape {recording.action.shape} or values that are not finite; "
                             f"a recording's actions are ({len(recording)}, {ACTION_DIM}) finite numbers")
    narrowed = meta.get("setting") or {}
    if not isinstance(narrowed, dict) or set(narrowed) - {"objects", "pose_scale"}:
        raise RecordingError(f"{path}: setting {narrowed!r} is not a narrowed setting (objects, pose_scale)")
    try:
        setting = setting_options(meta["task"], narrowed.get("objects"), narrowed.get("pose_scale", 1.0))
    except (TypeError, ValueError) as error:
        raise RecordingError(f"{path}: setting {narrowed!r}: {error}") from None
    if camera_size is None:
        recorded = next((images.rgb.shape[1:3] for images in recording.images.values() if len(images.rgb)), None)
        if recorded is None:
            raise RecordingError(f"{path}: holds no camera image to take the camera size from; give one "
                                 f"(--camera-size)")
        if recorded[0] != recorded[1]:
            raise RecordingError(f"{path}: camera images are {recorded[0]} x {recorded[1]}; our cameras are square")
        camera_size = int(recorded[0])
    if camera_size < 8:
        raise ValueError(f"--camera-size must be >= 8, got {camera_size}")
    return EpisodeSetting(meta["task"], setting, meta["disturbance"], meta["seed"], camera_size)


class RecordedActions:
    """A recording's actions played back in order whatever is observed, behind the policy interface's
    ``reset`` / ``act``; ``played`` counts the actions given."""

    def __init__(self, actions: np.ndarray):
        import torch

        self.actions = torch.as_tensor(np.asarray(actions, np.float32))
        self.played = 0

    def reset(self, env_ids=None) -> None:
        self.played = 0

    def act(self, obs):
        from tensordict import TensorDict

        action = self.actions[min(self.played, len(self.actions) - 1)]
        self.played += 1
        return TensorDict(action=action.expand(*obs.batch_size, -1).to(obs.device), batch_size=obs.batch_size)


@dataclass(frozen=True)
class ReplayedVideo:
    """A recording's video: the mp4 written, its frames (one per control step simulated again), the recorded
    steps and the largest distance (m) between the recorded and the simulated TCP positions."""
    path: Path
    frames: int
    recorded_steps: int
    drift_m: float

    @property
    def drifted(self) -> bool:
        return self.frames != self.recorded_steps or not self.drift_m <= DRIFT_TOLERANCE_M


def recording_video(recording_path: Path, mp4_path: Path, camera_size: Optional[int] = None,
                    allow_drift: bool = False) -> ReplayedVideo:
    """Simulate the episode of ``recording_path`` again from its seed and recorded actions and write it to
    ``mp4_path`` (wrist and scene camera side by side, a frame per step). :class:`RecordingError` for a file
    that is not a readable recording of our tasks; :class:`ReplayDriftError`, and no file, when the episode
    simulated again departs from the recorded one, unless ``allow_drift`` (then :attr:`ReplayedVideo.drifted`
    says so)."""
    from bvcf.data.video import Mp4Writer, observation_frame
    from bvcf.envs import ManiSkillTorchRLEnv
    from bvcf.rollout import run_episode

    recording_path = Path(recording_path)
    recording = load_recording(recording_path)
    episode = episode_setting(recording, recording_path, camera_size)
    env = ManiSkillTorchRLEnv(episode.task, camera_size=episode.camera_size, seed=episode.seed,
                              disturbance=episode.disturbance, scene_camera=True, **episode.setting)
    try:
        policy, positions = RecordedActions(recording.action), []
        with Mp4Writer(mp4_path, fps=1.0 / float(env.maniskill_env.unwrapped.control_timestep)) as writer:
            _, _, steps = run_episode(env, policy, episode.seed, positions=positions,
                                      on_observation=lambda t, obs: writer.append(observation_frame(obs)),
                                      should_stop=lambda: policy.played >= len(recording))
            n = min(steps, len(recording))
            drift = float(np.linalg.norm(np.stack(positions)[:n] - recording.tcp[:n, :3], axis=1).max())
            video = ReplayedVideo(Path(mp4_path), writer.frames, len(recording), drift)
            if video.drifted and not allow_drift:
                raise ReplayDriftError(f"{recording_path}: {drift_message(video)}; not the recorded episode "
                                       f"(made by another version of the tasks, in a narrowed setting the file "
                                       f"does not name, or edited); no video written (--allow-drift writes it "
                                       f"anyway)")
    finally:
        env.close()
    return video


def drift_message(video: ReplayedVideo) -> str:
    """How the episode simulated again departs from the recording."""
    return (f"simulated again it ran {video.frames} of the {video.recorded_steps} recorded steps and its TCP "
            f"departed up to {1000 * video.drift_m:.1f} mm from the recorded path (tolerance "
            f"{1000 * DRIFT_TOLERANCE_M:g} mm)")


@dataclass
class VideoConfig:
    """An episode recording as an mp4: ``python -m bvcf.replay --mp4 OUT.mp4 RECORDING.h5``."""

    recording: tyro.conf.Positional[Path]
    """the episode recording (``*.h5``, as under ``<out>/recordings/``)"""
    mp4: Path
    """the video to write"""
    camera_size: Optional[int] = None
    """pixels, both cameras; default: the recorded size"""
    allow_drift: bool = False
    """write the video even when the episode simulated again departs from the recorded one"""


def write_video(config: VideoConfig) -> None:
    video = recording_video(config.recording, config.mp4, config.camera_size, config.allow_drift)
    if video.drifted:
        print(f"warning: {config.recording}: {drift_message(video)}", file=sys.stderr)
    print(f"{video.path}: {video.frames} frames")


# the command ----------------------------------------------------------------------------------------------------

def main(args: Optional[list[str]] = None) -> None:
    from bvcf.cli import report_error, run_command

    args = sys.argv[1:] if args is None else list(args)
    if any(a == "--mp4" or a.startswith("--mp4=") for a in args):
        run_command(write_video, VideoConfig, args=args)
        return
    if any(a in ("-h", "--help") for a in args):
        print("python -m bvcf.replay --mp4 OUT.mp4 RECORDING.h5 turns an episode recording into a video "
              "(--mp4 OUT.mp4 --help: its options). ManiSkill's trajectory replay:")

    import bvcf  # noqa: F401  registers the tasks
    from mani_skill.trajectory.replay_trajectory import main as replay, parse_args

    parsed = parse_args(args)
    try:
        check_trajectory_file(parsed.traj_path)
    except (OSError, ValueError) as error:
        sys.exit(report_error(error))
    replay(parsed)


if __name__ == "__main__":
    main()
