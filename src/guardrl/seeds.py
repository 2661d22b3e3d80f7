"""The one place for episode-seed bases, so that no two purposes share a seed.

* Evaluation episodes (every reported figure): ``EVAL_SEED_BASE + i``.
* Selection-pool episodes (thresholds and presets are chosen on these, never on the
  evaluation seeds): ``SELECTION_SEED_BASE + i``.
* Online-learning episodes of training seed ``k``: ``ONLINE_SEED_BASE + k·10⁶ + i``.
* Offline collection and demonstrations of seed ``k``: ``k·10⁶ + i`` and
  ``k·10⁶ + 500,000 + i``.

With fewer than 10⁶ episodes per purpose and seed these ranges never overlap.
"""

from __future__ import annotations

EVAL_SEED_BASE = 900_000_000
"""First evaluation episode seed; held out from every training stage."""
SELECTION_SEED_BASE = 5_000_000
"""First selection-pool episode seed: never an evaluation seed."""
ONLINE_SEED_BASE = 100_000_000
"""First online-learning episode seed (guardrail and Recovery RL), for training seed 0."""
STRIDE = 1_000_000
"""Seeds reserved per training seed within one purpose."""
DEMONSTRATION_OFFSET = 500_000
"""Offset of behaviour-cloning demonstrations within a seed's collection range."""


def eval_seeds(episodes: int, offset: int = 0) -> list[int]:
    """The held-out evaluation seeds ``EVAL_SEED_BASE + offset + i``."""
    return [EVAL_SEED_BASE + offset + i for i in range(episodes)]


def selection_seeds(episodes: int, offset: int = 0) -> list[int]:
    """The selection-pool seeds ``SELECTION_SEED_BASE + offset + i``."""
    return [SELECTION_SEED_BASE + offset + i for i in range(episodes)]


def online_episode_seed(training_seed: int, episode: int) -> int:
    """Seed of online-learning episode ``episode`` of training seed ``training_seed``."""
    return ONLINE_SEED_BASE + training_seed * STRIDE + episode


def collection_seed(seed: int, episode: int) -> int:
    """Seed of offline-collection episode ``episode`` with collection seed ``seed``."""
    return seed * STRIDE + episode


def demonstration_seed(seed: int, episode: int) -> int:
    """Seed of behaviour-cloning demonstration ``episode`` with seed ``seed``."""
    return seed * STRIDE + DEMONSTRATION_OFFSET + episode
