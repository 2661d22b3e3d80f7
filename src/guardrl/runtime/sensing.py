"""Delay- and noise-aware sensing: the present safety geometry from a late, noisy one.

The thesis's guard decides on the geometry of the state the action is executed in. A real
arm sees that state late (an observation latency of k control steps) and noisily (clearance
and obstacle normal from a depth sensor). :class:`Sensing` sits between the task adapter's
geometry and :func:`~guardrl.runtime.step.guarded_step` and turns the geometry the guard is
shown into an estimate of the present one. Two options of
:class:`~guardrl.runtime.config.GuardConfig` switch it on; with both at 0 it is not built.

**Delay** (``observation_latency`` k). The geometry shown was measured k steps ago; since
then the guard itself executed k actions, which it remembers. The task's forward model
(:meth:`~guardrl.tasks.base.Task.predict_geometry`) moves the measured geometry on by those
actions: d_obs' = d_obs + ĝᵀΔx with Δx the commanded displacement (exact for the arms'
displacement commands while the same planar face is nearest) and a point-mass rollout on
PointMaze. When the observation carries the step index it was measured at (its *stamp*),
its age is checked: an observation older than k steps (or from the future) is *stale*, and
the guard fails closed with :attr:`GuardConfig.on_invalid` (``"raise"``:
:class:`StaleObservationError`). In an episode's first steps, when fewer than k actions have
been executed since the stamp, only those are replayed.

**Noise** (``clearance_noise`` σ, metres: the clearance sensor's noise level). A predictive
filter keeps an estimate (d̂, ĝ̂): each step it is moved on by the last executed action with
the same forward model and blended with the new measurement with the task's gain K
(``Task.sensing_gain``; an α filter, whose error under white measurement noise has standard
deviation σ_f = σ·√(K / (2 − K))). The better the forward model, the smaller K can be:
Panda's is good (K = 0.2), Meta-World's errs near the wall (K = 0.6, and ĝ used as
measured, ``Task.sensing_filters_away``). The critic's features are computed from the estimate. The
Recovery entry and release tests (Eq. 4.13 and the exit rule) read the lower confidence
bound d̂ − :data:`NOISE_MARGIN`·σ_f, so a noisy reading neither delays an entry nor releases
a lock early; σ_f is the estimate's own spread, tracked step by step (σ at a fresh start,
shrinking to σ·√(K / (2 − K))). The approach speed is recomputed from the filtered ĝ̂.

**Restarts.** The forward model is the filter's weak point. Where another face of the
obstacle becomes the nearest, ĝ turns at once, and a small gain turns ĝ̂ too slowly: the
forward model then moves d̂ along the old face's normal, and the Recovery Actor, which reads
the filtered features, pushes away from the old face (measured on Panda: the estimate stayed
at 5 cm while the hand closed from 4 cm to contact under Recovery). Where the measured ĝ is
:data:`TURN_RESTART` degrees or more from ĝ̂, ĝ̂ therefore restarts from the reading. An
optional innovation gate (``gate``, off by default) also restarts d̂ when a reading's
innovation d_meas − d̂_pred exceeds ``gate`` standard deviations of the innovation
(√(σ_f² + σ²)). ``pessimistic`` (``Task.sensing_pessimistic``) computes the features at
the lower bound as well, so that the critic and the emergency test read the cautious
clearance too.

Everything here runs once per control step, outside the allocation-free decision, and only
when an option is on (or observations are stamped); it allocates a few small arrays per
step, like the task adapter's geometry record itself.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from guardrl.errors import InvalidInputError

if TYPE_CHECKING:
    from guardrl.runtime.config import GuardConfig
    from guardrl.tasks.base import Geometry, Task

__all__ = ["INNOVATION_GATE", "NOISE_GAIN", "NOISE_MARGIN", "TURN_RESTART", "Sensing",
           "StaleObservationError", "sensing_for"]

NOISE_GAIN = 0.35
"""K of the predictive clearance filter where the task gives none (``Task.sensing_gain``:
Panda 0.2 and Meta-World 0.6, chosen on their selection pools, see
``docs/robustness.md#noise-aware-guarding``)."""
INNOVATION_RATE = 0.05
"""λ of the running mean of squared innovations (d_meas − d̂_pred)² behind the adaptive
margin: about the last 20 steps."""
LAG_MEMORY = 32
"""Executed actions kept for a lagged forward model's starting motion (Meta-World: the lag
α = 0.9 forgets 97% of a command in 32 steps)."""
NOISE_MARGIN = 2.0
"""z of the lower confidence bound d̂ − z·σ_f that the Recovery entry and exit read."""
INNOVATION_GATE = 3.0
"""The innovation gate's usual setting, ``Sensing(gate=INNOVATION_GATE)``: innovations
beyond this many standard deviations restart the estimate from the reading. Off by default:
on Panda's selection pool it did not lower the collision rate (``docs/robustness.md``)."""
TURN_RESTART = 30.0
"""A measured ĝ this many degrees or more from the filtered ĝ̂ restarts ĝ̂ from the
reading: another face of the obstacle has become the nearest (None: never)."""


class StaleObservationError(InvalidInputError):
    """An observation older than the guard's known latency (or stamped in the future)."""


class Sensing:
    """Per-env estimate of the present geometry (see the module docstring).

    ``observe(geometry, stamp)`` returns (geometry for the guard, its features);
    ``record(action)`` must follow with the action actually executed; ``reset()`` at every
    episode start. ``stamp`` is the step index (counted from 0 at the reset) the shown
    geometry was measured at, or None where the observation carries none (then its age is
    taken to be the known latency).
    """

    def __init__(self, task: Task, latency: int = 0, noise: float = 0.0,
                 gain: float | None = None, margin: float = NOISE_MARGIN,
                 filter_away: bool | None = None, adaptive: bool = False,
                 gate: float | None = None,
                 turn: float | None = TURN_RESTART,
                 pessimistic: bool | None = None) -> None:
        if gain is None:
            gain = float(getattr(task, "sensing_gain", NOISE_GAIN))
        if filter_away is None:
            filter_away = bool(getattr(task, "sensing_filters_away", True))
        if isinstance(latency, bool) or int(latency) != latency or latency < 0:
            raise ValueError(f"Sensing: latency must be an integer >= 0, got {latency!r}")
        if not (math.isfinite(noise) and noise >= 0):
            raise ValueError(f"Sensing: noise must be finite and >= 0, got {noise!r}")
        if not 0 < gain <= 1:
            raise ValueError(f"Sensing: gain must be in (0, 1], got {gain!r}")
        if gate is not None and not gate > 0:
            raise ValueError(f"Sensing: gate must be > 0 or None, got {gate!r}")
        if turn is not None and not 0 < turn < 180:
            raise ValueError(f"Sensing: turn must be in (0, 180) degrees or None, got {turn!r}")
        self.task = task
        self.latency = int(latency)
        self.noise = float(noise)
        self.gain = float(gain)
        self.margin = float(margin)
        self.filter_away = filter_away
        """Whether ĝ is filtered too (else the measured ĝ is used as it comes)."""
        self.filtered_sigma = self.noise * math.sqrt(self.gain / (2.0 - self.gain))
        """σ_f: the steady-state standard deviation of the filtered clearance under white
        noise σ."""
        self.gate = gate
        """Innovation gate in standard deviations (None: off)."""
        self.turn = turn
        """ĝ̂ restarts from a reading at least this many degrees off (None: never)."""
        if pessimistic is None:
            pessimistic = bool(getattr(task, "sensing_pessimistic", False))
        self.pessimistic = pessimistic
        """Whether the features φ are computed at the lower bound d̂ − z·σ_f too (else at
        d̂)."""
        self.restarts = 0
        """Estimate restarts by the innovation gate since construction."""
        self._memory = LAG_MEMORY if getattr(task, "motion_lag", 0.0) > 0 else 0
        self._actions = np.zeros((max(self.latency, 1) + 1 + self._memory, task.action_dim))
        self.adaptive = adaptive
        """Whether the margin grows with the noise level the innovations show."""
        self._count = 0
        self._estimate: Geometry | None = None
        self._innovation = 0.0
        self._variance = 0.0
        self.reset()

    def reset(self) -> None:
        self._count = 0
        self._estimate = None
        self._innovation = self.noise ** 2 * 2.0 / (2.0 - self.gain)
        self._variance = self.noise ** 2

    def record(self, action: np.ndarray) -> None:
        """Remember the executed action (the forward model replays it)."""
        self._actions[self._count % len(self._actions)] = action
        self._count += 1

    def _since(self, age: int) -> np.ndarray:
        """The last ``age`` executed actions, oldest first."""
        n = len(self._actions)
        idx = [(self._count - age + i) % n for i in range(age)]
        return self._actions[idx]

    def _before(self, age: int) -> np.ndarray | None:
        """Up to :data:`LAG_MEMORY` actions executed before the last ``age`` (oldest first),
        for a task whose forward model has a lag; None otherwise."""
        if not self._memory:
            return None
        n = len(self._actions)
        count = min(self._memory, self._count - age)
        idx = [(self._count - age - count + i) % n for i in range(count)]
        return self._actions[idx]

    def _predict(self, geometry: Geometry, age: int) -> Geometry:
        return self.task.predict_geometry(geometry, self._since(age), self._before(age))

    def age(self, stamp: int | None) -> int:
        """Steps between the shown measurement and now; raises on a stale observation."""
        if stamp is None:
            return min(self.latency, self._count)
        age = self._count - int(stamp)
        if age < 0 or age > self.latency:
            raise StaleObservationError(
                f"observation measured at step {stamp} is {age} steps old at step "
                f"{self._count}; the guard's known latency is {self.latency} "
                f"(GuardConfig.observation_latency)")
        return age

    def observe(self, geometry: Geometry, stamp: int | None = None
                ) -> tuple[Geometry, np.ndarray]:
        """(geometry to decide on, features φ) for the shown ``geometry``."""
        present = self._predict(geometry, self.age(stamp))
        if self.noise == 0.0:
            return present, self.task.features(present)
        estimate = self._filter(present)
        shown = dataclasses.replace(estimate,
                                    clearance=estimate.clearance - self.margin * self.sigma_f)
        return shown, self.task.features(shown if self.pessimistic else estimate)

    @property
    def sigma_f(self) -> float:
        """σ_f of the lower bound: the estimate's spread under the told σ (σ at a fresh
        start, then shrinking to :attr:`filtered_sigma`), times :meth:`_scale`."""
        return math.sqrt(self._variance) * self._scale()

    def _scale(self) -> float:
        """1, or (``adaptive``) how far the noise level the innovations show exceeds the
        told σ (at least 1)."""
        if not self.adaptive or self.noise == 0.0:
            return 1.0
        measured = math.sqrt(max(self._innovation, 0.0) * (2.0 - self.gain) / 2.0)
        return max(1.0, measured / self.noise)

    def _filter(self, measured: Geometry) -> Geometry:
        previous = self._estimate
        sigma2 = self.noise * self.noise
        predicted = None if previous is None else self._predict(previous, min(1, self._count))
        if predicted is not None:
            innovation = measured.clearance - predicted.clearance
            self._innovation += INNOVATION_RATE * (innovation * innovation - self._innovation)
            spread2 = (self._variance + sigma2) * self._scale() ** 2
            if self.gate is not None and innovation * innovation > self.gate ** 2 * spread2:
                predicted = None  # the model lost the truth: restart from the reading
                self.restarts += 1
        if predicted is None:
            estimate = measured
            self._variance = sigma2
        else:
            k = self.gain
            self._variance = (1 - k) * (1 - k) * self._variance + k * k * sigma2
            seen = np.asarray(measured.away, dtype=np.float64)
            prior = np.asarray(predicted.away, dtype=np.float64)
            turned = self.turn is not None and float(seen @ prior) < math.cos(
                math.radians(self.turn)) * float(np.linalg.norm(seen) * np.linalg.norm(prior))
            if self.filter_away and not turned:
                away = (1 - k) * prior + k * seen
                norm = float(np.linalg.norm(away))
                away = away / norm if norm > 1e-9 else seen
            else:
                away = seen
            velocity = np.asarray(measured.velocity, dtype=np.float64)
            estimate = dataclasses.replace(
                measured, clearance=(1 - k) * predicted.clearance + k * measured.clearance,
                away=away, approach_speed=float(-velocity @ away))
        self._estimate = estimate
        return estimate


def sensing_for(task: Task, config: GuardConfig, stamped: bool = False) -> Sensing | None:
    """The :class:`Sensing` that ``config``'s options ask for: None when both are off and
    the observations carry no stamp (``stamped``); with stamps, even a guard told latency 0
    checks every observation's age and fails closed on a late one."""
    latency = int(getattr(config, "observation_latency", 0))
    noise = float(getattr(config, "clearance_noise", 0.0))
    if latency == 0 and noise == 0.0 and not stamped:
        return None
    return Sensing(task, latency=latency, noise=noise)
