"""The runtime safety guardrail: a cascade of gate, triggers, soft correction and Recovery.

This module implements thesis Sec. 4.5.1-4.5.2 (Eqs. 4.12-4.22). For one state with safety
features ``phi``, nominal action ``a_nom``, obstacle clearance ``d_obs`` and approach speed
``v_app`` the guard decides, in this order:

0. **Recovery lock** (hysteresis). While a lock started by an emergency is active, the
   Recovery Actor keeps acting until the clearance reaches ``recovery_exit`` or the lock has
   lasted ``recovery_max_lock`` steps; then the lock is released and the normal flow below
   runs in the same step.
1. **Directional gate** (Eq. 4.12): ``v_app <= v_thre`` executes ``a_nom`` without
   evaluating the critic (tier ``gated``).
2. **Critic evaluation** of ``Q̂_H`` (Eq. 4.6), ``Q̂_S`` (Eq. 4.7) and ``û_H`` at ``a_nom``.
3. **Emergency Recovery** (Eq. 4.13): ``Q̂_H^ref(phi, a_nom) >= θ_rec`` and
   ``d_obs < δ_enter`` execute ``a_rec`` (Eq. 4.22) and start a lock (tier ``recovery``).
4. **Trigger** (Eqs. 4.14-4.17): C1 ``Q̂_H >= θ_H^high``, C2 ``Q̂_H >= θ_H^low`` and
   ``Q̂_S >= θ_S``, C3 ``û_H >= θ_u``; none executes ``a_nom`` (tier ``nominal``).
5. **Soft correction**: K candidates in the trust region, scored by Eq. 4.18, the best
   ``n_refine`` refined by projected normalised gradient descent (Eq. 4.19) on Eq. 4.20.
6. **Acceptance** (Eq. 4.21) plus a merit rule; the correction is executed (tier ``soft``)
   or discarded (tier ``soft_rejected``).

The decision runs on float32 numpy copies of the critic and Recovery weights
(:class:`NumpyTwinCritic`, :class:`NumpyRecovery`); torch is only used to *read* weights when
a guard is built or refreshed, never inside :meth:`Guardrail.decide`. The twin forward pass
and the soft-correction numerics (scoring, refinement, final pick) are compiled with numba
(:mod:`guardrl._kernels`), with BLAS for the matrix products; everything works in
preallocated buffers. :mod:`guardrl.guard_reference` is the same cascade written literally
in torch with autograd, against which the tests check this one. One cascade
(:meth:`Guardrail.decide_batch`) serves single environments, vectorised environments with
a :class:`RecoveryLock`, and the policy-consistent Bellman targets of online learning.

Design choices where the thesis is silent (all documented again where they apply):

* ``hinge_ratio`` κ = 0.9 is the thesis's robot-arm value; the PointMaze table omits κ.
* When no candidate lowers ``Q̂_H`` below ``Q̂_H(a_nom)``, the refinement still starts from
  the ``n_refine`` best-scoring candidates: gradient steps may find a descent the random
  candidates missed, and the acceptance test rejects the result if they do not.
* The projection ``Π`` first projects radially onto the trust ball around ``a_nom`` and then
  clips to the action box. Because ``a_nom`` lies in the box, clipping moves every
  coordinate towards ``a_nom`` and so never leaves the ball: the result is in both sets.
* ``a_soft`` is the refined point with the lowest ``Q̂_H``, ties broken by the Eq. 4.18
  score, which maximises the feasibility margin that the acceptance test checks.
* Merit rule: ``Δ_M = [Q̂_S(a_nom) - Q̂_S(a_soft)] - β_M ||a_soft - a_nom||²``; a correction
  whose hard improvement is only marginal (``ε_F <= Δ_F < ε_M``) must also have
  ``Δ_M >= 0``.
* After a lock is released because it reached ``recovery_max_lock``, the normal flow may
  start a new lock in the same step if the emergency condition still holds.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from scipy.special import expit

from guardrl._kernels import forward_rows, soft_correct_rows
from guardrl.errors import ConfigError, InvalidInputError
from guardrl.io import check_finite

if TYPE_CHECKING:  # torch is imported only to read weights from modules (cold-start cost)
    from torch import nn

__all__ = [
    "BOX_TOLERANCE",
    "Decision",
    "GuardConfig",
    "Guardrail",
    "NumpyRecovery",
    "NumpyTwinCritic",
    "RecoveryLock",
    "Tier",
    "Triggers",
    "accept_correction",
    "project_to_trust_region",
    "sample_trust_region",
    "time_decisions",
]

BOX_TOLERANCE = 1e-6
"""How far (per coordinate) a nominal action may lie outside the action box."""

_SOFT_CHUNK = 16
"""States whose soft corrections are computed together (bounds the candidate buffers)."""

_F32 = np.float32


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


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
    """θ_H^high of trigger C1 (Eq. 4.14): ``Q̂_H >= θ_H^high``; in [0, 1]."""
    hard_low: float = 0.30
    """θ_H^low of trigger C2 (Eq. 4.15): ``Q̂_H >= θ_H^low`` and ``Q̂_S >= θ_S``; <= hard_high."""
    soft_threshold: float = 7.0
    """θ_S of trigger C2 (Eq. 4.15), on the discounted soft cost Q̂_S; >= 0."""
    uncertainty_threshold: float = 0.30
    """θ_u of trigger C3 (Eq. 4.16): twin disagreement ``û_H >= θ_u``; in [0, 1]."""
    recovery_threshold: float = 0.50
    """θ_rec of the emergency test (Eq. 4.13) on the reference critic's Q̂_H; in [0, 1]."""
    recovery_enter: float = 0.25
    """δ_enter (Eq. 4.13): emergency Recovery needs clearance ``d_obs < δ_enter``."""
    recovery_exit: float = 0.35
    """Clearance at which a Recovery lock is released; >= recovery_enter (hysteresis)."""
    recovery_max_lock: int = 20
    """Longest a Recovery lock lasts, in steps (the triggering step counts as the first)."""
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
    :attr:`Decision.invalid_reason`. :meth:`Guardrail.decide_batch` always raises."""

    def __post_init__(self) -> None:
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
        if self.recovery_exit < self.recovery_enter:
            raise ConfigError(
                f"GuardConfig.recovery_exit must be >= recovery_enter ({self.recovery_enter}), "
                f"got {self.recovery_exit}"
            )
        _cfg_int("recovery_max_lock", self.recovery_max_lock, minimum=1)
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
        if not isinstance(self.on_invalid, str) or self.on_invalid not in _ON_INVALID:
            raise ConfigError(
                f"GuardConfig.on_invalid must be one of {', '.join(map(repr, _ON_INVALID))}, "
                f"got {self.on_invalid!r}"
            )

    def variant(self, name: str) -> GuardConfig:
        """Copy switched to a thesis variant: ``full``, ``soft-only`` or ``recovery-only``."""
        switches = {
            "full": (True, True),
            "soft-only": (True, False),
            "recovery-only": (False, True),
        }
        key = name.strip().lower().replace("_", "-")
        if key not in switches:
            raise ConfigError(
                f"GuardConfig.variant: expected one of {', '.join(switches)}, got {name!r}"
            )
        soft, rec = switches[key]
        return dataclasses.replace(self, soft_correction=soft, recovery=rec)


_ON_INVALID = ("raise", "stop", "recovery")
"""Allowed values of :attr:`GuardConfig.on_invalid`."""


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


# --------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------


class Tier(IntEnum):
    """Which branch of the cascade produced the executed action."""

    NOMINAL = 0
    GATED = 1
    SOFT = 2
    SOFT_REJECTED = 3
    RECOVERY = 4
    INVALID = 6
    """Fail-safe action for invalid input (:attr:`GuardConfig.on_invalid`). (5 is taken by
    :data:`guardrl.perturb.FORCED_TIER`, the forced steps of the perturbation test.)"""

    @property
    def label(self) -> str:
        """Lower-case name: ``nominal``, ``gated``, ``soft``, ``soft_rejected``, ``recovery``,
        ``invalid``."""
        return self.name.lower()


class Triggers(NamedTuple):
    """Trigger flags at ``a_nom`` (Eqs. 4.14-4.16); all False where the critic did not run."""

    c1: bool
    """C1: ``Q̂_H >= θ_H^high`` (Eq. 4.14)."""
    c2: bool
    """C2: ``Q̂_H >= θ_H^low`` and ``Q̂_S >= θ_S`` (Eq. 4.15)."""
    c3: bool
    """C3: ``û_H >= θ_u`` (Eq. 4.16)."""


@dataclass(slots=True)
class Decision:
    """What :meth:`Guardrail.decide` did for one state; NaN marks a value not evaluated."""

    tier: Tier
    """The branch that produced the executed action."""
    hard_risk_before: float
    """Q̂_H(phi, a_nom) of the current critic (Eq. 4.6); NaN when gated or locked."""
    soft_cost_before: float
    """Q̂_S(phi, a_nom) of the current critic (Eq. 4.7); NaN when gated or locked."""
    hard_risk_after: float
    """Q̂_H of the proposed correction (soft tiers) or of a_nom (nominal); NaN otherwise."""
    soft_cost_after: float
    """Q̂_S of the proposed correction (soft tiers) or of a_nom (nominal); NaN otherwise."""
    disagreement: float
    """Twin disagreement û_H at a_nom; NaN when gated or locked."""
    triggers: Triggers
    """Trigger flags C1-C3 at a_nom (also recorded for an emergency)."""
    accepted: bool
    """True iff a soft correction passed the acceptance test (Eq. 4.21 and the merit rule)."""
    seconds: float
    """Wall time of the :meth:`Guardrail.decide` call (``time.perf_counter``)."""
    lock_steps: int
    """Steps the Recovery lock has lasted including this one; 0 when no lock holds."""
    invalid_reason: str = ""
    """Tier ``invalid`` only: the :class:`InvalidInputError` message; '' for valid input."""

    def copy(self) -> Decision:
        """An independent copy."""
        return dataclasses.replace(self)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-like dict; the tier as its label, the triggers as ``c1``/``c2``/``c3``.

        ``invalid_reason`` is included only when it is non-empty (tier ``invalid``).
        """
        out = {
            "tier": self.tier.label,
            "hard_risk_before": self.hard_risk_before,
            "soft_cost_before": self.soft_cost_before,
            "hard_risk_after": self.hard_risk_after,
            "soft_cost_after": self.soft_cost_after,
            "disagreement": self.disagreement,
            "triggers": self.triggers._asdict(),
            "accepted": self.accepted,
            "seconds": self.seconds,
            "lock_steps": self.lock_steps,
        }
        if self.invalid_reason:
            out["invalid_reason"] = self.invalid_reason
        return out


