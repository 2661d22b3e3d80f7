"""What the guard reports per decision: :class:`Tier`, :class:`Triggers`, :class:`Decision`,
and the per-environment Recovery hysteresis state :class:`RecoveryLock`."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from guardrl.errors import InvalidInputError

if TYPE_CHECKING:  # torch is imported only to read weights from modules (cold-start cost)
    pass


class Tier(IntEnum):
    """Which branch of the cascade produced the executed action."""

    NOMINAL = 0
    GATED = 1
    SOFT = 2
    SOFT_REJECTED = 3
    RECOVERY = 4
    INVALID = 5
    """Fail-safe action for invalid input (:attr:`GuardConfig.on_invalid`)."""

    @property
    def label(self) -> str:
        """Lower-case name: ``nominal``, ``gated``, ``soft``, ``soft_rejected``, ``recovery``,
        ``invalid``."""
        return self.name.lower()


def critic_evaluated(tier: np.ndarray, lock_steps: np.ndarray) -> np.ndarray:
    """Which recorded decisions evaluated the critic at a_nom: not gated (Eq. 4.12) and not a
    step of a Recovery lock after its first (the entry step runs the critic, later lock
    steps do not)."""
    tier = np.asarray(tier)
    return (tier != int(Tier.GATED)) & ~((tier == int(Tier.RECOVERY))
                                         & (np.asarray(lock_steps) > 1))


class Triggers(NamedTuple):
    """Trigger flags at ``a_nom`` (Eqs. 4.14-4.17); all False where the critic did not run."""

    c1: bool
    """C1: ``Q̂_H >= θ_H^high`` (Eq. 4.15)."""
    c2: bool
    """C2: ``Q̂_H >= θ_H^low`` and ``Q̂_S >= θ_S`` (Eq. 4.16)."""
    c3: bool
    """C3: ``û_H >= θ_u`` (Eq. 4.17)."""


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

    __slots__ = ("active", "steps", "warm", "offset", "handover")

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
        self.handover = np.zeros(int(n_envs), dtype=np.int64)
        """Steps of the hand-over to soft correction left after env ``i``'s last lock
        (:attr:`GuardConfig.recovery_handover`)."""

    def __len__(self) -> int:
        return int(self.active.shape[0])

    def reset(self, index: int | np.ndarray | Sequence[int] | None = None) -> None:
        """Release the lock of env(s) ``index``, or of every env when ``None``."""
        if index is None:
            self.active[:] = False
            self.steps[:] = 0
            self.warm[:] = False
            self.handover[:] = 0
        else:
            self.active[index] = False
            self.steps[index] = 0
            self.warm[index] = False
            self.handover[index] = 0

