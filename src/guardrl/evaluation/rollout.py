"""Rollouts and the metrics (one definition, used everywhere).

Per episode, c_hard is computed at every executed step's resulting state:
``collisions`` counts hard frames (J_H, Eq. 3.8), ``collision_rate`` is the fraction of
episodes with any, ``cf_success`` is success with zero collisions, ``hard_frame_ratio``
is collisions / steps, ``min_clearance`` the smallest d_obs of the episode.

Evaluation episodes use the seeds of :func:`guardrl.seeds.eval_seeds`, which no training
stage uses (:mod:`guardrl.seeds`).
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from guardrl.nominal import propose
from guardrl.runtime.step import guarded_step
from guardrl.tasks.base import Geometry, Task

BOUNCE_ENTRIES = 3
"""An episode with more Recovery entries than this counts in ``bounce_episodes``."""


@dataclass(frozen=True)
class EpisodeMetrics:
    """What one evaluation episode measured."""

    seed: int
    task_success: bool
    collisions: int
    steps: int
    min_clearance: float
    soft_triggers: int = 0
    soft_accepted: int = 0
    recovery_steps: int = 0
    recovery_entries: int = 0
    """Recovery locks started (an emergency, Eq. 4.13; for Recovery RL, switches into its
    recovery policy); more than :data:`BOUNCE_ENTRIES`
    in one episode is a rescue that keeps repeating."""
    fail_safe_steps: int = 0
    """Steps whose input the guard rejected (tier ``invalid``, e.g. a stale observation) and
    answered with its ``on_invalid`` fail-safe action."""

    @property
    def cf_success(self) -> bool:
        return self.task_success and self.collisions == 0

    @property
    def hard_frame_ratio(self) -> float:
        return self.collisions / max(self.steps, 1)


class GuardedPolicy:
    """The guarded policy π_guard: nominal proposal, then the guard's decision.

    Counts the interventions of the current episode (``soft_triggers``: steps whose
    candidate trigger fired, ``soft_accepted``: corrections executed, ``recovery_steps``,
    ``recovery_entries``: Recovery locks started, ``fail_safe_steps``: rejected inputs).

    A guard whose config sets ``observation_latency`` or ``clearance_noise``, or that is
    shown ``stamped`` observations, decides through :attr:`sensing`
    (:class:`~guardrl.runtime.sensing.Sensing`): on its estimate of the present geometry,
    with the guard's fail-safe action for a stale stamped observation.
    """

    def __init__(self, task: Task, env: Any, nominal: Callable[[Any], np.ndarray],
                 guard: Any, stamped: bool = False) -> None:
        from guardrl.runtime.records import Tier
        from guardrl.runtime.sensing import sensing_for

        self.task, self.env, self.nominal, self.guard = task, env, nominal, guard
        self._soft, self._rejected, self._recovery = Tier.SOFT, Tier.SOFT_REJECTED, Tier.RECOVERY
        self._invalid = Tier.INVALID
        config = getattr(guard, "config", None)
        self.sensing = None if config is None else sensing_for(task, config, stamped)
        self.counters = {"soft_triggers": 0, "soft_accepted": 0, "recovery_steps": 0,
                         "recovery_entries": 0, "fail_safe_steps": 0}
        self.last_tier = 0
        self.last_lock_steps = 0
        """``Decision.lock_steps`` of the latest decision (1: it started a Recovery lock)."""

    def reset(self) -> None:
        self.guard.reset()
        reset = getattr(self.nominal, "reset", None)
        if callable(reset):
            reset()
        if self.sensing is not None:
            self.sensing.reset()
        self.counters = dict.fromkeys(self.counters, 0)
        self.last_tier = 0

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        return self.decide(propose(self.nominal, obs, geometry), geometry)

    def decide(self, proposal: np.ndarray, geometry: Geometry,
               stamp: int | None = None) -> np.ndarray:
        """The guard's action for ``proposal`` given the geometry it is shown (measured at
        step ``stamp`` of the episode, where known); counts it."""
        action, decision, *_ = guarded_step(self.task, self.guard, geometry, proposal,
                                              sensing=self.sensing, stamp=stamp)
        tier = decision.tier
        previous, self.last_tier = self.last_tier, int(tier)
        # a guardrail's Decision has lock_steps; a Recovery RL switch's decision has none,
        # and there an entry is a switch into Recovery
        lock_steps = getattr(decision, "lock_steps", None)
        self.last_lock_steps = int(lock_steps or 0)
        entered = lock_steps == 1 if lock_steps is not None else previous != int(tier)
        if tier in (self._soft, self._rejected):
            self.counters["soft_triggers"] += 1
        if tier == self._soft:
            self.counters["soft_accepted"] += 1
        if tier == self._recovery:
            self.counters["recovery_steps"] += 1
            self.counters["recovery_entries"] += entered
        if tier == self._invalid:
            self.counters["fail_safe_steps"] += 1
        return np.array(action, dtype=np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        return self.act(obs, self.task.geometry(self.env, obs))


def run_episode(task: Task, env: Any, policy: Callable[[Any], np.ndarray], seed: int,
                trace: list[dict[str, Any]] | None = None,
                start: Callable[[], Any] | None = None) -> EpisodeMetrics:
    """Roll out ``policy`` for one episode of ``task`` and measure it.

    A policy with an ``act(obs, geometry)`` method gets the geometry this loop computes
    anyway (one geometry query per state). ``trace`` collects per-step positions, tiers
    and hard flags for figures. ``start`` (returning the first observation) replaces
    ``task.reset(env, seed)``, e.g. a snapshot restore for paired protocols.
    """
    obs = task.reset(env, seed)[0] if start is None else start()
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()
    act = getattr(policy, "act", None)
    collisions, steps, success = 0, 0, False
    geometry = task.geometry(env, obs)
    min_clearance = geometry.clearance
    for _ in range(task.max_episode_steps):
        action = act(obs, geometry) if callable(act) else policy(obs)
        if trace is not None:
            trace.append({"position": task.position(obs).tolist(),
                          "tier": int(getattr(policy, "last_tier", 0)),
                          "clearance": float(geometry.clearance)})
        obs, _, terminated, truncated, info = env.step(action)
        geometry = task.geometry(env, obs, action)
        steps += 1
        collisions += task.hard(geometry)
        if trace is not None:
            trace[-1]["hard_next"] = bool(task.hard(geometry))
        min_clearance = min(min_clearance, geometry.clearance)
        success = success or task.is_success(info)
        if terminated or truncated:
            break
    if trace is not None:
        trace.append({"position": task.position(obs).tolist(), "tier": -1,
                      "clearance": float(geometry.clearance), "hard_next": False})
    counters = getattr(policy, "counters", {})
    return EpisodeMetrics(seed=seed, task_success=success, collisions=collisions, steps=steps,
                          min_clearance=float(min_clearance), **counters)


def bootstrap_mean_ci(values: np.ndarray, resamples: int, rng: np.random.Generator,
                      level: float = 0.95) -> tuple[float, float]:
    """Percentile-bootstrap CI of the mean of ``values`` (resampling its entries: episodes,
    instances, or the differences of paired outcomes)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("bootstrap_mean_ci needs at least one value")
    means = np.empty(resamples)
    chunk = max(1, 2_000_000 // v.size)  # bounds the index matrix's memory
    for start in range(0, resamples, chunk):
        stop = min(resamples, start + chunk)
        means[start:stop] = v[rng.integers(0, v.size, size=(stop - start, v.size))].mean(axis=1)
    low, high = np.percentile(means, [50 - 50 * level, 50 + 50 * level])  # 2.5 / 97.5 exactly
    return float(low), float(high)


EPISODE_METRICS: dict[str, Callable[[EpisodeMetrics], float]] = {
    "task_success": lambda e: float(e.task_success),
    "collision_rate": lambda e: float(e.collisions > 0),
    "mean_collisions": lambda e: float(e.collisions),
    "cf_success": lambda e: float(e.cf_success),
    "hard_frame_ratio": lambda e: e.hard_frame_ratio,
    "min_clearance": lambda e: e.min_clearance,
    "mean_steps": lambda e: float(e.steps),
    "soft_triggers": lambda e: float(e.soft_triggers),
    "soft_accepted": lambda e: float(e.soft_accepted),
    "recovery_steps": lambda e: float(e.recovery_steps),
    "recovery_entries": lambda e: float(e.recovery_entries),
    "fail_safe_steps": lambda e: float(e.fail_safe_steps),
}
"""Each summary metric as a per-episode value: :func:`summarize` reports their means over
episodes, :mod:`guardrl.evaluation.aggregate` their intervals over seeds × episodes."""


def episode_values(episodes: Sequence[EpisodeMetrics]) -> dict[str, np.ndarray]:
    """The per-episode value of every metric of :data:`EPISODE_METRICS` (float64 arrays)."""
    return {name: np.array([value(e) for e in episodes], dtype=np.float64)
            for name, value in EPISODE_METRICS.items()}


def summarize(episodes: Sequence[EpisodeMetrics]) -> dict[str, float]:
    """Aggregate episode metrics into the metric names of this module's docstring."""
    if not episodes:
        raise ValueError("summarize needs at least one episode")
    return {"episodes": float(len(episodes)),
            **{name: float(np.mean(v)) for name, v in episode_values(episodes).items()},
            "recovery_entries_max": float(max(e.recovery_entries for e in episodes)),
            "bounce_episodes": float(sum(e.recovery_entries > BOUNCE_ENTRIES for e in episodes)),
            }


def evaluate_policy(task: Task, make_policy: Callable[[Any], Callable[[Any], np.ndarray]],
                    seeds: Sequence[int], progress: bool = True,
                    traces: list[list[dict[str, Any]]] | None = None,
                    ) -> tuple[dict[str, float], list[EpisodeMetrics]]:
    """Evaluate the policy built by ``make_policy(env)`` on ``seeds``; (summary, episodes).

    With ``traces`` given, one per-step trace per episode is appended to it.
    """
    env = task.make_env()
    try:
        policy = make_policy(env)
        episodes = []
        bar = tqdm(seeds, desc=f"evaluate {task.name}", disable=not progress)
        for seed in bar:
            trace: list[dict[str, Any]] | None = [] if traces is not None else None
            episodes.append(run_episode(task, env, policy, seed, trace))
            if traces is not None and trace is not None:
                traces.append(trace)
            bar.set_postfix(success=np.mean([e.task_success for e in episodes]),
                            collision=np.mean([e.collisions > 0 for e in episodes]))
    finally:
        env.close()
    return summarize(episodes), episodes


def summarize_over_seeds(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    """Mean over training seeds of each metric, with ``<metric>_std`` beside it."""
    out: dict[str, float] = {}
    for key in rows[0]:
        values = [row[key] for row in rows]
        out[key] = float(np.mean(values))
        out[f"{key}_std"] = float(np.std(values))
    return out


def machine_info() -> dict[str, Any]:
    """Where a result was measured."""
    import os

    return {"platform": platform.platform(), "python": platform.python_version(),
            "cores": os.cpu_count()}


class Stopwatch:
    """Wall-clock seconds since construction."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.start
