"""What every benchmark shares: the median of repeated timings, a synthetic observation batch, and a compiled
copy of a policy."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

import torch
from tensordict import TensorDict

from bvcf.envs import ACTION_DIM, COMMAND_HISTORY, ESTIMATE_SIZE, PROPRIO_SIZES


def median_seconds(fn: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def observation_batch(batch: int, size: int):
    g = torch.Generator().manual_seed(0)
    intrinsic = torch.tensor([[size * 0.9, 0, size / 2], [0, size * 0.9, size / 2], [0, 0, 1.0]])
    extrinsic = torch.tensor([[1.0, 0, 0, 0.1], [0, -1, 0, 0.0], [0, 0, -1, 0.4]])
    return TensorDict(
        rgb=torch.randint(0, 255, (batch, size, size, 3), generator=g, dtype=torch.uint8),
        depth=torch.randint(200, 600, (batch, size, size, 1), generator=g).to(torch.int16),
        intrinsic=intrinsic.expand(batch, 3, 3).clone(), extrinsic=extrinsic.expand(batch, 3, 4).clone(),
        **{key: torch.randn(batch, size, generator=g) for key, size in PROPRIO_SIZES.items()},
        object_estimate=torch.randn(batch, ESTIMATE_SIZE, generator=g),
        previous_actions=torch.rand(batch, COMMAND_HISTORY * ACTION_DIM, generator=g) * 2 - 1, batch_size=[batch])


def compiled_copy(policy):
    """A copy of ``policy`` (same weights, eval mode) with its per-step inference compiled
    (``Policy.compile_inference``), or None where the method does not compile."""
    copy = type(policy)(policy.config).eval()
    copy.load_state_dict(policy.state_dict())
    return copy if copy.compile_inference() else None
