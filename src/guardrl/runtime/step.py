"""The one guarded step: from a task adapter's geometry and a nominal proposal to the
executed action (Sec. 4.5.1).

:func:`guarded_step` is the only place that turns a state's geometry
(:class:`~guardrl.tasks.base.Geometry`) into the guard's inputs: the feature vector φ(s)
(``task.features``), the clearance d_obs and the approach signal v_app that the directional
gate (Eq. 4.12) and the emergency test (Eq. 4.13) read for this proposal
(``task.gate_approach``). :class:`~guardrl.runtime.wrappers.GuardedEnv`, the evaluator's
:class:`~guardrl.evaluation.rollout.GuardedPolicy`, the online learner and the Recovery RL
loop all call it, so a guard decides identically wherever it runs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np

from guardrl.runtime.sensing import StaleObservationError

if TYPE_CHECKING:
    from guardrl.runtime.sensing import Sensing
    from guardrl.tasks.base import Geometry, Task


class Decider(Protocol):
    """Anything that decides like :meth:`guardrl.runtime.guard.Guardrail.decide`: the
    guardrail, its torch reference path, the Recovery RL switch."""

    def decide(self, features: Any, nominal_action: Any, clearance: float,
               approach_speed: float) -> tuple[np.ndarray, Any]: ...


class GuardedStep(NamedTuple):
    """What one guarded step decided, with the inputs the guard saw."""

    action: np.ndarray
    """The executed action (float32, in the action box)."""
    decision: Any
    """The guard's record (:class:`~guardrl.runtime.records.Decision` for a guardrail)."""
    clearance: float
    """d_obs the guard was shown."""
    approach: float
    """v_app the gate and the emergency test read for this proposal."""
    features: np.ndarray
    """φ(s) the guard decided on (for the geometry it was shown, after the imminent view and
    any sensing estimate)."""


def _view_setting(task: Task, guard: Any, name: str) -> float:
    """The guard config's imminent-view field ``name``, or the task's attribute of the same
    name where that is None; 0 (off) for a decider without a guard config or the field."""
    config = getattr(guard, "config", None)
    value = getattr(config, name, 0.0) if config is not None else 0.0
    return float(getattr(task, name) if value is None else value)


def lookahead_of(task: Task, guard: Any) -> float:
    """τ of the imminent-obstacle view for ``guard`` on ``task``: the guard config's
    :attr:`~guardrl.runtime.config.GuardConfig.obstacle_lookahead`, or the task's where that
    is None; 0 for a decider without a guard config (the Recovery RL baseline reads the
    nearest obstacle, as its paper does)."""
    return _view_setting(task, guard, "obstacle_lookahead")


def corner_of(task: Task, guard: Any) -> float:
    """The corner clearance of the imminent-obstacle view for ``guard`` on ``task``: the
    guard config's :attr:`~guardrl.runtime.config.GuardConfig.corner_clearance`, or the
    task's where that is None; 0 (off) for a decider without a guard config."""
    return _view_setting(task, guard, "corner_clearance")


def imminent_view(geometry: Geometry, lookahead: float, corner: float = 0.0) -> Geometry:
    """The geometry the guard reads with the imminent-obstacle view of look-ahead τ.

    The thesis's geometry describes the nearest obstacle (Sec. 4.2). Sliding along one wall
    toward another, the agent does not approach the nearest one (v_app ≈ 0: the gate passes
    a_nom unchecked and the critic reads a safe state) until the other wall is the
    nearest, by which time the approach can be too fast to stop. Where the geometry has an
    obstacle ahead (:attr:`Geometry.ahead`, the first one on the straight-line path) with
    d_ahead − τ·v_ahead < d_obs − τ·max(v_app, 0), i.e. the agent reaches it first on a
    τ-second look-ahead, ĝ and v_app are that obstacle's; the clearance stays d_obs (the
    nearest), so the features read the closer distance and every label and metric stays the
    nearest obstacle's. τ = 0, or nothing ahead: ``geometry`` itself.

    ``corner`` > 0 (with τ > 0) reads a corner as one obstacle: where the obstacle ahead is
    itself within ``corner`` (d_ahead < corner), ĝ is the normalised sum of the nearest and
    the ahead obstacle's ĝ and v_app = vᵀ(−ĝ) the approach along it, whichever of the two
    the look-ahead rule would pick. Without it the view can switch between a corner's two
    walls at every step, and so can the Recovery action that reads it
    (``docs/robustness.md#corner-view``)."""
    ahead = getattr(geometry, "ahead", None)  # a duck-typed geometry may have none
    if lookahead <= 0.0 or ahead is None:
        return geometry
    if ahead.clearance < corner:
        away = np.asarray(geometry.away, dtype=np.float64) + ahead.away
        norm = math.hypot(*away)
        if norm > 1e-9:
            away = away / norm
            approach = -float(np.asarray(geometry.velocity, dtype=np.float64) @ away)
            return dataclasses.replace(geometry, away=away, approach_speed=approach,
                                       ahead=None)
    if ahead.approach_speed <= geometry.approach_speed:
        return geometry
    if ahead.clearance - lookahead * ahead.approach_speed >= \
            geometry.clearance - lookahead * max(geometry.approach_speed, 0.0):
        return geometry
    return dataclasses.replace(geometry, away=ahead.away, approach_speed=ahead.approach_speed,
                               ahead=None)


def guarded_step(task: Task, guard: Decider, geometry: Geometry, proposal: np.ndarray,
                 features: np.ndarray | None = None, sensing: Sensing | None = None,
                 stamp: int | None = None) -> GuardedStep:
    """Decide the executed action for ``proposal`` (a_nom) in the state ``geometry``.

    ``features`` is φ(s) when the caller has already computed it (``task.features(geometry)``
    otherwise). With ``sensing`` (:mod:`guardrl.runtime.sensing`), ``geometry`` is what the
    guard is shown (measured at step ``stamp``, where known): the guard decides on the
    estimate of the present geometry, a stale observation gets the guard's ``on_invalid``
    fail-safe (or raises :class:`StaleObservationError` with ``"raise"``; clearance and
    approach are then NaN), and the executed action is recorded for the forward model.
    """
    geometry = imminent_view(geometry, lookahead_of(task, guard), corner_of(task, guard))
    if sensing is not None:
        try:
            geometry, features = sensing.observe(geometry, stamp)
        except StaleObservationError as exc:
            if guard.config.on_invalid == "raise":  # type: ignore[attr-defined]
                raise
            phi = task.features(geometry)
            fail_safe = guard.fail_safe  # type: ignore[attr-defined]
            action, decision = fail_safe(phi, proposal, str(exc))
            sensing.record(action)
            return GuardedStep(action, decision, math.nan, math.nan, phi)
    approach = task.gate_approach(geometry.approach_speed, geometry.away, proposal)
    phi = task.features(geometry) if features is None else features
    action, decision = guard.decide(phi, proposal, geometry.clearance, approach)
    if sensing is not None:
        sensing.record(action)
    return GuardedStep(action, decision, geometry.clearance, approach, phi)