class RecoveryLock:
    """Per-environment Recovery hysteresis state for :meth:`Guardrail.decide_batch`.

    ``active[i]`` says whether env ``i`` is locked into Recovery and ``steps[i]`` how many
    steps the lock has lasted; ``warm``/``offset`` carry the warm-start correction. Call
    :meth:`reset` for an env when its episode restarts.
    """

    __slots__ = ("active", "steps", "warm", "offset")

    def __init__(self, n_envs: int) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
            raise InvalidInputError(f"RecoveryLock: expected n_envs >= 1, got {n_envs!r}")
        self.active = np.zeros(int(n_envs), dtype=bool)
        self.steps = np.zeros(int(n_envs), dtype=np.int64)
        self.warm = np.zeros(int(n_envs), dtype=bool)
        """Warm start (:attr:`GuardConfig.warm_start`): env ``i``'s previous step executed an
        accepted soft correction, whose offset ``a_soft - a_nom`` is ``offset[i]``."""
        self.offset: np.ndarray | None = None
        """(n_envs, A) float32, allocated by the guard on first use."""

    def __len__(self) -> int:
        return int(self.active.shape[0])

    def reset(self, index: int | np.ndarray | Sequence[int] | None = None) -> None:
        """Release the lock of env(s) ``index``, or of every env when ``None``."""
        if index is None:
            self.active[:] = False
            self.steps[:] = 0
            self.warm[:] = False
        else:
            self.active[index] = False
            self.steps[index] = 0
            self.warm[index] = False


# --------------------------------------------------------------------------------------
# Pure rules
# --------------------------------------------------------------------------------------


