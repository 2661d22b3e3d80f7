"""Rollouts and the metrics of ``DESIGN.md`` (one definition, used everywhere).

Per episode, c_hard is computed at every executed step's resulting state:
``collisions`` counts hard frames (J_H, Eq. 3.8), ``collision_rate`` is the fraction of
episodes with any, ``cf_success`` is success with zero collisions, ``hard_frame_ratio``
is collisions / steps, ``min_clearance`` the smallest d_obs of the episode.

Evaluation episodes use seeds from :data:`EVAL_SEED_BASE` on, which no training stage
uses (training stages seed episodes with ``seed·10⁶ + i`` for i < 10⁶ and small seeds).
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from guardrl.tasks.base import Task

EVAL_SEED_BASE = 900_000_000
"""First evaluation episode seed; held out from every training stage."""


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

    @property
    def cf_success(self) -> bool:
        return self.task_success and self.collisions == 0

    @property
    def hard_frame_ratio(self) -> float:
        return self.collisions / max(self.steps, 1)


def eval_seeds(episodes: int, offset: int = 0) -> list[int]:
    """The held-out evaluation seeds ``EVAL_SEED_BASE + offset + i``."""
    return [EVAL_SEED_BASE + offset + i for i in range(episodes)]


def run_episode(task: Task, env: Any, policy: Callable[[Any], np.ndarray], seed: int,
                ) -> EpisodeMetrics:
    """Roll out ``policy`` for one episode of ``task`` and measure it."""
    obs, _ = task.reset(env, seed)
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()
    collisions, steps, success = 0, 0, False
    min_clearance = task.geometry(env, obs).clearance
    for _ in range(task.max_episode_steps):
        action = policy(obs)
        obs, _, terminated, truncated, info = env.step(action)
        geometry = task.geometry(env, obs, action)
        steps += 1
        collisions += task.hard(geometry)
        min_clearance = min(min_clearance, geometry.clearance)
        success = success or task.is_success(info)
        if terminated or truncated:
            break
    return EpisodeMetrics(seed=seed, task_success=success, collisions=collisions, steps=steps,
                          min_clearance=float(min_clearance))


def summarize(episodes: Sequence[EpisodeMetrics]) -> dict[str, float]:
    """Aggregate episode metrics into the metric names of ``DESIGN.md``."""
    if not episodes:
        raise ValueError("summarize needs at least one episode")

    def mean(values: Sequence[float]) -> float:
        return float(np.mean(values))

    return {
        "episodes": float(len(episodes)),
        "task_success": mean([e.task_success for e in episodes]),
        "collision_rate": mean([e.collisions > 0 for e in episodes]),
        "mean_collisions": mean([e.collisions for e in episodes]),
        "cf_success": mean([e.cf_success for e in episodes]),
        "hard_frame_ratio": mean([e.hard_frame_ratio for e in episodes]),
        "min_clearance": mean([e.min_clearance for e in episodes]),
        "mean_steps": mean([e.steps for e in episodes]),
        "soft_triggers": mean([e.soft_triggers for e in episodes]),
        "soft_accepted": mean([e.soft_accepted for e in episodes]),
        "recovery_steps": mean([e.recovery_steps for e in episodes]),
    }


def evaluate_policy(task: Task, make_policy: Callable[[Any], Callable[[Any], np.ndarray]],
                    seeds: Sequence[int], progress: bool = True,
                    ) -> tuple[dict[str, float], list[EpisodeMetrics]]:
    """Evaluate the policy built by ``make_policy(env)`` on ``seeds``; (summary, episodes)."""
    env = task.make_env()
    try:
        policy = make_policy(env)
        episodes = []
        bar = tqdm(seeds, desc=f"evaluate {task.name}", disable=not progress)
        for seed in bar:
            episodes.append(run_episode(task, env, policy, seed))
            bar.set_postfix(success=np.mean([e.task_success for e in episodes]),
                            collision=np.mean([e.collisions > 0 for e in episodes]))
    finally:
        env.close()
    return summarize(episodes), episodes


def machine_info() -> dict[str, Any]:
    """Where a result was measured."""
    import os

    return {"platform": platform.platform(), "python": platform.python_version(),
            "cores": os.cpu_count()}


def episode_rows(episodes: Sequence[EpisodeMetrics]) -> list[dict[str, Any]]:
    """Per-episode metrics as JSON-ready dicts."""
    return [asdict(e) | {"cf_success": e.cf_success} for e in episodes]


class Stopwatch:
    """Wall-clock seconds since construction."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.start
