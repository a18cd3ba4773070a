"""The web app's live mode: roll a listed checkpoint's policy out in the simulator, showing the episode as it
runs and saving its recording beside the others."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

from .markup import plain


def run_live(app, checkpoint: Path, level: Optional[str], seed: int) -> None:
    """One live episode of ``checkpoint`` on ``seed`` at disturbance ``level`` (None: the task's own), shown in
    ``app`` (a :class:`~bvcf.web.app.WebApp`) as it goes; its status line says how it went, errors included."""
    # the simulator and the policies load on the first live run: the app shows recordings without them
    from bvcf.checkpoint import load_policy
    from bvcf.data.recording import EpisodeRecorder
    from bvcf.envs import POLICY_CAMERA_SIZE, ManiSkillTorchRLEnv
    from bvcf.rollout import level_name as level_of, record_episode

    try:
        app.live_status.content = f"loading {plain(checkpoint)} ..."
        policy, identity = load_policy(checkpoint)
        task = identity["task"]
        env = ManiSkillTorchRLEnv(task, camera_size=int(identity.get("camera_size", POLICY_CAMERA_SIZE)),
                                  seed=seed, disturbance=level)
        meta = dict(method=identity["method"], task=task, checkpoint=str(checkpoint), live=True)
        recorder = EpisodeRecorder(env, dict(meta, disturbance=level_of(env, level), seed=seed), image_stride=1)
        last = [0.0]

        def on_step(t: int) -> None:
            now = time.monotonic()
            if now - last[0] < 0.2:
                return
            last[0] = now
            with app.lock:
                app.playing = False
                app.show(recorder.finish(), None, step=t)
                app.live_status.content = (f"live: {plain(identity['method'])} on {plain(task)}, seed {seed}, "
                                            f"step {t + 1}")

        success, _, steps, out, _ = record_episode(env, policy, seed, app.runs / "live" / "recordings", meta,
                                                   level, on_step=on_step, should_stop=app.live_stop.is_set,
                                                   recorder=recorder)
        recording = recorder.finish()
        env.close()
        with app.lock:
            app.show(recording, None, step=len(recording) - 1)
            app.catalog.refresh()
        app.live_status.content = (f"live run done: {'success' if success else 'failure'} after {steps} steps; "
                                    f"saved to {plain(out)}")
    except Exception as error:  # shown in the page; the server keeps serving
        app.live_status.content = f"live run failed: {plain(type(error).__name__)}: {plain(error)}"
