"""The web_open section: seconds for the web app to open a 3000-step recording, next to h5py alone."""

from __future__ import annotations

import dataclasses
import socket
import tempfile
from pathlib import Path

import h5py
import numpy as np
import torch
import viser
from tensordict import TensorDict

from bvcf.data.recording import CameraImages, EpisodeRecorder, recording_name
from bvcf.envs import ManiSkillTorchRLEnv
from bvcf.rollout import run_episode
from bvcf.web.app import WebApp

from .timing import median_seconds


def long_recording(path, steps: int = 3000, recorded: int = 60):
    """A ``steps``-long recording: a real episode of ``recorded`` steps (DynamicOps, 64 x 64, a constant
    descending action) tiled in time."""
    class Descend:
        def reset(self, env_ids=None):
            pass

        def act(self, obs):
            b = obs.batch_size[0]
            action = torch.zeros(b, 7)
            action[:, 2] = -0.05
            return TensorDict(action=action, w_v=torch.rand(b), w_c=torch.rand(b), sigma_v=torch.rand(b),
                              sigma_c=torch.rand(b), attention=torch.rand(b, 4, 4, 4), batch_size=[b])

    env = ManiSkillTorchRLEnv("UR5eDynamicOps-v1", camera_size=64, seed=0)
    recorder = EpisodeRecorder(env, dict(method="bench", task="UR5eDynamicOps-v1", disturbance="moderate", seed=0))
    run_episode(env, Descend(), 0, recorder=recorder, should_stop=lambda: recorder.step >= recorded)
    short = recorder.finish()
    env.close()
    reps = -(-steps // recorded)
    tile = lambda a: np.concatenate([a] * reps)[:steps]  # noqa: E731
    images = {name: CameraImages(np.concatenate([c.steps + k * recorded for k in range(reps)]),
                                 tile(c.rgb), tile(c.depth)) for name, c in short.images.items()}
    for camera in images.values():
        keep = camera.steps < steps
        camera.steps, camera.rgb, camera.depth = camera.steps[keep], camera.rgb[keep], camera.depth[keep]
    long = dataclasses.replace(
        short, meta=dict(short.meta, steps=steps), qpos=tile(short.qpos), tcp=tile(short.tcp),
        ft_wrench=tile(short.ft_wrench), action=tile(short.action), path_deviation=tile(short.path_deviation),
        success=tile(short.success), events={k: tile(v) for k, v in short.events.items()},
        diagnostics={k: tile(v) for k, v in short.diagnostics.items()},
        objects=[dataclasses.replace(o, poses=tile(o.poses)) for o in short.objects], images=images)
    return long.save(path / "run" / "recordings" / recording_name("bench", "UR5eDynamicOps-v1", "moderate", 0))


def bench_web_open(steps: int = 3000, repeats: int = 3) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as folder:
        path = long_recording(Path(folder), steps)

        def read_arrays():
            def read(_, node):
                if isinstance(node, h5py.Dataset):
                    node[()]

            with h5py.File(path, "r") as f:
                f.visititems(read)

        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
        apps = []

        def open_app():
            apps.append(WebApp(server, Path(folder)))
            apps[-1].close()

        floor = median_seconds(read_arrays, repeats, warmup=1)
        seconds = median_seconds(open_app, repeats, warmup=0)
        server.stop()
        size = path.stat().st_size / 2**20
    print(f"web_open: a {steps}-step recording ({size:.1f} MiB) opens in {seconds:.2f} s; reading its arrays with "
          f"h5py alone {floor:.2f} s (x{seconds / floor:.1f}). Target: <= 3 s")
    return dict(open_s=seconds, read_s=floor)
