"""Rates over training seeds × held-out episodes: the mean and its 95% interval.

An evaluation row is a score matrix ``Y`` of shape (n_seeds, n_episodes): one trained guard
per training seed, each run on the same held-out episodes (the seeds of
:func:`guardrl.seeds.eval_seeds`, so episode ``j`` starts from the same initial state for
every training seed). The row reports the mean of ``Y`` and a 95% percentile-bootstrap
interval of it from a **two-way (crossed) bootstrap**: every resample draws ``n_seeds``
training seeds with replacement and, independently, ``n_episodes`` episode indices with
replacement, and keeps the same episode indices for every drawn seed; its statistic is the
mean of the resampled ``Y[seeds][:, episodes]``. :data:`REPS` resamples, the 2.5th and
97.5th percentiles, a fixed :data:`BOOTSTRAP_SEED`: the same data give the same interval.

Why this design and not another:

* The episodes are *crossed* with the seeds, not nested in them, and outcomes of one
  initial state tend to agree across seeds (every seed runs the same held-out episodes).
  A hierarchical bootstrap (seeds, then episodes independently within each seed) or one
  over all seed × episode cells treats 3 × 100 runs as 300 independent episodes, and its
  interval can come out narrower than one seed's 100 episodes alone give. The two-way
  bootstrap draws the episode effect once per resample: repeating a seed adds no width
  and takes none away (identical rows give exactly the one-seed episode bootstrap,
  ``tests/test_aggregate.py``). It counts the seed-by-episode noise in both draws, so it
  errs wide, not narrow.
* rliable's ``StratifiedBootstrap`` on the (n_seeds, n_episodes) matrix (runs × tasks)
  expresses neither design. By default it keeps the episodes fixed and resamples seeds
  independently within each episode: that interval holds seed-to-seed noise only. With
  ``task_bootstrap`` it also resamples the episodes but still draws the seeds anew for
  each episode, so the effect of a seed (one trained guard runs all its episodes)
  averages out. rliable 1.2.0 also draws its indices from numpy's global random state
  (its ``random_state`` argument does not reach them), loops in Python over resamples,
  and brings arch, statsmodels, pandas and seaborn; arch 7.2, the newest it allows, does
  not import with pandas 3. Here the resampling is vectorised (resample counts and one
  matrix product per chunk of resamples).

One seed (``n_seeds`` 1, e.g. the nominal, which the training seed does not change, or a
robustness run) reduces to the plain bootstrap over episodes; one episode to the bootstrap
over seeds. Every seed must have run the same episodes: ragged matrices raise
``ValueError``. The paired protocols (:mod:`guardrl.experiments.paired`,
:mod:`guardrl.evaluation.counterfactual`) keep their paired bootstraps
(:func:`guardrl.evaluation.rollout.bootstrap_mean_ci`): they compare rows on the same
instances, and a difference has its own interval.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from guardrl.evaluation.rollout import (
    EPISODE_METRICS,
    EpisodeMetrics,
    episode_values,
    summarize_over_seeds,
)

REPS = 10_000
"""Bootstrap resamples of every interval."""
BOOTSTRAP_SEED = 0
"""Seed of the resampling (fixed: the same per-episode data give the same interval)."""
LEVEL = 0.95
"""Coverage of the interval."""
INTERVAL = {"method": "two-way bootstrap over training seeds and held-out episodes "
                      "(guardrl.evaluation.aggregate)",
            "level": LEVEL, "reps": REPS, "seed": BOOTSTRAP_SEED}
"""What a results file's ``<metric>_ci`` means; run_evaluate writes it as ``interval``."""

_CHUNK = 2_000_000
"""Bound on the elements of one chunk of resample draws (memory)."""


