"""The policy section: BVCF inference latency at batch 1 and 64 against an MLP floor, and training samples/s."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from bvcf.envs import PROPRIO_SIZES, state_size
from bvcf.data.dataset import augment
from bvcf.model.policy import BVCFPolicy
from bvcf.train import DEFAULT_RECIPE, WeightAverage

from .timing import compiled_copy, median_seconds, observation_batch


def bench_policy(resolution: int = 64, repeats: int = 50) -> dict[str, float]:
    torch.manual_seed(0)
    policy = BVCFPolicy().eval()
    mlp = torch.nn.Sequential(torch.nn.Linear(state_size(PROPRIO_SIZES), 256), torch.nn.ReLU(),
                              torch.nn.Linear(256, 256), torch.nn.ReLU(),
                              torch.nn.Linear(256, 7))
    results = {}
    print(f"\n== policy: inference, {resolution}x{resolution} RGB-D, median of {repeats}, "
          f"{torch.get_num_threads()} threads ==")
    print(f"{'batch':>6}{'BVCF ms':>10}{'Hz':>9}{'MLP ms':>9}{'x MLP':>8}")
    for batch in (1, 64):
        obs = observation_batch(batch, resolution)
        state = torch.cat([obs["qpos"], obs["qvel"], obs["tcp_pose"], obs["ft_wrench"]], -1)

        policy.reset()
        with torch.no_grad():  # warm-up fills the LSTM's memory window: the steady state of a rollout
            bvcf = median_seconds(lambda: policy.act(obs), repeats, warmup=policy.config.memory + 2)
            floor = median_seconds(lambda: mlp(state), repeats)
        results[f"act_ms_batch{batch}"] = bvcf * 1e3
        print(f"{batch:>6}{bvcf * 1e3:>10.2f}{batch / bvcf:>9.0f}{floor * 1e3:>9.3f}{bvcf / floor:>8.0f}")

    obs = observation_batch(1, resolution)
    compiled = compiled_copy(policy)
    if compiled is not None:
        compiled.reset()
        with torch.no_grad():  # the warm-up compiles
            seconds = median_seconds(lambda: compiled.act(obs), repeats, warmup=compiled.config.memory + 2)
        results["act_ms_batch1_compiled"] = seconds * 1e3
        print(f"{'1':>6}{seconds * 1e3:>10.2f}{1 / seconds:>9.0f}   compiled (BVCFPolicy.compile_inference), "
              f"x{results['act_ms_batch1'] / (seconds * 1e3):.2f} eager")

    policy.train()
    optimizer, average = policy.optimizer(DEFAULT_RECIPE["lr"]), WeightAverage(policy, 0.999)
    windows, steps = 16, 8
    obs = observation_batch(windows * steps, resolution).reshape(windows, steps)
    batch = TensorDict(observation=obs, action=torch.rand(windows, steps, 7) * 2 - 1, batch_size=[windows, steps])
    generator = torch.Generator().manual_seed(0)

    def train_step():  # what one step of bvcf.train does, the replay buffer's sampling aside
        step_batch = batch.clone(False)
        step_batch["observation"] = augment(batch["observation"], 3, generator)
        loss = policy.loss(step_batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        average.update()

    seconds = median_seconds(train_step, max(5, repeats // 5), warmup=2)
    results["train_samples_per_s"] = windows * steps / seconds
    print(f"training: {windows * steps / seconds:.0f} samples/s ({seconds * 1e3:.0f} ms per step of "
          f"{windows}x{steps})")
    compiled_hz = f", compiled {1e3 / results['act_ms_batch1_compiled']:.0f} Hz" \
        if "act_ms_batch1_compiled" in results else ""
    print(f"target: >= 500 Hz at batch 1  ->  measured {1e3 / results['act_ms_batch1']:.0f} Hz eager{compiled_hz}")
    return results
