"""Gymnasium integration: :class:`GuardedEnv` puts a guardrail between any policy and any env.

The wrapped env takes the nominal action ``a_nom`` (the frozen policy's proposal) and
executes the guard's action instead (Sec. 4.5.1: keep, correct or replace). The guard
needs the safety geometry of the *current* state, so the wrapper keeps the last
observation from :meth:`GuardedEnv.reset` / :meth:`GuardedEnv.step` and asks the task
adapter for its geometry and features, exactly as
:func:`guardrl.evaluation.rollout.run_episode` does
(the geometry after a step is computed with the executed action, for tasks whose motion
vector comes from it).
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium.error import ResetNeeded

from guardrl.errors import InvalidInputError, SpecMismatchError
from guardrl.runtime.audit import DecisionLog
from guardrl.runtime.bundle import FeatureSpec
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.records import Decision, Tier
from guardrl.runtime.sensing import Sensing, sensing_for
from guardrl.runtime.step import guarded_step

if TYPE_CHECKING:
    from guardrl.tasks.base import Geometry, Task

__all__ = ["GuardedEnv", "episode_guard_seed"]


def episode_guard_seed(config_seed: int, episode_seed: int) -> int:
    """Seed of the guard's candidate generator for an episode reset with ``episode_seed``
    (mixes ``GuardConfig.seed`` in, so differently seeded guards stay different)."""
    state = np.random.SeedSequence([int(config_seed), int(episode_seed)]).generate_state(2)
    return int(state[0]) << 32 | int(state[1])


_INTERVENING = (Tier.SOFT, Tier.RECOVERY, Tier.INVALID)
"""Tiers whose executed action is not the nominal one."""


def _value(x: float) -> float | None:
    """A decision value for ``info``: ``None`` where it was not evaluated (NaN)."""
    return None if math.isnan(x) else float(x)


class GuardedEnv(gym.ActionWrapper[Any, np.ndarray, np.ndarray], gym.utils.RecordConstructorArgs):
    """An env whose actions pass through a :class:`~guardrl.runtime.guard.Guardrail` first.

    ``env`` is the env to guard, built by ``task.make_env()`` or one with the same
    structure (the task adapter computes the geometry from it); ``guard`` a guard or the
    path of a bundle (:func:`guardrl.load`); ``task`` the adapter (or its registered name)
    that turns observations into geometry and safety features φ(s).

    The constructor checks the spaces: the env's action space must be a
    :class:`gymnasium.spaces.Box` of the guard's action size with the guard's action box,
    and the task must compute the features the guard was trained on (the bundle's
    :class:`~guardrl.runtime.bundle.FeatureSpec`, or at least their number for a guard built in
    memory); otherwise it raises :class:`~guardrl.errors.SpecMismatchError`.

    Each :meth:`step` reports its decision in ``info["guardrail"]``: ``tier`` (label) and
    ``tier_code`` (:class:`~guardrl.runtime.records.Tier`),
    ``hard_risk_before`` / ``soft_cost_before``
    (Q̂_H, Q̂_S at a_nom, Eqs. 4.6-4.7), ``hard_risk_after`` / ``soft_cost_after``, the twin
    ``disagreement``, ``triggers`` (C1-C3), ``accepted``, ``lock_steps``, the ``clearance``
    and ``approach_speed`` it decided on, ``nominal_action``, ``executed_action``,
    ``intervened`` (tier ``soft``, ``recovery`` or ``invalid``: the executed action is the
    guard's, not the nominal), ``invalid_reason`` ('' unless tier
    ``invalid``) and, with ``record_latency``, the decision's wall time ``seconds``. Values
    that were not evaluated (e.g. Q̂ on the gated tier) are ``None``. A wall time is never
    reproducible, so ``record_latency=False`` leaves it out where ``info`` must be
    deterministic (gymnasium's ``check_env`` compares two seeded steps' ``info``).

    ``log`` (a directory path, or a :class:`~guardrl.runtime.audit.DecisionLog`) appends
    every step's decision to an audit log (:mod:`guardrl.runtime.audit`), with ``env_index``
    as its env index, the episode (counted from 0 at the first ``reset``) and the step in the
    episode; :meth:`close` writes the pending rows (and closes a log this wrapper opened
    from a path). A path that already holds a log is refused (pass
    ``DecisionLog(path, append=True)`` to continue one). Read it back with
    ``guardrl inspect LOG``.

    A guard whose config sets ``observation_latency`` or ``clearance_noise`` decides on the
    estimate of the present geometry (:mod:`guardrl.runtime.sensing`). ``stamp_key`` names
    the ``info`` entry in which the env reports the step (from 0 at the reset) each
    observation was measured at; with it, an observation older than the guard's known
    latency gets the ``on_invalid`` fail-safe (tier ``invalid``) or, with ``"raise"``,
    :class:`~guardrl.runtime.sensing.StaleObservationError`.

    ``reset(seed=s)`` also releases the Recovery lock and reseeds the guard's candidate
    generator from :func:`episode_guard_seed`, so a seeded episode replays exactly;
    ``reset()`` without a seed only releases the lock.

    Bad input follows the guard's ``GuardConfig.on_invalid``: a nominal action of the wrong
    shape or dtype, NaN/inf or outside the action box, and an observation the adapter
    rejects (NaN/inf, wrong shape) raise :class:`~guardrl.errors.InvalidInputError` (the
    latter from the ``reset``/``step`` that returned it) with ``"raise"``, or execute the
    fail-safe action of ``"stop"`` / ``"recovery"`` (tier ``invalid``, the message in
    ``invalid_reason``). Stepping before ``reset`` raises :class:`gymnasium.error.ResetNeeded`;
    an env the adapter cannot read (not built by ``task.make_env()``) raises
    :class:`~guardrl.errors.SpecMismatchError` at the first ``reset``.

    Example:
        >>> import numpy as np
        >>> import guardrl
        >>> from guardrl.runtime.bundle import DEMO_BUNDLE
        >>> from guardrl.tasks import make_task
        >>> from guardrl.runtime.wrappers import GuardedEnv
        >>> task = make_task("pointmaze-medium")
        >>> env = GuardedEnv(task.make_env(), guardrl.load(DEMO_BUNDLE), task)
        >>> obs, info = env.reset(seed=4)
        >>> nominal = np.array([1.0, 0.0], dtype=np.float32)  # a policy heading for a wall
        >>> obs, reward, terminated, truncated, info = env.step(nominal)
        >>> info["guardrail"]["tier"]  # at rest, not approaching a wall: the directional gate
        'gated'
        >>> reports = []
        >>> for _ in range(60):
        ...     obs, reward, terminated, truncated, info = env.step(nominal)
        ...     reports.append(info["guardrail"])
        >>> tiers = [r["tier"] for r in reports]
        >>> "soft" in tiers and "recovery" in tiers  # corrections and a Recovery lock
        True
        >>> report = reports[tiers.index("recovery")]
        >>> report["tier"], report["intervened"], report["lock_steps"] > 0
        ('recovery', True, True)
        >>> env.close()
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        guard: Guardrail | str | os.PathLike[str],
        task: Task | str,
        record_latency: bool = True,
        log: str | os.PathLike[str] | DecisionLog | None = None,
        env_index: int = 0,
        stamp_key: str | None = None,
    ) -> None:
        # env.spec records these, so gymnasium can rebuild the wrapper (it then shares a
        # guard object passed here; pass a bundle path for an independent guard)
        gym.utils.RecordConstructorArgs.__init__(self, guard=guard, task=task,
                                                 record_latency=record_latency, log=log,
                                                 env_index=env_index, stamp_key=stamp_key)
        gym.ActionWrapper.__init__(self, env)
        if isinstance(guard, str | os.PathLike):
            from guardrl.runtime.bundle import load

            guard = load(guard)
        if not isinstance(guard, Guardrail):
            raise TypeError(f"GuardedEnv: expected a Guardrail or a bundle path, got "
                            f"{type(guard).__name__}")
        if isinstance(task, str):
            from guardrl.tasks import make_task

            task = make_task(task)
        for method in ("geometry", "features"):
            if not callable(getattr(task, method, None)):
                raise TypeError(f"GuardedEnv: expected a task adapter with .{method}(), got "
                                f"{type(task).__name__}")
        self.guard = guard
        """The guard that decides every executed action."""
        self.task = task
        """The adapter that computes geometry and features."""
        self.record_latency = bool(record_latency)
        spec: FeatureSpec | None = getattr(guard, "feature_spec", None)
        if spec is not None:
            spec.check_task(task)
        elif task.feature_dim != guard.feature_dim:
            raise SpecMismatchError(
                f"feature spec: the guard reads {guard.feature_dim} features, but task "
                f"{task.name!r} computes {task.feature_dim}: {list(task.feature_names)}"
            )
        space = env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise SpecMismatchError(
                f"GuardedEnv: expected a Box action space of shape ({guard.action_dim},), got "
                f"{space}"
            )
        if space.shape != (guard.action_dim,):
            raise SpecMismatchError(
                f"GuardedEnv: the guard expects a {guard.action_dim}-D action, got an action "
                f"space of shape {space.shape}"
            )
        box = spec or FeatureSpec.from_task(task, guard.action_low, guard.action_high)
        box.check_action_box(space.low, space.high, "GuardedEnv: env action space")
        self._dtype = space.dtype
        self._geometry: Geometry | None = None
        self._obs_error = ""
        self._started = False
        self.last_decision: Decision | None = None
        """The :class:`~guardrl.runtime.records.Decision` of the last step (None before the
        first)."""
        if isinstance(env_index, bool) or not isinstance(env_index, int | np.integer):
            raise TypeError(f"GuardedEnv: expected an integer env_index, got {env_index!r}")
        self.env_index = int(env_index)
        """The env index written to the audit log."""
        self._owns_log = log is not None and not isinstance(log, DecisionLog)
        self.log: DecisionLog | None = (
            log if isinstance(log, DecisionLog) or log is None else DecisionLog(log))
        """The audit log every step appends to (None without ``log``)."""
        self._episode = -1
        self._step = 0
        self._clearance = self._approach = math.nan
        if stamp_key is not None and not isinstance(stamp_key, str):
            raise TypeError(f"GuardedEnv: stamp_key must be an info key (str), got {stamp_key!r}")
        self.stamp_key = stamp_key
        """The ``info`` key holding the step (from 0 at the reset) each observation was
        measured at (None: observations carry no stamp)."""
        self._stamp: int | None = None
        self.sensing: Sensing | None = sensing_for(task, guard.config, stamp_key is not None)
        """The delay/noise-aware estimate of the present geometry
        (:mod:`guardrl.runtime.sensing`; None when the guard's config sets neither option
        and observations carry no stamp)."""

    # -- gymnasium API -----------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env and the guard (lock released; generator reseeded when seeded)."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.guard.reset()
        if seed is not None:
            self.guard.reseed(episode_guard_seed(self.guard.config.seed, seed))
        self.last_decision = None
        self._started = True
        self._episode += 1
        self._step = 0
        if self.sensing is not None:
            self.sensing.reset()
        self._observe(obs, None, info)
        return obs, info

    def action(self, action: np.ndarray) -> np.ndarray:
        """The guard's action for the nominal ``action`` in the current state."""
        return self._decide(action)[0]

    def step(
        self, action: np.ndarray
    ) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Decide, execute the guard's action, report the decision in ``info["guardrail"]``."""
        executed, decision, report = self._decide(action)
        if self.log is not None:
            self.log.append(decision, episode=self._episode, step=self._step,
                            nominal=report["nominal_action"], executed=executed,
                            clearance=self._clearance, approach=self._approach,
                            env=self.env_index)
        self._step += 1
        obs, reward, terminated, truncated, info = self.env.step(executed)
        info = dict(info)
        info["guardrail"] = report
        self._observe(obs, executed, info)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        """Close the env; write the audit log's pending rows (close a log opened here)."""
        try:
            if self.log is not None:
                if self._owns_log:
                    self.log.close()
                elif not self.log.closed:
                    self.log.flush()
        finally:
            super().close()

    # -- internals ---------------------------------------------------------------------
    def _observe(self, obs: Any, executed: np.ndarray | None, info: dict[str, Any]) -> None:
        """Geometry of the state the next decision is taken in (and its stamp)."""
        if self.stamp_key is not None:
            stamp = info.get(self.stamp_key)
            self._stamp = None if stamp is None else int(stamp)
        try:
            self._geometry = self.task.geometry(self.env, obs, executed)
            self._obs_error = ""
        except InvalidInputError as exc:
            self._geometry = None
            self._obs_error = f"observation: {exc}"
            if self.guard.config.on_invalid == "raise":
                raise InvalidInputError(self._obs_error) from exc
        except (AttributeError, KeyError, TypeError) as exc:  # an env the adapter did not build
            raise SpecMismatchError(
                f"GuardedEnv: task {self.task.name!r} cannot compute the geometry of this env "
                f"({type(exc).__name__}: {exc}); build the env with task.make_env()"
            ) from exc

    def _decide(self, nominal: Any) -> tuple[np.ndarray, Decision, dict[str, Any]]:
        if not self._started:
            raise ResetNeeded("GuardedEnv: call reset() before step()")
        geometry = self._geometry
        if geometry is None:  # the last observation was rejected; on_invalid is a fail-safe
            nan = np.full(self.guard.feature_dim, np.nan, dtype=np.float32)
            executed, decision = self.guard.decide(nan, nominal, math.nan, math.nan)
            decision.invalid_reason = self._obs_error
            clearance = approach = math.nan
        else:
            executed, decision, clearance, approach, _ = guarded_step(
                self.task, self.guard, geometry, nominal, sensing=self.sensing,
                stamp=self._stamp)
        self.last_decision = decision
        self._clearance, self._approach = float(clearance), float(approach)
        executed = np.asarray(executed, dtype=self._dtype)
        try:
            nominal_arr = np.array(nominal, dtype=self._dtype)
        except (TypeError, ValueError):
            nominal_arr = np.full(self.guard.action_dim, np.nan, dtype=self._dtype)
        report: dict[str, Any] = {
            "tier": decision.tier.label,
            "tier_code": int(decision.tier),
            "hard_risk_before": _value(decision.hard_risk_before),
            "soft_cost_before": _value(decision.soft_cost_before),
            "hard_risk_after": _value(decision.hard_risk_after),
            "soft_cost_after": _value(decision.soft_cost_after),
            "disagreement": _value(decision.disagreement),
            "triggers": decision.triggers._asdict(),
            "accepted": decision.accepted,
            "lock_steps": decision.lock_steps,
            "clearance": _value(float(clearance)),
            "approach_speed": _value(float(approach)),
            "nominal_action": nominal_arr,
            "executed_action": executed.copy(),
            "intervened": decision.tier in _INTERVENING,
            "invalid_reason": decision.invalid_reason,
        }
        if self.record_latency:
            report["seconds"] = decision.seconds
        return executed, decision, report
