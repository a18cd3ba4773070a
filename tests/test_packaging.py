"""The base install serves a ManiSkill user who only reuses the tasks: bvcf.tasks imports, and each task makes
and steps, with none of the training or web packages importable."""

import subprocess
import sys
import textwrap

from bvcf.tasks import TASK_IDS

BLOCKED = ("viser", "torchrl", "tensordict", "diffusers", "plotly", "tensorboard", "sentence_transformers")

SCRIPT = textwrap.dedent(f"""
    import importlib.abc, sys

    class Refuse(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in {BLOCKED!r}:
                raise ImportError(f"{{name}} is not part of the base install")
            return None

    sys.meta_path.insert(0, Refuse())
    import gymnasium as gym
    import torch
    import bvcf.tasks
    for task in {TASK_IDS!r}:
        env = gym.make(task, obs_mode="state", num_envs=1)
        env.reset(seed=0)
        env.step(torch.zeros(1, 7))
        env.close()
    print("ok", sorted(m for m in sys.modules if m.split(".")[0] in {BLOCKED!r}))
""")


def test_the_tasks_make_and_step_without_the_training_or_web_packages():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith("ok []"), done.stdout
