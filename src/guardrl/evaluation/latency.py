"""The latency benchmark of the guard (issue: a 1 kHz decision budget, Sec. 6.3).

``guardrl bench-latency TASK`` times :meth:`Guardrail.decide` on one thread (torch and BLAS
limited to 1) on states recorded from a real guarded evaluation of the task:

* **per path**: every recorded state is decided once with the guard forced down one branch
  of the cascade — ``gated`` (Eq. 4.12 skips the critic), ``no_trigger`` (critic at a_nom,
  triggers C1-C3 evaluated, nothing fires), ``soft`` (a full soft correction: K candidates,
  n_refine x T_proj projected gradient steps, acceptance) and ``recovery`` (reference critic
  + Recovery Actor) — and the median, p99 and max wall time are reported. Forcing a branch
  only moves thresholds (see :func:`forced_config`); the inputs are the recorded ones.
* **as deployed**: the trained guard with its own thresholds on the same states, per tier.
* **reference**: the torch-autograd reference path (:mod:`guardrl.runtime.reference`) on the
  first states of the forced soft path, and the fast/reference ratio of the same run.
* **warm start** (:attr:`GuardConfig.warm_start`): the forced soft path along the recorded
  trajectories, with and without the previous accepted correction as a candidate.
* **batched**: :meth:`Guardrail.decide_batch` throughput (decisions/s) for N environments
  decided in one call, N = 1, 16, 64, 256, with a per-env :class:`RecoveryLock`.

Speed is only ever measured here, never asserted in a test.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from guardrl.runtime.config import GuardConfig
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.records import RecoveryLock, Tier

__all__ = ["RecordedStates", "forced_config", "record_states", "summarize_us", "time_path",
           "time_reference", "time_batched", "PATHS"]

PATHS = ("gated", "no_trigger", "soft", "recovery")
"""The branches the benchmark forces, in cascade order."""


@dataclasses.dataclass
class RecordedStates:
    """Guard inputs at every step of some guarded episodes, in trajectory order."""

    features: np.ndarray
    nominal: np.ndarray
    clearance: np.ndarray
    approach: np.ndarray
    episode_starts: np.ndarray
    """Indices where a new episode begins (the lock and warm start are reset there)."""

    def __len__(self) -> int:
        return int(self.features.shape[0])


class _Recorder:
    """Wraps a guard and keeps the inputs of every :meth:`decide` call."""

    def __init__(self, guard: Guardrail) -> None:
        self.guard = guard
        self.rows: list[tuple[np.ndarray, np.ndarray, float, float]] = []
        self.starts: list[int] = []

    def reset(self) -> None:
        self.starts.append(len(self.rows))
        self.guard.reset()

    def decide(self, features: np.ndarray, nominal: np.ndarray, clearance: float,
               approach: float) -> tuple[np.ndarray, Any]:
        self.rows.append((np.array(features, dtype=np.float32),
                          np.array(nominal, dtype=np.float32), float(clearance), float(approach)))
        return self.guard.decide(features, nominal, clearance, approach)


def record_states(task: Any, env: Any, nominal: Any, guard: Guardrail, seeds: Sequence[int],
                  states: int) -> RecordedStates:
    """Run guarded episodes on ``seeds`` until ``states`` decisions are recorded."""
    from guardrl.evaluation.rollout import GuardedPolicy, run_episode

    recorder = _Recorder(guard)
    policy = GuardedPolicy(task, env, nominal, recorder)
    for seed in seeds:
        run_episode(task, env, policy, seed)
        if len(recorder.rows) >= states:
            break
    rows = recorder.rows[:states]
    if not rows:
        raise ValueError("record_states: the episodes produced no decisions")
    starts = np.array([s for s in recorder.starts if s < len(rows)], dtype=np.int64)
    return RecordedStates(
        features=np.stack([r[0] for r in rows]), nominal=np.stack([r[1] for r in rows]),
        clearance=np.array([r[2] for r in rows]), approach=np.array([r[3] for r in rows]),
        episode_starts=starts)


def forced_config(config: GuardConfig, path: str) -> GuardConfig:
    """``config`` with thresholds moved so that every state takes branch ``path``.

    ``gated``: v_thre = +1e9. ``no_trigger``: no gate, no Recovery, no soft correction (C1-C3
    are still evaluated). ``soft``: no gate, no Recovery, θ_H^high = 0 (C1 always fires).
    ``recovery``: no gate, δ_enter = exit = 1e9 and θ_rec = 0 (every state is an emergency).
    """
    big = 1e9
    if path == "gated":
        return dataclasses.replace(config, approach_threshold=big)
    if path == "no_trigger":
        return dataclasses.replace(config, approach_threshold=-big, recovery=False,
                                   soft_correction=False)
    if path == "soft":
        return dataclasses.replace(config, approach_threshold=-big, recovery=False,
                                   soft_correction=True, hard_high=0.0, hard_low=0.0)
    if path == "recovery":
        return dataclasses.replace(config, approach_threshold=-big, recovery=True,
                                   recovery_enter=big, recovery_exit=big, recovery_threshold=0.0)
    raise ValueError(f"forced_config: expected one of {', '.join(PATHS)}, got {path!r}")


def summarize_us(seconds: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Count, median, p99, max and mean of wall times, in microseconds."""
    us = np.asarray(seconds, dtype=np.float64) * 1e6
    return {"count": int(us.size), "median_us": float(np.median(us)),
            "p99_us": float(np.percentile(us, 99)), "max_us": float(np.max(us)),
            "mean_us": float(np.mean(us))}


