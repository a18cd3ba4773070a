"""The seed ranges of the experiment's protocol: what each range of episode seeds serves (see docs/protocol.md).

A seed fixes an episode (the object, its pose, every disturbance), so a range of seeds is a set of episodes. The
ranges are disjoint, so that no episode a method learned from or was chosen on is an episode it is tested on:

- demonstrations: from :data:`DEMO_SEED_START` (0) up, below :data:`VALIDATION_SEEDS`, each disturbance level's
  share from its own start (:data:`DEMO_LEVEL_SEED_START`);
- validation: :data:`VALIDATION_SEEDS`, every choice (options, budgets, learning curves, the end-of-training
  evaluation of ``bvcf.train``, probes);
- test: :data:`TEST_SEEDS`, only the published tables of ``bvcf.evaluate``, once per configuration;
- DAgger rounds from :data:`bvcf.data.dagger.DAGGER_SEED_BASE`, RL training episodes from
  :data:`bvcf.baselines.rl_ppo.RL_SEED_BASE`, both above the test range.
"""

from __future__ import annotations

PROTOCOL = "fair-1"
"""the protocol a trial was run under (docs/protocol.md); trials without it predate it: their cells are reported as
from the old protocol (task knowledge inside BVCF, choices made on the test seeds)"""


def predates_protocol(trials) -> bool:
    """Whether any of these trial records was run under another protocol than :data:`PROTOCOL` (or before it
    was recorded): the cell they make is from the old protocol."""
    return any(trial.get("protocol") != PROTOCOL for trial in trials)


DEMO_SEED_START = 0
"""the first demonstration episode's seed (episode k is seeded DEMO_SEED_START + k, skipping failed tries)"""
DEMO_LEVEL_SEED_START = {"none": 0, "moderate": 30_000, "strong": 60_000}
"""the first demonstration seed of each disturbance level's share of a training set: each level's episodes
are episodes of their own, below the validation seeds"""
VALIDATION_SEEDS = range(90_000, 100_000)
"""the validation episodes: every training-time evaluation, option and budget choice, learning curve and probe"""
TEST_SEEDS = range(100_000, 200_000)
"""the test episodes: only the published tables (bvcf.evaluate, bvcf.reproduce)"""


def seed_range_text(seeds: range) -> str:
    return f"{seeds.start}..{seeds.stop - 1}"


def overlaps_test_seeds(start: int, count: int) -> bool:
    """Whether seeds ``start .. start + count - 1`` meet :data:`TEST_SEEDS`."""
    return count > 0 and start < TEST_SEEDS.stop and start + count > TEST_SEEDS.start


def check_not_test_seeds(start: int, count: int, option: str = "--eval-seed-start") -> None:
    """A ValueError naming both ranges when a training-time evaluation would use test seeds."""
    if overlaps_test_seeds(start, count):
        raise ValueError(f"{option} {start}: the evaluation seeds {start}..{start + count - 1} overlap the test "
                         f"seeds {seed_range_text(TEST_SEEDS)}, which only the published tables use; validation "
                         f"seeds are {seed_range_text(VALIDATION_SEEDS)} (pass --allow-test-seeds to use them anyway)")