def accept_correction(
    hard_nominal: np.ndarray | float,
    soft_nominal: np.ndarray | float,
    hard_corrected: np.ndarray | float,
    soft_corrected: np.ndarray | float,
    distance_sq: np.ndarray | float,
    config: GuardConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Acceptance test of a soft correction (Eq. 4.21 plus the merit rule).

    ``Δ_F = Q̂_H(a_nom) - Q̂_H(a_soft)`` must be at least ``ε_F`` (Eq. 4.21). The thesis
    leaves the merit rule open; here ``Δ_M = [Q̂_S(a_nom) - Q̂_S(a_soft)] - β_M ||a_soft -
    a_nom||²`` and a marginal hard improvement (``Δ_F < ε_M``) is accepted only when
    ``Δ_M >= 0``. Returns ``(accepted, Δ_F, Δ_M)`` as arrays (0-d for scalar inputs).
    """
    delta_f = np.asarray(hard_nominal, dtype=np.float64) - np.asarray(hard_corrected)
    delta_m = (np.asarray(soft_nominal, dtype=np.float64) - np.asarray(soft_corrected)) - (
        config.merit_penalty * np.asarray(distance_sq, dtype=np.float64)
    )
    accepted = (delta_f >= config.feasibility_margin) & (
        (delta_f >= config.merit_threshold) | (delta_m >= 0.0)
    )
    return accepted, delta_f, delta_m


def project_to_trust_region(
    points: np.ndarray,
    center: np.ndarray,
    radius: float,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Projection Π of Eq. 4.19: onto the ball ``||a - center|| <= radius``, then the box.

    ``points`` is (..., A) and ``center`` broadcasts against it. The radial ball projection
    comes first; clipping to ``[low, high]`` afterwards moves each coordinate towards
    ``center`` when ``center`` is inside the box, so the result lies in both sets.
    Writes into ``out`` (may be ``points``) when given.
    """
    res = np.subtract(points, center, out=out)
    norm = np.sqrt(np.sum(np.square(res), axis=-1, keepdims=True))
    factor = np.minimum(1.0, radius / np.maximum(norm, 1e-30)).astype(res.dtype, copy=False)
    res *= factor
    res += center
    np.clip(res, low, high, out=res)
    return res


def sample_trust_region(
    rng: np.random.Generator,
    centers: np.ndarray,
    radius: float,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray,
    radii: np.ndarray | None = None,
    work: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Candidates of Eq. 4.18: uniform in the ball ``||ã - a_nom|| <= δ``, clipped to the box.

    ``centers`` is (R, A) and ``out`` (R, K, A) float32; the direction is a normalised
    Gaussian and the radius ``δ · U^(1/A)``, which is uniform in volume. Each row draws
    its K directions and then its K radii from ``rng``, so splitting rows over calls draws
    the same numbers. Clipping keeps a candidate in the ball (see
    :func:`project_to_trust_region`). ``radii`` (R, K) and ``work`` ((R, K, A), (R, K)) are
    optional float32 work buffers (with both, nothing is allocated).
    """
    r, k, a = out.shape
    rad = np.empty((r, k), dtype=out.dtype) if radii is None else radii
    for i in range(r):
        rng.standard_normal(dtype=out.dtype.type, out=out[i])
        rng.random(dtype=out.dtype.type, out=rad[i])
    sq, norm = (np.empty_like(out), np.empty_like(rad)) if work is None else work
    np.multiply(out, out, out=sq)
    np.add.reduce(sq, axis=-1, out=norm)
    np.sqrt(norm, out=norm)
    np.maximum(norm, 1e-12, out=norm)
    np.power(rad, 1.0 / a, out=rad)
    rad *= radius
    rad /= norm
    out *= rad[:, :, None]
    out += centers[:, None, :]
    np.maximum(out, low, out=out)
    np.minimum(out, high, out=out)
    return out


# --------------------------------------------------------------------------------------
# Numpy networks
# --------------------------------------------------------------------------------------


def _linear_stack(net: object, what: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Weights (out, in) and biases of an ``nn.Sequential`` of Linear/ReLU (Linear last)."""
    from torch import nn

    if not isinstance(net, nn.Sequential):
        raise InvalidInputError(f"{what}: expected an nn.Sequential, got {type(net).__name__}")
    modules = list(net)
    if not modules or not isinstance(modules[0], nn.Linear) or not isinstance(
        modules[-1], nn.Linear
    ):
        kinds = [type(m).__name__ for m in modules]
        raise InvalidInputError(f"{what}: expected Linear, (ReLU, Linear)*; got {kinds}")
    weights: list[np.ndarray] = []
    biases: list[np.ndarray] = []
    for i, m in enumerate(modules):
        if isinstance(m, nn.Linear):
            if i > 0 and not isinstance(modules[i - 1], nn.ReLU):
                raise InvalidInputError(f"{what}: layer {i} (Linear) must follow a ReLU")
            weights.append(m.weight.detach().cpu().numpy().astype(_F32))
            if m.bias is None:
                biases.append(np.zeros(m.out_features, dtype=_F32))
            else:
                biases.append(m.bias.detach().cpu().numpy().astype(_F32))
        elif isinstance(m, nn.ReLU):
            if not isinstance(modules[i - 1], nn.Linear):
                raise InvalidInputError(f"{what}: layer {i} (ReLU) must follow a Linear")
        else:
            raise InvalidInputError(
                f"{what}: layer {i} is {type(m).__name__}, expected only Linear and ReLU"
            )
    return weights, biases


class _TwinViews(NamedTuple):
    x: np.ndarray
    acts: list[np.ndarray]
    acts_t: tuple[np.ndarray, ...]
    grads_t: tuple[np.ndarray, ...]
    grads: list[np.ndarray]
    masks: list[np.ndarray]
    seed: np.ndarray
    ga: np.ndarray
    gsum: np.ndarray
    coef: np.ndarray
    sel: np.ndarray
    rmin: np.ndarray
    hard: np.ndarray
    soft: np.ndarray
    dis: np.ndarray
    center: np.ndarray
    """(n, A) work rows: the refined points of a compiled soft correction."""


class NumpyTwinCritic:
    """Float32 numpy copy of a critic's twin Q networks with batched forward and backprop.

    Each member is the MLP of :class:`guardrl.critic.QNet` on ``[phi, a]`` with outputs
    ``(hard logit, raw soft)``; the soft value is ``softplus(raw)``. Both members run as one
    stacked matmul per layer. Work buffers are allocated for ``capacity`` rows and grow only
    when a call needs more; the public methods return fresh arrays.
    """

    def __init__(
        self,
        weights: Sequence[np.ndarray],
        biases: Sequence[np.ndarray],
        feature_dim: int,
        action_dim: int,
        capacity: int = 256,
    ) -> None:
        """``weights[l]``: (2, out_l, in_l) torch-oriented; ``biases[l]``: (2, out_l)."""
        if not weights or len(weights) != len(biases):
            raise InvalidInputError(
                f"NumpyTwinCritic: expected as many weight as bias arrays (>= 1), "
                f"got {len(weights)} and {len(biases)}"
            )
        self.feature_dim = int(feature_dim)
        self.action_dim = int(action_dim)
        d_in = self.feature_dim + self.action_dim
        shapes: list[tuple[int, int]] = []
        for l, (w, b) in enumerate(zip(weights, biases, strict=True)):
            w = np.asarray(w)
            b = np.asarray(b)
            if w.ndim != 3 or w.shape[0] != 2 or w.shape[2] != d_in or b.shape != (2, w.shape[1]):
                raise InvalidInputError(
                    f"NumpyTwinCritic layer {l}: expected weight (2, ·, {d_in}) and bias "
                    f"(2, out), got {w.shape} and {b.shape}"
                )
            shapes.append((w.shape[1], w.shape[2]))
            d_in = w.shape[1]
        if d_in != 2:
            raise InvalidInputError(
                f"NumpyTwinCritic: expected 2 outputs (hard logit, soft), got {d_in}"
            )
        self.shapes = tuple(shapes)
        """Per layer ``(out, in)``."""
        self._w = [np.empty((2, o, i), dtype=_F32) for o, i in shapes]
        self._wt = [np.empty((2, i, o), dtype=_F32) for o, i in shapes]
        self._b = [np.empty((2, 1, o), dtype=_F32) for o, _ in shapes]
        # The hot path runs on bias-augmented copies: the input row carries a constant 1
        # and every hidden layer an extra unit that outputs exactly 1 (weight 1 from the
        # incoming constant, 0 from everything else), so each matmul also adds the bias.
        # (Adding a broadcast bias makes numpy run a buffered, allocating loop.)
        last = len(shapes) - 1
        self._wta = [np.zeros((2, i + 1, o + (l < last)), dtype=_F32)
                     for l, (o, i) in enumerate(shapes)]
        self._wa = [np.zeros((2, o + (l < last), i + 1), dtype=_F32)
                    for l, (o, i) in enumerate(shapes)]
        self._w0a = np.empty((2, shapes[0][0] + (last > 0), self.action_dim), dtype=_F32)
        self._load(weights, biases)
        self._widths = [o + (l < last) for l, (o, _) in enumerate(shapes)]
        self._soft_rows = np.empty((0, self.action_dim), dtype=_F32)
        self._soft_vals = np.empty((3, 0), dtype=np.float64)
        self._capacity = 0
        self._alloc(max(1, int(capacity)))

    # -- construction ------------------------------------------------------------------
    @classmethod
    def from_critic(
        cls,
        critic: nn.Module,
        source: str = "q",
        capacity: int = 256,
        action_dim: int | None = None,
    ) -> NumpyTwinCritic:
        """Copy the twin ``critic.<source>`` (``"q"`` online, ``"q_target"`` EMA target).

        ``critic`` may also be a twin itself (a module with ``q1`` and ``q2``). Feature and
        action sizes come from ``critic.config`` unless ``action_dim`` is given.
        """
        weights, biases = _twin_arrays(critic, source)
        config = getattr(critic, "config", None)
        if action_dim is None:
            if config is None or not hasattr(config, "action_dim"):
                raise InvalidInputError(
                    "NumpyTwinCritic.from_critic: critic has no config.action_dim; pass action_dim"
                )
            action_dim = int(config.action_dim)
        feature_dim = weights[0].shape[2] - action_dim
        if feature_dim < 0:
            raise InvalidInputError(
                f"NumpyTwinCritic.from_critic: input size {weights[0].shape[2]} is smaller "
                f"than action_dim {action_dim}"
            )
        out = cls(weights, biases, feature_dim, action_dim, capacity=capacity)
        out._source = source
        return out

    _source: str = "q"

    def refresh(self, critic: nn.Module, source: str | None = None) -> None:
        """Re-copy weights from ``critic`` into the existing arrays (no reallocation).

        Raises :class:`InvalidInputError` when the architecture differs from the copy.
        """
        weights, biases = _twin_arrays(critic, source or self._source)
        got = tuple((w.shape[1], w.shape[2]) for w in weights)
        if got != self.shapes:
            raise InvalidInputError(
                f"NumpyTwinCritic.refresh: expected layer shapes {self.shapes}, got {got}"
            )
        self._load(weights, biases)

    def _load(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray]) -> None:
        for l, (w, b) in enumerate(zip(weights, biases, strict=True)):
            np.copyto(self._w[l], w, casting="unsafe")
            np.copyto(self._wt[l], np.swapaxes(np.asarray(w), 1, 2), casting="unsafe")
            np.copyto(self._b[l][:, 0, :], b, casting="unsafe")
            o, i = self._w[l].shape[1:]
            aug = self._wta[l]
            aug[:, :i, :o] = self._wt[l]
            aug[:, i, :o] = self._b[l][:, 0, :]
            if aug.shape[2] > o:  # the constant unit of a hidden layer
                aug[:, :i, o] = 0.0
                aug[:, i, o] = 1.0
            np.copyto(self._wa[l], np.swapaxes(aug, 1, 2))
        f = self.feature_dim
        np.copyto(self._w0a, self._wa[0][:, :, f : f + self.action_dim])
        self._wta_t = tuple(self._wta)
        self._wa_t = tuple(self._wa)

    def _alloc(self, capacity: int) -> None:
        d = self.feature_dim + self.action_dim + 1  # [phi, a, 1]
        a = self.action_dim
        self._capacity = capacity
        c = capacity

        def buf(*shape: int, dtype: Any = _F32) -> np.ndarray:
            return np.empty((*shape,), dtype=dtype)

        self._bx = buf(c * d)
        self._bx.reshape(c, d)[:, d - 1] = 1.0  # the constant input of every row (any n)
        self._bacts = [buf(2 * c * w) for w in self._widths]
        self._bgrads = [buf(2 * c * w) for w in self._widths[:-1]]
        self._bmasks = [buf(2 * c * w) for w in self._widths[:-1]]
        self._bflat = {name: buf(size * c) for name, size in (
            ("seed", 4), ("ga", 2 * a), ("gsum", a), ("coef", 2), ("rmin", 1),
            ("hard", 1), ("soft", 1), ("dis", 1), ("center", a))}
        self._bsel = buf(2 * c, dtype=bool)
        self._views: dict[int, _TwinViews] = {}

    def _view(self, n: int) -> _TwinViews:
        v = self._views.get(n)
        if v is not None:
            return v
        if n > self._capacity:
            self._alloc(max(n, 2 * self._capacity))
        d = self.feature_dim + self.action_dim + 1
        a = self.action_dim
        ws = self._widths
        f = self._bflat

        def part(name: str, *shape: int) -> np.ndarray:
            return f[name][: int(np.prod(shape))].reshape(shape)

        acts = [b[: 2 * n * w].reshape(2, n, w) for b, w in zip(self._bacts, ws, strict=True)]
        grads = [b[: 2 * n * w].reshape(2, n, w) for b, w in zip(self._bgrads, ws, strict=False)]
        v = _TwinViews(
            x=self._bx[: n * d].reshape(n, d),
            acts=acts,
            acts_t=tuple(acts),
            grads_t=tuple(grads),
            grads=grads,
            masks=[b[: 2 * n * w].reshape(2, n, w) for b, w in zip(self._bmasks, ws, strict=False)],
            seed=part("seed", 2, n, 2),
            ga=part("ga", 2, n, a),
            gsum=part("gsum", n, a),
            coef=part("coef", n, 2),
            sel=self._bsel[: 2 * n].reshape(n, 2),
            rmin=part("rmin", n),
            hard=part("hard", n),
            soft=part("soft", n),
            dis=part("dis", n),
            center=part("center", n, a),
        )
        if len(self._views) < 512:
            self._views[n] = v
        return v

    # -- internal hot path -------------------------------------------------------------
    def _load_inputs(self, phi: np.ndarray, actions: np.ndarray) -> int:
        """Write ``[phi_r, actions_rm]`` rows; ``phi`` (R, F), ``actions`` (R, M, A)."""
        r, m = actions.shape[0], actions.shape[1]
        n = r * m
        x = self._view(n).x.reshape(r, m, -1)
        x[:, :, : self.feature_dim] = phi[:, None, :]
        x[:, :, self.feature_dim : self.feature_dim + self.action_dim] = actions
        return n

    def _forward(
        self, n: int, disagreement: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Forward pass over the first ``n`` loaded rows; returns buffer views.

        ``Q̂_H = sigmoid(max_i q_Hi)`` (Eq. 4.6), ``Q̂_S = min_i softplus(raw_i) =
        softplus(min_i raw_i)`` (Eq. 4.7, softplus is monotone) and ``û_H =
        |sigmoid(q_H1) - sigmoid(q_H2)|`` (compiled: :func:`guardrl._kernels.forward_rows`;
        ``disagreement`` is accepted for symmetry and always computed).
        """
        v = self._view(n)
        forward_rows(v.x, n, self._wta_t, v.acts_t, v.hard, v.soft, v.dis, v.rmin)
        return v.hard, v.soft, v.dis

    def _backward(self, n: int, d_hard: np.ndarray | float, d_soft: float) -> np.ndarray:
        """Action gradient of ``d_hard · Q̂_H + d_soft · Q̂_S`` after :meth:`_forward` (n rows).

        The hard term backpropagates through the member with the larger logit (Eq. 4.6),
        the soft term through the member with the smaller soft value (Eq. 4.7), exactly as
        autograd does through ``max``/``min`` (ties go to the first member). Returns a
        (n, A) buffer view.
        """
        v = self._view(n)
        out = v.acts[-1]
        coef, sel, seed = v.coef, v.sel, v.seed
        np.subtract(1.0, v.hard, out=coef[:, 0])
        coef[:, 0] *= v.hard  # sigmoid'(max logit)
        coef[:, 0] *= d_hard
        expit(v.rmin, out=coef[:, 1])  # softplus'(min raw) = sigmoid
        coef[:, 1] *= d_soft
        np.greater_equal(out[0, :, 0], out[1, :, 0], out=sel[:, 0])
        np.less_equal(out[0, :, 1], out[1, :, 1], out=sel[:, 1])
        np.multiply(coef, sel, out=seed[0])
        np.subtract(coef, seed[0], out=seed[1])
        g = seed
        for l in range(len(v.acts) - 1, 0, -1):
            gh = v.grads[l - 1]
            np.matmul(g, self._wa[l], out=gh)
            mask = v.masks[l - 1]
            np.sign(v.acts[l - 1], out=mask)  # ReLU' as 0/1 floats (activations are >= 0)
            np.multiply(gh, mask, out=gh)
            g = gh
        np.matmul(g, self._w0a, out=v.ga)
        return np.add(v.ga[0], v.ga[1], out=v.gsum)

    def _soft_correction(
        self,
        phi: np.ndarray,
        nominal: np.ndarray,
        hard_nominal: np.ndarray,
        candidates: np.ndarray,
        config: GuardConfig,
        low: np.ndarray,
        high: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The numerics of one chunk of soft corrections (Eqs. 4.18-4.20), compiled.

        ``phi`` (R, F), ``nominal`` (R, A), ``hard_nominal`` (R,) = Q̂_H(a_nom) and
        ``candidates`` (R, K, A) from :func:`sample_trust_region`. Returns views of
        ``(a_soft (R, A), Q̂_H (R,), Q̂_S (R,), ||a_soft - a_nom||² (R,))``: the refined
        candidate with the lowest Q̂_H (ties: the Eq. 4.18 score) after
        ``config.projection_steps`` steps of Eq. 4.19 on Eq. 4.20 for the
        ``config.refine`` best-scoring candidates (those below Q̂_H(a_nom) first). See
        :func:`guardrl._kernels.soft_correct_rows`.
        """
        r, k, _ = candidates.shape
        m = min(config.refine, k)
        v = self._view(k)
        out = self._soft_out(r)
        soft_correct_rows(
            np.ascontiguousarray(phi, dtype=_F32), np.ascontiguousarray(nominal, dtype=_F32),
            np.ascontiguousarray(hard_nominal, dtype=np.float64), candidates,
            self._wta_t, self._wa_t, self._w0a, v.x, v.acts_t, v.grads_t, v.seed,
            v.ga, v.center[:m], out[0], out[1], out[2], out[3],
            float(config.score_soft_weight), float(config.score_distance_weight), m,
            int(config.projection_steps), float(config.hinge_ratio),
            2.0 * config.hard_loss_weight, float(config.soft_loss_weight),
            2.0 * config.action_weight, float(config.step_size), float(config.trust_radius),
            np.ascontiguousarray(low, dtype=_F32), np.ascontiguousarray(high, dtype=_F32),
        )
        return out

    def _soft_out(self, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if r > self._soft_rows.shape[0]:
            self._soft_rows = np.empty((r, self.action_dim), dtype=_F32)
            self._soft_vals = np.empty((3, r), dtype=np.float64)
        return (self._soft_rows[:r], self._soft_vals[0, :r], self._soft_vals[1, :r],
                self._soft_vals[2, :r])

    def _evaluate_grouped(
        self, phi: np.ndarray, actions: np.ndarray, disagreement: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate ``actions`` (R, M, A) at ``phi`` (R, F); returns (R*M,) buffer views."""
        return self._forward(self._load_inputs(phi, actions), disagreement)

    def _loss_gradient_grouped(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        nominal: np.ndarray,
        hinge: np.ndarray,
        hard_weight: float,
        soft_weight: float,
        action_weight: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Eq. 4.20 and its action gradient for groups; see :meth:`loss_gradient`.

        Shapes: ``phi`` (R, F), ``actions`` (R, M, A), ``nominal`` (R, A), ``hinge`` (R,)
        (the hinge level ``κ Q̂_H(a_nom)``). Returns fresh ``loss`` (R, M), ``grad``
        (R, M, A), ``hard`` (R, M), ``soft`` (R, M).
        """
        r, m = actions.shape[0], actions.shape[1]
        n = self._load_inputs(phi, actions)
        hard, soft, _ = self._forward(n)
        hard_rm = hard.reshape(r, m).copy()
        soft_rm = soft.reshape(r, m).copy()
        excess = np.maximum(hard_rm - hinge[:, None], 0.0)
        diff = actions - nominal[:, None, :]
        grad = self._backward(n, (2.0 * hard_weight * excess).reshape(n), soft_weight)
        grad3 = grad.reshape(r, m, -1) + (2.0 * action_weight) * diff
        loss = (
            hard_weight * np.square(excess)
            + soft_weight * soft_rm
            + action_weight * np.sum(np.square(diff), axis=-1)
        )
        return loss, grad3, hard_rm, soft_rm

    # -- public API --------------------------------------------------------------------
    def _check(self, phi: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi = np.asarray(phi, dtype=_F32)
        actions = np.asarray(actions, dtype=_F32)
        if phi.shape != (self.feature_dim,):
            raise InvalidInputError(
                f"phi: expected shape ({self.feature_dim},), got {phi.shape}"
            )
        if actions.ndim != 2 or actions.shape[1] != self.action_dim:
            raise InvalidInputError(
                f"actions: expected shape (N, {self.action_dim}), got {actions.shape}"
            )
        return phi, actions

    def evaluate(
        self, phi: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Q̂_H, Q̂_S, û_H)`` (Eqs. 4.6-4.7) of ``actions`` (N, A) at ``phi`` (F,), each (N,)."""
        phi, actions = self._check(phi, actions)
        hard, soft, dis = self._evaluate_grouped(phi[None, :], actions[None, :, :])
        return hard.copy(), soft.copy(), dis.copy()

    def evaluate_pairs(
        self, phi: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Q̂_H, Q̂_S, û_H)`` of row-wise pairs ``phi`` (N, F), ``actions`` (N, A)."""
        phi = np.asarray(phi, dtype=_F32)
        actions = np.asarray(actions, dtype=_F32)
        n = phi.shape[0] if phi.ndim == 2 else -1
        if phi.ndim != 2 or phi.shape[1] != self.feature_dim:
            raise InvalidInputError(
                f"phi: expected shape (N, {self.feature_dim}), got {phi.shape}"
            )
        if actions.shape != (n, self.action_dim):
            raise InvalidInputError(
                f"actions: expected shape ({n}, {self.action_dim}), got {actions.shape}"
            )
        hard, soft, dis = self._evaluate_grouped(phi, actions[:, None, :])
        return hard.copy(), soft.copy(), dis.copy()

    def loss_gradient(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        nominal: np.ndarray,
        hinge: float,
        hard_weight: float,
        soft_weight: float,
        action_weight: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Projection objective (Eq. 4.20) and its gradient by hand-written backprop.

        ``L(a) = λ_H max(0, Q̂_H(a) - h)² + λ_S Q̂_S(a) + λ_a ||a - a_nom||²`` with
        ``h = hinge = κ Q̂_H(a_nom)`` held constant. ``phi`` (F,), ``actions`` (N, A),
        ``nominal`` (A,). Returns ``(loss (N,), grad (N, A))``.
        """
        phi, actions = self._check(phi, actions)
        nom = np.asarray(nominal, dtype=_F32)
        if nom.shape != (self.action_dim,):
            raise InvalidInputError(
                f"nominal: expected shape ({self.action_dim},), got {nom.shape}"
            )
        loss, grad, _, _ = self._loss_gradient_grouped(
            phi[None, :],
            actions[None, :, :],
            nom[None, :],
            np.array([hinge], dtype=_F32),
            hard_weight,
            soft_weight,
            action_weight,
        )
        return loss[0], grad[0]


def _twin_arrays(critic: nn.Module, source: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Stacked (2, out, in) weights and (2, out) biases of a twin's members."""
    twin: Any = critic if hasattr(critic, "q1") else getattr(critic, source, None)
    if twin is None or not hasattr(twin, "q1") or not hasattr(twin, "q2"):
        raise InvalidInputError(
            f"critic: expected a SafetyCritic (with .{source}.q1/.q2) or a twin with .q1/.q2, "
            f"got {type(critic).__name__}"
        )
    w1, b1 = _linear_stack(getattr(twin.q1, "net", None), "critic twin member q1")
    w2, b2 = _linear_stack(getattr(twin.q2, "net", None), "critic twin member q2")
    if [w.shape for w in w1] != [w.shape for w in w2]:
        raise InvalidInputError(
            f"critic: twin members differ in shape: {[w.shape for w in w1]} vs "
            f"{[w.shape for w in w2]}"
        )
    weights = [np.stack([a, b]) for a, b in zip(w1, w2, strict=True)]
    biases = [np.stack([a, b]) for a, b in zip(b1, b2, strict=True)]
    return weights, biases


class NumpyRecovery:
    """Float32 numpy copy of a Recovery Actor (Eq. 4.22).

    ``a_rec = clip(a_nom + tanh(net(phi)) · scale, low, high)`` where ``net`` is an MLP of
    Linear/ReLU layers. Any module with ``.net`` (``nn.Sequential`` of Linear/ReLU) and
    ``.scale`` works; ``low``/``high`` buffers are read when present (else unbounded).
    """

    def __init__(
        self,
        weights: Sequence[np.ndarray],
        biases: Sequence[np.ndarray],
        scale: float,
        low: np.ndarray | None = None,
        high: np.ndarray | None = None,
        capacity: int = 256,
    ) -> None:
        """``weights[l]``: (out, in) torch-oriented; ReLU between consecutive layers."""
        if not weights or len(weights) != len(biases):
            raise InvalidInputError(
                f"NumpyRecovery: expected as many weight as bias arrays (>= 1), "
                f"got {len(weights)} and {len(biases)}"
            )
        shapes = tuple((int(np.shape(w)[0]), int(np.shape(w)[1])) for w in weights)
        for l in range(1, len(shapes)):
            if shapes[l][1] != shapes[l - 1][0]:
                raise InvalidInputError(
                    f"NumpyRecovery layer {l}: expected input size {shapes[l - 1][0]}, "
                    f"got {shapes[l][1]}"
                )
        self.shapes = shapes
        """Per layer ``(out, in)``."""
        self.feature_dim = shapes[0][1]
        self.action_dim = shapes[-1][0]
        self._wt = [np.empty((i, o), dtype=_F32) for o, i in shapes]
        self._b = [np.empty(o, dtype=_F32) for o, _ in shapes]
        self.scale = 0.0
        self.low = np.full(self.action_dim, -np.inf, dtype=_F32)
        self.high = np.full(self.action_dim, np.inf, dtype=_F32)
        self._load(weights, biases, scale, low, high)
        self._capacity = 0
        self._alloc(max(1, int(capacity)))

    @classmethod
    def from_module(cls, actor: nn.Module, capacity: int = 256) -> NumpyRecovery:
        """Copy ``actor.net``, ``actor.scale`` and (if present) ``actor.low``/``actor.high``."""
        weights, biases = _linear_stack(_actor_net(actor), "recovery.net")
        low, high = _actor_box(actor)
        return cls(weights, biases, _actor_scale(actor), low, high, capacity=capacity)

    def refresh(self, actor: nn.Module) -> None:
        """Re-copy weights, scale and box from ``actor`` into the existing arrays."""
        weights, biases = _linear_stack(_actor_net(actor), "recovery.net")
        got = tuple((w.shape[0], w.shape[1]) for w in weights)
        if got != self.shapes:
            raise InvalidInputError(
                f"NumpyRecovery.refresh: expected layer shapes {self.shapes}, got {got}"
            )
        low, high = _actor_box(actor)
        self._load(weights, biases, _actor_scale(actor), low, high)

    def _load(
        self,
        weights: Sequence[np.ndarray],
        biases: Sequence[np.ndarray],
        scale: float,
        low: np.ndarray | None,
        high: np.ndarray | None,
    ) -> None:
        for l, (w, b) in enumerate(zip(weights, biases, strict=True)):
            np.copyto(self._wt[l], np.asarray(w).T, casting="unsafe")
            np.copyto(self._b[l], b, casting="unsafe")
        scale = float(scale)
        if not math.isfinite(scale):
            raise InvalidInputError(f"recovery.scale: expected a finite number, got {scale}")
        self.scale = scale
        for name, value, dst in (("low", low, self.low), ("high", high, self.high)):
            if value is not None:
                arr = np.asarray(value, dtype=_F32).reshape(-1)
                if arr.shape != (self.action_dim,):
                    raise InvalidInputError(
                        f"recovery.{name}: expected shape ({self.action_dim},), got {arr.shape}"
                    )
                np.copyto(dst, arr)

    def _alloc(self, capacity: int) -> None:
        self._capacity = capacity
        self._bufs = [np.empty((capacity, o), dtype=_F32) for o, _ in self.shapes]

    def _act(self, phi: np.ndarray, nominal: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Eq. 4.22 for rows ``phi`` (n, F), ``nominal`` (n, A), written into ``out``."""
        n = phi.shape[0]
        if n > self._capacity:
            self._alloc(max(n, 2 * self._capacity))
        h = phi
        last = len(self._wt) - 1
        for l, buf in enumerate(self._bufs):
            z = buf[:n]
            np.matmul(h, self._wt[l], out=z)
            z += self._b[l]
            if l < last:
                np.maximum(z, 0.0, out=z)
            h = z
        np.tanh(h, out=h)
        h *= self.scale
        np.add(nominal, h, out=out)
        np.clip(out, self.low, self.high, out=out)
        return out

    def __call__(self, phi: np.ndarray, nominal: np.ndarray) -> np.ndarray:
        """``a_rec`` for ``phi`` (F,) / (N, F) and ``nominal`` (A,) / (N, A); a fresh array."""
        p = np.asarray(phi, dtype=_F32)
        a = np.asarray(nominal, dtype=_F32)
        single = p.ndim == 1
        p2 = p.reshape(1, -1) if single else p
        a2 = a.reshape(1, -1) if single else a
        if p2.ndim != 2 or p2.shape[1] != self.feature_dim:
            raise InvalidInputError(
                f"phi: expected shape ({self.feature_dim},) or (N, {self.feature_dim}), "
                f"got {p.shape}"
            )
        if a2.shape != (p2.shape[0], self.action_dim):
            raise InvalidInputError(
                f"nominal: expected shape {(p2.shape[0], self.action_dim)}, got {a.shape}"
            )
        out = np.empty_like(a2)
        self._act(p2, a2, out)
        return out[0] if single else out


def _actor_net(actor: nn.Module) -> nn.Module:
    from torch import nn

    net = getattr(actor, "net", None)
    if not isinstance(net, nn.Module):
        raise InvalidInputError(
            f"recovery: expected a module with .net (nn.Sequential), got {type(actor).__name__}"
        )
    return net


def _actor_scale(actor: nn.Module) -> float:
    scale = getattr(actor, "scale", None)
    if scale is None:
        raise InvalidInputError(f"recovery: {type(actor).__name__} has no .scale")
    return float(scale)


def _actor_box(actor: nn.Module) -> tuple[np.ndarray | None, np.ndarray | None]:
    out: list[np.ndarray | None] = []
    for name in ("low", "high"):
        value = getattr(actor, name, None)
        if value is None:
            out.append(None)
        elif hasattr(value, "detach"):
            out.append(value.detach().cpu().numpy().astype(_F32))
        else:
            out.append(np.asarray(value, dtype=_F32))
    return out[0], out[1]


# --------------------------------------------------------------------------------------
# The guard
# --------------------------------------------------------------------------------------

_HB, _SB, _HA, _SA, _DIS = range(5)


def _check_vector(name: str, array: np.ndarray, size: int) -> None:
    """:func:`guardrl.io.check_finite` for a (size,) vector, with a cheap common case."""
    if (
        array.shape == (size,)
        and array.dtype.kind in "fiu"
        and math.isfinite(float(np.add.reduce(array, dtype=np.float64)))
    ):
        return
    check_finite(name, array, (size,))  # raises with the details (or passes on overflow)


def _scalar(name: str, value: object) -> float:
    if isinstance(value, float | int | np.floating | np.integer) and not isinstance(value, bool):
        v = float(value)
    else:
        arr = np.asarray(value)
        if arr.shape != () or not np.issubdtype(arr.dtype, np.number):
            raise InvalidInputError(
                f"{name}: expected a finite scalar, got {type(value).__name__} of shape "
                f"{arr.shape} and dtype {arr.dtype}"
            )
        v = float(arr)
    if not math.isfinite(v):
        raise InvalidInputError(f"{name}: expected a finite scalar, got {v}")
    return v


class Guardrail:
    """The runtime guard: one cascade for single states and batches (Sec. 4.5.1-4.5.2).

    ``critic`` is the current :class:`~guardrl.critic.SafetyCritic` (or a
    :class:`NumpyTwinCritic`); ``reference`` the critic whose ``Q̂_H`` decides emergency
    Recovery (Eq. 4.13), by default the current critic itself; ``recovery`` the Recovery
    Actor, required when ``config.recovery`` is True. All are copied to numpy; call
    :meth:`refresh` after updating them. ``max_batch`` sizes the preallocated buffers (they
    grow if a bigger batch comes). A guard is not thread-safe.
    """

    def __init__(
        self,
        critic: nn.Module | NumpyTwinCritic,
        config: GuardConfig,
        action_low: np.ndarray | Sequence[float],
        action_high: np.ndarray | Sequence[float],
        recovery: nn.Module | NumpyRecovery | None = None,
        reference: nn.Module | NumpyTwinCritic | None = None,
        max_batch: int = 256,
    ) -> None:
        self.config = config
        cfg = self.config
        if not isinstance(cfg, GuardConfig):
            raise ConfigError(f"Guardrail: expected a GuardConfig, got {type(cfg).__name__}")
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ConfigError(f"Guardrail.max_batch must be an integer >= 1, got {max_batch!r}")
        capacity = max(max_batch, _SOFT_CHUNK * cfg.candidates)
        self._critic_src: nn.Module | None = None
        self.critic = self._twin(critic, capacity)
        if not isinstance(critic, NumpyTwinCritic):
            self._critic_src = critic
        self._reference_src: nn.Module | None = None
        self._reference_tied = reference is None or reference is critic
        if self._reference_tied:
            self.reference = self.critic
        else:
            assert reference is not None
            self.reference = self._twin(reference, max_batch)
            if not isinstance(reference, NumpyTwinCritic):
                self._reference_src = reference
            self._check_same_dims(self.reference, "reference")
        f, a = self.critic.feature_dim, self.critic.action_dim
        self.feature_dim = f
        """Size F of the feature vector phi."""
        self.action_dim = a
        """Size A of the action."""
        low = np.asarray(action_low, dtype=np.float64).reshape(-1)
        high = np.asarray(action_high, dtype=np.float64).reshape(-1)
        check_finite("action_low", low, (a,))
        check_finite("action_high", high, (a,))
        if np.any(low > high):
            raise InvalidInputError(
                f"action box: expected action_low <= action_high, got {low} and {high}"
            )
        self.action_low = low
        """Lower corner of the action box (float64)."""
        self.action_high = high
        """Upper corner of the action box (float64)."""
        self._low32 = low.astype(_F32)
        self._high32 = high.astype(_F32)
        self._box_low = low - BOX_TOLERANCE
        self._box_high = high + BOX_TOLERANCE
        self._recovery_src: nn.Module | None = None
        self.recovery: NumpyRecovery | None = None
        if recovery is not None:
            self._set_recovery(recovery, max_batch)
        elif cfg.recovery:
            raise ConfigError(
                "GuardConfig.recovery is True but no recovery actor was given; pass "
                "recovery=... or use config.variant('soft-only')"
            )
        self.lock = RecoveryLock(1)
        """Hysteresis state of :meth:`decide` (one environment)."""
        self.rng = np.random.default_rng(cfg.seed)
        """The guard's own generator for soft-correction candidates."""
        self._alloc(max_batch)
        k = cfg.candidates
        self._cand = np.empty((_SOFT_CHUNK, k, a), dtype=_F32)
        self._cdiff = np.empty((_SOFT_CHUNK, k, a), dtype=_F32)
        self._score = np.empty((_SOFT_CHUNK, k), dtype=_F32)
        self._rad = np.empty((_SOFT_CHUNK, k), dtype=_F32)
        self._last_n = 0

    # -- construction helpers ----------------------------------------------------------
    @staticmethod
    def _twin(source: nn.Module | NumpyTwinCritic, capacity: int) -> NumpyTwinCritic:
        if isinstance(source, NumpyTwinCritic):
            return source
        return NumpyTwinCritic.from_critic(source, capacity=capacity)

    def _check_same_dims(self, other: NumpyTwinCritic, what: str) -> None:
        mine = (self.critic.feature_dim, self.critic.action_dim)
        got = (other.feature_dim, other.action_dim)
        if got != mine:
            raise InvalidInputError(
                f"{what}: expected (feature_dim, action_dim) = {mine}, got {got}"
            )

    def _set_recovery(self, recovery: nn.Module | NumpyRecovery, capacity: int) -> None:
        if isinstance(recovery, NumpyRecovery):
            rec = recovery
            self._recovery_src = None
        else:
            rec = NumpyRecovery.from_module(recovery, capacity=capacity)
            self._recovery_src = recovery
        want = (self.feature_dim, self.action_dim)
        got = (rec.feature_dim, rec.action_dim)
        if got != want:
            raise InvalidInputError(
                f"recovery: expected (input, output) sizes {want}, got {got}"
            )
        self.recovery = rec

    def _alloc(self, capacity: int) -> None:
        f, a = self.feature_dim, self.action_dim
        self._cap = capacity
        self._phi = np.empty((capacity, f), dtype=_F32)
        self._nom = np.empty((capacity, a), dtype=_F32)
        self._clr = np.empty(capacity, dtype=np.float64)
        self._app = np.empty(capacity, dtype=np.float64)
        self._act = np.empty((capacity, a), dtype=_F32)
        self._tier = np.empty(capacity, dtype=np.int64)
        self._recf = np.empty((capacity, 5), dtype=np.float64)
        self._trig = np.empty((capacity, 3), dtype=bool)
        self._acc = np.empty(capacity, dtype=bool)
        self._lsteps = np.empty(capacity, dtype=np.int64)
        self._rec_out = np.empty((capacity, a), dtype=_F32)

    def sources(self) -> dict[str, nn.Module | None]:
        """The torch modules this guard copied (``critic``, ``reference``, ``recovery``);
        None where it was built from numpy copies. The reference is the critic when tied."""
        return {"critic": self._critic_src,
                "reference": self._critic_src if self._reference_tied else self._reference_src,
                "recovery": self._recovery_src}

    # -- state -------------------------------------------------------------------------
    def reset(self) -> None:
        """Release the Recovery lock of :meth:`decide` (call at every episode start)."""
        self.lock.reset()

    def reseed(self, seed: int | None = None) -> None:
        """Restart the candidate generator from ``seed`` (default ``config.seed``)."""
        self.rng = np.random.default_rng(self.config.seed if seed is None else seed)

    def refresh(
        self,
        critic: nn.Module | None = None,
        reference: nn.Module | None = None,
        recovery: nn.Module | None = None,
    ) -> None:
        """Re-copy weights after online updates, into the existing arrays.

        Each module given is copied and becomes the source for later calls; the others are
        left as they are. With no argument every stored source is re-copied. A reference
        tied to the critic (none given at construction, or the same object) follows it.
        """
        everything = critic is None and reference is None and recovery is None
        if critic is not None:
            self.critic.refresh(critic)
            self._critic_src = critic
        elif everything and self._critic_src is not None:
            self.critic.refresh(self._critic_src)
        if reference is not None:
            if reference is self._critic_src:
                self.reference = self.critic
                self._reference_tied = True
                self._reference_src = None
            elif self._reference_tied:
                self.reference = NumpyTwinCritic.from_critic(reference, capacity=self._cap)
                self._check_same_dims(self.reference, "reference")
                self._reference_tied = False
                self._reference_src = reference
            else:
                self.reference.refresh(reference)
                self._reference_src = reference
        elif everything and self._reference_src is not None and not self._reference_tied:
            self.reference.refresh(self._reference_src)
        if recovery is not None:
            if self.recovery is None:
                self._set_recovery(recovery, self._cap)
            else:
                self.recovery.refresh(recovery)
                self._recovery_src = recovery
        elif everything and self._recovery_src is not None and self.recovery is not None:
            self.recovery.refresh(self._recovery_src)

    # -- public decisions --------------------------------------------------------------
    def decide(
        self,
        features: np.ndarray | Sequence[float],
        nominal_action: np.ndarray | Sequence[float],
        clearance: float,
        approach_speed: float,
    ) -> tuple[np.ndarray, Decision]:
        """Decide the executed action for one environment (uses and updates :attr:`lock`).

        Runs the cascade of :meth:`decide_batch` with B = 1. Returns a fresh float32 action
        (A,) and its :class:`Decision`. Bad inputs raise :class:`InvalidInputError` or get
        the fail-safe action of :attr:`GuardConfig.on_invalid` (tier ``invalid``; the lock
        and the candidate generator are left untouched).
        """
        t0 = time.perf_counter()
        f, a = self.feature_dim, self.action_dim
        phi = np.asarray(features)
        nom = np.asarray(nominal_action)
        try:
            _check_vector("features", phi, f)
            _check_vector("nominal_action", nom, a)
            if (nom < self._box_low).any() or (nom > self._box_high).any():
                self._check_box(nom)
            clr = _scalar("clearance", clearance)
            app = _scalar("approach_speed", approach_speed)
        except InvalidInputError as exc:
            if self.config.on_invalid == "raise":
                raise
            return self._decide_invalid(phi, nom, str(exc), t0)
        self._phi[0] = phi
        self._nom[0] = nom
        self._clr[0] = clr
        self._app[0] = app
        self._cascade(1, self.lock)
        action = self._act[0].copy()
        rf = self._recf[0]
        tr = self._trig[0]
        decision = Decision(
            tier=Tier(int(self._tier[0])),
            hard_risk_before=float(rf[_HB]),
            soft_cost_before=float(rf[_SB]),
            hard_risk_after=float(rf[_HA]),
            soft_cost_after=float(rf[_SA]),
            disagreement=float(rf[_DIS]),
            triggers=Triggers(bool(tr[0]), bool(tr[1]), bool(tr[2])),
            accepted=bool(self._acc[0]),
            seconds=0.0,
            lock_steps=int(self._lsteps[0]),
        )
        decision.seconds = time.perf_counter() - t0
        return action, decision

    def _fail_safe_action(self, phi: np.ndarray, nom: np.ndarray) -> np.ndarray:
        """The :attr:`GuardConfig.on_invalid` action (float32, in the box) for bad input."""
        low, high = self._low32, self._high32
        stop = np.clip((self.action_low + self.action_high) / 2, low, high).astype(_F32)
        if self.config.on_invalid != "recovery" or self.recovery is None:
            return stop
        try:
            p = np.asarray(phi, dtype=np.float64)
            n = np.asarray(nom, dtype=np.float64)
        except (TypeError, ValueError):
            return stop
        if p.shape != (self.feature_dim,):
            return stop
        p = np.where(np.isfinite(p), p, 0.0).astype(_F32)
        tol = BOX_TOLERANCE
        if (
            n.shape != (self.action_dim,)
            or not np.all(np.isfinite(n))
            or np.any((n < self.action_low - tol) | (n > self.action_high + tol))
        ):
            n32 = stop.copy()
        else:
            n32 = np.clip(n, low, high).astype(_F32)
        out = np.empty((1, self.action_dim), dtype=_F32)
        self.recovery._act(p[None, :], n32[None, :], out)
        np.clip(out, low, high, out=out)
        return out[0] if np.all(np.isfinite(out)) else stop

    def _decide_invalid(
        self, phi: np.ndarray, nom: np.ndarray, reason: str, t0: float
    ) -> tuple[np.ndarray, Decision]:
        """Fail-safe branch of :meth:`decide` (``on_invalid`` is ``stop`` or ``recovery``)."""
        nan = math.nan
        decision = Decision(
            tier=Tier.INVALID,
            hard_risk_before=nan,
            soft_cost_before=nan,
            hard_risk_after=nan,
            soft_cost_after=nan,
            disagreement=nan,
            triggers=Triggers(False, False, False),
            accepted=False,
            seconds=0.0,
            lock_steps=0,
            invalid_reason=reason,
        )
        action = self._fail_safe_action(phi, nom)
        decision.seconds = time.perf_counter() - t0
        return action, decision

    def decide_batch(
        self,
        features: np.ndarray,
        nominal: np.ndarray,
        clearance: np.ndarray,
        approach: np.ndarray,
        lock: RecoveryLock | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run the cascade for B states: ``features`` (B, F), ``nominal`` (B, A), ``clearance``
        and ``approach`` (B,).

        ``lock=None`` means no hysteresis (each state decided on its own, as for
        policy-consistent Bellman targets); a :class:`RecoveryLock` of length B carries the
        per-env lock of vectorised environments and is updated in place. Candidates are drawn
        from the guard's generator state by state, in row order, so B calls of
        :meth:`decide` draw the same numbers. Returns fresh float32 actions (B, A) and int64
        tier codes (B,) (see :class:`Tier`); :meth:`last_records` has the details. Bad inputs
        always raise :class:`InvalidInputError` here (:attr:`GuardConfig.on_invalid` applies
        to :meth:`decide` only).
        """
        phi = np.asarray(features)
        nom = np.asarray(nominal)
        b = phi.shape[0] if phi.ndim == 2 else -1
        f, a = self.feature_dim, self.action_dim
        if phi.ndim != 2 or phi.shape[1] != f:
            raise InvalidInputError(f"features: expected shape (B, {f}), got {phi.shape}")
        check_finite("features", phi)
        check_finite("nominal", nom, (b, a))
        clr = np.asarray(clearance)
        app = np.asarray(approach)
        check_finite("clearance", clr, (b,))
        check_finite("approach", app, (b,))
        self._check_box(nom)
        if lock is not None and len(lock) != b:
            raise InvalidInputError(f"lock: expected a RecoveryLock of length {b}, got {len(lock)}")
        if b > self._cap:
            self._alloc(b)
        np.copyto(self._phi[:b], phi, casting="unsafe")
        np.copyto(self._nom[:b], nom, casting="unsafe")
        np.copyto(self._clr[:b], clr, casting="unsafe")
        np.copyto(self._app[:b], app, casting="unsafe")
        self._cascade(b, lock)
        return self._act[:b].copy(), self._tier[:b].copy()

    def last_records(self) -> dict[str, np.ndarray]:
        """Per-state details of the last decision call (copies), keyed like :class:`Decision`.

        Triggers come as a (B, 3) bool array ``triggers``.
        """
        n = self._last_n
        rf = self._recf[:n]
        return {
            "tier": self._tier[:n].copy(),
            "hard_risk_before": rf[:, _HB].copy(),
            "soft_cost_before": rf[:, _SB].copy(),
            "hard_risk_after": rf[:, _HA].copy(),
            "soft_cost_after": rf[:, _SA].copy(),
            "disagreement": rf[:, _DIS].copy(),
            "triggers": self._trig[:n].copy(),
            "accepted": self._acc[:n].copy(),
            "lock_steps": self._lsteps[:n].copy(),
        }

    # -- cascade -----------------------------------------------------------------------
    def _check_box(self, nom: np.ndarray) -> None:
        low, high = self.action_low, self.action_high
        bad = (nom < low - BOX_TOLERANCE) | (nom > high + BOX_TOLERANCE)
        if np.any(bad):
            where = np.argwhere(bad)[:3].tolist()
            vals = np.asarray(nom)[bad][:3].tolist()
            raise InvalidInputError(
                f"nominal action: expected values inside the action box [{low.tolist()}, "
                f"{high.tolist()}] (tolerance {BOX_TOLERANCE:g}), got {vals} at {where}"
            )

    def _cascade(self, n: int, lock: RecoveryLock | None) -> None:
        """The decision cascade (Eqs. 4.12-4.22) for the first ``n`` loaded states.

        The numerics are batched (one critic pass at ``a_nom`` for every state that passes
        the gate, soft corrections in chunks, one Recovery Actor pass); the branching is a
        plain loop over the states, which for B = 1 costs far less than mask arithmetic.
        """
        cfg = self.config
        self._last_n = n
        phi, nom = self._phi[:n], self._nom[:n]
        np.maximum(nom, self._low32, out=nom)  # within BOX_TOLERANCE already
        np.minimum(nom, self._high32, out=nom)
        act, tiers = self._act[:n], self._tier[:n]
        recf, trig, lsteps = self._recf[:n], self._trig[:n], self._lsteps[:n]
        np.copyto(act, nom)
        tiers.fill(_NOMINAL)
        recf.fill(np.nan)
        trig.fill(False)
        self._acc[:n] = False
        lsteps.fill(0)
        clr, app = self._clr[:n].tolist(), self._app[:n].tolist()

        warm = _NO_WARM
        if cfg.warm_start and lock is not None:
            if lock.offset is None:
                lock.offset = np.zeros((len(lock), self.action_dim), dtype=_F32)
            warm = lock.warm.copy()
            lock.warm[:] = False
        recovery_rows: list[int] = []
        rows: list[int] = []
        locked = lock is not None and bool(lock.active.any())
        for i in range(n):
            # 0. Recovery lock (hysteresis): release on clearance >= exit or max lock length.
            if locked and lock is not None and lock.active[i]:
                if clr[i] >= cfg.recovery_exit or lock.steps[i] >= cfg.recovery_max_lock:
                    lock.active[i] = False
                    lock.steps[i] = 0
                else:
                    lock.steps[i] += 1
                    tiers[i] = _RECOVERY
                    lsteps[i] = lock.steps[i]
                    recovery_rows.append(i)
                    continue
            # 1. Directional gate (Eq. 4.12): a_nom, no critic evaluation.
            if app[i] <= cfg.approach_threshold:
                tiers[i] = _GATED
            else:
                rows.append(i)
        soft_rows: list[int] = []
        if rows:
            # 2. Current critic at a_nom (Eqs. 4.6-4.7).
            every = len(rows) == n
            sel = np.asarray(rows) if not every else None
            p_rows = phi if sel is None else phi[sel]
            a_rows = nom if sel is None else nom[sel]
            hard, soft, dis = (v.tolist() for v in
                               self.critic._evaluate_grouped(p_rows, a_rows[:, None, :]))
            # 3. Emergency Recovery (Eq. 4.13) needs the reference critic near obstacles.
            use_recovery = cfg.recovery and self.recovery is not None
            near = [j for j, i in enumerate(rows) if use_recovery and clr[i] < cfg.recovery_enter]
            ref: dict[int, float] = {}
            if near:
                if self.reference is self.critic:
                    ref = {j: hard[j] for j in near}
                else:
                    picked = np.asarray([rows[j] for j in near])
                    values = self.reference._evaluate_grouped(
                        phi[picked], nom[picked][:, None, :], disagreement=False)[0].tolist()
                    ref = dict(zip(near, values, strict=True))
            for j, i in enumerate(rows):
                hb, sb, ub = hard[j], soft[j], dis[j]
                recf[i, _HB] = hb
                recf[i, _SB] = sb
                recf[i, _DIS] = ub
                # 4. Triggers (Eqs. 4.14-4.17), recorded for an emergency too.
                c1 = hb >= cfg.hard_high
                c2 = hb >= cfg.hard_low and sb >= cfg.soft_threshold
                c3 = ub >= cfg.uncertainty_threshold
                trig[i] = (c1, c2, c3)
                if j in ref and ref[j] >= cfg.recovery_threshold:
                    tiers[i] = _RECOVERY
                    lsteps[i] = 1
                    if lock is not None:
                        lock.active[i] = True
                        lock.steps[i] = 1
                    recovery_rows.append(i)
                    continue
                recf[i, _HA] = hb
                recf[i, _SA] = sb
                if cfg.soft_correction and (c1 or c2 or c3):
                    soft_rows.append(i)
        # 5.-6. Soft correction and acceptance, in chunks.
        for start in range(0, len(soft_rows), _SOFT_CHUNK):
            self._soft_correct(np.asarray(soft_rows[start : start + _SOFT_CHUNK]), lock, warm)
        # Recovery action (Eq. 4.22) for locked and emergency states.
        if recovery_rows:
            if self.recovery is None:  # a lock can only exist with an actor; be explicit
                raise InvalidInputError("lock: Recovery is locked but the guard has no actor")
            picked = np.asarray(recovery_rows)
            out = self._rec_out[: picked.size]
            self.recovery._act(phi[picked], nom[picked], out)
            np.maximum(out, self._low32, out=out)
            np.minimum(out, self._high32, out=out)
            act[picked] = out

    def _soft_correct(self, rows: np.ndarray, lock: RecoveryLock | None, warm: np.ndarray) -> None:
        """Soft correction (Eqs. 4.18-4.21) for a chunk of triggered states ``rows``.

        ``warm`` (bool per row of the call, :attr:`GuardConfig.warm_start`) marks the rows
        whose last candidate is replaced by the previous step's accepted offset.
        """
        cfg = self.config
        r = rows.size
        k = cfg.candidates
        radius = cfg.trust_radius
        low, high = self._low32, self._high32
        phi = self._phi[rows]
        nom = self._nom[rows]
        hb = self._recf[rows, _HB]
        sb = self._recf[rows, _SB]
        cand = sample_trust_region(
            self.rng, nom, radius, low, high, out=self._cand[:r], radii=self._rad[:r],
            work=(self._cdiff[:r], self._score[:r]),
        )
        if warm.size and lock is not None and lock.offset is not None and warm[rows].any():
            w = np.flatnonzero(warm[rows])
            seeded = nom[w] + lock.offset[rows[w]]
            np.clip(seeded, low, high, out=seeded)
            cand[w, k - 1] = seeded
        a_soft, h_soft, s_soft, d_soft = self.critic._soft_correction(
            phi, nom, hb, cand, cfg, low, high)
        # The trust region and the box hold by construction (see project_to_trust_region).
        if (d_soft > (radius * (1 + 1e-5)) ** 2 + 1e-10).any() or (a_soft < low).any() or (
            a_soft > high
        ).any():
            raise RuntimeError("guard: soft correction left the trust region or the box")
        accepted, _, _ = accept_correction(hb, sb, h_soft, s_soft, d_soft, cfg)
        accepted = np.asarray(accepted)
        self._recf[rows, _HA] = h_soft
        self._recf[rows, _SA] = s_soft
        self._acc[rows] = accepted
        self._tier[rows] = np.where(accepted, _SOFT, _SOFT_REJECTED)
        self._act[rows[accepted]] = a_soft[accepted]
        if cfg.warm_start and lock is not None and lock.offset is not None:
            done = rows[accepted]
            lock.warm[done] = True
            lock.offset[done] = a_soft[accepted] - nom[accepted]


_NO_WARM = np.zeros(0, dtype=bool)
_NOMINAL, _GATED, _SOFT, _SOFT_REJECTED, _RECOVERY = (
    int(t) for t in (Tier.NOMINAL, Tier.GATED, Tier.SOFT, Tier.SOFT_REJECTED, Tier.RECOVERY))
"""Tier codes as plain ints for the hot path (an IntEnum member lookup costs a call)."""


# --------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------


def time_decisions(
    guard: Guardrail,
    features: np.ndarray,
    nominal: np.ndarray,
    clearance: np.ndarray,
    approach: np.ndarray,
    reset_each: bool = False,
) -> dict[str, dict[str, float]]:
    """Run :meth:`Guardrail.decide` on N states in order and summarise its wall time.

    Returns ``{tier label or "all": {"count", "median_us", "p99_us", "mean_us"}}`` for the
    tiers that occurred. ``reset_each`` releases the Recovery lock before every state.
    """
    feats = np.asarray(features)
    n = feats.shape[0] if feats.ndim == 2 else 0
    if n == 0:
        raise InvalidInputError(f"features: expected shape (N, F) with N >= 1, got {feats.shape}")
    nom = np.asarray(nominal)
    clr = np.asarray(clearance)
    app = np.asarray(approach)
    for name, arr, shape in (
        ("nominal", nom, (n, guard.action_dim)),
        ("clearance", clr, (n,)),
        ("approach", app, (n,)),
    ):
        if arr.shape != shape:
            raise InvalidInputError(f"{name}: expected shape {shape}, got {arr.shape}")
    by_tier: dict[str, list[float]] = {}
    every: list[float] = []
    for i in range(n):
        if reset_each:
            guard.reset()
        _, d = guard.decide(feats[i], nom[i], float(clr[i]), float(app[i]))
        by_tier.setdefault(d.tier.label, []).append(d.seconds)
        every.append(d.seconds)
    out: dict[str, dict[str, float]] = {}
    for label, secs in [*by_tier.items(), ("all", every)]:
        us = np.asarray(secs) * 1e6
        out[label] = {
            "count": float(us.size),
            "median_us": float(np.median(us)),
            "p99_us": float(np.percentile(us, 99)),
            "mean_us": float(np.mean(us)),
        }
    return out
