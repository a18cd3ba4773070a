"""The methods section: every registered method's inference latency side by side, as ratios to BVCF."""

from __future__ import annotations

from typing import Callable

import torch

from bvcf.registry import METHODS, build_policy, method_config

from .timing import median_seconds, observation_batch


def bench_methods(resolution: int = 64, repeats: int = 20) -> dict[str, float]:
    torch.manual_seed(0)
    rows: list[tuple[str, Callable[[int], Callable[[], object]], float]] = []

    def stepper(policy, warmup_steps: int = 10):
        def make(batch):
            obs = observation_batch(batch, resolution)
            policy.reset()
            for _ in range(warmup_steps):
                policy.act(obs)
            return lambda: policy.act(obs)
        return make

    for name in METHODS:
        try:
            policy = build_policy(name, method_config(name)).eval()
        except ImportError as error:  # an optional extra that is not installed
            print(f"{name}: skipped ({error})")
            continue
        if policy.replan_every > 1:  # an action chunk: one inference serves replan_every steps
            def make(batch, policy=policy):
                obs = observation_batch(batch, resolution)

                def replan():
                    policy.reset()  # an empty queue: this act infers a chunk
                    return policy.act(obs)
                return replan
            rows.append((f"{name}, per replanning", make, 1.0))
            rows.append((f"{name}, per step (1/{policy.replan_every} of a replanning)", make,
                         1.0 / policy.replan_every))
        else:
            rows.append((name, stepper(policy), 1.0))
    results = {}
    print(f"\n== methods: inference, {resolution}x{resolution} RGB-D, median ms, {torch.get_num_threads()} threads ==")
    print(f"{'method':<42}{'batch 1':>9}{'x BVCF':>8}{'batch 64':>10}{'x BVCF':>8}")
    reference = {}
    with torch.no_grad():
        for label, make, share in rows:
            cells = []
            for batch in (1, 64):
                ms = median_seconds(make(batch), repeats if batch == 1 else max(3, repeats // 4), warmup=1) * 1e3 * share
                reference.setdefault(batch, ms)  # the first row is BVCF
                results[f"{label} batch{batch}"] = ms
                cells.append(f"{ms:>9.2f}{ms / reference[batch]:>8.2f}")
            print(f"{label:<42}" + "".join(cells))
    return results
