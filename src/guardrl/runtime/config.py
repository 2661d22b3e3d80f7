"""Thresholds and search settings of the guard cascade (Table B.3): :class:`GuardConfig`."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from guardrl.errors import ConfigError

if TYPE_CHECKING:  # torch is imported only to read weights from modules (cold-start cost)
    pass


BOX_TOLERANCE = 1e-6
"""How far (per coordinate) a nominal action may lie outside the action box."""


@dataclass(frozen=True)
class GuardConfig:
    """Thresholds and search settings of the guard cascade (Table B.3, PointMaze defaults).

    The three thesis variants are switches of one guard: Full (``soft_correction`` and
    ``recovery``), Soft-only (``recovery=False``) and Recovery-only
    (``soft_correction=False``); see :meth:`variant`.
    """

    approach_threshold: float = 0.01
    """Directional gate v_thre (Eq. 4.12): ``v_app <= v_thre`` skips the critic."""
    hard_high: float = 0.40
    """θ_H^high of trigger C1 (Eq. 4.15): ``Q̂_H >= θ_H^high``; in [0, 1]."""
    hard_low: float = 0.30
    """θ_H^low of trigger C2 (Eq. 4.16): ``Q̂_H >= θ_H^low`` and ``Q̂_S >= θ_S``; <= hard_high."""
    soft_threshold: float = 7.0
    """θ_S of trigger C2 (Eq. 4.16), on the discounted soft cost Q̂_S; >= 0."""
    uncertainty_threshold: float = 0.30
    """θ_u of trigger C3 (Eq. 4.17): twin disagreement ``û_H >= θ_u``; in [0, 1]."""
    recovery_threshold: float = 0.50
    """θ_rec of the emergency test (Eq. 4.13) on the reference critic's Q̂_H; in [0, 1]."""
    recovery_enter: float = 0.25
    """δ_enter (Eq. 4.13): emergency Recovery needs clearance ``d_obs < δ_enter``."""
    recovery_braking: float = 0.0
    """a_brake (a deviation, ``docs/robustness.md#speed-aware-entry``): > 0 widens δ_enter
    of the emergency test (Eq. 4.13) by the stopping distance v_app² / (2·a_brake) of the
    approach the gate reads (:meth:`entry_clearance`), in the units of v_app per second;
    a fast approach then enters Recovery while it can still be stopped. 0 (the thesis):
    δ_enter alone."""
    recovery_exit: float = 0.35
    """Clearance at which a Recovery lock is released; >= recovery_enter (hysteresis)."""
    recovery_max_lock: int = 20
    """Longest a Recovery lock lasts, in steps (the triggering step counts as the first)."""
    recovery_release: str = "exit"
    """When a Recovery lock ends. ``"exit"`` (Sec. 4.5.1): the clearance reaches
    ``recovery_exit`` or the lock has lasted ``recovery_max_lock`` steps. ``"settled"``
    (a deviation, ``docs/preventive-tier.md``) also ends it as soon as the state is no
    longer approaching (``v_app <= v_thre``) and the emergency test of Eq. 4.13 no longer
    holds for ``a_nom`` (``d_obs >= δ_enter`` or ``Q̂_H^ref(a_nom) < θ_rec``): a lock that
    has stopped the approach hands back before it drives the agent further away."""
    recovery_handover: int = 0
    """Hand-over after a Recovery lock (a deviation, ``docs/robustness.md#hand-over``): the
    first this-many steps after a lock's release that pass the directional gate (the state
    approaches again) run soft correction as if trigger C1 had fired, so the nominal cannot
    steer straight back in unopposed; an emergency (Eq. 4.13) still re-enters Recovery, and
    an episode reset ends the hand-over. 0 (the thesis): off. Needs a per-env state:
    :meth:`Guardrail.decide` or a :class:`RecoveryLock`."""
    candidates: int = 64
    """Number K of random candidates drawn in the trust region (Eq. 4.18); >= 1."""
    refine: int = 4
    """Number n_refine of best candidates refined by projection (Eq. 4.19); 1..K."""
    projection_steps: int = 8
    """Projected gradient steps T_proj per refined candidate (Eq. 4.19); >= 0."""
    trust_radius: float = 0.50
    """Trust-region radius δ: every correction satisfies ``||a - a_nom|| <= δ``; > 0."""
    step_size: float = 0.08
    """Step η of the normalised gradient step ``a <- Π[a - η ∇L/||∇L||]`` (Eq. 4.19); > 0."""
    hinge_ratio: float = 0.9
    """κ of the hard hinge in Eq. 4.20; the PointMaze table omits it, 0.9 is the arm value."""
    hard_loss_weight: float = 12.0
    """λ_H of the hinge term ``max(0, Q̂_H(a) - κ Q̂_H(a_nom))²`` in Eq. 4.20; >= 0."""
    soft_loss_weight: float = 0.10
    """λ_S of the soft term ``Q̂_S(a)`` in Eq. 4.20; >= 0."""
    action_weight: float = 1.0
    """λ_a of the proximity term ``||a - a_nom||²`` in Eq. 4.20; >= 0."""
    score_soft_weight: float = 0.1
    """w_S of the soft cost in the candidate score (Eq. 4.18); >= 0."""
    score_distance_weight: float = 4.0
    """w_d of the squared distance to a_nom in the candidate score (Eq. 4.18); >= 0."""
    feasibility_margin: float = 0.0005
    """ε_F (Eq. 4.21): a correction needs ``Q̂_H(a_nom) - Q̂_H(a_soft) >= ε_F``; >= 0."""
    merit_threshold: float = 0.002
    """ε_M: hard improvements below it also need a non-negative merit change Δ_M; >= 0."""
    merit_penalty: float = 0.1
    """β_M: weight of ``||a_soft - a_nom||²`` in the merit change Δ_M; >= 0."""
    soft_correction: bool = True
    """Run the soft correction on a trigger (False: the Recovery-only variant)."""
    recovery: bool = True
    """Allow emergency Recovery (False: the Soft-only variant)."""
    seed: int = 0
    """Seed of the guard's own candidate generator; >= 0."""
    warm_start: bool = False
    """Warm start (Sec. 6.3): when the previous step of the same env executed an accepted
    soft correction ``Δ = a_soft - a_nom``, the last of this step's K candidates is replaced
    by ``clip(a_nom + Δ)`` (still in the trust region). The K candidates are drawn as
    without it, so the generator stays in step. Needs a per-env state: :meth:`Guardrail.decide`
    or :meth:`Guardrail.decide_batch` with a :class:`RecoveryLock`."""
    on_invalid: str = "raise"
    """What :meth:`Guardrail.decide` does with invalid input: NaN/inf or wrong-shaped
    features/clearance/approach, or a nominal action that is NaN or outside the action box
    beyond :data:`BOX_TOLERANCE`. ``"raise"`` (default): :class:`InvalidInputError` saying
    what was expected and what came. ``"stop"``: execute the zero-effort action, the
    action-box midpoint clipped into the box. ``"recovery"``: execute the Recovery Actor's
    action on a sanitised input (non-finite features set to 0, an invalid nominal replaced by
    the box midpoint); ``"stop"`` when there is no actor or the features cannot be
    sanitised (wrong shape). Both fail-safes record tier ``invalid`` and the message in
    :attr:`Decision.invalid_reason`. :meth:`Guardrail.decide_batch` applies the same
    policy row by row (arrays of the wrong shape always raise)."""

    held_action_dims: tuple[int, ...] = ()
    """Action components the soft correction keeps at a_nom's value
    (``docs/presets.md#metaworld-pick-place-wall-held_action_dims``, not in the thesis): its
    candidates are drawn uniformly in the trust ball of the other components, and its
    projected gradient steps (Eq. 4.19) move only those. Recovery is unchanged. () (the
    thesis, and every preset): every component. Holding Meta-World's gripper (3,) was
    measured and cost task success."""
    observation_latency: int = 0
    """Known observation latency k in control steps (``docs/robustness.md#delay-aware-guarding``,
    not in the thesis): the geometry shown was measured k steps ago, and the guard moves it
    on to the present with the task's forward model and its own last k executed actions
    (:mod:`guardrl.runtime.sensing`). An observation stamped older than k steps fails closed
    with :attr:`on_invalid`. 0 (the thesis): decide on what is shown."""
    clearance_noise: float = 0.0
    """Noise level σ (metres, task units) of the clearance sensor
    (``docs/robustness.md#noise-aware-guarding``, not in the thesis): > 0 filters the
    clearance and obstacle normal with the forward model and makes the Recovery entry and
    release read a lower confidence bound (:mod:`guardrl.runtime.sensing`). 0: off."""

    obstacle_lookahead: float | None = None
    """τ (seconds) of the imminent-obstacle view (``docs/robustness.md#imminent-obstacle``, not
    in the thesis): where the agent's straight-line path heads for another obstacle than the
    nearest and d_ahead − τ·v_ahead < d_obs − τ·max(v_app, 0), the gate, the critic's
    features and the Recovery Actor read that obstacle's direction and approach speed (the
    clearance stays the nearest one's), so a slide along one wall into the next is seen
    before the next wall is the nearest (:func:`guardrl.runtime.step.imminent_view`).
    None: the task adapter's :attr:`~guardrl.tasks.base.Task.obstacle_lookahead`; 0: the
    nearest obstacle (Sec. 4.2)."""
    corner_clearance: float | None = None
    """Corner reading of the imminent-obstacle view (``docs/robustness.md#corner-view``, not in
    the thesis): where the obstacle ahead on the agent's path is itself within this
    clearance, ĝ is the normalised sum of the nearest and the ahead obstacle's directions
    and v_app the approach along it, so a corner reads as one obstacle and the view (with
    the Recovery action that reads it) does not switch between its two walls from step to
    step (:func:`guardrl.runtime.step.imminent_view`). Needs an imminent view (τ > 0).
    None: the task adapter's :attr:`~guardrl.tasks.base.Task.corner_clearance` (PointMaze
    0.45, the arms 0); 0: off."""

    def __post_init__(self) -> None:
        held = self.held_action_dims
        if isinstance(held, list | np.ndarray):  # from JSON
            object.__setattr__(self, "held_action_dims", tuple(int(i) for i in held))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first field that is out of range."""
        _cfg_float("approach_threshold", self.approach_threshold)
        for name in ("hard_high", "hard_low", "uncertainty_threshold", "recovery_threshold"):
            _cfg_float(name, getattr(self, name), low=0.0, high=1.0)
        if self.hard_low > self.hard_high:
            raise ConfigError(
                f"GuardConfig.hard_low must be <= hard_high ({self.hard_high}), "
                f"got {self.hard_low}"
            )
        _cfg_float("soft_threshold", self.soft_threshold, low=0.0)
        _cfg_float("recovery_enter", self.recovery_enter)
        _cfg_float("recovery_exit", self.recovery_exit)
        _cfg_float("recovery_braking", self.recovery_braking, low=0.0)
        if self.corner_clearance is not None:
            _cfg_float("corner_clearance", self.corner_clearance, low=0.0)
        if self.recovery_exit < self.recovery_enter:
            raise ConfigError(
                f"GuardConfig.recovery_exit must be >= recovery_enter ({self.recovery_enter}), "
                f"got {self.recovery_exit}"
            )
        _cfg_int("recovery_max_lock", self.recovery_max_lock, minimum=1)
        _cfg_int("recovery_handover", self.recovery_handover, minimum=0)
        if not isinstance(self.recovery_release, str) or \
                self.recovery_release not in _RECOVERY_RELEASE:
            raise ConfigError(
                f"GuardConfig.recovery_release must be one of "
                f"{', '.join(map(repr, _RECOVERY_RELEASE))}, got {self.recovery_release!r}"
            )
        _cfg_int("candidates", self.candidates, minimum=1)
        _cfg_int("refine", self.refine, minimum=1)
        if self.refine > self.candidates:
            raise ConfigError(
                f"GuardConfig.refine must be <= candidates ({self.candidates}), "
                f"got {self.refine}"
            )
        _cfg_int("projection_steps", self.projection_steps, minimum=0)
        _cfg_float("trust_radius", self.trust_radius, low=0.0, low_open=True)
        _cfg_float("step_size", self.step_size, low=0.0, low_open=True)
        _cfg_float("hinge_ratio", self.hinge_ratio, low=0.0, high=1.0)
        for name in (
            "hard_loss_weight",
            "soft_loss_weight",
            "action_weight",
            "score_soft_weight",
            "score_distance_weight",
            "feasibility_margin",
            "merit_threshold",
            "merit_penalty",
        ):
            _cfg_float(name, getattr(self, name), low=0.0)
        for name in ("soft_correction", "recovery", "warm_start"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"GuardConfig.{name} must be a bool, got {getattr(self, name)!r}")
        _cfg_int("seed", self.seed, minimum=0)
        held = self.held_action_dims
        if not isinstance(held, tuple) or any(
                isinstance(i, bool) or not isinstance(i, int | np.integer) or i < 0 for i in held):
            raise ConfigError("GuardConfig.held_action_dims must be a tuple of action "
                              f"indices >= 0, got {held!r}")
        if len(set(held)) != len(held):
            raise ConfigError(f"GuardConfig.held_action_dims repeats an index: {held!r}")
        _cfg_int("observation_latency", self.observation_latency, minimum=0)
        _cfg_float("clearance_noise", self.clearance_noise, low=0.0)
        if self.obstacle_lookahead is not None:
            _cfg_float("obstacle_lookahead", self.obstacle_lookahead, low=0.0)
        if not isinstance(self.on_invalid, str) or self.on_invalid not in _ON_INVALID:
            raise ConfigError(
                f"GuardConfig.on_invalid must be one of {', '.join(map(repr, _ON_INVALID))}, "
                f"got {self.on_invalid!r}"
            )

    def entry_clearance(self, approach: float) -> float:
        """The clearance below which the emergency test (Eq. 4.13) may fire for a state
        approaching at ``approach``: δ_enter, plus v_app² / (2·a_brake) for an approach
        when :attr:`recovery_braking` > 0."""
        if self.recovery_braking > 0.0 and approach > 0.0:
            return self.recovery_enter + approach * approach / (2.0 * self.recovery_braking)
        return self.recovery_enter

    def variant(self, name: str) -> GuardConfig:
        """Copy switched to one of :data:`VARIANTS` (``guardrail``, ``soft_only``,
        ``recovery_only``, ``guardrail_warm``)."""
        if name not in VARIANTS:
            raise ConfigError(
                f"GuardConfig.variant: expected one of {', '.join(VARIANTS)}, got {name!r}"
            )
        return dataclasses.replace(self, **VARIANTS[name])


_ON_INVALID = ("raise", "stop", "recovery")
"""Allowed values of :attr:`GuardConfig.on_invalid`."""
_RECOVERY_RELEASE = ("exit", "settled")
"""Allowed values of :attr:`GuardConfig.recovery_release`."""


def _cfg_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f"GuardConfig.{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ConfigError(f"GuardConfig.{name} must be >= {minimum}, got {value}")


def _cfg_float(
    name: str,
    value: object,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"GuardConfig.{name} must be a number, got {value!r}")
    v = float(value)
    too_low = v <= low if low_open else v < low
    if not math.isfinite(v) or too_low or v > high:
        left = "(" if low_open else "["
        right = ")" if math.isinf(high) else "]"
        raise ConfigError(
            f"GuardConfig.{name} must be finite and in {left}{low:g}, {high:g}{right}, got {v}"
        )


VARIANTS: dict[str, dict[str, Any]] = {
    "guardrail": {"soft_correction": True, "recovery": True},
    "soft_only": {"soft_correction": True, "recovery": False},
    "recovery_only": {"soft_correction": False, "recovery": True},
    "guardrail_warm": {"soft_correction": True, "recovery": True, "warm_start": True},
}
"""The one name of each guard variant: the ablations of Table 5.3 (switches of one guard) and
the full guard with the warm start of Sec. 6.3 (:attr:`GuardConfig.warm_start`). Results
rows, the CLI and :meth:`GuardConfig.variant` all use these names."""


PATHS = ("gated", "no_trigger", "soft", "recovery")
"""The branches of the cascade that :func:`forced_config` can force, in cascade order."""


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
    raise ConfigError(f"forced_config: expected one of {', '.join(PATHS)}, got {path!r}")
