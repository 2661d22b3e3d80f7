"""Frozen nominal policies (Sec. 4.4).

Anything callable as ``policy(obs) -> action`` is a nominal policy: the guardrail treats
it as a black box and never updates it. :mod:`guardrl.nominal.bc` provides the
behaviour-cloned actor used on PointMaze.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    """A nominal policy: maps a raw env observation to an action."""

    def __call__(self, obs: Any) -> np.ndarray: ...


@runtime_checkable
class StochasticPolicy(Policy, Protocol):
    """A nominal policy that can also sample (used for online data collection)."""

    def sample(self, obs: Any, rng: np.random.Generator) -> np.ndarray: ...


__all__ = ["Policy", "StochasticPolicy"]
