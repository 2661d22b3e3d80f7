"""Replay buffer of labelled transitions for online guardrail learning (Sec. 4.7).

Episodes are turned into transitions only when they end (the soft label looks H steps
ahead), by :func:`episode_transitions`, which both the online learner and the offline
dataset use, so online and offline samples carry exactly the same fields:

* ``features``, ``action``, ``next_features``, ``hard`` (c_hard(s_t)), ``terminal``;
* ``nominal`` (a_nom(s_t), deterministic), ``away``, ``clearance`` — for the Recovery
  Actor's losses;
* ``next_nominal``, ``next_clearance``, ``next_approach`` — to simulate the guard at s′
  for the 1-step hard target;
* ``nstep_return`` = Σ_{k<m} γ_S^k c_soft(t+k), ``nstep_features``, ``nstep_nominal``,
  ``nstep_clearance``, ``nstep_approach`` of s_{t+m} and ``nstep_discount`` = γ_S^m (0 if
  the episode terminated there), m = min(n, T − t) — the n-step soft target.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from guardrl.errors import ConfigError

FIELDS = (
    "features", "action", "next_features", "hard", "terminal", "nominal", "away",
    "clearance", "next_nominal", "next_clearance", "next_approach", "nstep_return",
    "nstep_features", "nstep_nominal", "nstep_clearance", "nstep_approach", "nstep_discount",
)


def episode_transitions(states: Mapping[str, np.ndarray], actions: np.ndarray,
                        terminated: bool, n_step: int, soft_discount: float,
                        ) -> dict[str, np.ndarray]:
    """Transitions of one episode of T steps.

    ``states`` holds per-state arrays with T + 1 rows: ``features``, ``nominal``,
    ``clearance``, ``approach``, ``away``, ``hard``, ``soft``. ``terminated`` says whether
    the last state is terminal (success), as opposed to a truncation.
    """
    if n_step < 1:
        raise ConfigError(f"n_step must be ≥ 1, got {n_step}")
    T = len(actions)
    rows = {k: np.asarray(v) for k, v in states.items()}
    for key, value in rows.items():
        if len(value) != T + 1:
            raise ValueError(f"states[{key!r}] has {len(value)} rows, expected T + 1 = {T + 1}")
    t = np.arange(T)
    m = np.minimum(n_step, T - t)
    end = t + m
    powers = soft_discount ** np.arange(n_step)
    soft = rows["soft"].astype(np.float64)
    nstep_return = np.array([np.dot(powers[: m[i]], soft[i:end[i]]) for i in range(T)])
    discount = soft_discount**m
    if terminated:
        discount = np.where(end == T, 0.0, discount)
    terminal = np.zeros(T, dtype=np.float32)
    if terminated:
        terminal[-1] = 1.0
    f32 = np.float32
    return {
        "features": rows["features"][:-1].astype(f32),
        "action": np.asarray(actions, dtype=f32),
        "next_features": rows["features"][1:].astype(f32),
        "hard": rows["hard"][:-1].astype(f32),
        "terminal": terminal,
        "nominal": rows["nominal"][:-1].astype(f32),
        "away": rows["away"][:-1].astype(f32),
        "clearance": rows["clearance"][:-1].astype(f32),
        "next_nominal": rows["nominal"][1:].astype(f32),
        "next_clearance": rows["clearance"][1:].astype(f32),
        "next_approach": rows["approach"][1:].astype(f32),
        "nstep_return": nstep_return.astype(f32),
        "nstep_features": rows["features"][end].astype(f32),
        "nstep_nominal": rows["nominal"][end].astype(f32),
        "nstep_clearance": rows["clearance"][end].astype(f32),
        "nstep_approach": rows["approach"][end].astype(f32),
        "nstep_discount": discount.astype(f32),
    }


class ReplayBuffer:
    """A ring buffer of transitions with the fields of :data:`FIELDS`."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ConfigError(f"replay capacity must be ≥ 1, got {capacity}")
        self.capacity = capacity
        self.data: dict[str, np.ndarray] = {}
        self.size = 0
        self.cursor = 0

    def __len__(self) -> int:
        return self.size

    def add(self, transitions: Mapping[str, np.ndarray]) -> None:
        """Append a batch of transitions (e.g. one episode), overwriting the oldest."""
        missing = set(FIELDS) - set(transitions)
        if missing:
            raise ValueError(f"transitions lack fields {sorted(missing)}")
        n = len(transitions["features"])
        if not self.data:
            self.data = {k: np.zeros((self.capacity, *np.shape(transitions[k])[1:]),
                                     dtype=np.float32) for k in FIELDS}
        idx = (self.cursor + np.arange(n)) % self.capacity
        for key in FIELDS:
            self.data[key][idx] = transitions[key]
        self.cursor = int((self.cursor + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``n`` transitions drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=n)
        return {k: v[idx] for k, v in self.data.items()}

    def state(self) -> dict[str, object]:
        """Everything needed to rebuild the buffer (for checkpoints)."""
        return {"capacity": self.capacity, "size": self.size, "cursor": self.cursor,
                "data": {k: v[: self.size].copy() for k, v in self.data.items()}}

    @classmethod
    def from_state(cls, state: Mapping[str, object]) -> ReplayBuffer:
        buffer = cls(int(state["capacity"]))  # type: ignore[call-overload]
        data = state["data"]
        assert isinstance(data, Mapping)
        if data:
            size = int(state["size"])  # type: ignore[call-overload]
            buffer.data = {k: np.zeros((buffer.capacity, *np.shape(v)[1:]), dtype=np.float32)
                           for k, v in data.items()}
            for k, v in data.items():
                buffer.data[k][:size] = np.asarray(v)
            buffer.size = size
            buffer.cursor = int(state["cursor"])  # type: ignore[call-overload]
        return buffer


def concat_batches(*batches: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Concatenate sampled batches field by field."""
    return {k: np.concatenate([b[k] for b in batches]) for k in FIELDS}


def replay_to_tensors(replay: ReplayBuffer) -> dict[str, Any]:
    """:meth:`ReplayBuffer.state` with tensors, loadable by ``torch.load(weights_only=True)``."""
    import torch

    state = replay.state()
    data = state["data"]
    assert isinstance(data, dict)
    return {**state, "data": {k: torch.from_numpy(v) for k, v in data.items()}}


def replay_from_tensors(state: dict[str, Any]) -> ReplayBuffer:
    """Inverse of :func:`replay_to_tensors`."""
    return ReplayBuffer.from_state({**state, "data": {k: v.numpy()
                                                      for k, v in state["data"].items()}})