def _score_matrix(per_episode: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """``per_episode`` as a float64 (n_seeds, n_episodes) matrix, or a clear error."""
    if isinstance(per_episode, np.ndarray):
        y = per_episode.astype(np.float64)
    else:
        counts = [len(row) for row in per_episode]
        if len(set(counts)) > 1:
            raise ValueError(
                "every training seed must run the same held-out episodes (the bootstrap "
                f"resamples episodes across seeds); got episode counts {counts}")
        y = np.array([list(row) for row in per_episode], dtype=np.float64)
    if y.ndim != 2 or y.size == 0:
        raise ValueError("need a non-empty (n_seeds, n_episodes) matrix of per-episode "
                         f"values, got shape {y.shape}")
    return y


def _bootstrap(y: np.ndarray, reps: int, seed: int, level: float, centre: np.ndarray,
               ) -> tuple[np.ndarray, np.ndarray]:
    """(lows, highs) of the two-way bootstrap of each metric of ``y`` (n_metrics, n_seeds,
    n_episodes); every metric is resampled with the same seed and episode draws. A metric
    whose values are all equal gets ``[centre, centre]`` (its mean, without rounding)."""
    if y.ndim != 3 or 0 in y.shape:
        raise ValueError(f"need a (n_metrics, n_seeds, n_episodes) array, got {y.shape}")
    if reps < 1:
        raise ValueError(f"reps must be ≥ 1, got {reps}")
    n_metrics, n_seeds, n_episodes = y.shape
    # two streams, so the episode draws do not depend on n_seeds (nor the seed draws on
    # n_episodes)
    seed_rng, episode_rng = (np.random.default_rng(s)
                             for s in np.random.SeedSequence(seed).spawn(2))
    flat_y = y.reshape(n_metrics * n_seeds, n_episodes)
    boot = np.empty((reps, n_metrics))
    chunk = max(1, _CHUNK // (n_seeds + n_episodes))
    for start in range(0, reps, chunk):
        c = min(reps, start + chunk) - start
        # how often each seed and each episode is drawn (they sum to n_seeds, n_episodes)
        row = np.arange(c)[:, None]
        seeds = seed_rng.integers(0, n_seeds, size=(c, n_seeds)) + row * n_seeds
        episodes = episode_rng.integers(0, n_episodes, size=(c, n_episodes)) + row * n_episodes
        w_seed = np.bincount(seeds.ravel(), minlength=c * n_seeds).reshape(c, n_seeds)
        w_ep = np.bincount(episodes.ravel(), minlength=c * n_episodes).reshape(c, n_episodes)
        # mean of Y[seeds][:, episodes] = w_seed · Y · w_ep / (n_seeds · n_episodes); exact
        # for counts and 0/1 outcomes (integer sums)
        per_seed = (w_ep.astype(np.float64) @ flat_y.T).reshape(c, n_metrics, n_seeds)
        boot[start:start + c] = np.einsum("cms,cs->cm", per_seed, w_seed.astype(np.float64))
    boot /= n_seeds * n_episodes
    low, high = np.percentile(boot, [50 - 50 * level, 50 + 50 * level], axis=0)
    # a resampled mean lies within the data's range: clip the rounding of float metrics
    lo_y, hi_y = y.min(axis=(1, 2)), y.max(axis=(1, 2))
    low, high = np.clip(low, lo_y, hi_y), np.clip(high, lo_y, hi_y)
    flat = lo_y == hi_y
    return np.where(flat, centre, low), np.where(flat, centre, high)


def seed_episode_cis(scores: np.ndarray, reps: int = REPS, seed: int = BOOTSTRAP_SEED,
                     level: float = LEVEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Means and two-way bootstrap intervals of several metrics of one row at once.

    ``scores`` has shape (n_metrics, n_seeds, n_episodes), finite values; every metric is
    resampled with the same seed and episode draws. Returns (means, lows, highs), each of
    shape (n_metrics,).
    """
    y = np.asarray(scores, dtype=np.float64)
    if not np.all(np.isfinite(y)):
        raise ValueError("per-episode values must be finite")
    means = y.mean(axis=2).mean(axis=1)  # the mean over seeds of the per-seed means
    low, high = _bootstrap(y, reps, seed, level, means)
    return means, low, high


def seed_episode_ci(per_episode: Sequence[Sequence[float]] | np.ndarray, reps: int = REPS,
                    seed: int = BOOTSTRAP_SEED, level: float = LEVEL,
                    ) -> tuple[float, float, float]:
    """(mean, low, high) of one metric: ``per_episode[i][j]`` is seed ``i``'s episode ``j``.

    Ragged input (seeds with different episode counts) raises ``ValueError``.
    """
    means, low, high = seed_episode_cis(_score_matrix(per_episode)[None], reps, seed, level)
    return float(means[0]), float(low[0]), float(high[0])


def _episodes(rows: Sequence[EpisodeMetrics | Mapping[str, Any]]) -> list[EpisodeMetrics]:
    return [e if isinstance(e, EpisodeMetrics) else EpisodeMetrics(**e) for e in rows]


def summarize_with_cis(rows: Sequence[Mapping[str, float]],
                       per_episode: Sequence[Sequence[EpisodeMetrics | Mapping[str, Any]]],
                       reps: int = REPS, seed: int = BOOTSTRAP_SEED) -> dict[str, Any]:
    """One evaluation row: :func:`~guardrl.evaluation.rollout.summarize_over_seeds` of the
    per-seed ``rows`` (means and ``<metric>_std``), plus ``<metric>_ci`` ([low, high], the
    two-way bootstrap of this module) for every per-episode metric the rows carry, and
    ``n_seeds`` / ``n_episodes``: the shape of the matrix behind the intervals.

    ``per_episode[i]`` is training seed ``i``'s episodes (``EpisodeMetrics`` or their
    ``dataclasses.asdict``). It may hold fewer seeds than ``rows`` where the rows repeat one
    evaluation (the nominal, which no training seed changes): the interval uses the
    distinct evaluations only. Episode ``j`` must be the same episode seed for every
    training seed.
    """
    out: dict[str, Any] = dict(summarize_over_seeds([dict(r) for r in rows]))
    seeds = [_episodes(r) for r in per_episode]
    if not seeds:
        raise ValueError("summarize_with_cis needs the episodes of at least one seed")
    counts = [len(s) for s in seeds]
    if len(set(counts)) > 1 or counts[0] == 0:
        raise ValueError(
            "every training seed must run the same held-out episodes (the bootstrap "
            f"resamples episodes across seeds); got episode counts {counts}")
    order = [e.seed for e in seeds[0]]
    if any([e.seed for e in s] != order for s in seeds[1:]):
        raise ValueError("the training seeds ran different episode seeds (or in another "
                         "order); the two-way bootstrap needs the same episodes for each")
    values = [episode_values(s) for s in seeds]
    scores = {k: np.array([v[k] for v in values]) for k in EPISODE_METRICS if k in out}
    names = [k for k, y in scores.items() if np.all(np.isfinite(y))]  # no interval of inf
    if names:
        y = np.array([scores[k] for k in names])
        centre = np.array([out[k] for k in names])
        means = y.mean(axis=2).mean(axis=1)
        for k, m in zip(names, means, strict=True):
            if not np.isclose(m, out[k], rtol=1e-9, atol=1e-12):
                raise ValueError(f"{k}: the per-seed rows' mean {out[k]} is not the mean of "
                                 f"their episodes {m}; rows and per_episode disagree")
        low, high = _bootstrap(y, reps, seed, LEVEL, centre)
        for k, lo, hi in zip(names, low, high, strict=True):
            out[f"{k}_ci"] = [float(lo), float(hi)]
    out["n_seeds"] = len(seeds)
    out["n_episodes"] = counts[0]
    return out
