"""Velocity-perturbation stress test (thesis Sec. 5.1.2.2, Table 5.2, Fig. 5.2).

A perturbation overrides the evaluated policy (nominal or guarded) for ``forced_steps`` = 5
consecutive steps with a full push toward the nearest obstacle, a = clip(−ĝ · a_max), and
then hands control back. The metric is the 10-step post-perturbation survival: the
fraction of perturbations after which none of the states reached by the first
``survival_window`` = 10 actions of the returned-to policy is a hard frame
(d_obs ≤ ε_coll, Eq. 4.2). The guardrail cannot act during the push; survival measures
whether it escapes the danger region once it can (Sec. 5.1.2.2).

:class:`PerturbedPolicy` wraps any evaluation policy and plugs into
:func:`guardrl.evaluation.rollout.run_episode` unchanged: it implements ``act(obs, geometry)``,
``reset()``, passes the inner policy's ``counters`` through, and reports
``last_tier = FORCED_TIER`` (-2, no guard tier) on forced steps so traces and figures can mark them.

Design choices where the thesis is silent:

* Schedule: ``perturbations`` = 2 starts per episode, drawn uniformly among all start
  sets with starts in [``earliest_start``, ``latest_start``] = [10, 150] that are at least
  ``min_gap`` = 30 steps apart (so one perturbation's forced steps and survival window
  end before the next begins). The rng is seeded by (seed, episode index), so the same seed
  gives the same schedules in the same order. Starts are early enough that almost every
  Large-maze episode (≈ 480 steps on average) lives through both; a perturbation whose
  episode ends before its last forced step is not counted.
* The push direction ĝ is re-read from each forced step's current geometry (always toward
  the then-nearest wall), with a_max = 1 (the PointMaze action box), then clipped to the box.
* The inner policy is not called during forced steps (its state, e.g. a Recovery lock,
  carries over).
* The survival window covers the states produced by the 10 actions after control returns;
  ``run_episode`` shows a state to the policy when the next action is due, so the state
  after an episode's last action is not seen. A window cut short by the episode's end is
  judged on the states it saw.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from guardrl.errors import ConfigError
from guardrl.tasks.base import Geometry, Task, away_in_action_space

__all__ = [
    "FORCED_TIER",
    "EpisodePerturbations",
    "PerturbationConfig",
    "PerturbationRecord",
    "PerturbedPolicy",
    "perturbation_schedule",
    "push_action",
]

FORCED_TIER = -2
"""``last_tier`` of a forced step (one above the guard's highest tier, Recovery = 4)."""


@dataclass(frozen=True)
class PerturbationConfig:
    """The stress test's parameters (Sec. 5.1.2.2; the schedule is ours)."""

    forced_steps: int = 5
    """Consecutive steps each perturbation overrides the policy."""
    perturbations: int = 2
    """Perturbations per episode."""
    earliest_start: int = 10
    """No perturbation starts before this episode step (0-based)."""
    latest_start: int = 150
    """No perturbation starts after this episode step."""
    min_gap: int = 30
    """Minimum number of steps between two perturbation starts."""
    survival_window: int = 10
    """Steps after control returns in which a hard frame counts as not surviving."""
    push_magnitude: float = 1.0
    """a_max: the push is −ĝ · a_max, clipped to the action box."""

    def __post_init__(self) -> None:
        if self.forced_steps < 1 or self.survival_window < 1 or self.perturbations < 0:
            raise ConfigError("forced_steps and survival_window must be ≥ 1 and "
                              "perturbations ≥ 0")
        if self.earliest_start < 0 or self.push_magnitude <= 0.0:
            raise ConfigError("earliest_start must be ≥ 0 and push_magnitude positive")
        if self.perturbations > 1 and self.min_gap < self.forced_steps:
            raise ConfigError(f"min_gap {self.min_gap} is shorter than forced_steps "
                              f"{self.forced_steps}: perturbations would overlap")
        span = self.latest_start - self.earliest_start
        if self.perturbations > 0 and span < (self.perturbations - 1) * self.min_gap:
            raise ConfigError(f"{self.perturbations} starts at least {self.min_gap} apart do "
                              f"not fit in [{self.earliest_start}, {self.latest_start}]")


def perturbation_schedule(config: PerturbationConfig, seed: int, episode: int) -> list[int]:
    """Sorted start steps of episode ``episode``'s perturbations (same inputs, same list).

    Uniform over all start sets in [earliest, latest] with gaps ≥ min_gap: sort k uniform
    draws from the range shrunk by (k − 1)·min_gap, then shift the i-th by i·min_gap.
    """
    k = config.perturbations
    if k == 0:
        return []
    rng = np.random.default_rng([seed, episode, 0x9E27])
    high = config.latest_start - (k - 1) * config.min_gap
    draws = np.sort(rng.integers(config.earliest_start, high + 1, size=k))
    return [int(d) + i * config.min_gap for i, d in enumerate(draws)]


def push_action(geometry: Geometry, magnitude: float, low: np.ndarray,
                high: np.ndarray) -> np.ndarray:
    """The forced action −ĝ · a_max, clipped to the action box."""
    away = away_in_action_space(geometry.away, np.shape(low)[0])
    return np.clip(-away * magnitude, low, high)


@dataclass
class PerturbationRecord:
    """One scheduled perturbation and what followed it."""

    start: int
    """Episode step of the first forced action."""
    forced_done: int = 0
    """Forced actions executed so far."""
    window_seen: int = 0
    """States of the survival window observed so far."""
    hard_in_window: bool = False
    """A hard frame occurred in the survival window."""

    def occurred(self, forced_steps: int) -> bool:
        """All forced steps were executed."""
        return self.forced_done >= forced_steps


@dataclass
class EpisodePerturbations:
    """Per-episode summary of the stress test."""

    schedule: list[int]
    records: list[PerturbationRecord]
    flags: list[tuple[int, bool]] = field(default_factory=list)
    """(episode step, forced) for every executed action, for figures."""

    def occurred(self, forced_steps: int) -> int:
        return sum(r.occurred(forced_steps) for r in self.records)

    def survived(self, forced_steps: int) -> int:
        return sum(r.occurred(forced_steps) and not r.hard_in_window for r in self.records)


class PerturbedPolicy:
    """Wraps an evaluation policy with the five-step velocity perturbations of Sec. 5.1.2.2.

    ``episodes`` holds one :class:`EpisodePerturbations` per episode run so far (the current
    one last); :meth:`survival` is the 10-step survival over all of them.
    """

    def __init__(self, task: Task, env: Any, policy: Callable[[Any], np.ndarray],
                 config: PerturbationConfig | None = None, seed: int = 0) -> None:
        self.task, self.env, self.policy = task, env, policy
        self.config = config if config is not None else PerturbationConfig()
        self.seed = seed
        space = env.action_space
        self.low = np.asarray(space.low, dtype=np.float64)
        self.high = np.asarray(space.high, dtype=np.float64)
        self.episodes: list[EpisodePerturbations] = []
        self.last_tier = 0
        self._step = 0

    @property
    def counters(self) -> dict[str, int]:
        """The inner policy's intervention counters (empty for a plain nominal)."""
        counters: dict[str, int] = getattr(self.policy, "counters", {})
        return counters

    @property
    def current(self) -> EpisodePerturbations:
        """The running episode's bookkeeping (:meth:`reset` starts one)."""
        if not self.episodes:
            self.reset()
        return self.episodes[-1]

    @property
    def schedule(self) -> list[int]:
        """The running episode's perturbation starts."""
        return self.current.schedule

    def reset(self) -> None:
        """Start a new episode: draw its schedule and reset the inner policy."""
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()
        schedule = perturbation_schedule(self.config, self.seed, len(self.episodes))
        self.episodes.append(EpisodePerturbations(
            schedule=schedule, records=[PerturbationRecord(start=s) for s in schedule]))
        self._step = 0
        self.last_tier = 0

    def is_forced(self, step: int) -> bool:
        """Whether the action of episode step ``step`` is forced."""
        return any(s <= step < s + self.config.forced_steps for s in self.current.schedule)

    def _observe(self, geometry: Geometry) -> None:
        """Book the state reached by the previous action into open survival windows."""
        hard = self.task.hard(geometry)
        cfg = self.config
        for record in self.current.records:
            returned = record.start + cfg.forced_steps  # first step of returned control
            # The state seen at step t was produced by the action of step t − 1.
            if record.occurred(cfg.forced_steps) and \
                    returned < self._step <= returned + cfg.survival_window:
                record.window_seen += 1
                record.hard_in_window = record.hard_in_window or hard

    def act(self, obs: Any, geometry: Geometry) -> np.ndarray:
        episode = self.current
        self._observe(geometry)
        step = self._step
        forced = self.is_forced(step)
        if forced:
            action = push_action(geometry, self.config.push_magnitude, self.low, self.high)
            for record in episode.records:
                if record.start <= step < record.start + self.config.forced_steps:
                    record.forced_done += 1
            self.last_tier = FORCED_TIER
        else:
            inner_act = getattr(self.policy, "act", None)
            action = inner_act(obs, geometry) if callable(inner_act) else self.policy(obs)
            self.last_tier = int(getattr(self.policy, "last_tier", 0))
        episode.flags.append((step, forced))
        self._step += 1
        return np.asarray(action, dtype=np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        return self.act(obs, self.task.geometry(self.env, obs))

    def counts(self) -> list[dict[str, int]]:
        """Per episode: scheduled, occurred and survived perturbations."""
        forced = self.config.forced_steps
        return [{"scheduled": len(e.schedule), "occurred": e.occurred(forced),
                 "survived": e.survived(forced)} for e in self.episodes]

    def survival(self) -> float:
        """10-step post-perturbation survival over every perturbation that occurred so far
        (NaN before any has)."""
        rows = self.counts()
        occurred = sum(r["occurred"] for r in rows)
        if occurred == 0:
            return float("nan")
        return sum(r["survived"] for r in rows) / occurred
