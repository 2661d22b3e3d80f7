"""Behaviour policies for offline data collection (Sec. 4.3).

The critic must see collision and pre-collision states, which a competent policy rarely
visits, so data come from a mix of behaviours. All of them act from the task-agnostic
:class:`~guardrl.tasks.base.Geometry` plus the task's scripted expert, so one
implementation serves every task family:

* ``task``: the expert with Gaussian action noise (σ drawn per episode);
* ``random``: temporally correlated random actions (an AR(1) process, so the agent
  actually travels instead of jittering in place);
* ``avoid``: a random wander pushed away from obstacles inside the active range R;
* ``seek``: alternates between steering at the nearest obstacle and following the
  expert, so it hits many different walls at many approach angles.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from guardrl.tasks.base import Geometry, away_in_action_space

BEHAVIOURS = ("task", "random", "avoid", "seek")


class Behaviour(Protocol):
    """A data-collection policy: sees the raw observation and the safety geometry."""

    def reset(self, rng: np.random.Generator) -> None: ...

    def __call__(self, obs: Any, geometry: Geometry) -> np.ndarray: ...


class _Box:
    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.scale = (self.high - self.low) / 2.0
        self.mid = (self.high + self.low) / 2.0

    def clip(self, action: np.ndarray) -> np.ndarray:
        return np.clip(action, self.low, self.high).astype(np.float32)

    def from_unit(self, direction: np.ndarray) -> np.ndarray:
        """Map a vector in [-1, 1]^A onto the box."""
        return self.mid + self.scale * direction


class NoisyExpert:
    """The task expert plus Gaussian noise, σ ~ U[noise_min, noise_max] per episode."""

    def __init__(self, expert: Callable[[Any], np.ndarray], low: np.ndarray, high: np.ndarray,
                 noise_min: float = 0.1, noise_max: float = 0.5) -> None:
        self.expert, self.box = expert, _Box(low, high)
        self.noise_min, self.noise_max = noise_min, noise_max
        self.rng = np.random.default_rng(0)
        self.sigma = noise_min

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.sigma = float(rng.uniform(self.noise_min, self.noise_max))

    def __call__(self, obs: Any, geometry: Geometry) -> np.ndarray:
        action = np.asarray(self.expert(obs), dtype=np.float64)
        noise = self.rng.normal(0.0, self.sigma, size=action.shape) * self.box.scale
        return self.box.clip(action + noise)


class CorrelatedRandom:
    """a_t = ρ a_{t−1} + √(1 − ρ²) ξ_t, ξ ~ N(0, I), squashed into the action box."""

    def __init__(self, low: np.ndarray, high: np.ndarray, correlation: float = 0.9) -> None:
        self.box, self.rho = _Box(low, high), correlation
        self.rng = np.random.default_rng(0)
        self.state = np.zeros_like(self.box.low)

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.state = rng.normal(size=self.box.low.shape)

    def step_direction(self) -> np.ndarray:
        xi = self.rng.normal(size=self.state.shape)
        self.state = self.rho * self.state + np.sqrt(1.0 - self.rho**2) * xi
        return np.tanh(self.state)

    def __call__(self, obs: Any, geometry: Geometry) -> np.ndarray:
        return self.box.clip(self.box.from_unit(self.step_direction()))


class Avoider(CorrelatedRandom):
    """Random wander plus a repulsion gain·(1 − d/R)·ĝ inside the active range R."""

    def __init__(self, low: np.ndarray, high: np.ndarray, active_range: float,
                 gain: float = 2.0) -> None:
        super().__init__(low, high, correlation=0.95)
        self.active_range, self.gain = active_range, gain

    def __call__(self, obs: Any, geometry: Geometry) -> np.ndarray:
        direction = self.step_direction()
        closeness = max(0.0, 1.0 - geometry.clearance / self.active_range)
        away = away_in_action_space(geometry.away, direction.shape[0])
        direction = direction + self.gain * closeness * away
        return self.box.clip(self.box.from_unit(np.clip(direction, -1.0, 1.0)))


class Seeker:
    """Alternates 'seek' phases (full speed at the nearest obstacle, −ĝ, plus noise) with
    'travel' phases (the expert); phase lengths are geometric with the given means."""

    def __init__(self, expert: Callable[[Any], np.ndarray], low: np.ndarray, high: np.ndarray,
                 seek_steps: float = 25.0, travel_steps: float = 40.0,
                 noise: float = 0.3) -> None:
        self.expert, self.box = expert, _Box(low, high)
        self.seek_steps, self.travel_steps, self.noise = seek_steps, travel_steps, noise
        self.rng = np.random.default_rng(0)
        self.seeking = True

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.seeking = bool(rng.random() < 0.5)

    def __call__(self, obs: Any, geometry: Geometry) -> np.ndarray:
        mean = self.seek_steps if self.seeking else self.travel_steps
        if self.rng.random() < 1.0 / mean:
            self.seeking = not self.seeking
        if not self.seeking:
            return self.box.clip(np.asarray(self.expert(obs), dtype=np.float64))
        away = away_in_action_space(geometry.away, self.box.low.shape[0])
        direction = -away + self.rng.normal(0.0, self.noise, size=self.box.low.shape)
        return self.box.clip(self.box.from_unit(np.clip(direction, -1.0, 1.0)))


def make_behaviour(name: str, expert: Callable[[Any], np.ndarray], low: np.ndarray,
                   high: np.ndarray, active_range: float) -> Behaviour:
    """Build the behaviour called ``name`` (one of :data:`BEHAVIOURS`)."""
    if name == "task":
        return NoisyExpert(expert, low, high)
    if name == "random":
        return CorrelatedRandom(low, high)
    if name == "avoid":
        return Avoider(low, high, active_range)
    if name == "seek":
        return Seeker(expert, low, high)
    raise ValueError(f"unknown behaviour {name!r}; expected one of {BEHAVIOURS}")
