"""Rollout videos: camera frames to an mp4 that plays in a browser, the one way every command writes one.

A frame is the wrist camera's RGB and the scene camera's beside it (:func:`side_by_side`,
:func:`observation_frame`), one per control step, taken from the observation the policy acts on. The file is
H.264 (libx264, yuv420p, even width and height: what browsers decode) in an mp4 whose index comes first, so it
plays while it downloads; frames are scaled up by a whole factor (pixels kept sharp) to at least
:data:`MIN_FRAME_HEIGHT` rows. The encoder is the ffmpeg that ``imageio-ffmpeg`` ships (ManiSkill's
``images_to_video`` writes through the same one), driven by :func:`imageio_ffmpeg.write_frames` so that
frames stream to the file as they come and the file appears only once complete.

:class:`Mp4Writer` appends frames one at a time; :func:`write_mp4` writes a list; :func:`video_name` is a
video's file name, the recording's name (:func:`bvcf.data.recording.recording_name`) ending in ``.mp4``;
:class:`VideoSpec` says which episodes of an evaluation cell are filmed while they run.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np

from bvcf.data.recording import recording_name
from bvcf.files import temporary_path

MIN_FRAME_HEIGHT = 256
"""pixels: smaller frames (the policies' 32-128 pixel cameras) are scaled up by a whole factor to at least this"""
VIDEO_CAMERA_KEYS = ("rgb", "scene_rgb")
"""the observation keys a frame shows, left to right: the wrist camera's RGB, the scene camera's RGB"""
CRF = 18
"""libx264's constant rate factor (0 lossless to 51): small enough that the cameras' noise and edges survive"""


def video_name(method: str, task: str, disturbance: str, seed: int) -> str:
    """The file name of an episode's video: its recording's name with ``.mp4`` for ``.h5``."""
    return str(Path(recording_name(method, task, disturbance, seed)).with_suffix(".mp4"))


def _rgb(image, what: str) -> np.ndarray:
    array = np.asarray(image.detach().cpu() if hasattr(image, "detach") else image)
    if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8 or min(array.shape[:2]) < 1:
        raise ValueError(f"{what}: a frame's image is H x W x 3 uint8, got {array.shape} {array.dtype}")
    return array


def side_by_side(images: Sequence[np.ndarray]) -> np.ndarray:
    """The images (each H x W x 3 uint8, any sizes) left to right, each scaled by the whole factor that brings
    it nearest the tallest one's height without passing it and centred on black above and below."""
    images = [_rgb(image, f"image {k}") for k, image in enumerate(images)]
    if not images:
        raise ValueError("side_by_side needs at least one image")
    height = max(image.shape[0] for image in images)
    columns = []
    for image in images:
        factor = max(1, height // image.shape[0])
        image = np.repeat(np.repeat(image, factor, 0), factor, 1) if factor > 1 else image
        top = (height - image.shape[0]) // 2
        columns.append(np.pad(image, ((top, height - image.shape[0] - top), (0, 0), (0, 0))))
    return np.concatenate(columns, axis=1)


def observation_frame(obs, env_index: int = 0) -> np.ndarray:
    """One video frame from a :class:`bvcf.envs.ManiSkillTorchRLEnv` observation (a TensorDict, batch first):
    env ``env_index``'s wrist RGB and, where the env renders it, the scene camera's RGB beside it."""
    found = [obs[key][env_index] for key in VIDEO_CAMERA_KEYS if key in obs.keys()]
    if not found:
        raise ValueError(f"the observation has no camera image ({', '.join(VIDEO_CAMERA_KEYS)}); a video needs "
                         f"an rgbd env")
    return side_by_side(found)


def _browser_frame(frame: np.ndarray, factor: int, size: tuple[int, int]) -> np.ndarray:
    """``frame`` scaled up by ``factor`` and padded with black to ``size`` (height, width: even numbers)."""
    if factor > 1:
        frame = np.repeat(np.repeat(frame, factor, 0), factor, 1)
    pad = ((0, size[0] - frame.shape[0]), (0, size[1] - frame.shape[1]), (0, 0))
    return np.ascontiguousarray(np.pad(frame, pad) if any(p[1] for p in pad) else frame)


class Mp4Writer:
    """An H.264 mp4 at ``path`` being written, ``fps`` frames per second (a control step each: ``1 /
    control_dt``). Every frame has the first one's size (H x W x 3 uint8). Written beside ``path`` under a
    temporary name and moved there by :meth:`close`; a ``with`` block that raises leaves no file (and
    :meth:`discard` drops one explicitly). ``frames`` counts what was written."""

    def __init__(self, path: Path, fps: float):
        try:
            rate = float(fps)
        except (TypeError, ValueError):
            rate = math.nan
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"{path}: a video's frame rate must be a positive number, got {fps!r}")
        self.path, self.fps = Path(path), rate
        self.frames = 0
        self._tmp = temporary_path(self.path)
        self._encoder = None
        self._shape: Optional[tuple[int, ...]] = None

    def _start(self, frame: np.ndarray) -> None:
        import imageio_ffmpeg

        self._shape = frame.shape
        self._factor = max(1, -(-MIN_FRAME_HEIGHT // frame.shape[0]))
        height, width = (self._factor * n for n in frame.shape[:2])
        self._size = (height + height % 2, width + width % 2)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._encoder = imageio_ffmpeg.write_frames(
            str(self._tmp), (self._size[1], self._size[0]), fps=self.fps, codec="libx264", pix_fmt_out="yuv420p",
            quality=None, macro_block_size=1, ffmpeg_log_level="error",
            output_params=["-crf", str(CRF), "-f", "mp4", "-movflags", "+faststart"])
        self._encoder.send(None)

    def append(self, frame: np.ndarray) -> None:
        frame = _rgb(frame, f"{self.path} frame {self.frames}")
        if self._encoder is None:
            self._start(frame)
        elif frame.shape != self._shape:
            raise ValueError(f"{self.path}: frame {self.frames} is {frame.shape}, the video's frames are "
                             f"{self._shape}")
        self._encoder.send(_browser_frame(frame, self._factor, self._size))
        self.frames += 1

    def close(self) -> Path:
        """Finish the file and move it to ``path``; ValueError when no frame was appended."""
        if self._encoder is None:
            raise ValueError(f"{self.path}: no frame to write")
        self._encoder.close()
        self._encoder = None
        os.replace(self._tmp, self.path)
        return self.path

    def discard(self) -> None:
        """Stop writing and leave no file."""
        if self._encoder is not None:
            try:
                self._encoder.close()
            finally:
                self._encoder = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "Mp4Writer":
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.discard()


def write_mp4(frames: Iterable[np.ndarray], path: Path, fps: float) -> Path:
    """Write ``frames`` (each H x W x 3 uint8, all of one size) to the mp4 ``path``; returns ``path``."""
    with Mp4Writer(path, fps) as writer:
        for frame in frames:
            writer.append(frame)
    return writer.path


@dataclass(frozen=True)
class VideoSpec:
    """Which episodes of one (method, task, level) are filmed while they run, a frame per step, and the folder
    their videos go to, named by :func:`video_name` (picklable, for a worker process)."""

    folder: Path
    method: str
    task: str
    level: str
    """the disturbance level the videos are named by"""
    seeds: tuple[int, ...]

    def writer(self, env, seed: int) -> Optional[Mp4Writer]:
        """The video of ``seed``'s episode on ``env`` (a :class:`bvcf.envs.ManiSkillTorchRLEnv`: a frame per
        control step), None where that seed is not filmed."""
        if seed not in self.seeds:
            return None
        return Mp4Writer(Path(self.folder) / video_name(self.method, self.task, self.level, seed),
                         fps=1.0 / float(env.maniskill_env.unwrapped.control_timestep))