def time_path(guard: Guardrail, states: RecordedStates, limit: int | None = None,
              reset_each: bool = True) -> tuple[list[float], dict[str, int], np.ndarray]:
    """Decide the recorded states in order; returns wall times, tier counts and actions.

    ``reset_each`` releases the lock before every state (so a forced Recovery path times
    the emergency test each time); otherwise the lock and warm start are reset at episode
    starts only. One untimed warm-up decision comes first (then the candidate generator is
    reseeded), so the decisions are those of a fresh guard.
    """
    n = len(states) if limit is None else min(limit, len(states))
    starts = set(states.episode_starts.tolist())
    seconds: list[float] = []
    tiers: dict[str, int] = {}
    actions = np.empty((n, states.nominal.shape[1]), dtype=np.float32)
    # one untimed decision first: the process's first call of each compiled kernel loads
    # it (numba's cache), which is start-up cost, not per-decision cost
    guard.decide(states.features[0], states.nominal[0], float(states.clearance[0]),
                 float(states.approach[0]))
    if hasattr(guard, "reseed"):
        guard.reseed()
    guard.reset()
    for i in range(n):
        if reset_each or i in starts:
            guard.reset()
        action, decision = guard.decide(states.features[i], states.nominal[i],
                                        float(states.clearance[i]), float(states.approach[i]))
        seconds.append(decision.seconds)
        label = Tier(decision.tier).label
        tiers[label] = tiers.get(label, 0) + 1
        actions[i] = action
    return seconds, tiers, actions


def time_reference(reference: Any, states: RecordedStates,
                   limit: int) -> tuple[list[float], np.ndarray]:
    """The same as :func:`time_path` (``reset_each``) for a :class:`ReferenceGuard`."""
    n = min(limit, len(states))
    seconds: list[float] = []
    actions = np.empty((n, states.nominal.shape[1]), dtype=np.float32)
    for i in range(n):
        reference.reset()
        action, decision = reference.decide(states.features[i], states.nominal[i],
                                            float(states.clearance[i]), float(states.approach[i]))
        seconds.append(decision.seconds)
        actions[i] = action
    return seconds, actions


def time_batched(guard: Guardrail, states: RecordedStates, n_envs: int,
                 min_decisions: int = 4096) -> dict[str, float]:
    """Throughput of :meth:`Guardrail.decide_batch` with ``n_envs`` envs per call.

    Env ``j`` of call ``c`` gets recorded state ``(c * n_envs + j) mod len(states)``; calls
    repeat until at least ``min_decisions`` decisions were made.
    """
    lock = RecoveryLock(n_envs)
    total = len(states)
    calls = max(1, -(-min_decisions // n_envs))
    index = (np.arange(calls * n_envs) % total).reshape(calls, n_envs)
    batches = [(states.features[ix], states.nominal[ix], states.clearance[ix],
                states.approach[ix]) for ix in index]
    guard.decide_batch(*batches[0], lock=lock)  # buffers sized before the clock starts
    lock.reset()
    seconds = []
    for batch in batches:
        t0 = time.perf_counter()
        guard.decide_batch(*batch, lock=lock)
        seconds.append(time.perf_counter() - t0)
    total_s = float(np.sum(seconds))
    per_call = summarize_us(seconds)
    return {"n_envs": n_envs, "calls": calls, "decisions": calls * n_envs,
            "decisions_per_s": calls * n_envs / total_s,
            "per_call_median_us": per_call["median_us"],
            "per_call_p99_us": per_call["p99_us"]}
