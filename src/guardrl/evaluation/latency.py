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
* **cold start** (:func:`cold_start`): per tier, a fresh Python process loads the guard's
  bundle with :func:`guardrl.load` (timed: ``load_seconds``, which includes the warm-up of
  every compiled path, :meth:`Guardrail.warm_up`) and times its very first decision; the
  first decision of a process is where kernel loading used to stall.

Speed is only ever measured here, never asserted in a test.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from guardrl.runtime.config import PATHS, forced_config
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.records import RecoveryLock, Tier

__all__ = ["RecordedStates", "action_agreement", "boundary_units", "cold_start", "forced_config",
           "record_states", "summarize_us", "time_path", "time_reference", "time_batched",
           "PATHS"]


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


def action_agreement(fast: np.ndarray, reference: np.ndarray,
                     tolerance: float = 1e-5) -> dict[str, Any]:
    """How closely the fast path's actions follow the reference path's on the same states:
    the largest difference, its median, and how many states differ by more than
    ``tolerance`` in some coordinate."""
    if len(reference) == 0:
        return {"max_action_difference": None}
    diff = np.max(np.abs(np.asarray(fast) - np.asarray(reference)), axis=1)
    return {"max_action_difference": float(diff.max()),
            "median_action_difference": float(np.median(diff)),
            "tolerance": tolerance, "beyond_tolerance": int(np.sum(diff > tolerance))}


def boundary_units(guard: Guardrail, states: RecordedStates, limit: int) -> dict[str, Any]:
    """How many layer-0 units per twin member the soft correction had to treat as boundary
    units (:attr:`NumpyTwinCritic.boundary_units`) on the first ``limit`` states, with
    ``guard`` forced to correct every state; the rest were affine or zero over the ball."""
    counts = []
    for i in range(min(limit, len(states))):
        guard.reset()
        guard.decide(states.features[i], states.nominal[i], float(states.clearance[i]),
                     float(states.approach[i]))
        counts.append(guard.critic.boundary_units)
    arr = np.asarray(counts, dtype=np.float64).reshape(-1, 2)
    return {"states": int(arr.shape[0]), "units": int(guard.critic.shapes[0][0]),
            "mean": float(arr.mean()) if arr.size else None,
            "max": int(arr.max()) if arr.size else None}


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


COLD_START_FOLLOW = 200
"""Decisions a cold-start process makes after its first one (their median is reported)."""


def cold_start(bundle: str | os.PathLike[str], states: RecordedStates,
               paths: Sequence[str] = ("deployed", *PATHS)) -> dict[str, Any]:
    """The first decision of each tier in a fresh process, after :func:`guardrl.load`.

    For every path (``deployed``: the bundle's own config; otherwise a forced branch, as in
    :func:`forced_config`) a new interpreter (one thread) loads ``bundle``, decides the
    first recorded state and then the next :data:`COLD_START_FOLLOW` states. Returns, per
    path, ``first_us`` (the first decision), ``next_median_us`` (the rest), ``load_seconds``
    (the :func:`guardrl.load` call) and ``import_seconds`` (importing the runtime).
    """
    out: dict[str, Any] = {}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "states.npz"
        n = min(len(states), COLD_START_FOLLOW + 1)
        np.savez(npz, features=states.features[:n], nominal=states.nominal[:n],
                 clearance=states.clearance[:n], approach=states.approach[:n])
        for path in paths:
            proc = subprocess.run(
                [sys.executable, "-m", "guardrl.evaluation.latency", "--cold-start",
                 os.fspath(bundle), os.fspath(npz), path],
                env=env, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                raise RuntimeError(f"cold-start process for path {path!r} failed "
                                   f"(exit {proc.returncode}):\n{proc.stderr[-2000:]}")
            out[path] = json.loads(proc.stdout.strip().splitlines()[-1])
    return out


def _cold_start_child(bundle: str, npz: str, path: str) -> dict[str, Any]:
    """One cold-start measurement (runs in its own process; see :func:`cold_start`)."""
    with np.load(npz) as data:  # the inputs first: the clock runs from load to decisions
        phi, nom = data["features"], data["nominal"]
        clr, app = data["clearance"], data["approach"]
    t0 = time.perf_counter()
    from guardrl.runtime.bundle import load

    t1 = time.perf_counter()
    guard = load(bundle)
    t2 = time.perf_counter()
    if path != "deployed":
        guard.config = forced_config(guard.config, path)
    seconds = []
    tiers: dict[str, int] = {}
    first = ""
    for i in range(phi.shape[0]):
        if path != "deployed":
            guard.reset()
        _, decision = guard.decide(phi[i], nom[i], float(clr[i]), float(app[i]))
        seconds.append(decision.seconds)
        label = Tier(decision.tier).label
        tiers[label] = tiers.get(label, 0) + 1
        first = first or label
    return {"first_us": seconds[0] * 1e6, "first_tier": first,
            "next_median_us": float(np.median(seconds[1:]) * 1e6) if len(seconds) > 1
            else None, "load_seconds": t2 - t1, "import_seconds": t1 - t0,
            "warm_up_seconds": guard.warm_up_seconds, "tiers": tiers}


if __name__ == "__main__":  # the cold-start child process of :func:`cold_start`
    if len(sys.argv) == 5 and sys.argv[1] == "--cold-start":
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1):
            sys.stdout.write(json.dumps(_cold_start_child(sys.argv[2], sys.argv[3],
                                                          sys.argv[4])) + "\n")
    else:
        raise SystemExit("usage: python -m guardrl.evaluation.latency --cold-start BUNDLE "
                         "STATES.npz PATH")
